import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbomac.bounds.pac_bayes import (
    expected_kl_posterior_prior,
    kl_hyper,
    linear_level_term,
    meta_complexity_coef,
    theorem1,
    tightened_theorem1,
)


def _diag_kl(mu_q, lv_q, mu_p, lv_p):
    """KL(N(mu_q, e^lv_q) || N(mu_p, e^lv_p)) summed over dimensions (NumPy)."""
    return 0.5 * np.sum(lv_p - lv_q - 1 + (np.exp(lv_q) + (mu_q - mu_p) ** 2) / np.exp(lv_p))


def test_kl_hyper_closed_form_and_monte_carlo():
    rng = np.random.default_rng(0)
    mean = [{"w": rng.normal(size=(3, 4)), "b": rng.normal(size=4)}]
    log_var = [{"w": rng.normal(-2, 0.3, size=(3, 4)), "b": rng.normal(-2, 0.3, size=4)}]
    kp, kq = 2.0, 0.5
    theta = np.concatenate([mean[0]["w"].ravel(), mean[0]["b"], log_var[0]["w"].ravel(), log_var[0]["b"]])
    D = theta.size
    assert D == 2 * 16
    # the KL of two isotropic Gaussians, written independently
    ref = _diag_kl(theta, np.full(D, 2 * math.log(kq)), np.zeros(D), np.full(D, 2 * math.log(kp)))
    got = float(kl_hyper(mean, log_var, kp, kq))
    assert got == pytest.approx(ref, rel=1e-6)  # float32
    # Monte Carlo: E_{x~HQ}[log HQ(x) - log HP(x)]
    x = theta + kq * rng.standard_normal((200_000, D))
    log_q = -0.5 * np.sum(((x - theta) / kq) ** 2, 1) - D * math.log(kq)
    log_p = -0.5 * np.sum((x / kp) ** 2, 1) - D * math.log(kp)
    mc = np.mean(log_q - log_p)
    assert got == pytest.approx(mc, abs=5 * np.std(log_q - log_p) / math.sqrt(len(x)))


def test_expected_kl_against_monte_carlo_over_the_prior():
    rng = np.random.default_rng(1)
    shape = (5, 3)
    mu_i, lv_i = rng.normal(size=shape), rng.normal(-1, 0.5, size=shape)
    mu_p, lv_p = rng.normal(size=shape), rng.normal(-1, 0.5, size=shape)
    kq = 0.3
    got = float(expected_kl_posterior_prior({"w": mu_i}, {"w": lv_i}, {"w": mu_p}, {"w": lv_p}, kq))
    samples = 100_000
    eps_m = rng.standard_normal((samples,) + shape)
    eps_l = rng.standard_normal((samples,) + shape)
    mp, lp = mu_p + kq * eps_m, lv_p + kq * eps_l
    kls = 0.5 * np.sum(lp - lv_i - 1 + (np.exp(lv_i) + (mu_i - mp) ** 2) / np.exp(lp), axis=(1, 2))
    assert got == pytest.approx(kls.mean(), abs=5 * kls.std() / math.sqrt(samples))
    # with kappa_q -> 0 it is the plain KL to the mean prior
    plain = float(expected_kl_posterior_prior({"w": mu_i}, {"w": lv_i}, {"w": mu_p}, {"w": lv_p}, 0.0))
    assert plain == pytest.approx(_diag_kl(mu_i, lv_i, mu_p, lv_p), rel=1e-6)


def test_kl_is_zero_when_posterior_equals_prior_and_kappa_q_vanishes():
    tree = {"w": jnp.ones((4, 4))}
    assert float(expected_kl_posterior_prior(tree, tree, tree, tree, 0.0)) == pytest.approx(0.0, abs=1e-6)


def test_theorem1_terms():
    t = theorem1(0.2, 100.0, 50.0, n=10, m=1000, delta=0.1, loss_range=1.0)
    log = math.log(20)
    assert t["task_complexity"] == pytest.approx((100 + log) / 10)
    assert t["sample_complexity"] == pytest.approx((150 + log) / 10_000)
    assert t["confidence"] == pytest.approx(0.25)
    assert t["value"] == pytest.approx(0.2 + (100 + log) / 10 + (150 + log) / 10_000 + 0.25)
    assert meta_complexity_coef(10, 1000, 2.0, 3.0) == pytest.approx(2 / 10_000 + 3 / 10)
    with pytest.raises(ValueError):
        theorem1(0.2, 1.0, 1.0, n=0, m=10, delta=0.1, loss_range=1.0)
    assert meta_complexity_coef(10, 1000, 2.0, 3.0, 4.0) == pytest.approx(2 / 40_000 + 3 / 10)


