"""Exact proper fractional covers and the fractional chromatic number ``X*`` (docs/theory.md §3.2-§3.4).

A cover is a list of ``(C_j, w_j)`` with ``C_j`` a frozenset of vertices. It is *proper* when
every ``C_j`` is an independent set and ``w_j > 0``, and *exact* when every vertex ``v`` has

    sum_{j : v in C_j} w_j = 1;

its weight is ``W = sum_j w_j`` and ``X*(G) = min W`` over exact proper covers. Lemma 2 follows:
``sum_v t_v = sum_j w_j sum_{v in C_j} t_v`` for every vector ``t``, so ``K = sum_j w_j |C_j|``.

How ``X*`` is computed here:

- closed forms: edgeless graph ``1`` (one set); ``K_r``: ``r`` (singletons); ``P_T^k`` (``k``-th
  power of a path): ``min(k+1, T)``, ``C_j = {t : t mod (k+1) = j}``; a disjoint union: the maximum
  over components, the components' covers laid side by side (:func:`union_cover`);
- the window graph of a whole dataset (:class:`~pbomac.dgod.graphs.WindowGraph`), structurally,
  in ``O(K log K)``: :func:`window_cover`;
- any other graph: the linear programme over independent sets ``I``

      min sum_I w_I   s.t.  sum_{I ∋ v} w_I >= 1  for all v,   w >= 0,

  solved with HiGHS (:func:`lp_cover`). Its columns are all maximal independent sets when there
  are at most ``enumerate_limit`` of them (then the LP is exact), otherwise column generation
  prices new columns with an exact maximum-weight independent set under the duals ``y``
  (``networkx.max_weight_clique`` on the complement, integer-scaled weights), stopping when
  ``max_I y(I) <= 1 + tol`` (Farley's bound ``LP / max_I y(I) <= X*`` brackets the gap).
  A ``>=`` cover becomes exact by removing over-covered vertices from sets
  (subsets of independent sets are independent), splitting a set where only part of its weight
  must go: the total weight is unchanged. Limited to ``LP_MAX_VERTICES`` (100) vertices
  (:class:`CoverSizeError` beyond): seconds at 40-60 vertices, up to minutes near 100.
- fallback for any graph: a greedy proper colouring, colour classes of weight 1 (``W`` = number of
  colours >= ``X*``): :func:`greedy_cover`.
"""

from __future__ import annotations

import bisect
import math
from collections import defaultdict
from dataclasses import dataclass
from itertools import islice
from typing import Iterable, Sequence

import networkx as nx
import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from pbomac.dgod.graphs import WindowGraph
from pbomac.errors import PbomacError

Cover = list[tuple[frozenset, float]]

LP_MAX_VERTICES = 100  # lp_cover refuses larger graphs: seconds at 40-60 vertices, minutes at 100
ENUMERATE_LIMIT = 5_000  # maximal independent sets enumerated up front before column generation
_EPS = 1e-12  # weights below this are zero


class CoverError(PbomacError):
    """A fractional cover that is not proper or not exact, or one that cannot be computed."""


class CoverSizeError(CoverError):
    """A graph beyond the documented size limit of the exact LP."""


# --------------------------------------------------------------------------------------------
# checking


def check_cover(graph: nx.Graph, cover: Iterable, tol: float = 1e-9) -> float:
    """The weight ``W = sum_j w_j`` of ``cover``, after checking that it is proper (each set an
    independent set of ``graph``, ``w_j > 0``) and exact (``|sum_{j: v in C_j} w_j - 1| <= tol``
    for every vertex). Raises :class:`CoverError` naming the first violation."""
    totals = dict.fromkeys(graph.nodes, 0.0)
    weight = 0.0
    for j, (members, w) in enumerate(cover):
        members = list(members)
        w = float(w)
        if not (math.isfinite(w) and w > 0):
            raise CoverError(f"set {j} has weight {w!r}; weights must be finite and > 0")
        if len(set(members)) != len(members):
            raise CoverError(f"set {j} lists a vertex more than once")
        outside = [v for v in members if v not in totals]
        if outside:
            raise CoverError(f"set {j} contains {outside[:5]!r}, not vertices of the graph")
        inside = set(members)
        for u in members:
            hit = next((v for v in graph.adj[u] if v in inside), None)
            if hit is not None:
                raise CoverError(f"set {j} is not independent: it contains the edge ({u!r}, {hit!r})")
            totals[u] += w
        weight += w
    for v, total in totals.items():
        if abs(total - 1.0) > tol:
            raise CoverError(
                f"cover is not exact: vertex {v!r} has total weight {total:.12g} (must be 1 within {tol:g})"
            )
    return weight


