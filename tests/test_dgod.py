"""DGOD: dependency graphs, exact proper fractional covers, X*, decomposition and samplers
(docs/theory.md §3), checked against the known values and the definitions."""

from __future__ import annotations

import itertools
import time
from fractions import Fraction

import jax
import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from pbomac.data.dataset import MultiTaskDataset, TaskData
from pbomac.dgod import (
    CoverError,
    CoverSizeError,
    DGODSampler,
    WindowGraph,
    check_cover,
    check_window_cover,
    decompose,
    fractional_cover,
    greedy_cover,
    lemma2_sum,
    lp_cover,
    path_power,
    path_power_order,
    sample_task_indices,
    sub_dataset,
    task_graph,
    window_cover,
    window_graph,
    window_members,
)
from pbomac.errors import PbomacError

FAST = settings(max_examples=30, deadline=None)


def synthetic_dataset(lengths: dict[int, list[int]], first_step: int = 0) -> MultiTaskDataset:
    """Tasks -> trajectory lengths; observation = (task, trajectory, step) for easy checking."""
    tasks = {}
    for task, lens in lengths.items():
        traj = np.concatenate([np.full(n, i) for i, n in enumerate(lens)])
        step = np.concatenate([np.arange(n) + first_step for n in lens])
        m = len(step)
        obs = np.stack([np.full(m, task), traj, step], axis=1).astype(np.float32)
        tasks[task] = TaskData(
            obs, np.zeros((m, 1)), np.zeros(m), obs, np.zeros(m, bool), np.zeros(m, bool), traj, step
        )
    return MultiTaskDataset("synthetic", tasks)


def brute_force_dependent(wg: WindowGraph) -> set[tuple[int, int]]:
    """The window model's edge set straight from its definition."""
    return {
        (u, v)
        for u, v in itertools.combinations(range(wg.n_vertices), 2)
        if wg.task[u] == wg.task[v] and wg.traj[u] == wg.traj[v] and abs(int(wg.step[u]) - int(wg.step[v])) <= wg.k
    }


# --------------------------------------------------------------------------------------------
# known values, closed forms and the LP


@pytest.mark.parametrize("n", [1, 2, 7])
def test_edgeless_graph(n):
    g = nx.empty_graph(n)
    x, cover = fractional_cover(g)
    assert x == 1 and cover == [(frozenset(range(n)), 1.0)]
    assert check_cover(g, cover) == 1
    assert lp_cover(g)[0] == pytest.approx(1)
    assert fractional_cover(nx.Graph()) == (0.0, [])


@pytest.mark.parametrize("r", [2, 3, 6])
def test_complete_graph(r):
    g = nx.complete_graph(r)
    x, cover = fractional_cover(g)
    assert x == r and check_cover(g, cover) == r and len(cover) == r
    assert lp_cover(g)[0] == pytest.approx(r)


@pytest.mark.parametrize(
    "name, graph, expected",
    [
        ("C5", nx.cycle_graph(5), Fraction(5, 2)),
        ("C7", nx.cycle_graph(7), Fraction(7, 3)),
        ("C9", nx.cycle_graph(9), Fraction(9, 4)),
        ("Petersen = KG(5,2)", nx.petersen_graph(), Fraction(5, 2)),
        ("KG(6,2)", nx.kneser_graph(6, 2), Fraction(3)),
        ("KG(7,2)", nx.kneser_graph(7, 2), Fraction(7, 2)),
    ],
)
@pytest.mark.parametrize("column_generation", [False, True])
def test_lp_known_values(name, graph, expected, column_generation):
    kw = {"enumerate_limit": 0} if column_generation else {}
    info = {}
    x, cover = lp_cover(graph, info=info, **kw)
    assert x == pytest.approx(float(expected), rel=1e-7), name
    assert check_cover(graph, cover) == pytest.approx(x, rel=1e-12)
    assert info["lower_bound"] == pytest.approx(float(expected), rel=1e-7)
    assert fractional_cover(graph)[0] == pytest.approx(float(expected), rel=1e-7)