def test_theorem1_at_another_lambda_is_the_linear_level_term():
    """lambda_ratio c sets the sample level's lambda = c n m / X*(S): (KL + log)/lambda +
    lambda X*(S) (b-a)^2 / (8 n m); the task level keeps the paper's (b-a)^2 / 8."""
    kl, ekl, n, m, delta, b, xs = 30.0, 200.0, 10, 1000, 0.1, 2.0, 5.0
    log = math.log(2 / delta)
    for c in (0.5, 1.0, 8.0):
        t = theorem1(0.1, kl, ekl, n, m, delta, b, xs, 1.0, c)
        lam = c * n * m / xs
        assert t["sample_complexity"] + t["confidence"] - b**2 / 8 == pytest.approx(
            linear_level_term(kl + ekl + log, xs, n * m, b, lam)
        )
    assert theorem1(0.1, kl, ekl, n, m, delta, b, xs) == theorem1(0.1, kl, ekl, n, m, delta, b, xs, 1.0, 1.0)
    with pytest.raises(ValueError, match="lambda_ratio"):
        theorem1(0.1, kl, ekl, n, m, delta, b, xs, 1.0, 0.0)


@settings(max_examples=50, deadline=None)
@given(
    kl=st.floats(0, 1e4),
    ekl=st.floats(0, 1e4),
    xs=st.floats(1, 50),
    xd=st.floats(1, 50),
    delta=st.floats(0.01, 0.5),
    factor=st.floats(1.01, 10),
)
def test_bound_monotone_in_x_star_kl_and_inverse_delta(kl, ekl, xs, xd, delta, factor):
    base = theorem1(0.1, kl, ekl, 10, 100, delta, 1.0, xs, xd)["value"]
    assert theorem1(0.1, kl, ekl, 10, 100, delta, 1.0, xs * factor, xd)["value"] > base
    assert theorem1(0.1, kl, ekl, 10, 100, delta, 1.0, xs, xd * factor)["value"] > base
    assert theorem1(0.1, kl * factor + 1, ekl, 10, 100, delta, 1.0, xs, xd)["value"] > base
    assert theorem1(0.1, kl, ekl * factor + 1, 10, 100, delta, 1.0, xs, xd)["value"] > base
    assert theorem1(0.1, kl, ekl, 10, 100, delta / factor, 1.0, xs, xd)["value"] > base


def test_kl_terms_are_jittable_and_differentiable():
    prior = {"w": jnp.zeros(3)}
    g = jax.grad(lambda m: kl_hyper({"w": m}, prior, 2.0, 0.1))(jnp.ones(3))
    assert np.allclose(g, 1 / 4.0)


def test_tightened_bound_is_the_grid_minimum():
    kl, ekl, n, m, delta, b, xs, xd, G = 30.0, 200.0, 10, 1000, 0.1, 1.0, 20.0, 1.0, 16
    t = tightened_theorem1(0.1, kl, ekl, n, m, delta, b, xs, xd, G)
    log = math.log(2 * G / delta)
    for name, kl_log, W, K in (("task_complexity", kl + log, xd, n), ("sample_complexity", kl + ekl + log, xs, n * m)):
        grid = [K / W * 2.0 ** (g - G // 2) for g in range(G)]
        best = min(kl_log / lam + lam * W * b**2 / (8 * K) for lam in grid)
        assert t["terms"][name] == pytest.approx(best)
        # never below the continuous optimum sqrt(W (KL + log) (b-a)^2 / (2K))
        assert t["terms"][name] >= math.sqrt(W * kl_log * b**2 / (2 * K)) * (1 - 1e-12)
    assert t["terms"]["value"] == pytest.approx(0.1 + t["terms"]["task_complexity"] + t["terms"]["sample_complexity"])
    # with many samples the tightened form beats the paper's constant (b-a)^2/4
    assert t["terms"]["value"] < theorem1(0.1, kl, ekl, n, m, delta, b, xs, xd)["value"]