def lemma2_sum(cover: Iterable, t) -> float:
    """Lemma 2's right-hand side ``sum_j w_j sum_{v in C_j} t[v]`` (equal to ``sum_v t[v]`` for
    an exact cover); ``t`` is a mapping or an array indexed by vertex."""
    return float(sum(w * sum(t[v] for v in members) for members, w in cover))


# --------------------------------------------------------------------------------------------
# closed forms


def edgeless_cover(nodes: Iterable) -> tuple[float, Cover]:
    """An edgeless graph: ``X* = 1``, the whole vertex set with weight 1."""
    nodes = frozenset(nodes)
    return (1.0, [(nodes, 1.0)]) if nodes else (0.0, [])


def clique_cover(nodes: Iterable) -> tuple[float, Cover]:
    """The complete graph ``K_r``: ``X* = r``, every singleton with weight 1."""
    cover = [(frozenset([v]), 1.0) for v in nodes]
    return float(len(cover)), cover


def path_power_cover(order: Sequence, k: int) -> tuple[float, Cover]:
    """``P_T^k`` with vertices ``order[0..T-1]`` along the path: ``X* = min(k+1, T)``, attained by
    ``C_j = {order[t] : t mod (k+1) = j}``, ``w_j = 1`` (two members of ``C_j`` are > k apart)."""
    n_sets = min(k + 1, len(order))
    return float(n_sets), [(frozenset(order[j :: k + 1]), 1.0) for j in range(n_sets)]


def greedy_cover(graph: nx.Graph, strategy: str = "largest_first") -> tuple[float, Cover]:
    """A greedy proper colouring (``networkx.greedy_color``): colour classes of weight 1, an exact
    proper cover of weight ``W`` = number of colours >= ``X*``."""
    _check_no_selfloops(graph)
    classes = defaultdict(list)
    for v, c in nx.greedy_color(graph, strategy=strategy).items():
        classes[c].append(v)
    return float(len(classes)), [(frozenset(vs), 1.0) for _, vs in sorted(classes.items())]


def union_cover(parts: Iterable[tuple[float, Cover]]) -> tuple[float, Cover]:
    """Covers of the components of a disjoint union combined into one of weight ``max_c W_c``.

    Component ``c``'s sets are laid end to end on ``[0, W_c)``, set ``j`` on an interval of length
    ``w_j``; cutting ``[0, max W_c)`` at every end point, each piece ``[a, b)`` gives the union of
    the sets over it (independent: no edges between components) with weight ``b - a``. Every
    vertex keeps its total weight."""
    covers = [[(frozenset(s), float(w)) for s, w in cover] for _, cover in parts]
    covers = [p for p in covers if p]
    if not covers:
        return 0.0, []
    if len(covers) == 1:
        return sum(w for _, w in covers[0]), covers[0]
    ends = [np.concatenate([[0.0], np.cumsum([w for _, w in p])]) for p in covers]
    total = max(float(e[-1]) for e in ends)
    cuts = np.unique(np.concatenate(ends))
    cuts = cuts[np.concatenate([[True], np.diff(cuts) > _EPS])]
    cuts[-1] = max(cuts[-1], total)
    out: defaultdict[frozenset, float] = defaultdict(float)
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        mid = 0.5 * (a + b)
        members: set = set()
        for p, e in zip(covers, ends, strict=True):
            j = bisect.bisect_right(e, mid) - 1
            if j < len(p):
                members |= p[j][0]
        out[frozenset(members)] += float(b - a)
    return total, [(s, w) for s, w in out.items() if s]


