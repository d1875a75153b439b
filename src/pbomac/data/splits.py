"""Trajectory splits of a task's data, fixed before training (``docs/certificates.md``).

Each meta-test task's trajectories are split three ways by a permutation that depends only on the
split seed, the task id and the number of trajectories (never on the data's content):

- ``norm``: fits the observation normaliser, so that the certified loss is a fixed function of
  ``(h, z)`` on the other two parts;
- ``adapt``: the data the posterior adapts on and the per-task certificate is computed on;
- ``heldout``: seen by neither; the loss measured on it is checked against the certificate.

With ``prior_fraction > 0`` (benchmarks meta-tested on their training tasks) a fourth part comes
first, ``prior``: the only trajectories of the task that meta-training reads, so the prior is
independent of the three certified parts, cut from the rest (a data-dependent prior,
Perez-Ortiz et al. 2021).
"""

from __future__ import annotations

from typing import NamedTuple, cast

import numpy as np

from pbomac.data.dataset import TaskData
from pbomac.errors import ConfigError

SPLITS = ("norm", "adapt", "heldout")


class TaskSplit(NamedTuple):
    norm: TaskData | None  # None: no normaliser split (the normaliser comes from ``adapt``)
    adapt: TaskData
    heldout: TaskData | None  # None: nothing held out
    prior: TaskData | None = None  # what meta-training reads of the task (``prior_fraction > 0``)


def split_counts(n_trajectories: int, norm_fraction: float, heldout_fraction: float) -> tuple[int, int, int]:
    """Trajectories per part: ``round(f n)`` for each non-zero fraction (at least one), the rest
    adapts; a task too small for all three keeps at least one to adapt on, then one held out, and
    goes without the normaliser split (its certificate is then marked not valid)."""
    check_fractions(norm_fraction, heldout_fraction)
    n = n_trajectories
    n_held = max(1, round(heldout_fraction * n)) if heldout_fraction > 0 and n >= 2 else 0
    n_norm = max(1, round(norm_fraction * n)) if norm_fraction > 0 and n - n_held >= 2 else 0
    n_adapt = n - n_norm - n_held
    if n_adapt < 1:
        raise ConfigError(
            f"a task with {n_trajectories} trajectories leaves none to adapt on after "
            f"norm_fraction={norm_fraction} and heldout_fraction={heldout_fraction}"
        )
    return n_norm, n_adapt, n_held


def check_fractions(norm_fraction: float, heldout_fraction: float) -> None:
    for name, f in (("norm_fraction", norm_fraction), ("heldout_fraction", heldout_fraction)):
        if not 0 <= f < 1:
            raise ConfigError(f"{name} must be in [0, 1), got {f}")
    if norm_fraction + heldout_fraction >= 1:
        raise ConfigError(
            f"norm_fraction + heldout_fraction must be < 1 (the rest adapts), got {norm_fraction} + {heldout_fraction}"
        )


def split_task(
    task: TaskData,
    task_id: int,
    norm_fraction: float,
    heldout_fraction: float,
    seed: int = 0,
    prior_fraction: float = 0.0,
    adapt_trajectories: int = 0,
) -> TaskSplit:
    """Split ``task``'s trajectories into norm / adapt / held-out parts (see the module docstring),
    after a ``prior`` part of ``round(prior_fraction n)`` trajectories (at least one) when
    ``prior_fraction > 0``. The permutation is the same with or without it. With
    ``adapt_trajectories = K > 0`` the adapt part is its first ``K`` trajectories in the
    permutation's order (a few-shot context: ``K = 1`` lies inside ``K = 5``; the rest of the part
    goes unused, the other parts are unchanged)."""
    ids = np.unique(task.traj_id)
    order = ids[np.random.default_rng([int(seed), int(task_id), len(ids)]).permutation(len(ids))]
    prior = None
    if prior_fraction > 0:
        if not 0 < prior_fraction < 1:
            raise ConfigError(f"prior_fraction must be in [0, 1), got {prior_fraction}")
        n_prior = max(1, round(prior_fraction * len(ids)))
        if n_prior >= len(ids):
            raise ConfigError(
                f"a task with {len(ids)} trajectories leaves none to certify after prior_fraction={prior_fraction}"
            )
        prior, order = task.select_trajectories(order[:n_prior]), order[n_prior:]
    n_norm, n_adapt, _ = split_counts(len(order), norm_fraction, heldout_fraction)
    parts = np.split(order, [n_norm, n_norm + n_adapt])
    if adapt_trajectories > 0:
        if adapt_trajectories > n_adapt:
            raise ConfigError(
                f"task {task_id}: adapt_trajectories={adapt_trajectories}, but its adaptation split has "
                f"{n_adapt} trajectories (of {len(ids)})"
            )
        parts[1] = parts[1][:adapt_trajectories]
    norm, adapt, held = (task.select_trajectories(p) if len(p) else None for p in parts)
    return TaskSplit(norm, cast(TaskData, adapt), held, prior)  # split_counts keeps at least one to adapt on
