"""Dependency graphs of offline data (docs/theory.md §3.1).

Sample level: one vertex per transition. Under the ``k``-dependence window model two transitions
``u, v`` are dependent (an edge of ``Gamma(S)``) iff

    task(u) = task(v),  traj(u) = traj(v)  and  |step(u) - step(v)| <= k;

``k = 0`` makes the data i.i.d. (no edges), ``k >= T - 1`` makes every trajectory a clique, and
different trajectories and tasks are independent. Such a graph is a disjoint union (one component
per trajectory) of powers of paths ``P_T^k``; with 10^4-10^6 vertices it is kept *structurally*
(:class:`WindowGraph`: per-vertex task, trajectory and step, plus ``k``), never as an edge list.
:meth:`WindowGraph.to_networkx` materialises it for small cases and tests.

Task level: one vertex per task; tasks drawn i.i.d. from ``tau`` give an edgeless graph
(:func:`task_graph`), or the caller names the dependent pairs.

Vertex ids of a :class:`WindowGraph` are global: task ``task_ids[i]``'s row ``r`` (its position
in :class:`~pbomac.data.dataset.TaskData`) is vertex ``offsets[i] + r``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import networkx as nx
import numpy as np

from pbomac.data.dataset import MultiTaskDataset

MATERIALISE_LIMIT = 50_000  # most vertices :meth:`WindowGraph.to_networkx` builds by default


@dataclass(frozen=True, eq=False)
class WindowGraph:
    """The ``k``-dependence window graph of a multi-task dataset, described per vertex.

    ``task[v]`` is the index into ``task_ids`` of vertex ``v``'s task, ``traj[v]`` its trajectory
    id within the task, ``step[v]`` its step within the trajectory; ``offsets`` (length
    ``len(task_ids) + 1``) gives each task's block of consecutive vertex ids.
    """

    task_ids: tuple[int, ...]
    offsets: np.ndarray
    task: np.ndarray
    traj: np.ndarray
    step: np.ndarray
    k: int

    def __post_init__(self):
        for name, dtype in (("offsets", np.int64), ("task", np.int32), ("traj", np.int64), ("step", np.int64)):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        n = len(self.step)
        if not (len(self.task) == len(self.traj) == n):
            raise ValueError(
                f"task, traj and step must have one entry per vertex ({len(self.task)}, {len(self.traj)}, {n})"
            )
        if self.k < 0:
            raise ValueError(f"the dependence window k must be >= 0, got {self.k}")
        if len(self.offsets) != len(self.task_ids) + 1 or self.offsets[0] != 0 or self.offsets[-1] != n:
            raise ValueError("offsets must run from 0 to the number of vertices, one block per task")
        if np.any(self.task != np.repeat(np.arange(len(self.task_ids)), np.diff(self.offsets))):
            raise ValueError("vertices must be grouped by task, in task_ids order")

    @classmethod
    def from_arrays(cls, traj: Iterable, step: Iterable, k: int | None, task=None) -> "WindowGraph":
        """A window graph from per-vertex arrays (``task`` defaults to a single task 0; tasks are
        relabelled ``0..n-1`` in order of first appearance and must be contiguous)."""
        traj, step = np.asarray(traj), np.asarray(step)
        task = np.zeros(len(step), np.int64) if task is None else np.asarray(task)
        change = np.flatnonzero(np.diff(task)) + 1
        starts = np.concatenate([[0], change])
        ids = tuple(int(t) for t in task[starts]) if len(task) else ()
        if len(set(ids)) != len(ids):
            raise ValueError("vertices of one task must be contiguous")
        offsets = np.concatenate([starts, [len(step)]]) if len(task) else np.zeros(1, np.int64)
        local = np.repeat(np.arange(len(ids)), np.diff(offsets))
        return cls(ids, offsets, local, traj, step, _resolve_k(k, step))

    @property
    def n_vertices(self) -> int:
        return len(self.step)

    def vertex(self, task_id: int, row) -> np.ndarray | int:
        """Global vertex id(s) of row(s) ``row`` of task ``task_id``."""
        i = self.task_ids.index(task_id)
        return self.offsets[i] + row

    def rows(self, vertices) -> tuple[np.ndarray, np.ndarray]:
        """``(task_id, row)`` of each global vertex id: the inverse of :meth:`vertex`."""
        vertices = np.asarray(vertices, np.int64)
        i = self.task[vertices]
        return np.asarray(self.task_ids, np.int64)[i], vertices - self.offsets[i]

    def dependent(self, u, v) -> np.ndarray:
        """Whether vertices ``u`` and ``v`` (arrays, broadcast) are joined by an edge (``u != v``)."""
        u, v = np.asarray(u), np.asarray(v)
        return (
            (u != v)
            & (self.task[u] == self.task[v])
            & (self.traj[u] == self.traj[v])
            & (np.abs(self.step[u] - self.step[v]) <= self.k)
        )

    def sorted_order(self) -> np.ndarray:
        """Vertex ids sorted by (task, trajectory, step)."""
        return np.lexsort((self.step, self.traj, self.task))

    def edges(self) -> np.ndarray:
        """All edges as an ``(E, 2)`` array of vertex ids (``E`` is about ``k`` per vertex)."""
        order = self.sorted_order()
        t, j, s = self.task[order], self.traj[order], self.step[order]
        out, d = [], 1
        while d < len(order):
            ok = (t[d:] == t[:-d]) & (j[d:] == j[:-d]) & (s[d:] - s[:-d] <= self.k)
            if not ok.any():  # sorted: nothing farther apart in rank can be closer in step
                break
            out.append(np.stack([order[:-d][ok], order[d:][ok]], axis=1))
            d += 1
        return np.concatenate(out) if out else np.zeros((0, 2), np.int64)

    def to_networkx(self, max_vertices: int = MATERIALISE_LIMIT) -> nx.Graph:
        """The graph as a :class:`networkx.Graph` on ``0..n-1`` (node attributes task, traj,
        step); refuses beyond ``max_vertices`` (use :func:`pbomac.dgod.window_cover` instead)."""
        if self.n_vertices > max_vertices:
            raise ValueError(
                f"refusing to materialise {self.n_vertices} vertices (limit "
                f"{max_vertices}); work on the WindowGraph structure instead"
            )
        g = nx.Graph(k=self.k)
        g.add_nodes_from(
            (v, {"task": self.task_ids[self.task[v]], "traj": int(self.traj[v]), "step": int(self.step[v])})
            for v in range(self.n_vertices)
        )
        g.add_edges_from(map(tuple, self.edges().tolist()))
        return g


def _resolve_k(k, step) -> int:
    """``k = None`` means "whole trajectory": the largest step span, so each trajectory is a clique."""
    if k is None:
        return int(np.max(step) - np.min(step)) if len(step) else 0
    if int(k) != k:
        raise ValueError(f"k must be an integer, got {k!r}")
    return int(k)


def window_graph(dataset: MultiTaskDataset, k: int | None, tasks=None) -> WindowGraph:
    """The sample-level dependency graph ``Gamma(S)`` of ``dataset`` (tasks ``tasks``, default all
    in sorted order) under the ``k``-window model, from each task's ``traj_id`` and ``step``.
    ``k = None`` makes every trajectory a clique."""
    tasks = sorted(dataset.tasks) if tasks is None else list(tasks)
    missing = [t for t in tasks if t not in dataset.tasks]
    if missing:
        raise KeyError(f"tasks {missing} are not in the dataset (present: {sorted(dataset.tasks)})")
    sizes = [len(dataset.tasks[t]) for t in tasks]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    task = np.repeat(np.arange(len(tasks)), sizes)
    traj = np.concatenate([dataset.tasks[t].traj_id for t in tasks]) if tasks else np.zeros(0)
    step = np.concatenate([dataset.tasks[t].step for t in tasks]) if tasks else np.zeros(0)
    return WindowGraph(tuple(tasks), offsets, task, traj, step, _resolve_k(k, step))


def task_graph(task_ids: Iterable, dependent_pairs: Iterable = ()) -> nx.Graph:
    """The task-level graph ``Gamma(D)``: one vertex per task, an edge per given dependent pair
    (none by default: tasks drawn i.i.d. from ``tau``, ``X*(D) = 1``)."""
    g = nx.Graph()
    g.add_nodes_from(task_ids)
    for u, v in dependent_pairs:
        if u not in g or v not in g:
            raise KeyError(f"dependent pair ({u!r}, {v!r}) names a task not in {sorted(g)}")
        g.add_edge(u, v)
    return g


def path_power(T: int, k: int) -> nx.Graph:
    """``P_T^k``: vertices ``0..T-1``, an edge iff ``0 < |t - t'| <= k`` (one trajectory's graph)."""
    g = nx.empty_graph(T)
    g.add_edges_from((t, t + d) for d in range(1, k + 1) for t in range(T - d))
    return g