def path_power_order(graph: nx.Graph) -> tuple[list, int] | None:
    """If ``graph`` is isomorphic to ``P_T^k`` with ``T >= k + 2 >= 3``, the vertices along the
    path and ``k``; otherwise ``None``. The candidate order is built greedily and verified."""
    n, m = graph.number_of_nodes(), graph.number_of_edges()
    if n < 3 or m == n * (n - 1) // 2 or not nx.is_connected(graph):
        return None
    # |E(P_T^k)| = k T - k (k + 1) / 2  =>  k^2 - (2T - 1) k + 2 m = 0
    disc = (2 * n - 1) ** 2 - 8 * m
    if disc < 0:
        return None
    k = ((2 * n - 1) - math.isqrt(disc)) // 2
    if not (1 <= k <= n - 2) or k * n - k * (k + 1) // 2 != m:
        return None
    deg = dict(graph.degree)
    start = min(deg, key=deg.__getitem__)
    if deg[start] != k:
        return None
    order, placed = [start], {start}
    for p in range(1, n):
        cands = [v for v in graph.adj[order[max(0, p - k)]] if v not in placed]
        if not cands:
            return None
        nxt = min(cands, key=deg.__getitem__)  # ties only among universal vertices, which are interchangeable
        order.append(nxt)
        placed.add(nxt)
    pos = {v: i for i, v in enumerate(order)}
    if all(abs(pos[u] - pos[v]) <= k for u, v in graph.edges):  # and |E| matches: the edge sets agree
        return order, k
    return None


def _component_cover(graph: nx.Graph, **lp_kw) -> tuple[float, Cover]:
    """The cover of a connected graph: closed form when it is complete or a path power, else the LP."""
    n, m = graph.number_of_nodes(), graph.number_of_edges()
    if m == n * (n - 1) // 2:
        return clique_cover(graph.nodes)
    found = path_power_order(graph)
    if found is not None:
        return path_power_cover(*found)
    return lp_cover(graph, **lp_kw)


def fractional_cover(graph: nx.Graph, method: str = "auto", **lp_kw) -> tuple[float, Cover]:
    """``(X*, cover)``: the fractional chromatic number of ``graph`` and an optimal exact proper
    fractional cover, a list of ``(frozenset_of_nodes, weight)``.

    ``method="auto"`` splits ``graph`` into connected components, uses the closed forms for
    single vertices, cliques and path powers and the LP (:func:`lp_cover`, keyword arguments
    ``lp_kw``) for any other component, and combines them (:func:`union_cover`, ``X*`` = max over
    components). ``"lp"`` runs the LP on the whole graph; ``"greedy"`` returns the greedy
    colouring cover (an upper bound on ``X*``, not ``X*`` itself).
    """
    _check_no_selfloops(graph)
    if method == "lp":
        return lp_cover(graph, **lp_kw)
    if method == "greedy":
        return greedy_cover(graph)
    if method != "auto":
        raise ValueError(f"method must be 'auto', 'lp' or 'greedy', got {method!r}")
    if graph.number_of_nodes() == 0:
        return 0.0, []
    if graph.number_of_edges() == 0:
        return edgeless_cover(graph.nodes)
    isolated = [v for v, d in graph.degree if d == 0]
    parts = [edgeless_cover(isolated)] if isolated else []
    for comp in nx.connected_components(graph):
        if len(comp) > 1:
            parts.append(_component_cover(graph.subgraph(comp), **lp_kw))
    x_star = max(w for w, _ in parts)
    _, cover = union_cover(parts)
    return x_star, cover


# --------------------------------------------------------------------------------------------
# the linear programme