@pytest.mark.parametrize("T, k", [(3, 1), (10, 1), (10, 3), (12, 5), (7, 6), (5, 9), (200, 4)])
def test_path_power(T, k):
    g = path_power(T, k)
    x, cover = fractional_cover(g)
    assert x == min(k + 1, T) and check_cover(g, cover) == x
    if T < k + 2:  # a clique
        assert nx.density(g) == 1
    else:
        residues = [(frozenset(range(j, T, k + 1)), 1.0) for j in range(k + 1)]
        assert sorted(cover, key=lambda c: min(c[0])) == residues
        # detection does not depend on the labels
        perm = np.random.default_rng(T + k).permutation(T)
        h = nx.relabel_nodes(g, {i: f"v{p}" for i, p in enumerate(perm)})
        order, kk = path_power_order(h)
        assert kk == k and all(abs(order.index(f"v{perm[u]}") - order.index(f"v{perm[v]}")) <= k for u, v in g.edges)
        x2, cover2 = fractional_cover(h)
        assert x2 == min(k + 1, T) and check_cover(h, cover2) == x2
    if T <= 12:
        assert lp_cover(g)[0] == pytest.approx(min(k + 1, T))


def test_path_power_detection_rejects_lookalikes():
    # same vertex and edge counts as P_6^2 but not a path power
    g = path_power(6, 2)
    h = nx.cycle_graph(6)
    h.add_edges_from([(0, 2), (1, 4), (3, 5)])
    assert h.number_of_edges() == g.number_of_edges() and path_power_order(h) is None
    assert path_power_order(nx.cycle_graph(5)) is None and path_power_order(nx.path_graph(5))[1] == 1


def test_disjoint_unions_take_the_max_over_components():
    parts = [nx.complete_graph(3), nx.cycle_graph(5), path_power(8, 2), nx.empty_graph(2)]
    g = nx.disjoint_union_all(parts)
    x, cover = fractional_cover(g)
    assert x == 3 and check_cover(g, cover) == pytest.approx(3)
    g = nx.disjoint_union_all([nx.cycle_graph(5), nx.complete_graph(2), nx.cycle_graph(7)])
    x, cover = fractional_cover(g)  # fractional components laid side by side
    assert x == pytest.approx(2.5) and check_cover(g, cover) == pytest.approx(2.5)
    assert lp_cover(g)[0] == pytest.approx(2.5)


@st.composite
def structured_graphs(draw):
    """A disjoint union of cliques and path powers with random sizes, and its X*."""
    parts, x_star = [], 0
    for _ in range(draw(st.integers(1, 4))):
        if draw(st.booleans()):
            r = draw(st.integers(1, 5))
            parts.append(nx.complete_graph(r))
            x_star = max(x_star, r)
        else:
            T, k = draw(st.integers(2, 10)), draw(st.integers(0, 4))
            parts.append(path_power(T, k))
            x_star = max(x_star, min(k + 1, T))
    return nx.disjoint_union_all(parts), x_star


@FAST
@given(structured_graphs(), st.booleans())
def test_lp_matches_closed_forms_on_structured_graphs(case, column_generation):
    g, x_star = case
    x, cover = lp_cover(g, **({"enumerate_limit": 0} if column_generation else {}))  # no detection
    assert x == pytest.approx(x_star, rel=1e-7)
    assert check_cover(g, cover) == pytest.approx(x, rel=1e-12)
    x_auto, cover_auto = fractional_cover(g)
    assert x_auto == x_star and check_cover(g, cover_auto) == pytest.approx(x_star)


@st.composite
def small_graphs(draw):
    n = draw(st.integers(1, 10))
    p = draw(st.sampled_from([0.0, 0.2, 0.4, 0.6, 0.9, 1.0]))
    return nx.gnp_random_graph(n, p, seed=draw(st.integers(0, 2**31 - 1)))


@FAST
@given(small_graphs())
def test_greedy_cover_is_valid_and_never_below_x_star(g):
    x_star, cover = fractional_cover(g)
    assert check_cover(g, cover) == pytest.approx(x_star, rel=1e-9)
    assert lp_cover(g)[0] == pytest.approx(x_star, rel=1e-7)
    for strategy in ("largest_first", "random_sequential", "DSATUR"):
        w, greedy = greedy_cover(g, strategy=strategy)
        assert check_cover(g, greedy) == w
        assert w >= x_star - 1e-7
    clique_number = max((len(c) for c in nx.find_cliques(g)), default=0)
    assert clique_number - 1e-7 <= x_star


