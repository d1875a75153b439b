"""How the Theorem-1 bound and the measured held-out loss move with n, m, k and the network width.

    python experiments/bound_study.py --data DIR --out OUTDIR [--steps N] [--seed S] [--quick]

Point-Robot-Wind, one factor varied at a time around the default setting

    n = 10 training tasks, m = 50 trajectories per task (of 20 steps), k = 19, hidden (64, 64)

* ``n`` (2, 5, 10): the family option ``n_train`` with ``n_tasks = 15``, so the meta-test tasks
  are ``n .. 14``;
* ``m`` (10, 25, 50): every task's data (training and meta-test tasks alike, so that a new task
  also brings ``m`` trajectories to adapt on) is cut to its first ``m`` trajectories by
  ``traj_id`` before training; the bound's ``m`` is the number of transitions, ``20 m``;
* ``k`` (0, 4, 19): the window of the sample dependency graph. It only changes ``X*(S)`` in the
  certificate, so ONE trained run (the default) is certified at every ``k``; ``k = 19`` is the
  whole trajectory (``X*(S) = 20``), ``k = 0`` treats transitions as independent;
* the width: hidden ``(16, 16)``, ``(64, 64)``, ``(128, 128)``.

Each trained setting has its own run directory ``OUTDIR/runs/<name>`` (``pbomac.running.train``
format). A run directory that already holds ``summary.json`` is reused: its checkpoint is loaded
instead of retraining. Every run is meta-tested once more here (the posteriors of the meta-test
tasks adapted from the prior on their own data) and certified with
:func:`pbomac.running.certificate.certificate`.

Writes ``OUTDIR/bound_study.json`` (every term of both forms per setting, rewritten after each
run), ``OUTDIR/bound_study.md`` (a Markdown table) and ``OUTDIR/bound_study.png`` (one panel per
factor, log-scale y), prints the table and the smallest bound reached (paper and tightened form).
``--quick`` is a smoke test: two values per factor, small networks, 200 meta-steps.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

from pbomac.algos import pbomac as pb
from pbomac.algos.pbomac import PBOMACConfig
from pbomac.data.dataset import MultiTaskDataset, TaskData, FIELDS
from pbomac.envs import get_family
from pbomac.io import atomic_path, write_json, write_text
from pbomac.running.certificate import certificate
from pbomac.running.config import TrainConfig, to_dict
from pbomac.checkpoint import load_checkpoint
from pbomac.running.train import CHECKPOINT_FILE, SUMMARY_FILE, Setup, load_run, meta_test, train

ENV = "point-robot-wind"
N_TASKS = 15
HORIZON = 20
FACTORS = ("n", "m", "k", "hidden")
FACTOR_LABELS = {"n": "training tasks n", "m": "trajectories per task m", "k": "window k",
                 "hidden": "hidden width"}
STUDY_FILE = "study_setting.json"  # in each run dir: what the run's config alone does not say (m)

FULL = {
    "default": {"n": 10, "m": 50, "k": 19, "hidden": (64, 64)},
    "values": {"n": [2, 5, 10], "m": [10, 25, 50], "k": [0, 4, 19],
               "hidden": [(16, 16), (64, 64), (128, 128)]},
    "steps": 2000,
}
QUICK = {
    "default": {"n": 5, "m": 10, "k": 19, "hidden": (16, 16)},
    "values": {"n": [2, 5], "m": [5, 10], "k": [0, 19], "hidden": [(8, 8), (16, 16)]},
    "steps": 200,  # and no meta-test of the training tasks inside train()
}


# --------------------------------------------------------------------------------------------
# settings, data and runs


def settings(plan: dict) -> list[dict]:
    """One row per (factor, value): the default with that factor replaced."""
    rows = []
    for factor in FACTORS:
        for value in plan["values"][factor]:
            s = dict(plan["default"], **{factor: value})
            s["hidden"] = tuple(s["hidden"])
            rows.append({"id": len(rows), "factor": factor, "value": value, **s,
                         "is_default": s == {**plan["default"], "hidden": tuple(plan["default"]["hidden"])}})
    return rows


def run_name(n: int, m: int, hidden, steps: int, seed: int) -> str:
    return f"n{n}_m{m}_h{'x'.join(map(str, hidden))}_steps{steps}_seed{seed}"


def first_trajectories(dataset: MultiTaskDataset, m: int) -> MultiTaskDataset:
    """Every task cut to its first ``m`` trajectories (by ``traj_id``)."""
    tasks = {}
    for k, t in dataset.tasks.items():
        ids = np.unique(t.traj_id)
        if len(ids) < m:
            sys.exit(f"task {k} has only {len(ids)} trajectories, fewer than m = {m}")
        keep = np.isin(t.traj_id, ids[:m])
        tasks[k] = TaskData(**{name: getattr(t, name)[keep] for name in FIELDS})
    extra = {**dataset.extra, "trajectories_per_task": m}
    return MultiTaskDataset(dataset.env, tasks, dict(dataset.task_params), dataset.behaviour, dataset.seed,
                            dataset.source, extra)


def steps_per_call(steps: int) -> int:
    for spc in (250, 100, 50, 10, 2):
        if steps % spc == 0:
            return spc
    sys.exit(f"--steps must be a multiple of 2, got {steps}")


def train_config(data: str, n: int, hidden, steps: int, seed: int, eval_train: bool = True) -> TrainConfig:
    spc = steps_per_call(steps) if steps else 250
    return TrainConfig(env=ENV, env_options={"n_tasks": N_TASKS, "n_train": n}, data=data, steps=steps,
                       seed=seed, steps_per_call=spc, eval_every=steps or spc, eval_train_tasks=eval_train,
                       pbomac=PBOMACConfig(hidden=tuple(hidden)))


def get_run(run_dir: Path, cfg: TrainConfig, m: int, full: MultiTaskDataset) -> tuple[Setup, object, dict, float, bool]:
    """Train the run (or reuse a finished one); returns its setup on the cut data, the trained
    state, its summary, the training wall time and whether it was reused."""
    marker = {"m_trajectories": m, "n": cfg.env_options["n_train"], "hidden": list(cfg.pbomac.hidden)}
    dataset = first_trajectories(full, m)
    reused = (run_dir / SUMMARY_FILE).exists()
    t0 = time.perf_counter()
    if reused:
        saved = json.loads((run_dir / STUDY_FILE).read_text()) if (run_dir / STUDY_FILE).exists() else {}
        if saved and {k: saved.get(k) for k in marker} != marker:
            sys.exit(f"{run_dir}: holds a different setting ({run_dir / STUDY_FILE}); remove it or choose another --out")
        loaded, state, _ = load_run(run_dir)
        if to_dict(loaded.cfg) != to_dict(replace(cfg, data=loaded.cfg.data)):
            sys.exit(f"{run_dir}: its config differs from this study's setting; remove it or choose another --out")
        # load_run rebuilds the setup from the full data: put back the cut data the run was trained on
        setup = Setup(loaded.cfg, loaded.family, dataset)
    else:
        write_json(run_dir / STUDY_FILE, marker)
        setup = Setup(cfg, get_family(cfg.env, **cfg.env_options), dataset)
        train(cfg, run_dir, progress=False, setup=setup, log=lambda s: print("  " + s))
        # the setup that trained keeps its device arrays and compiled adaptation
        template = pb.init_state(jax.random.PRNGKey(cfg.seed), cfg.pbomac, len(setup.family.train_tasks),
                                 setup.obs_dim, setup.act_dim)
        state, _ = load_checkpoint(run_dir / CHECKPOINT_FILE, template)
        saved = {**marker, "train_wall_s": round(time.perf_counter() - t0, 1)}
        write_json(run_dir / STUDY_FILE, saved)
    train_s = saved.get("train_wall_s") if reused else time.perf_counter() - t0
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    return setup, state, summary, train_s, reused


def n_critic_params(state) -> int:
    """``D``: the prior's critic parameters (means and log-variances, both twins)."""
    return 2 * sum(int(leaf.size) for leaf in jax.tree.leaves(state.critic_prior.mean))


