"""The certified loss of the actor and the per-task objective built from it (``docs/certificates.md``).

The certified loss reads only the actor's weights ``h`` and one transition ``z = (s, a)``:

    d(h, z) = ||pi_h(s) - a||_inf / max_action,     g(h, z) = clip((d - eps/2) / (eps/2), 0, 1)

a ramp that is 0 below ``eps/2`` and 1 from ``eps`` on, so ``1{d >= eps} <= g <= 1{d > eps/2}``:
a bound on ``E g`` bounds the share of the expert's states where the policy's action is ``eps``
(in units of ``max_action``) or more away from the expert's. No target network, critic or data
statistic enters ``g``; the observation normaliser comes from a split the bound does not use.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pbomac.bounds.kl import kl_inverse_jax
from pbomac.nets.gaussian import Gaussian, mean_forward, mlp_forward


def deviation(pi, action, max_action: float):
    """``||pi - a||_inf / max_action`` over the last axis."""
    return jnp.max(jnp.abs(pi - action), axis=-1) / max_action


def ramp_loss(dev, eps: float):
    """``clip((d - eps/2) / (eps/2), 0, 1)``: between ``1{d >= eps}`` and ``1{d > eps/2}``."""
    half = eps / 2
    return jnp.clip((dev - half) / half, 0.0, 1.0)


def kl_gaussian(post: Gaussian, prior: Gaussian):
    """``KL(Q||P) = 1/2 sum_d [l_P - l_Q - 1 + (exp(l_Q) + (mu_Q - mu_P)^2) exp(-l_P)]`` for mean-field Gaussians."""

    def term(mq, lq, mp, lp):
        return 0.5 * jnp.sum(lp - lq - 1.0 + (jnp.exp(lq) + jnp.square(mq - mp)) * jnp.exp(-lp))

    return sum(jax.tree.leaves(jax.tree.map(term, post.mean, post.log_var, prior.mean, prior.log_var)))


def sample_weights(dist: Gaussian, key) -> list:
    """One draw ``h ~ N(mean, diag(exp(log_var)))`` of every weight."""
    leaves, tree = jax.tree.flatten(dist.mean)
    keys = jax.tree.unflatten(tree, list(jax.random.split(key, len(leaves))))
    return jax.tree.map(
        lambda m, lv, k: m + jnp.exp(0.5 * lv) * jax.random.normal(k, m.shape, m.dtype), dist.mean, dist.log_var, keys
    )


def policy_losses(actor_weights: list, obs, action, max_action: float, eps: float):
    """``g(h, z)`` per row for one weight vector ``h``."""
    pi = max_action * mean_forward(actor_weights, obs, out_act=jnp.tanh)
    return ramp_loss(deviation(pi, action, max_action), eps)


def sampled_actions(post: Gaussian, obs, key, max_action: float):
    """``a_max tanh(f_{h_r}(s_r))`` with an independent ``h_r ~ Q`` for every row (local reparameterisation)."""
    return max_action * mlp_forward(post, obs, key, out_act=jnp.tanh)


def gibbs_losses(post: Gaussian, obs, action, mask, key, samples: int, max_action: float, eps: float, chunk: int = 10):
    """``(1/n) sum_rows mask g(h_{l,r}, z_r)`` for ``samples`` passes ``l`` (shape ``(samples,)``),
    with an independent draw ``h_{l,r} ~ Q`` for every row ``r`` of every pass: the local
    reparameterisation (:func:`pbomac.nets.gaussian.mlp_forward`) is exact for weights drawn
    independently per row, since each layer's pre-activation given its input is then Gaussian with
    the sampled mean and variance. The ``samples * n`` terms are independent, in [0, 1], and their
    means average to ``e_hat_S(Q)``."""
    keys = jax.random.split(key, samples)
    n = mask.sum()

    def one(k):
        pi = sampled_actions(post, obs, k, max_action)
        return jnp.sum(ramp_loss(deviation(pi, action, max_action), eps) * mask) / n

    return jax.lax.map(one, keys, batch_size=min(chunk, samples))


def bound_objective(post: Gaussian, prior: Gaussian, obs, action, key, units, const, max_action: float, eps: float):
    """One task's per-task certificate as a function of ``Q``:
    ``kl^-1(e_hat(Q), (KL(Q||P) + const) / units)``, ``e_hat`` estimated on ``(obs, action)`` with one
    local-reparameterisation draw per row. Returns ``(value, e_hat, KL)``."""
    pi = sampled_actions(post, obs, key, max_action)
    e_hat = jnp.mean(ramp_loss(deviation(pi, action, max_action), eps))
    kl = kl_gaussian(post, prior)
    return task_bound(e_hat, kl, units, const), e_hat, kl


def task_bound(e_hat, kl, units, const):
    """``kl^-1(e_hat, (KL + const) / units)``: the expression of the per-task certificate
    (``const = ln(candidates) + ln xi + ln(1/delta_i)``), in JAX and differentiable."""
    return kl_inverse_jax(e_hat, (kl + const) / units)