@FAST
@given(small_graphs(), st.data())
def test_lemma2_identity(g, data):
    _, cover = fractional_cover(g)
    t = data.draw(st.lists(st.floats(-1e3, 1e3), min_size=g.number_of_nodes(), max_size=g.number_of_nodes()))
    assert lemma2_sum(cover, t) == pytest.approx(sum(t), abs=1e-6)
    assert sum(w * len(c) for c, w in cover) == pytest.approx(g.number_of_nodes())  # K = sum_j w_j |C_j|


# --------------------------------------------------------------------------------------------
# the checker


def test_checker_rejects_non_independent_sets():
    g = nx.cycle_graph(5)
    with pytest.raises(CoverError, match=r"set 0 is not independent: it contains the edge \(0, 1\)"):
        check_cover(g, [(frozenset({0, 1}), 1.0), (frozenset({2, 4}), 1.0), (frozenset({3}), 1.0)])
    assert issubclass(CoverError, PbomacError)


def test_checker_rejects_non_exact_covers():
    g = nx.cycle_graph(5)
    _, cover = fractional_cover(g)
    with pytest.raises(CoverError, match=r"not exact: vertex 3 has total weight 0.5"):
        check_cover(g, [(frozenset({0, 2}), 1.0), (frozenset({1, 3}), 0.5), (frozenset({4, 1}), 0.5)])
    with pytest.raises(CoverError, match="not exact"):  # a >= cover is not enough
        check_cover(g, cover + [(frozenset({0}), 0.25)])
    with pytest.raises(CoverError, match="weight"):
        check_cover(g, [(frozenset({0, 2}), -1.0)])
    with pytest.raises(CoverError, match="not vertices of the graph"):
        check_cover(g, [(frozenset({0, 9}), 1.0)])


def test_limits_and_errors_are_clear():
    with pytest.raises(CoverSizeError, match="limited to 100 vertices"):
        lp_cover(nx.empty_graph(101))
    g = nx.empty_graph(3)
    g.add_edge(1, 1)
    with pytest.raises(CoverError, match="self-loops"):
        fractional_cover(g)
    with pytest.raises(ValueError, match="method"):
        fractional_cover(nx.empty_graph(2), method="magic")


# --------------------------------------------------------------------------------------------
# dependency graphs


def test_task_graph():
    assert fractional_cover(task_graph(range(20)))[0] == 1  # i.i.d. tasks: X*(D) = 1
    g = task_graph(range(5), [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0)])
    assert fractional_cover(g)[0] == pytest.approx(2.5)
    with pytest.raises(KeyError):
        task_graph(range(3), [(0, 7)])


@pytest.mark.parametrize("k", [0, 1, 2, 6, None])
def test_window_graph_matches_definition_and_x_star(k):
    data = synthetic_dataset({3: [5, 7], 8: [1, 4, 6], 11: [7]})
    wg = window_graph(data, k)
    assert wg.task_ids == (3, 8, 11) and wg.n_vertices == 30 and list(wg.offsets) == [0, 12, 23, 30]
    g = wg.to_networkx()
    assert {tuple(sorted(e)) for e in g.edges} == brute_force_dependent(wg)
    k_eff = 6 if k is None else k
    assert wg.k == k_eff and (
        k is not None or all(len(c) == 1 or nx.density(g.subgraph(c)) == 1 for c in nx.connected_components(g))
    )
    wc = window_cover(wg)
    assert wc.x_star == min(k_eff + 1, 7) == fractional_cover(g)[0]
    assert check_window_cover(wg, wc) == wc.x_star == check_cover(g, wc.as_cover())
    assert np.array_equal(wc.labels, wg.step % (k_eff + 1))  # the residue classes of the step
    # vertex ids <-> (task, row)
    tid, row = wg.rows(np.arange(30))
    assert all(wg.vertex(int(t), int(r)) == v for v, (t, r) in enumerate(zip(tid, row, strict=True)))


