"""Return certificates: test-set bounds on a fixed policy's normalised return (Langford 2005,
"Tutorial on practical prediction theory for classification", the test-set bound in kl form;
``docs/certificates.md`` (C) derives them).

The cost of an episode of return ``R`` on task ``i`` is fixed before any evaluation episode:

    c_i(R) = 1 - clip((R - R_random_i) / (R_data_i - R_random_i), 0, 1)   in [0, 1],

with ``R_random_i`` the uniform random policy's mean return on task ``i`` (its own rollouts) and
``R_data_i`` the behaviour data's mean trajectory return on task ``i`` (the dataset), both from
data other than the evaluation episodes (a task with ``R_data_i <= R_random_i`` has no scale: its
cost is the step ``1{R < max(R_data_i, R_random_i)}``, flagged ``degenerate``).

- :func:`episode_costs` ``c_i(R)`` of every episode;
- :func:`chernoff_kl_upper` ``E c <= kl^-1(c_hat, (ln K + ln(1/delta)) / N)`` for ``N`` i.i.d.
  values in [0, 1] with empirical mean ``c_hat`` (one-sided Chernoff bound in kl form);
- per task: the ``N`` episodes of one fixed policy on one task are i.i.d. given the policy, so
  with probability at least ``1 - delta``, ``E c_i <= kl^-1(c_hat_i, ln(1/delta) / N)``: the
  policy's expected normalised (clipped) return is at least ``1 - kl^-1(...)``;
- transfer: the same over ``n`` tasks: given the prior and the adaptation procedure,
  the per-task mean costs ``c_hat_i`` are i.i.d. in [0, 1] with mean the transfer cost (the
  expected cost on a new task, after adaptation), so ``E c <= kl^-1(mean_i c_hat_i,
  (ln K + ln(1/delta)) / n)``, ``ln K`` the cost of the data-dependent choices (a union bound);
- :func:`return_certificate` both, for the returns of one policy on ``n`` tasks.

Since ``clip(x, 0, 1) <= 1{x > 0}``, a lower bound ``L`` on the expected clipped normalised
return is also a lower bound on the probability that an episode beats the random policy's mean.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pbomac.bounds.kl import kl_inverse

COST = "c = 1 - clip((R - R_random) / (R_data - R_random), 0, 1), per task"


def episode_costs(returns, r_random: float, r_data: float) -> np.ndarray:
    """``1 - clip((R - r_random) / (r_data - r_random), 0, 1)`` of every return ``R`` (any shape);
    with ``r_data <= r_random`` the step ``1{R < max(r_data, r_random)}``."""
    returns = np.asarray(returns, np.float64)
    scale = float(r_data) - float(r_random)
    if not scale > 0:
        return (returns < max(r_data, r_random)).astype(np.float64)
    return 1.0 - np.clip((returns - r_random) / scale, 0.0, 1.0)


def chernoff_kl_upper(values, delta: float, log_k: float = 0.0) -> float:
    """``kl^-1(mean, (ln K + ln(1/delta)) / N)``: with probability at least ``1 - delta`` over ``N``
    i.i.d. ``values`` in [0, 1], an upper bound on their expectation (the one-sided Chernoff bound
    in kl form, Langford 2005), with a union bound over ``K`` candidates (``log_k = ln K``). The
    per-task return certificate uses it over a task's episodes (``log_k = 0``), the transfer
    certificates over the tasks' means."""
    values = np.asarray(values, np.float64).ravel()
    if values.size == 0:
        raise ValueError("chernoff_kl_upper: no values")
    if not 0 < delta < 1:
        raise ValueError(f"delta must be in (0, 1), got {delta}")
    if not log_k >= 0:
        raise ValueError(f"log_k must be >= 0, got {log_k}")
    if np.any(values < 0) or np.any(values > 1):
        raise ValueError("chernoff_kl_upper: values must lie in [0, 1]")
    return kl_inverse(float(np.clip(values.mean(), 0.0, 1.0)), (log_k + math.log(1 / delta)) / values.size)


def return_certificate(
    returns, tasks, r_random, r_data, delta_task: float, delta_transfer: float, log_k: float = 0.0
) -> dict:
    """The return certificates of one policy: ``returns`` of shape ``(n, N)`` (``N`` episodes on
    each of ``tasks``), ``r_random`` and ``r_data`` per task. ``per_task``: for each task
    ``lower = 1 - kl^-1(c_hat_i, ln(1/delta_task) / N)`` on its expected normalised return (``mean``:
    the empirical ``1 - c_hat_i``); ``transfer``: ``lower = 1 - kl^-1(mean_i c_hat_i, (ln K +
    ln(1/delta_transfer)) / n)`` on a new task's. Each statement holds with probability at least
    ``1 - delta`` of its own; the caller splits the total."""
    returns = np.asarray(returns, np.float64)
    if returns.ndim != 2 or returns.shape[0] != len(tasks):
        raise ValueError(f"returns must have shape (n_tasks, episodes) = ({len(tasks)}, N), got {returns.shape}")
    rows, means = [], []
    for task, r, lo, hi in zip(tasks, returns, r_random, r_data, strict=True):
        costs = episode_costs(r, lo, hi)
        upper = chernoff_kl_upper(costs, delta_task)
        means.append(float(costs.mean()))
        row: dict[str, Any] = {
            "task": int(task),
            "lower": 1.0 - upper,
            "mean": 1.0 - means[-1],
            "episodes": int(r.size),
            "cost_mean": means[-1],
            "cost_upper": upper,
            "return_mean": float(r.mean()),
            "r_random": float(lo),
            "r_data": float(hi),
        }
        if not float(hi) - float(lo) > 0:
            row["degenerate"] = "R_data <= R_random: cost 1{R < max(R_data, R_random)}"
        rows.append(row)
    upper = chernoff_kl_upper(means, delta_transfer, log_k)
    c = (log_k + math.log(1 / delta_transfer)) / len(means)
    transfer = {
        "lower": 1.0 - upper,
        "mean": 1.0 - float(np.mean(means)),
        "n_tasks": len(means),
        "cost_upper": upper,
        "kl": float(log_k),
        "ceiling": 1.0 - kl_inverse(0.0, c),  # the largest lower bound n tasks allow (zero cost)
        "delta": delta_transfer,
    }
    return {
        "per_task": rows,
        "transfer": transfer,
        "delta_per_task": delta_task,
        "ceiling_per_task": 1.0 - kl_inverse(0.0, math.log(1 / delta_task) / returns.shape[1]),
        "cost": COST,
    }
