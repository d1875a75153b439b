import jax
import jax.extend.random as jxr
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from pbomac.nets.gaussian import (
    Gaussian,
    init_gaussian_mlp,
    mean_forward,
    mlp_forward,
    standard_normal,
    stochastic_linear,
    threefry2x32,
)


def test_the_unrolled_threefry_is_jaxs_hash_bit_for_bit():
    words = jax.random.bits(jax.random.PRNGKey(7), (2, 1001), jnp.uint32)
    for seed in (0, 1, 2**31 + 5):
        key = jax.random.PRNGKey(seed)
        expected = jxr.threefry_2x32(key, jnp.concatenate([words[0], words[1]]))
        got = jnp.concatenate(threefry2x32(key[0], key[1], words[0], words[1]))
        assert bool(jnp.all(got == expected))


def test_standard_normal_draws_are_standard_normal_and_independent():
    """The local reparameterisation's noise (two draws per hash, not ``jax.random.normal``'s stream):
    N(0, 1) by a KS test, no correlation between the two words of a hash (columns j and j + 151 of an
    odd-width row) nor between rows, typed and raw keys alike, other keys other draws."""
    key = jax.random.PRNGKey(11)
    z = np.asarray(standard_normal(key, (800, 301)))
    assert z.shape == (800, 301) and z.dtype == np.float32 and np.all(np.isfinite(z))
    assert scipy.stats.kstest(z.ravel(), "norm").pvalue > 1e-3
    assert abs(z.mean()) < 4 / np.sqrt(z.size) and abs(z.var() - 1) < 0.01
    pairs = np.corrcoef(z[:, :150].ravel(), z[:, 151:].ravel())[0, 1]
    rows = np.corrcoef(z[:-1].ravel(), z[1:].ravel())[0, 1]
    assert abs(pairs) < 0.01 and abs(rows) < 0.01
    typed = jax.random.wrap_key_data(key)
    assert np.array_equal(np.asarray(standard_normal(typed, (800, 301))), z)
    other = np.asarray(standard_normal(jax.random.PRNGKey(12), (800, 301)))
    assert abs(np.corrcoef(z.ravel(), other.ravel())[0, 1]) < 0.01
    batched = jax.vmap(lambda k: standard_normal(k, (3, 5)))(jax.random.split(key, 4))
    assert batched.shape == (4, 3, 5) and len(np.unique(np.asarray(batched))) == 60


def test_local_reparameterisation_matches_weight_sampling():
    """The layer's output distribution equals that of x W + b with W, b drawn from the Gaussian."""
    key = jax.random.PRNGKey(0)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    x = jax.random.normal(k1, (1, 3))
    mean = {"w": jax.random.normal(k2, (3, 2)), "b": jnp.array([0.1, -0.2])}
    log_var = {"w": jnp.log(jnp.full((3, 2), 0.04)), "b": jnp.log(jnp.array([0.01, 0.09]))}
    n = 200_000
    lrt = jax.vmap(lambda k: stochastic_linear(x, mean, log_var, k)[0])(jax.random.split(k3, n))

    def sample_weights(k):
        kw, kb = jax.random.split(k)
        w = mean["w"] + jnp.exp(0.5 * log_var["w"]) * jax.random.normal(kw, (3, 2))
        b = mean["b"] + jnp.exp(0.5 * log_var["b"]) * jax.random.normal(kb, (2,))
        return (x @ w + b)[0]

    direct = jax.vmap(sample_weights)(jax.random.split(k4, n))
    exp_mean = np.asarray(x @ mean["w"] + mean["b"])[0]
    exp_var = np.asarray((x**2) @ jnp.exp(log_var["w"]) + jnp.exp(log_var["b"]))[0]
    for samples in (lrt, direct):
        assert np.asarray(samples.mean(0)) == pytest.approx(exp_mean, abs=float(4 * np.sqrt(exp_var.max() / n) + 1e-4))
        assert np.asarray(samples.var(0)) == pytest.approx(exp_var, rel=0.02)


def test_init_and_mean_network():
    params = init_gaussian_mlp(jax.random.PRNGKey(1), [4, 8, 2])
    assert isinstance(params, Gaussian)
    w = np.asarray(params.mean[0]["w"])
    assert w.shape == (4, 8) and np.abs(w).max() <= 0.5
    lv = np.asarray(params.log_var[1]["w"])
    assert lv.mean() == pytest.approx(-10, abs=0.1) and lv.std() == pytest.approx(0.1, abs=0.05)
    x = jnp.ones((5, 4))
    assert np.allclose(mlp_forward(params, x), mean_forward(params.mean, x))
    noisy = mlp_forward(params, x, jax.random.PRNGKey(2))
    assert noisy.shape == (5, 2) and not np.allclose(noisy, mean_forward(params.mean, x))