@FAST
@given(
    st.lists(st.tuples(st.integers(0, 2), st.integers(0, 2), st.integers(0, 9)), min_size=1, max_size=25),
    st.integers(0, 4),
)
def test_window_cover_is_optimal_with_gaps_and_offsets(vertices, k):
    """Arbitrary (even repeated) steps: the rank-based cover stays proper, exact and optimal."""
    vertices = sorted(vertices)
    task, traj, step = map(np.array, zip(*vertices, strict=True))
    wg = WindowGraph.from_arrays(traj, step, k, task=task)
    g = wg.to_networkx()
    wc = window_cover(wg)
    assert check_window_cover(wg, wc) == wc.x_star
    assert check_cover(g, wc.as_cover()) == wc.x_star
    assert wc.x_star == pytest.approx(fractional_cover(g)[0])
    assert wc.x_star == max(len(c) for c in nx.find_cliques(g))


def test_window_checker_rejects_bad_covers():
    wg = window_graph(synthetic_dataset({0: [6, 4]}), 2)
    wc = window_cover(wg)
    sets = [s.copy() for s in wc.sets]
    sets[0] = np.append(sets[0], sets[1][0])  # vertex 1 (step 1) joins steps 0 and 3
    sets[1] = sets[1][1:]
    with pytest.raises(CoverError, match=r"not independent: .*steps 0 and 1\) are within the window k=2"):
        check_window_cover(wg, sets, wc.weights)
    with pytest.raises(CoverError, match=r"not exact: vertex 2 .*total weight 0"):
        check_window_cover(wg, [wc.sets[0], wc.sets[1]], [1.0, 1.0])
    with pytest.raises(CoverError, match="weight"):
        check_window_cover(wg, wc.sets, [1.0, 0.0, 1.0])


def test_window_cover_speed():
    """10 tasks x 50 trajectories x 200 steps: graph, cover and check well under a second."""
    n_tasks, n_traj, T, k = 10, 50, 200, 5
    task = np.repeat(np.arange(n_tasks), n_traj * T)
    traj = np.tile(np.repeat(np.arange(n_traj), T), n_tasks)
    step = np.tile(np.arange(T), n_tasks * n_traj)
    t0 = time.perf_counter()
    wg = WindowGraph.from_arrays(traj, step, k, task=task)
    wc = window_cover(wg)
    t1 = time.perf_counter()
    assert check_window_cover(wg, wc) == k + 1
    t2 = time.perf_counter()
    print(f"\nwindow cover of {wg.n_vertices} vertices: {1e3 * (t1 - t0):.1f} ms, check {1e3 * (t2 - t1):.1f} ms")
    assert t1 - t0 < 2.0 and t2 - t1 < 2.0


def test_lp_speed_on_a_40_vertex_graph():
    g = nx.gnp_random_graph(40, 0.3, seed=0)
    times = {}
    for name, kw in (("enumerated", {}), ("column generation", {"enumerate_limit": 0})):
        t0 = time.perf_counter()
        x, cover = lp_cover(g, **kw)
        times[name] = time.perf_counter() - t0
        assert check_cover(g, cover) == pytest.approx(x)
        assert x == pytest.approx(5.2492753623, rel=1e-8)  # = 3622/690, the LP optimum
        assert x < greedy_cover(g)[0]
    print("\nLP on G(40, 0.3): " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()))
    assert max(times.values()) < 30


# --------------------------------------------------------------------------------------------
# decomposition and sampling


@pytest.fixture(scope="module")
def window_case():
    data = synthetic_dataset({0: [9, 5, 11], 4: [3, 10], 7: [8, 8, 2, 6]})
    wg = window_graph(data, 2)
    return data, wg, window_cover(wg)