def lp_cover(
    graph: nx.Graph,
    *,
    max_vertices: int = LP_MAX_VERTICES,
    enumerate_limit: int = ENUMERATE_LIMIT,
    max_rounds: int = 2_000,
    tol: float = 1e-7,
    info: dict | None = None,
) -> tuple[float, Cover]:
    """``(X*, cover)`` from the LP ``min sum_I w_I s.t. sum_{I ∋ v} w_I >= 1, w >= 0`` over
    independent sets, solved with HiGHS, made exact (see the module docstring).

    Exact when the graph has at most ``enumerate_limit`` maximal independent sets (all are
    columns); otherwise column generation with exact max-weight-independent-set pricing runs until
    no column has reduced cost below ``-tol``. Raises :class:`CoverSizeError` for more than
    ``max_vertices`` vertices and :class:`CoverError` if HiGHS fails or ``max_rounds`` pricing
    rounds do not converge. ``info``, if given, receives ``columns``, ``rounds``, ``enumerated``
    and ``lower_bound`` (Farley's bound; equals ``X*`` up to ``tol`` at convergence).
    """
    _check_no_selfloops(graph)
    nodes = list(graph.nodes)
    n = len(nodes)
    if n == 0:
        return 0.0, []
    if n > max_vertices:
        raise CoverSizeError(
            f"the exact fractional-cover LP is limited to {max_vertices} vertices "
            f"(got {n}); use greedy_cover for an upper bound, or window_cover "
            f"for window-model dependency graphs"
        )
    index = {v: i for i, v in enumerate(nodes)}
    adj: list[set[int]] = [set() for _ in range(n)]
    for u, v in graph.edges:
        adj[index[u]].add(index[v])
        adj[index[v]].add(index[u])
    relabelled = nx.relabel_nodes(graph, index)
    complement = nx.complement(relabelled)
    columns = [frozenset(c) for c in islice(nx.find_cliques(complement), enumerate_limit + 1)]
    enumerated = len(columns) <= enumerate_limit
    if not enumerated:
        columns = columns[:enumerate_limit]
    seen = set(columns)
    for cls, _ in greedy_cover(relabelled)[1]:  # good warm start
        col = _maximalise(cls, adj, n)
        if col not in seen:
            seen.add(col)
            columns.append(col)

    lower = 0.0
    for rounds in range(max_rounds + 1):  # noqa: B007 (read after the loop)
        res = _solve_master(columns, n)
        if enumerated:
            lower = res.fun
            break
        y = np.maximum(-res.ineqlin.marginals, 0.0)
        members, value, bound = _max_weight_independent_set(complement, y)
        lower = max(lower, res.fun / max(bound, 1.0))
        if value <= 1.0 + tol:
            break
        col = _maximalise(members, adj, n, y)
        if col in seen:  # HiGHS already prices it at >= 0: optimal within the solver's tolerance
            break
        seen.add(col)
        columns.append(col)
    else:
        raise CoverError(f"column generation did not converge in {max_rounds} rounds (gap {res.fun - lower:.3g})")
    keep = np.flatnonzero(res.x > _EPS)
    cover = _make_exact(range(n), [columns[j] for j in keep], res.x[keep])
    if info is not None:
        info.update(columns=len(columns), rounds=rounds, enumerated=enumerated, lower_bound=float(lower))
    return (float(sum(w for _, w in cover)), [(frozenset(nodes[i] for i in s), w) for s, w in cover])


def _solve_master(columns: list[frozenset], n: int):
    """HiGHS on ``min 1'w s.t. A w >= 1, w >= 0`` (``A`` the vertex-column incidence)."""
    rows = np.fromiter((v for c in columns for v in c), np.int64)
    cols = np.repeat(np.arange(len(columns)), [len(c) for c in columns])
    a = sparse.csr_matrix((-np.ones(len(rows)), (rows, cols)), shape=(n, len(columns)))
    res = linprog(np.ones(len(columns)), A_ub=a, b_ub=-np.ones(n), bounds=(0, None), method="highs")
    if res.status != 0:
        raise CoverError(f"HiGHS failed on the fractional-cover LP: {res.message}")
    return res


