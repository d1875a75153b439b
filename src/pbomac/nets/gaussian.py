"""Mean-field Gaussian MLPs with the local reparameterisation trick (docs/theory.md §1).

A distribution over the weights of an MLP is a :class:`Gaussian`: a pair of pytrees ``mean``
and ``log_var`` of identical structure, each a list of layers ``{"w": (in, out), "b": (out,)}``.
Extra leading axes (a task axis, the twin-critic axis) are handled with ``jax.vmap``.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp


class Gaussian(NamedTuple):
    """``N(mean, diag(exp(log_var)))`` over a pytree of weights."""

    mean: list
    log_var: list


def init_gaussian_mlp(key, sizes: Sequence[int], log_var_mean: float = -10.0, log_var_std: float = 0.1) -> Gaussian:
    """Means ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``, log-variances ``N(log_var_mean, log_var_std^2)``."""
    mean, log_var = [], []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        key, kw, kb, klw, klb = jax.random.split(key, 5)
        bound = 1.0 / jnp.sqrt(fan_in)
        mean.append(
            {
                "w": jax.random.uniform(kw, (fan_in, fan_out), minval=-bound, maxval=bound),
                "b": jax.random.uniform(kb, (fan_out,), minval=-bound, maxval=bound),
            }
        )
        log_var.append(
            {
                "w": log_var_mean + log_var_std * jax.random.normal(klw, (fan_in, fan_out)),
                "b": log_var_mean + log_var_std * jax.random.normal(klb, (fan_out,)),
            }
        )
    return Gaussian(mean, log_var)


def stochastic_linear(x, mean: dict, log_var: dict, key):
    """Local reparameterisation: ``x W_mu + b_mu + eps * sqrt(x^2 exp(W_l) + exp(b_l))``, ``eps ~ N(0, 1)``
    drawn per example and output unit (the exact distribution of the pre-activation)."""
    mu = x @ mean["w"] + mean["b"]
    var = (x * x) @ jnp.exp(log_var["w"]) + jnp.exp(log_var["b"])
    return mu + jnp.sqrt(var) * jax.random.normal(key, mu.shape, mu.dtype)


def mlp_forward(params: Gaussian, x, key=None, out_act=None):
    """ReLU MLP. With ``key`` it samples through the local reparameterisation trick; with
    ``key=None`` it is the mean network."""
    n = len(params.mean)
    keys = [None] * n if key is None else list(jax.random.split(key, n))
    for i, (m, lv, k) in enumerate(zip(params.mean, params.log_var, keys)):
        x = x @ m["w"] + m["b"] if k is None else stochastic_linear(x, m, lv, k)
        if i < n - 1:
            x = jax.nn.relu(x)
    return x if out_act is None else out_act(x)


def mean_forward(mean: list, x, out_act=None):
    """The mean network from the ``mean`` pytree alone (target networks keep only means)."""
    n = len(mean)
    for i, m in enumerate(mean):
        x = x @ m["w"] + m["b"]
        if i < n - 1:
            x = jax.nn.relu(x)
    return x if out_act is None else out_act(x)