def test_decomposition_into_iid_sub_datasets(window_case):
    data, wg, wc = window_case
    parts = decompose(wg, wc)
    assert len(parts) == 3
    for task, td in data.tasks.items():
        rows = np.concatenate([p[task] for p in parts if task in p])
        assert np.array_equal(np.sort(rows), np.arange(len(td)))  # a partition of the task's rows
    for j, part in enumerate(parts):
        sub = sub_dataset(data, part)
        for task, td in sub.tasks.items():
            assert np.all(td.step % 3 == j) and np.all(td.obs[:, 0] == task)


def _assert_pairwise_independent(wg, vertices):
    u = np.unique(vertices)
    a, b = np.triu_indices(len(u), 1)
    assert not wg.dependent(u[a], u[b]).any()


def test_numpy_sampler_batches_are_independent_and_frequencies_match(window_case):
    _, wg, wc = window_case
    sampler = DGODSampler(wc)
    assert sampler.K == wg.n_vertices and np.isclose(sampler.probs.sum(), 1)
    assert np.allclose(sampler.probs, np.bincount(wc.labels) / wg.n_vertices)
    rng = np.random.default_rng(0)
    draws = 6000
    counts = np.zeros(len(sampler), int)
    for _ in range(draws):
        j, idx = sampler.sample(rng, 16)
        counts[j] += 1
        assert np.all(wc.labels[idx] == j)
        _assert_pairwise_independent(wg, idx)
    assert stats.chisquare(counts, draws * sampler.probs).pvalue > 1e-3
    j, idx = sampler.sample(rng, 10, replace=False)
    assert len(np.unique(idx)) == 10
    with pytest.raises(ValueError, match="fewer than batch_size"):
        sampler.sample(rng, 10_000, replace=False)


def test_numpy_sampler_on_a_fractional_cover():
    """Unequal weights: pi_j = w_j |C_j| / K for C_5 plus K_2."""
    g = nx.disjoint_union(nx.cycle_graph(5), nx.complete_graph(2))
    _, cover = fractional_cover(g)
    sampler = DGODSampler(cover)
    expected = np.array([w * len(c) for c, w in cover]) / g.number_of_nodes()
    assert sampler.K == pytest.approx(7) and np.allclose(sampler.probs, expected)
    rng = np.random.default_rng(1)
    draws = 5000
    counts = np.zeros(len(sampler), int)
    for _ in range(draws):
        j, idx = sampler.sample(rng, 4)
        counts[j] += 1
        assert not any(g.has_edge(int(u), int(v)) for u, v in itertools.combinations(set(idx), 2))
    assert stats.chisquare(counts, draws * expected).pvalue > 1e-3


def test_jax_sampler_batches_are_independent_and_frequencies_match(window_case):
    _, wg, wc = window_case
    wm = window_members(wg, wc)
    n_tasks, J, width = wm.members.shape
    assert (n_tasks, J) == (3, 3) and width == int(wm.sizes.max())
    sizes = np.asarray(wm.sizes)
    for i, _task in enumerate(wg.task_ids):  # members[i, j] = the task's rows with step mod 3 = j
        steps = wg.step[wg.offsets[i] : wg.offsets[i + 1]]
        for j in range(J):
            assert np.array_equal(np.asarray(wm.members[i, j, : sizes[i, j]]), np.flatnonzero(steps % 3 == j))
    probs = np.asarray(wm.probs, np.float64)
    assert np.allclose(probs, sizes / sizes.sum(1, keepdims=True))

    draws, batch = 4000, 8
    keys = jax.random.split(jax.random.key(0), draws)
    js, idx = jax.jit(jax.vmap(lambda key: sample_task_indices(key, wm, batch)))(keys)
    js, idx = np.asarray(js), np.asarray(idx)
    assert js.shape == (draws, n_tasks) and idx.shape == (draws, n_tasks, batch)
    for i, task in enumerate(wg.task_ids):
        counts = np.bincount(js[:, i], minlength=J)
        assert stats.chisquare(counts, draws * probs[i] / probs[i].sum()).pvalue > 1e-3
        vertices = wg.vertex(task, idx[:, i, :])  # (draws, batch) global ids
        steps = wg.step[vertices]
        assert np.all(steps % 3 == js[:, i : i + 1])  # every batch inside its sub-dataset
        for d in range(0, draws, 97):
            _assert_pairwise_independent(wg, vertices[d])
