"""Offline decomposition and DGOD minibatch sampling (docs/theory.md §3.5).

A cover ``{(C_j, w_j)}`` splits the data into sub-datasets ``S_j = {z_v : v in C_j}``, each i.i.d.
under the dependency model. A minibatch is drawn from ONE sub-dataset, chosen with probability

    pi_j = w_j |C_j| / K,      K = sum_j w_j |C_j|   (the number of samples, Lemma 2),

so every sample has marginal probability ``sum_{j ∋ v} pi_j / |C_j| = 1/K`` of being picked per
draw, as with uniform sampling, while the samples of one batch are pairwise independent.

Within ``S_j`` the batch is drawn uniformly WITH replacement by default: a repeated index is the
same sample counted twice, never two dependent samples. (:meth:`DGODSampler.sample` also offers
``replace=False``.) For the window model, two rows of one trajectory in the same ``S_j`` have steps
a multiple of ``k + 1 > k`` apart, so a batch never holds two dependent transitions.

Two interfaces: :class:`DGODSampler` (NumPy, any cover, global vertex ids) and, for a jitted JAX
training loop, :func:`window_members` (per task, padded ``members[j, :]`` of row indices, sizes and
``pi``) with the pure :func:`sample_indices` (jittable, vmappable over tasks).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pbomac.data.dataset import FIELDS, MultiTaskDataset, TaskData
from pbomac.dgod.covers import WindowCover, window_cover
from pbomac.dgod.graphs import WindowGraph


def _sets_and_weights(cover, weights=None) -> tuple[list[np.ndarray], np.ndarray]:
    """``(sets, weights)`` from a :class:`WindowCover`, a list of ``(members, weight)`` pairs, or
    index arrays plus ``weights``."""
    if isinstance(cover, WindowCover):
        return [np.asarray(s) for s in cover.sets], np.asarray(cover.weights, np.float64)
    if weights is None:
        pairs = list(cover)
        sets = [list(s) for s, _ in pairs]
        weights = [w for _, w in pairs]
    else:
        sets = [list(s) for s in cover]
    out = []
    for s in sets:
        try:
            s = sorted(s)
        except TypeError:  # unorderable node labels: keep the given order
            pass
        arr = np.asarray(s) if len(s) else np.zeros(0, np.int64)
        if arr.ndim != 1:  # tuple-valued node labels: a 1-D array of objects
            arr = np.empty(len(s), dtype=object)
            for i, v in enumerate(s):
                arr[i] = v
        out.append(arr)
    weights = np.asarray(weights, np.float64)
    if len(weights) != len(out):
        raise ValueError(f"{len(out)} sets but {len(weights)} weights")
    return out, weights


def decompose(wg: WindowGraph, cover=None) -> list[dict[int, np.ndarray]]:
    """The sub-datasets of a cover of ``wg`` (default: :func:`window_cover`) as, for each ``j``,
    ``{task_id: rows}``: the positions in that task's :class:`TaskData` of ``C_j``'s transitions
    (sorted; tasks with no row in ``C_j`` are omitted)."""
    sets, _ = _sets_and_weights(window_cover(wg) if cover is None else cover)
    out = []
    for s in sets:
        task_id, row = wg.rows(np.sort(np.asarray(s, np.int64)))
        out.append({int(t): row[task_id == t] for t in np.unique(task_id)})
    return out


def sub_dataset(dataset: MultiTaskDataset, rows_by_task: dict[int, np.ndarray]) -> MultiTaskDataset:
    """The dataset restricted to the given rows of each task (one ``S_j`` of :func:`decompose`)."""
    tasks = {k: TaskData(**{f: getattr(dataset.tasks[k], f)[rows] for f in FIELDS}) for k, rows in rows_by_task.items()}
    return MultiTaskDataset(
        dataset.env,
        tasks,
        {k: dataset.task_params.get(k, {}) for k in tasks},
        dataset.behaviour,
        dataset.seed,
        dataset.source,
        dataset.extra,
    )


class DGODSampler:
    """Minibatches from one sub-dataset at a time: ``j ~ pi``, ``pi_j = w_j |C_j| / K``, then
    ``batch_size`` members of ``C_j`` uniformly.

    ``cover`` is a :class:`WindowCover`, a list of ``(members, weight)`` as returned by
    :func:`pbomac.dgod.fractional_cover`, or a list of index arrays with ``weights``.
    """

    def __init__(self, cover, weights=None):
        self.members, self.weights = _sets_and_weights(cover, weights)
        if np.any(~np.isfinite(self.weights) | (self.weights <= 0)):
            raise ValueError("cover weights must be finite and > 0")
        self.sizes = np.array([len(s) for s in self.members], np.int64)
        mass = self.weights * self.sizes
        self.K = float(mass.sum())  # = number of samples for an exact cover (Lemma 2)
        if self.K <= 0:
            raise ValueError("the cover is empty")
        self.probs = mass / self.K

    def __len__(self) -> int:
        return len(self.members)

    def sample(self, rng: np.random.Generator, batch_size: int, replace: bool = True):
        """``(j, indices)``: the chosen sub-dataset and ``batch_size`` of its members (with
        replacement by default; ``replace=False`` needs ``batch_size <= |C_j|``)."""
        j = int(rng.choice(len(self.probs), p=self.probs))
        members = self.members[j]
        if replace:
            return j, members[rng.integers(0, len(members), batch_size)]
        if batch_size > len(members):
            raise ValueError(
                f"sub-dataset {j} has {len(members)} samples, fewer than batch_size={batch_size} without replacement"
            )
        return j, members[rng.choice(len(members), batch_size, replace=False)]


class WindowMembers(NamedTuple):
    """Per-task sub-datasets of the window cover, padded for JAX (a pytree of arrays).

    ``members[i, j, :sizes[i, j]]`` are the rows (positions in task ``i``'s :class:`TaskData`) of
    ``S_j`` restricted to task ``i`` (padding: 0), ``probs[i, j] = w_j |C_j ∩ S_i| / m_i``.
    """

    members: jax.Array  # (n_tasks, J, max_size) int32
    sizes: jax.Array  # (n_tasks, J) int32
    probs: jax.Array  # (n_tasks, J) float32


def window_members(wg: WindowGraph, cover: WindowCover | None = None) -> WindowMembers:
    """The JAX form of the window cover (default :func:`window_cover`), task by task, in
    ``wg.task_ids`` order: for steps ``0..T-1``, sub-dataset ``j`` of a task is its rows with
    ``step mod (k+1) = j``."""
    cover = window_cover(wg) if cover is None else cover
    n_tasks, n_sets = len(wg.task_ids), len(cover.sets)
    per_task = []
    for i in range(n_tasks):
        labels = cover.labels[wg.offsets[i] : wg.offsets[i + 1]]
        order = np.argsort(labels, kind="stable")
        counts = np.bincount(labels, minlength=n_sets)
        per_task.append((np.split(order, np.cumsum(counts)[:-1]), counts))
    width = max([int(c.max()) for _, c in per_task if len(c)] + [1])
    members = np.zeros((n_tasks, n_sets, width), np.int32)
    sizes = np.zeros((n_tasks, n_sets), np.int32)
    for i, (rows, counts) in enumerate(per_task):
        for j, r in enumerate(rows):
            members[i, j, : len(r)] = r
        sizes[i] = counts
    mass = sizes * np.asarray(cover.weights)[None, :]
    probs = mass / np.maximum(mass.sum(axis=1, keepdims=True), 1e-300)
    return WindowMembers(jnp.asarray(members), jnp.asarray(sizes), jnp.asarray(probs, jnp.float32))


@partial(jax.jit, static_argnames="batch_size")
def sample_indices(key, members, sizes, probs, batch_size: int):
    """``(j, idx)``: ``j ~ probs`` (over the ``J`` rows of ``members``), then ``batch_size``
    entries of ``members[j, :sizes[j]]`` uniformly with replacement. Pure; vmap it over tasks
    (:func:`sample_task_indices`)."""
    k_set, k_row = jax.random.split(key)
    j = jax.random.choice(k_set, members.shape[0], p=probs)
    pos = jax.random.randint(k_row, (batch_size,), 0, jnp.maximum(sizes[j], 1))
    return j, members[j, pos]


@partial(jax.jit, static_argnames="batch_size")
def sample_task_indices(key, wm: WindowMembers, batch_size: int):
    """:func:`sample_indices` for every task with independent keys: ``j`` of shape ``(n_tasks,)``
    and row indices of shape ``(n_tasks, batch_size)``, ready for ``take_along_axis`` on padded
    per-task arrays."""
    keys = jax.random.split(key, wm.members.shape[0])
    one = partial(sample_indices, batch_size=batch_size)
    return jax.vmap(one)(keys, wm.members, wm.sizes, wm.probs)
