"""DGOD: dependency graphs, exact proper fractional covers, ``X*`` and offline decomposition
(docs/theory.md §3).

- graphs: :class:`WindowGraph` / :func:`window_graph` (sample level, ``k``-window model, kept
  structurally), :func:`task_graph` (task level), :func:`path_power`;
- covers: :func:`fractional_cover` (``(X*, cover)`` of a :class:`networkx.Graph`),
  :func:`check_cover`, :func:`lp_cover`, :func:`greedy_cover` and the closed forms;
  :func:`window_cover` / :func:`check_window_cover` for a whole dataset's window graph;
- sampling: :func:`decompose`, :func:`sub_dataset`, :class:`DGODSampler` (NumPy) and
  :func:`window_members` + :func:`sample_indices` / :func:`sample_task_indices` (JAX).
"""

from pbomac.dgod.covers import (
    ENUMERATE_LIMIT,
    LP_MAX_VERTICES,
    Cover,
    CoverError,
    CoverSizeError,
    WindowCover,
    check_cover,
    check_window_cover,
    clique_cover,
    edgeless_cover,
    fractional_cover,
    greedy_cover,
    lemma2_sum,
    lp_cover,
    path_power_cover,
    path_power_order,
    union_cover,
    window_cover,
)
from pbomac.dgod.graphs import WindowGraph, path_power, task_graph, window_graph
from pbomac.dgod.sampler import (
    DGODSampler,
    WindowMembers,
    decompose,
    sample_indices,
    sample_task_indices,
    sub_dataset,
    window_members,
)

__all__ = [
    "Cover",
    "CoverError",
    "CoverSizeError",
    "DGODSampler",
    "ENUMERATE_LIMIT",
    "LP_MAX_VERTICES",
    "WindowCover",
    "WindowGraph",
    "WindowMembers",
    "check_cover",
    "check_window_cover",
    "clique_cover",
    "decompose",
    "edgeless_cover",
    "fractional_cover",
    "greedy_cover",
    "lemma2_sum",
    "lp_cover",
    "path_power",
    "path_power_cover",
    "path_power_order",
    "sample_indices",
    "sample_task_indices",
    "sub_dataset",
    "task_graph",
    "union_cover",
    "window_cover",
    "window_graph",
    "window_members",
]
