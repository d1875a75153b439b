import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.nets.gaussian import Gaussian, init_gaussian_mlp, mean_forward, mlp_forward, stochastic_linear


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