def _max_weight_independent_set(complement: nx.Graph, y: np.ndarray) -> tuple[list, float, float]:
    """``(I, y(I), upper bound on max_I y(I))`` over independent sets of the graph whose
    complement is given: ``networkx.max_weight_clique`` (exact branch and bound) on the
    complement, vertices with ``y_v > 0`` only, weights ``floor(y_v S)`` with ``S = 10^12 /
    max(1, max y)`` (exact integers; the rounding loses at most ``n / S`` of the optimum)."""
    pos = np.flatnonzero(y > _EPS)
    scale = 1e12 / max(1.0, float(y.max(initial=0.0)))
    sub = complement.subgraph(pos.tolist()).copy()
    for v in pos.tolist():
        sub.nodes[v]["w"] = int(y[v] * scale)
    members, _ = nx.max_weight_clique(sub, weight="w") if len(pos) else ([], 0)
    value = float(y[members].sum()) if members else 0.0
    return list(members), value, value + len(pos) / scale


def _maximalise(members, adj: list[set], n: int, y=None) -> frozenset:
    """Extend an independent set to a maximal one (highest ``y`` first)."""
    out = set(members)
    blocked = set().union(*(adj[v] for v in out)) if out else set()
    order = range(n) if y is None else np.argsort(-y, kind="stable").tolist()
    for v in order:
        if v not in out and v not in blocked:
            out.add(v)
            blocked |= adj[v]
    return frozenset(out)


def _make_exact(nodes: Iterable, sets: Sequence, weights: Sequence[float]) -> Cover:
    """Turn a ``>=`` cover into an exact one of the same total weight: for each over-covered
    vertex, drop it from sets (splitting the last one) until its total is 1; a vertex short by
    more than round-off gets a singleton for the remainder."""
    sets = [set(s) for s in sets]
    weights = [float(w) for w in weights]
    member = defaultdict(list)
    for j, s in enumerate(sets):
        for v in s:
            member[v].append(j)
    for v in nodes:
        excess = sum(weights[j] for j in member[v]) - 1.0
        if excess < -_EPS:
            sets.append({v})
            weights.append(-excess)
            continue
        for j in list(member[v]):
            if excess <= _EPS:
                break
            if weights[j] <= excess + _EPS:
                sets[j].discard(v)
                excess -= weights[j]
            else:  # keep v in (C_j, w_j - excess), move excess weight to C_j \ {v}
                weights[j] -= excess
                sets.append(sets[j] - {v})
                weights.append(excess)
                for u in sets[-1]:
                    member[u].append(len(sets) - 1)
                excess = 0.0
    merged: defaultdict[frozenset, float] = defaultdict(float)
    for s, w in zip(sets, weights, strict=True):
        if s and w > _EPS:
            merged[frozenset(s)] += w
    return list(merged.items())


def _check_no_selfloops(graph: nx.Graph) -> None:
    loops = list(islice(nx.nodes_with_selfloops(graph), 3))
    if loops:
        raise CoverError(f"vertices {loops!r} have self-loops: no independent set contains them")


# --------------------------------------------------------------------------------------------
# the window model, structurally


@dataclass(frozen=True, eq=False)
class WindowCover:
    """An optimal exact proper cover of a :class:`WindowGraph`: ``sets[j]`` holds the (sorted)
    vertex ids of ``C_j``, ``weights[j] = w_j = 1``, ``labels[v]`` the set containing ``v``."""

    x_star: float
    labels: np.ndarray
    sets: tuple[np.ndarray, ...]
    weights: np.ndarray

    def as_cover(self) -> Cover:
        """The generic form, a list of ``(frozenset_of_vertex_ids, weight)``."""
        return [(frozenset(s.tolist()), float(w)) for s, w in zip(self.sets, self.weights, strict=True)]