# --------------------------------------------------------------------------------------------
# one record per setting


def record(row: dict, cert: dict, returns: np.ndarray, summary: dict, D: int, run: str, train_s: float,
           reused: bool) -> dict:
    paper, tight = cert["terms"], cert["tightened"]["terms"]
    return {
        "factor": row["factor"], "value": list(row["value"]) if isinstance(row["value"], tuple) else row["value"],
        "is_default": row["is_default"],
        "n": cert["n"], "m_trajectories": row["m"], "m": cert["m"], "k": row["k"], "hidden": list(row["hidden"]),
        "D": D, "x_star_s": cert["x_star_s"], "x_star_d": cert["x_star_d"], "delta": cert["delta"],
        "kl_hyper": cert["kl_hyper"], "kl_tasks_sum": cert["kl_tasks_sum"],
        "paper": {**paper, "value": cert["value"], "vacuous": cert["vacuous"]},
        "tightened": {**tight, "value": cert["tightened"]["value"], "vacuous": cert["tightened"]["vacuous"],
                      "lambda": cert["tightened"]["lambda"], "grid_size": cert["tightened"]["grid_size"],
                      "log_term": cert["tightened"]["log_term"]},
        "empirical_surrogate": paper["empirical"],
        "meta_test_surrogate": cert["meta_test_surrogate"],
        "meta_test_return": float(np.mean(returns)),
        "meta_test_tasks": summary["meta_test"]["tasks"],
        "meta_train_return": summary.get("meta_train", {}).get("return_mean"),
        "loss_range": cert["loss_range"],
        "run": run, "steps": summary["steps"], "train_wall_s": None if train_s is None else round(train_s, 1), "reused": reused,
    }


