"""PAC-Bayes-kl certificates: the binary kl, its inversion, and the bounds built from them
(``docs/certificates.md`` derives each one).

- :func:`kl_bernoulli` ``kl(q||p) = q ln(q/p) + (1-q) ln((1-q)/(1-p))``;
- :func:`kl_inverse` ``kl^-1(q, c) = sup{p in [q, 1] : kl(q||p) <= c}`` (bisection, float64) and
  :func:`kl_inverse_jax`, the same in JAX with the implicit-function gradient;
- :func:`log_xi` ``ln xi(m)``, ``xi(m) = sum_k C(m,k) (k/m)^k (1-k/m)^(m-k)`` (Maurer 2004:
  ``E exp(m kl(e_hat||e)) <= xi(m)`` for ``m`` i.i.d. losses in [0, 1]; ``sqrt(m) <= xi(m) <= 2 sqrt(m)``
  for ``m >= 8``);
- :func:`cover_log_xi` the same constant for a fractional cover of a dependency graph;
- :func:`monte_carlo_upper` (Langford & Caruana 2002) and :func:`pac_bayes_kl` (Seeger 2002,
  Maurer 2004, with the chromatic form of Ralaivola et al. 2010).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import gammaln

BISECTION_STEPS = 200  # halves [q, 1] until float64 stops changing (about 60 steps suffice)


def kl_bernoulli(q, p):
    """``kl(q||p)`` for ``q, p`` in [0, 1] (``0 ln 0 = 0``; ``+inf`` where ``p`` is 0 or 1 and ``q`` is not)."""
    q, p = np.asarray(q, np.float64), np.asarray(p, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(q > 0, q * np.log(q / p), 0.0)
        b = np.where(q < 1, (1 - q) * np.log((1 - q) / (1 - p)), 0.0)
    return a + b


def _check_q_c(q: float, c: float) -> None:
    if not 0 <= q <= 1:
        raise ValueError(f"kl_inverse: q must be in [0, 1], got {q}")
    if not c >= 0:
        raise ValueError(f"kl_inverse: c must be >= 0, got {c}")


def kl_inverse(q: float, c: float) -> float:
    """``kl^-1(q, c) = sup{p in [q, 1] : kl(q||p) <= c}``: the largest true risk ``p`` whose binary kl
    from the empirical ``q`` is at most ``c``. Increasing in ``q`` and in ``c``; bisection on
    ``[q, 1]`` returns the upper end of the final bracket, so the result never undershoots."""
    q, c = float(q), float(c)
    _check_q_c(q, c)
    if q >= 1 or kl_bernoulli(q, 1.0) <= c:
        return 1.0
    lo, hi = q, 1.0
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if kl_bernoulli(q, mid) <= c:
            lo = mid
        else:
            hi = mid
    return hi


def _kl_jax(q, p):
    q = jnp.clip(q, 0.0, 1.0)
    a = jnp.where(q > 0, q * jnp.log(jnp.where(q > 0, q, 1.0) / p), 0.0)
    b = jnp.where(q < 1, (1 - q) * jnp.log(jnp.where(q < 1, 1 - q, 1.0) / (1 - p)), 0.0)
    return a + b


@jax.custom_jvp
def kl_inverse_jax(q, c):
    """:func:`kl_inverse` in JAX (bisection, 60 steps in the input's precision), differentiable:
    with ``p = kl^-1(q, c)`` inside ``(q, 1)``, ``kl(q||p) = c`` gives
    ``dp/dc = p (1 - p) / (p - q)`` and ``dp/dq = -ln(q (1 - p) / (p (1 - q))) p (1 - p) / (p - q)``."""
    q = jnp.clip(q, 0.0, 1.0)
    p_max = 1.0 - 1e-7

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        ok = _kl_jax(q, mid) <= c
        return jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 60, body, (q, jnp.full_like(q, p_max)))
    return jnp.where(_kl_jax(q, p_max) <= c, 1.0, hi)


@kl_inverse_jax.defjvp
def _kl_inverse_jvp(primals, tangents):
    q, c = primals
    dq, dc = tangents
    p = kl_inverse_jax(q, c)
    qc = jnp.clip(q, 1e-12, 1 - 1e-12)
    pc = jnp.clip(p, 1e-12, 1 - 1e-12)
    inner = (pc > qc) & (p < 1.0)
    scale = jnp.where(inner, pc * (1 - pc) / jnp.where(inner, pc - qc, 1.0), 0.0)
    dkl_dq = jnp.where(inner, jnp.log(qc * (1 - pc) / (pc * (1 - qc))), 0.0)  # p = 1: flat, no 0 * inf
    return p, scale * dc - scale * dkl_dq * dq


def log_xi(m: int) -> float:
    """``ln xi(m)``, ``xi(m) = sum_{k=0..m} C(m, k) (k/m)^k (1 - k/m)^(m - k)``, exactly (log-sum-exp)."""
    if m < 1 or int(m) != m:
        raise ValueError(f"log_xi: m must be a positive integer, got {m}")
    m = int(m)
    k = np.arange(m + 1, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_terms = (
            gammaln(m + 1)
            - gammaln(k + 1)
            - gammaln(m - k + 1)
            + np.where(k > 0, k * np.log(k / m), 0.0)
            + np.where(k < m, (m - k) * np.log1p(-k / m), 0.0)
        )
    top = log_terms.max()
    return float(top + np.log(np.exp(log_terms - top).sum()))


def cover_log_xi(set_sizes, weights) -> float:
    """``ln sum_j (w_j / W) xi(|C_j|)`` for an exact proper fractional cover ``{(C_j, w_j)}``
    (``W = sum_j w_j``): the constant of :func:`pac_bayes_kl` for dependent data. By Jensen it is
    at most ``ln(2 sqrt(K / W))`` when every ``|C_j| >= 8`` (``K = sum_j w_j |C_j|`` samples)."""
    sizes, w = np.asarray(set_sizes), np.asarray(weights, np.float64)
    if sizes.shape != w.shape or sizes.size == 0 or np.any(w <= 0) or np.any(sizes < 1):
        raise ValueError("cover_log_xi: need one positive weight per non-empty set")
    logs = np.array([log_xi(int(s)) for s in sizes]) + np.log(w / w.sum())
    top = logs.max()
    return float(top + np.log(np.exp(logs - top).sum()))


def monte_carlo_upper(estimate: float, samples: int, delta: float) -> float:
    """Upper bound on a Gibbs risk ``e_hat(Q) = E_{h~Q} e_hat(h)`` from the mean ``estimate`` of
    ``samples`` independent terms in [0, 1] whose means average to ``e_hat(Q)`` (i.i.d. draws
    ``e_hat(h_l)``, or the per-row terms ``g(h_{l,r}, z_r)`` of independent per-row draws): with
    probability ``>= 1 - delta`` over the draws, ``e_hat(Q) <= kl^-1(estimate, ln(1/delta) / samples)``
    (the one-sided Chernoff bound in kl form, which holds for independent terms that are not
    identically distributed: Hoeffding 1963, Theorem 1; Langford & Caruana 2002)."""
    if samples < 1:
        raise ValueError(f"monte_carlo_upper: samples must be >= 1, got {samples}")
    _check_delta(delta)
    return kl_inverse(estimate, math.log(1 / delta) / samples)


def pac_bayes_kl(empirical: float, kl: float, units: float, log_xi_term: float, delta: float) -> float:
    """The PAC-Bayes-kl bound: with probability ``>= 1 - delta`` over the data, for every posterior Q,

        e(Q) <= kl^-1(e_hat(Q), (KL(Q||P) + ln xi + ln(1/delta)) / units)

    with ``units = K / X*`` (``K`` samples, ``X*`` the weight of the exact fractional cover; ``K``
    for i.i.d. data) and ``ln xi`` from :func:`cover_log_xi` (:func:`log_xi` for i.i.d. data).
    With i.i.d. data and ``xi(m) <= 2 sqrt(m)`` it is Maurer's ``(KL + ln(2 sqrt(m)/delta)) / m``."""
    if not units > 0:
        raise ValueError(f"pac_bayes_kl: units must be > 0, got {units}")
    if not kl >= 0:
        raise ValueError(f"pac_bayes_kl: KL must be >= 0, got {kl}")
    _check_delta(delta)
    return kl_inverse(min(max(empirical, 0.0), 1.0), (kl + log_xi_term + math.log(1 / delta)) / units)


def _check_delta(delta: float) -> None:
    if not 0 < delta < 1:
        raise ValueError(f"delta must be in (0, 1), got {delta}")
