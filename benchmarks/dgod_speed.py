"""DGOD speed: the structured window cover of a whole dataset and the exact LP on general graphs.

    python benchmarks/dgod_speed.py --out FILE.json [--quick]

Cases (median of ``--reps`` repetitions, wall-clock seconds, one process):

1. *window*: a window-model graph of 10 tasks x 50 trajectories x 200 steps (10^5 vertices) for
   several ``k``: building the :class:`~pbomac.dgod.WindowGraph`, :func:`~pbomac.dgod.window_cover`,
   :func:`~pbomac.dgod.check_window_cover` and :func:`~pbomac.dgod.window_members` (the JAX form);
2. *lp*: :func:`~pbomac.dgod.lp_cover` on 40-vertex general graphs (``G(40, 0.3)``, ``G(40, 0.1)``)
   and the Kneser graph ``KG(7, 2)`` (21 vertices, ``X* = 7/2``), with all maximal independent sets
   as columns when there are at most 5,000 (the default: otherwise the first 5,000 start column
   generation) and with column generation from a greedy colouring only (``enumerate_limit=0``),
   plus the exactness check.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import statistics
import time

import networkx as nx
import numpy as np

from pbomac.dgod import (
    WindowGraph,
    check_cover,
    check_window_cover,
    greedy_cover,
    lp_cover,
    window_cover,
    window_members,
)
from pbomac.io import write_json


def _median_time(fn, reps: int):
    times, out = [], None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def bench_window(k: int, reps: int, n_tasks=10, n_traj=50, T=200) -> dict:
    task = np.repeat(np.arange(n_tasks), n_traj * T)
    traj = np.tile(np.repeat(np.arange(n_traj), T), n_tasks)
    step = np.tile(np.arange(T), n_tasks * n_traj)
    t_graph, wg = _median_time(lambda: WindowGraph.from_arrays(traj, step, k, task=task), reps)
    t_cover, wc = _median_time(lambda: window_cover(wg), reps)
    t_check, w = _median_time(lambda: check_window_cover(wg, wc), reps)
    t_members, _ = _median_time(lambda: window_members(wg, wc), reps)
    return {
        "k": k,
        "vertices": wg.n_vertices,
        "x_star": wc.x_star,
        "checked_weight": w,
        "graph_s": t_graph,
        "cover_s": t_cover,
        "check_s": t_check,
        "members_s": t_members,
    }


def bench_lp(name: str, graph: nx.Graph, reps: int) -> list[dict]:
    rows = []
    for mode, kw in (("default", {}), ("greedy start + CG", {"enumerate_limit": 0})):
        info = {}
        t, (x, cover) = _median_time(lambda: lp_cover(graph, info=info, **kw), reps)
        t_check, w = _median_time(lambda: check_cover(graph, cover), reps)
        rows.append(
            {
                "graph": name,
                "vertices": graph.number_of_nodes(),
                "edges": graph.number_of_edges(),
                "mode": mode,
                "x_star": x,
                "lower_bound": info["lower_bound"],
                "greedy_weight": greedy_cover(graph)[0],
                "columns": info["columns"],
                "rounds": info["rounds"],
                "all_maximal_sets": info["enumerated"],
                "lp_s": t,
                "check_s": t_check,
                "checked_weight": w,
            }
        )
    return rows


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--quick", action="store_true", help="smoke test: one repetition")
    p.add_argument("--reps", type=int, default=5, help="repetitions per case (median reported)")
    args = p.parse_args(argv)
    reps = 1 if args.quick else args.reps
    t0 = time.perf_counter()
    windows = [bench_window(k, reps) for k in (0, 1, 5, 199)]
    graphs = [
        ("G(40,0.3)", nx.gnp_random_graph(40, 0.3, seed=0)),
        ("G(40,0.1)", nx.gnp_random_graph(40, 0.1, seed=0)),
        ("KG(7,2)", nx.convert_node_labels_to_integers(nx.kneser_graph(7, 2))),
    ]
    lps = [row for name, g in graphs for row in bench_lp(name, g, reps)]
    result = {
        "benchmark": "DGOD covers (seconds)",
        "quick": args.quick,
        "reps": reps,
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "window": windows,
        "lp": lps,
        "wall_s": time.perf_counter() - t0,
    }
    write_json(args.out, result)

    print(f"window model, 10 tasks x 50 trajectories x 200 steps (median of {reps})")
    hdr = f"{'k':>4} {'vertices':>9} {'X*':>5} {'graph ms':>9} {'cover ms':>9} {'check ms':>9} {'members ms':>10}"
    print(hdr + "\n" + "-" * len(hdr))
    for r in windows:
        print(
            f"{r['k']:>4} {r['vertices']:>9} {r['x_star']:>5.0f} {1e3 * r['graph_s']:>9.1f} "
            f"{1e3 * r['cover_s']:>9.1f} {1e3 * r['check_s']:>9.1f} {1e3 * r['members_s']:>10.1f}"
        )
    print(f"\nexact LP (HiGHS), median of {reps}")
    hdr = (
        f"{'graph':<10} {'V':>3} {'E':>4} {'mode':<18} {'X*':>10} {'greedy':>6} {'columns':>7} "
        f"{'rounds':>6} {'all MIS':>7} {'LP s':>7} {'check ms':>8}"
    )
    print(hdr + "\n" + "-" * len(hdr))
    for r in lps:
        print(
            f"{r['graph']:<10} {r['vertices']:>3} {r['edges']:>4} {r['mode']:<18} {r['x_star']:>10.6f} "
            f"{r['greedy_weight']:>6.0f} {r['columns']:>7} {r['rounds']:>6} "
            f"{str(r['all_maximal_sets']):>7} "
            f"{r['lp_s']:>7.3f} "
            f"{1e3 * r['check_s']:>8.2f}"
        )
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
