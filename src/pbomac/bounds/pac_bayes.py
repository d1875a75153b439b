"""Closed-form KL terms and the Theorem-1 bound (docs/theory.md §4).

Notation: the prior ``P = N(mu_P, diag(exp(l_P)))`` has parameters ``theta_P = (mu_P, l_P)`` of
dimension ``D = 2 * #weights``; the hyper-prior is ``HP = N(0, kappa_p^2 I)`` and the
hyper-posterior ``HQ = N(theta_P_bar, kappa_q^2 I)``; task posteriors ``Q_i = N(mu_i, diag(exp(l_i)))``.
Every function takes plain arrays or pytrees and works under ``jax.jit``/``jax.grad`` as well as
on NumPy inputs.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def _tree_sum(fn, *trees):
    return sum(jnp.sum(leaf) for leaf in jax.tree.leaves(jax.tree.map(fn, *trees)))


def kl_hyper(prior_mean, prior_log_var, kappa_p: float, kappa_q: float):
    """``KL(HQ || HP) = (||theta_P_bar||^2 + D kappa_q^2) / (2 kappa_p^2) + D ln(kappa_p/kappa_q) - D/2``,
    the KL between isotropic Gaussians ``N(theta_P_bar, kappa_q^2 I)`` and ``N(0, kappa_p^2 I)``."""
    sq = _tree_sum(jnp.square, prior_mean) + _tree_sum(jnp.square, prior_log_var)
    dim = sum(leaf.size for leaf in jax.tree.leaves(prior_mean)) * 2
    return (sq + dim * kappa_q**2) / (2 * kappa_p**2) + dim * math.log(kappa_p / kappa_q) - dim / 2


def expected_kl_posterior_prior(post_mean, post_log_var, prior_mean, prior_log_var, kappa_q: float):
    """``E_{P~HQ} KL(Q_i || P) = 1/2 sum_d [lbar_P - l_i - 1
    + (exp(l_i) + (mu_i - mubar_P)^2 + kappa_q^2) exp(-lbar_P + kappa_q^2/2)]``,
    exact: ``mu_P ~ N(mubar_P, kappa_q^2)`` and ``l_P ~ N(lbar_P, kappa_q^2)`` independently."""

    def term(mu_i, l_i, mu_p, l_p):
        return 0.5 * (
            l_p - l_i - 1.0 + (jnp.exp(l_i) + jnp.square(mu_i - mu_p) + kappa_q**2) * jnp.exp(-l_p + kappa_q**2 / 2)
        )

    return _tree_sum(term, post_mean, post_log_var, prior_mean, prior_log_var)


def meta_complexity_coef(
    n: int, m: int, x_star_s: float = 1.0, x_star_d: float = 1.0, lambda_ratio: float = 1.0
) -> float:
    """The weight of ``KL(HQ||HP) + ln(2/delta)`` in the objective: ``X*(S)/(c n m) + X*(D)/n``
    (``c = lambda_ratio``, 1 in the paper)."""
    return x_star_s / (lambda_ratio * n * m) + x_star_d / n


def theorem1(
    empirical_loss,
    kl_hq_hp,
    sum_expected_kl,
    n: int,
    m: int,
    delta: float,
    loss_range: float,
    x_star_s: float = 1.0,
    x_star_d: float = 1.0,
    lambda_ratio: float = 1.0,
) -> dict:
    """Theorem 1 of Sun et al. (2023), every term by name::

        L(HQ, tau) <= Lhat + X*(D) (KL(HQ||HP) + ln(2/delta)) / n
                           + X*(S) (KL(HQ||HP) + sum_i E KL(Q_i||P) + ln(2/delta)) / (c n m)
                           + (1 + c) (b - a)^2 / 8

    ``loss_range = b - a``; ``c = lambda_ratio`` sets the sample level's ``lambda = c n m / X*(S)``
    (:func:`linear_level_term`); ``c = 1`` is the paper's statement. Returns floats: ``empirical``,
    ``task_complexity`` (task level), ``sample_complexity`` (sample level), ``confidence`` and
    their sum ``value``.
    """
    if not lambda_ratio > 0:
        raise ValueError(f"lambda_ratio must be > 0, got {lambda_ratio}")
    if n < 1 or m < 1:
        raise ValueError(f"n and m must be >= 1, got n={n}, m={m}")
    if not 0 < delta < 1:
        raise ValueError(f"delta must be in (0, 1), got {delta}")
    log_term = math.log(2 / delta)
    terms = {
        "empirical": float(empirical_loss),
        "task_complexity": float(x_star_d * (kl_hq_hp + log_term) / n),
        "sample_complexity": float(x_star_s * (kl_hq_hp + sum_expected_kl + log_term) / (lambda_ratio * n * m)),
        "confidence": float((1 + lambda_ratio) * loss_range**2 / 8),
    }
    terms["value"] = sum(terms.values())
    return terms


def linear_level_term(kl_plus_log, weight: float, count: int, loss_range: float, lam: float) -> float:
    """One level of the bound for a fixed ``lambda > 0``:
    ``(KL + log) / lambda + lambda W (b - a)^2 / (8 K)``. The paper's choice ``lambda = K / W``
    gives ``W (KL + log) / K + (b - a)^2 / 8``; the best ``lambda`` gives
    ``sqrt(W (KL + log) (b - a)^2 / (2 K))``."""
    return float(kl_plus_log / lam + lam * weight * loss_range**2 / (8 * count))


def lambda_grid(count: int, weight: float, grid_size: int) -> list[float]:
    """``lambda_g = (K / W) 2^g`` for ``g = -G/2 .. G/2 - 1`` (contains the paper's ``K / W``)."""
    return [count / weight * 2.0 ** (g - grid_size // 2) for g in range(grid_size)]


def tightened_theorem1(
    empirical_loss,
    kl_hq_hp,
    sum_expected_kl,
    n: int,
    m: int,
    delta: float,
    loss_range: float,
    x_star_s: float = 1.0,
    x_star_d: float = 1.0,
    grid_size: int = 32,
) -> dict:
    """Theorem 1 with ``lambda`` chosen per level from a grid of ``G = grid_size`` values
    (:func:`lambda_grid`); the union bound over the ``2G`` events replaces ``ln(2/delta)`` by
    ``ln(2G/delta)``. Returns the terms, the chosen ``lambda`` per level and ``value``."""
    if grid_size < 1:
        raise ValueError(f"grid_size must be >= 1, got {grid_size}")
    log_term = math.log(2 * grid_size / delta)
    levels = {
        "task_complexity": (kl_hq_hp + log_term, x_star_d, n),
        "sample_complexity": (kl_hq_hp + sum_expected_kl + log_term, x_star_s, n * m),
    }
    terms, lambdas = {"empirical": float(empirical_loss)}, {}
    for name, (kl_log, weight, count) in levels.items():
        values = [
            (linear_level_term(kl_log, weight, count, loss_range, lam), lam)
            for lam in lambda_grid(count, weight, grid_size)
        ]
        terms[name], lambdas[name] = min(values)
    terms["value"] = sum(terms.values())
    return {"terms": terms, "lambda": lambdas, "grid_size": grid_size, "log_term": log_term}