# --------------------------------------------------------------------------------------------
# outputs


def _g(x, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def markdown_table(records: list[dict]) -> str:
    head = ["factor", "n", "m traj", "m", "k", "hidden", "D", "X*(S)", "KL(HQ‖HP)", "Σ E KL(Qi‖P)",
            "empirical", "task (paper)", "sample (paper)", "conf (paper)", "bound (paper)",
            "task (tight)", "sample (tight)", "bound (tight)", "vacuous p/t", "held-out surrogate",
            "meta-test return"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        p, t = r["paper"], r["tightened"]
        cells = [r["factor"] + (" *" if r["is_default"] else ""), r["n"], r["m_trajectories"], r["m"], r["k"],
                 "x".join(map(str, r["hidden"])), r["D"], _g(r["x_star_s"]), _g(r["kl_hyper"], 6),
                 _g(r["kl_tasks_sum"]), _g(p["empirical"]), _g(p["task_complexity"]),
                 _g(p["sample_complexity"]), _g(p["confidence"]), _g(p["value"]), _g(t["task_complexity"]),
                 _g(t["sample_complexity"]), _g(t["value"]),
                 f"{'yes' if p['vacuous'] else 'no'}/{'yes' if t['vacuous'] else 'no'}",
                 _g(r["meta_test_surrogate"]), _g(r["meta_test_return"])]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    return "\n".join(lines) + "\n"


def smallest(records: list[dict]) -> dict:
    out = {}
    for form in ("paper", "tightened"):
        best = min(records, key=lambda r: r[form]["value"])
        out[form] = {"value": best[form]["value"], "vacuous": best[form]["vacuous"], "n": best["n"],
                     "m_trajectories": best["m_trajectories"], "m": best["m"], "k": best["k"],
                     "hidden": best["hidden"], "D": best["D"]}
    return out


def describe_smallest(best: dict, b: float) -> str:
    lines = []
    for form, s in best.items():
        lines.append(f"smallest bound ({form} form): {s['value']:.6g} (b = {b:g}; "
                     f"{'vacuous' if s['vacuous'] else 'non-vacuous'}) at n = {s['n']}, "
                     f"m = {s['m_trajectories']} trajectories ({s['m']} transitions), k = {s['k']}, "
                     f"hidden = {tuple(s['hidden'])}, D = {s['D']}")
    return "\n".join(lines)


def plot(records: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = [  # (label, getter, colour, style)
        ("task complexity (paper)", lambda r: r["paper"]["task_complexity"], "tab:blue", "-"),
        ("task complexity (tightened)", lambda r: r["tightened"]["task_complexity"], "tab:blue", "--"),
        ("sample complexity (paper)", lambda r: r["paper"]["sample_complexity"], "tab:orange", "-"),
        ("sample complexity (tightened)", lambda r: r["tightened"]["sample_complexity"], "tab:orange", "--"),
        ("bound (paper)", lambda r: r["paper"]["value"], "black", "-"),
        ("bound (tightened)", lambda r: r["tightened"]["value"], "black", "--"),
        ("held-out surrogate (meta-test, adapted)", lambda r: r["meta_test_surrogate"], "tab:green", "-"),
        ("empirical surrogate (training tasks)", lambda r: r["empirical_surrogate"], "tab:green", ":"),
    ]
    b = records[0]["loss_range"][1] if records else 1.0
    fig, axes = plt.subplots(2, 2, figsize=(13, 9.5), sharey=True)
    axes = axes.ravel()
    handles = None
    for ax, factor in zip(axes, FACTORS):
        rows = [r for r in records if r["factor"] == factor]
        if not rows:
            ax.set_visible(False)
            continue
        if factor == "hidden":
            xs = [r["hidden"][0] for r in rows]
            ticks = [("x".join(map(str, r["hidden"]))) for r in rows]
        else:
            xs = [r["m_trajectories"] if factor == "m" else r[factor] for r in rows]
            ticks = [str(x) for x in xs]
        for label, get, colour, style in series:
            ys = np.array([get(r) for r in rows], float)
            ys = np.where(ys > 0, ys, np.nan)
            wide = label.startswith("task")  # drawn wide: the bound lies almost on top of it
            ax.plot(xs, ys, style, color=colour, marker="o", ms=4, lw=3.5 if wide else 1.4, alpha=0.6 if wide else 1,
                    label=label)
        ax.axhline(b, color="red", lw=0.8, ls="-.", label=f"vacuity threshold b - a = {b:g}")
        ax.set_yscale("log")
        ax.set_xticks(xs)
        ax.set_xticklabels(ticks)
        ax.set_xlabel(FACTOR_LABELS[factor])
        default = next((r for r in rows if r["is_default"]), None)
        if default is not None:
            dx = default["hidden"][0] if factor == "hidden" else (
                default["m_trajectories"] if factor == "m" else default[factor])
            ax.axvline(dx, color="grey", lw=0.6, ls=":")
        rets = ", ".join(f"{r['meta_test_return']:.3g}" for r in rows)
        ax.set_title(f"vary {factor} (others at the default)\nmeta-test return: {rets}", fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
        handles = ax.get_legend_handles_labels()
    for ax in axes[::2]:
        ax.set_ylabel("value (log scale)")
    if handles:
        fig.legend(*handles, loc="lower center", ncol=3, fontsize=9, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.09, 1, 0.96))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="Point-Robot-Wind data (our format or the authors' layout)")
    ap.add_argument("--out", required=True, help="study folder: run directories and the outputs")
    ap.add_argument("--steps", type=int, default=None, help="meta-steps per run (default 2000; 200 with --quick)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--delta", type=float, default=None, help="confidence parameter (default: the config's)")
    ap.add_argument("--grid-size", type=int, default=32, help="lambda grid of the tightened form")
    ap.add_argument("--quick", action="store_true", help="smoke test: 2 values per factor, small nets, 200 steps")
    args = ap.parse_args(argv)

    plan = QUICK if args.quick else FULL
    steps = plan["steps"] if args.steps is None else args.steps
    out = Path(args.out)
    data = str(Path(args.data).resolve())
    rows = settings(plan)
    t_start = time.perf_counter()

    base = Setup.build(train_config(data, plan["default"]["n"], plan["default"]["hidden"], steps, args.seed))
    full = base.dataset
    trained: dict[tuple, list[dict]] = {}  # one run per (n, m, hidden), certified at every k it is needed
    for row in rows:
        trained.setdefault((row["n"], row["m"], row["hidden"]), []).append(row)
    d = plan["default"]
    order = sorted(trained, key=lambda key: key != (d["n"], d["m"], tuple(d["hidden"])))  # default first

    by_row: dict[int, dict] = {}
    meta = {"env": ENV, "data": data, "steps": steps, "seed": args.seed, "quick": args.quick,
            "default": {**d, "hidden": list(d["hidden"])},
            "values": {f: [list(v) if isinstance(v, tuple) else v for v in vals] for f, vals in plan["values"].items()},
            "notes": ["m: every task (training and meta-test) cut to its first m trajectories; "
                      "the bound's m is transitions per task",
                      "k: one trained run certified at several windows (only X*(S) changes)",
                      "held-out surrogate: the clipped TD error of the meta-test tasks' adapted posteriors "
                      "on those tasks' own (adaptation) data"]}

    def results(partial: bool) -> dict:
        recs = [by_row[i] for i in sorted(by_row)]
        return {**meta, "partial": partial, "wall_s": round(time.perf_counter() - t_start, 1),
                "smallest": smallest(recs) if recs else None, "settings": recs}

    for j, (n, m, hidden) in enumerate(order):
        name = run_name(n, m, hidden, steps, args.seed)
        run_dir = out / "runs" / name
        t0 = time.perf_counter()
        print(f"[{j + 1}/{len(order)}] {name}: n = {n}, m = {m} trajectories, hidden = {hidden}", flush=True)
        cfg = train_config(data, n, hidden, steps, args.seed, eval_train=not args.quick)
        setup, state, summary, train_s, reused = get_run(run_dir, cfg, m, full)
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed + 4), int(state.step))
        k_adapt, k_cert = jax.random.split(key)
        returns, adapted, _, test_data = meta_test(setup, state, setup.family.test_tasks, k_adapt)
        D = n_critic_params(state)
        certs = {}  # one certificate per window k of this run
        for row in trained[(n, m, hidden)]:
            if row["k"] not in certs:
                certs[row["k"]] = certificate(setup, state, adapted, test_data, k_cert, window=row["k"],
                                              delta=args.delta, grid_size=args.grid_size)
            by_row[row["id"]] = record(row, certs[row["k"]], returns, summary, D, str(run_dir), train_s, reused)
        write_json(out / "bound_study.json", results(partial=j + 1 < len(order)))
        how = (f"reused (trained earlier in {train_s:.0f} s)" if reused and train_s is not None else
               "reused" if reused else f"trained in {train_s:.0f} s")
        print(f"  {how}; {time.perf_counter() - t0:.0f} s for this setting in all; "
              f"meta-test return {np.mean(returns):.3f}", flush=True)

    res = results(partial=False)
    table = markdown_table(res["settings"])
    b = res["settings"][0]["loss_range"][1]
    best_text = describe_smallest(res["smallest"], b)
    header = (f"# Theorem-1 bound study (Point-Robot-Wind)\n\n"
              f"data `{data}`, {steps} meta-steps per run, seed {args.seed}{', quick' if args.quick else ''}; "
              f"default setting (*) n = {d['n']}, m = {d['m']} trajectories, k = {d['k']}, hidden = {tuple(d['hidden'])}. "
              f"Surrogate loss: critic squared TD error clipped to [0, {b:g}]; bounds above {b:g} are vacuous. "
              f"'m' is transitions per task ({HORIZON} per trajectory); D counts the critic prior's means "
              f"and log-variances (both twins).\n\n")
    write_text(out / "bound_study.md", header + table + "\n" + best_text.replace("\n", "\n\n") + "\n")
    plot(res["settings"], out / "bound_study.png",
         f"Theorem-1 terms vs one factor at a time (Point-Robot-Wind, {steps} meta-steps, default "
         f"n={d['n']}, m={d['m']} traj, k={d['k']}, hidden={tuple(d['hidden'])})")
    write_json(out / "bound_study.json", res)
    print()
    print(table)
    print(best_text)
    print(f"wall time {res['wall_s']:.0f} s; wrote {out / 'bound_study.json'}, {out / 'bound_study.md'}, "
          f"{out / 'bound_study.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
