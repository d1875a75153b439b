"""Mean-field Gaussian MLPs with the local reparameterisation trick (docs/theory.md §1).

A distribution over the weights of an MLP is a :class:`Gaussian`: a pair of pytrees ``mean``
and ``log_var`` of identical structure, each a list of layers ``{"w": (in, out), "b": (out,)}``.
Extra leading axes (a task axis, the twin-critic axis) are handled with ``jax.vmap``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


class Gaussian(NamedTuple):
    """``N(mean, diag(exp(log_var)))`` over a pytree of weights."""

    mean: Any  # a pytree: a list of layers, or one array (algos.latent's Gaussians over z)
    log_var: Any


def init_gaussian_mlp(key, sizes: Sequence[int], log_var_mean: float = -10.0, log_var_std: float = 0.1) -> Gaussian:
    """Means ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``, log-variances ``N(log_var_mean, log_var_std^2)``."""
    mean, log_var = [], []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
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


# --------------------------------------------------------------------------------------------
# the noise of the local reparameterisation

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_NORMAL_LOW = np.nextafter(np.float32(-1.0), np.float32(0.0))


def threefry2x32(k1, k2, x1, x2):
    """The Threefry-2x32 hash with 20 rounds (Salmon et al., 2011), the hash under JAX's default PRNG:
    key words ``(k1, k2)``, counter words ``(x1, x2)``, two output words. Unrolled jnp, so XLA:CPU
    fuses it with its consumers (JAX's own CPU lowering is a rolled loop that writes every round's
    words to memory). ``tests/test_nets.py`` checks it bit for bit against
    ``jax.extend.random.threefry_2x32``."""
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(0x1BD11BDA))
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = x1 ^ ((x2 << np.uint32(r)) | (x2 >> np.uint32(32 - r)))
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x1, x2


def standard_normal(key, shape):
    """``N(0, 1)`` draws of ``shape`` (float32), two per Threefry-2x32 hash.

    ``jax.random.normal`` (partitionable threefry, JAX's default) spends one hash per draw and XORs its
    two output words. Here both words are used: hash ``i`` of ``ceil(last / 2)`` per row (counter
    ``(i, 0)``, ``i`` the flat index) gives the row's ``i``-th and ``(ceil(last/2) + i)``-th 32-bit word.
    Each word becomes a float as JAX's ``uniform`` does it (23 mantissa bits, mapped to ``(-1, 1)``) and
    ``sqrt(2) erf^-1(u)`` is normal, as in ``jax.random.normal``. Same distribution, another stream;
    the key's last two data words are the hash key (a threefry key's two words). Compiled, XLA:CPU
    (jaxlib 0.10.2) computes each word in its own fusion with all 20 rounds, so the speed comes from
    the unrolled hash fusing with the float conversion, not from sharing the hash (benchmarks/README.md)."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    *lead, last = shape
    half = -(-last // 2)
    counter = lax.iota(jnp.uint32, int(np.prod(lead, dtype=np.int64)) * half).reshape(*lead, half)
    words = jnp.concatenate(threefry2x32(data[..., -2], data[..., -1], counter, jnp.zeros_like(counter)), axis=-1)
    floats = lax.bitcast_convert_type((words[..., :last] >> np.uint32(9)) | np.uint32(0x3F800000), jnp.float32)
    u = jnp.maximum(_NORMAL_LOW, 2.0 * floats - 3.0)  # [1, 2) -> [-1, 1), clipped to (-1, 1)
    return np.float32(np.sqrt(2.0)) * lax.erf_inv(u)


def stochastic_linear(x, mean: dict, log_var: dict, key):
    """Local reparameterisation: ``x W_mu + b_mu + eps * sqrt(x^2 exp(W_l) + exp(b_l))``, ``eps ~ N(0, 1)``
    drawn per example and output unit (:func:`standard_normal`; the exact distribution of the
    pre-activation)."""
    mu = x @ mean["w"] + mean["b"]
    var = (x * x) @ jnp.exp(log_var["w"]) + jnp.exp(log_var["b"])
    return mu + jnp.sqrt(var) * standard_normal(key, mu.shape).astype(mu.dtype)


def mlp_forward(params: Gaussian, x, key=None, out_act=None):
    """ReLU MLP. With ``key`` it samples through the local reparameterisation trick; with
    ``key=None`` it is the mean network."""
    n = len(params.mean)
    keys = [None] * n if key is None else list(jax.random.split(key, n))
    for i, (m, lv, k) in enumerate(zip(params.mean, params.log_var, keys, strict=True)):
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