def window_cover(wg: WindowGraph) -> WindowCover:
    """``X*`` and an optimal cover of the window graph, in ``O(K log K)`` without any edge list.

    Within each trajectory sort the vertices by step and let ``rank`` be the position; with
    ``omega`` the clique number (the most vertices of one trajectory whose steps fit in a window
    ``[s, s + k]``), ``C_j = {v : rank(v) mod omega = j}``, ``w_j = 1``. Two dependent vertices have
    ranks ``1..omega-1`` apart, so the sets are independent; each vertex is in exactly one, and
    ``W = omega <= X* <= W``. For trajectories with steps ``0..T-1`` this is ``omega = min(k+1,
    T_max)`` and ``C_j = {v : step(v) mod (k+1) = j}``: the residue classes across all trajectories
    and tasks.
    """
    n = wg.n_vertices
    if n == 0:
        return WindowCover(0.0, np.zeros(0, np.int64), (), np.zeros(0))
    order = wg.sorted_order()
    t, j, s = wg.task[order], wg.traj[order], wg.step[order]
    first = np.ones(n, bool)
    first[1:] = (t[1:] != t[:-1]) | (j[1:] != j[:-1])
    group = np.cumsum(first) - 1
    rank = np.arange(n) - np.flatnonzero(first)[group]
    s0 = s - s.min()
    key = group * (int(s0.max()) + wg.k + 1) + s0  # increasing; a window never crosses a group
    omega = int((np.searchsorted(key, key + wg.k, side="right") - np.arange(n)).max())
    labels = np.empty(n, np.int64)
    labels[order] = rank % omega
    by_label = np.argsort(labels, kind="stable")
    sets = tuple(np.split(by_label, np.cumsum(np.bincount(labels, minlength=omega))[:-1]))
    return WindowCover(float(omega), labels, sets, np.ones(omega))


def check_window_cover(wg: WindowGraph, cover, weights=None, tol: float = 1e-9) -> float:
    """The weight ``W`` of a cover of ``wg`` given as index arrays (a :class:`WindowCover`, or
    ``sets`` with ``weights``), after checking that it is proper and exact; vectorised, about
    ``O(K log K)``. Raises :class:`CoverError` naming the first violation."""
    sets: Sequence[np.ndarray]
    if isinstance(cover, WindowCover):
        sets, weights = cover.sets, cover.weights
    else:
        sets = cover
        if weights is None:
            raise ValueError("weights are required when the cover is given as index arrays")
    sets = [np.asarray(c, np.int64) for c in sets]
    weights = np.asarray(weights, np.float64)
    if len(weights) != len(sets):
        raise CoverError(f"{len(sets)} sets but {len(weights)} weights")
    if np.any(~np.isfinite(weights) | (weights <= 0)):
        j = int(np.flatnonzero(~np.isfinite(weights) | (weights <= 0))[0])
        raise CoverError(f"set {j} has weight {weights[j]!r}; weights must be finite and > 0")
    n = wg.n_vertices
    for j, c in enumerate(sets):
        if len(c) and (c.min() < 0 or c.max() >= n):
            raise CoverError(f"set {j} contains vertex ids outside 0..{n - 1}")
        o = c[np.lexsort((wg.step[c], wg.traj[c], wg.task[c]))]
        same = (wg.task[o[1:]] == wg.task[o[:-1]]) & (wg.traj[o[1:]] == wg.traj[o[:-1]])
        gap = wg.step[o[1:]] - wg.step[o[:-1]]
        if np.any(same & (o[1:] == o[:-1])):
            raise CoverError(f"set {j} lists vertex {int(o[1:][same & (o[1:] == o[:-1])][0])} twice")
        bad = np.flatnonzero(same & (gap <= wg.k))
        if len(bad):  # sorted by step: the closest pair of a trajectory is adjacent in the order
            u, v = int(o[bad[0]]), int(o[bad[0] + 1])
            raise CoverError(
                f"set {j} is not independent: vertices {u} and {v} (task "
                f"{wg.task_ids[wg.task[u]]}, trajectory {wg.traj[u]}, steps {wg.step[u]} "
                f"and {wg.step[v]}) are within the window k={wg.k}"
            )
    sizes = [len(c) for c in sets]
    ids = np.concatenate(sets) if sets else np.zeros(0, np.int64)
    totals = np.bincount(ids, weights=np.repeat(weights, sizes), minlength=n)
    bad = np.flatnonzero(np.abs(totals - 1.0) > tol)
    if len(bad):
        v = int(bad[0])
        raise CoverError(
            f"cover is not exact: vertex {v} (task {wg.task_ids[wg.task[v]]}, trajectory "
            f"{wg.traj[v]}, step {wg.step[v]}) has total weight {totals[v]:.12g} "
            f"({len(bad)} vertices off 1 by more than {tol:g})"
        )
    return float(weights.sum())
