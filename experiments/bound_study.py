"""How the certificates, the held-out loss and the return move with n, m, k and the network width.

    python experiments/bound_study.py --data DIR --out OUTDIR [--steps N] [--seed S] [--quick]
                                      [--factors n,m,k,hidden] [--delta D] [--jax-cache DIR]

Point-Robot-Wind (15-task family), one factor varied at a time around the default setting

    n = 10 training tasks, m = 50 trajectories per task (of 20 steps), k = 19, hidden (64, 64)

* ``n`` (2, 5, 10): the family option ``n_train`` with ``n_tasks = 15``, so the meta-test tasks
  are ``n .. 14``;
* ``m`` (10, 25, 50): every task's data (training and meta-test tasks alike, so that a new task
  also brings ``m`` trajectories) is cut to its first ``m`` trajectories by ``traj_id`` before
  training; a meta-test task's ``m`` trajectories are then split (``certificate`` section of the
  config) into normaliser / adaptation / held-out trajectories;
* ``k`` (0, 4, 19): the window of the dependency graph. It only enters the certificates (the
  DGOD cover of each task's adaptation split, hence ``m_eff``, and ``X*(S)`` of Theorem 1), so
  ONE trained run per ``(n, m, hidden)`` is certified at every ``k``; ``k = 19`` is the whole
  trajectory (``X* = 20``), ``k = 0`` treats transitions as independent;
* the width: hidden ``(16, 16)``, ``(64, 64)``, ``(128, 128)``.

Each run is certified (:func:`pbomac.running.certificate.certify_run`) after two meta-test
adaptations of the same trained state on the same data (no retraining):

* ``td3bc``: the run's own adaptation (Algorithm 2, TD3+BC losses + KL);
* ``bound``: each meta-test task's actor posterior minimises its own per-task certificate
  (``adapt_objective = "bound"``, at the window ``k`` it is certified at).

Reported per setting and adaptation: (A) the per-task certificates (mean and max over the meta-test
tasks), the held-out loss (mean, max), mean ``KL(Q||P)`` and mean ``m_eff``; (B) the transfer
certificate and its floor (its value at zero per-task certificates); the meta-test return
(``num_evals`` episodes per task, from the config). Per setting also Theorem 1 as the paper states
it and its tightened form (section ``paper``; not a valid certificate, kept for comparison).

Each trained setting has its own run directory ``OUTDIR/runs/<name>`` (``pbomac.running.train``
format). A run directory that already holds ``summary.json`` is reused: its checkpoint is loaded
instead of retraining.

Writes ``OUTDIR/bound_study.json`` (every setting, rewritten after each run), ``OUTDIR/bound_study.md``
(Markdown tables) and ``OUTDIR/bound_study.png`` (one panel per factor), prints the tables, the
smallest per-task max and transfer certificates reached and whether every held-out loss was below
its bound. ``--quick`` is a smoke test: two values per factor, small networks, 200 meta-steps,
200 weight draws per Gibbs estimate, no meta-test of the training tasks. ``--factors`` varies only
the factors named. XLA compilation dominates small runs, so JAX's persistent compilation cache is
on by default (``OUTDIR/jax_cache``).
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

from pbomac.algos.td3bc import TD3BCConfig
from pbomac.checkpoint import load_checkpoint
from pbomac.data.dataset import MultiTaskDataset
from pbomac.envs import get_family
from pbomac.io import atomic_path, write_json, write_text
from pbomac.running.certificate import certify_run
from pbomac.running.config import CertificateConfig, MetaTestConfig, TrainConfig, config_from_json, to_dict
from pbomac.running.learners import make_learner
from pbomac.running.setup import Setup
from pbomac.running.train import CHECKPOINT_FILE, CONFIG_FILE, SUMMARY_FILE, train

ENV = "point-robot-wind"
N_TASKS = 15
HORIZON = 20
FACTORS = ("n", "m", "k", "hidden")
OBJECTIVES = ("td3bc", "bound")
FACTOR_LABELS = {"n": "training tasks n", "m": "trajectories per task m", "k": "window k", "hidden": "hidden width"}
STUDY_FILE = "study_setting.json"  # in each run dir: what the run's config alone does not say (m)

FULL = {
    "default": {"n": 10, "m": 50, "k": 19, "hidden": (64, 64)},
    "values": {"n": [2, 5, 10], "m": [10, 25, 50], "k": [0, 4, 19], "hidden": [(16, 16), (64, 64), (128, 128)]},
    "steps": 2000,
    "config": {},  # the defaults: cert_samples 10000, meta-test of the training tasks, 10 episodes
}
QUICK = {
    "default": {"n": 5, "m": 10, "k": 19, "hidden": (16, 16)},
    "values": {"n": [2, 5], "m": [5, 10], "k": [0, 19], "hidden": [(8, 8), (16, 16)]},
    "steps": 200,
    "config": {"eval_train_tasks": False, "random_episodes": 2, "cert_samples": 200},
}


# --------------------------------------------------------------------------------------------
# settings, data and runs


def settings(plan: dict, factors=FACTORS) -> list[dict]:
    """One row per (factor, value) of ``factors``: the default with that factor replaced."""
    default = {**plan["default"], "hidden": tuple(plan["default"]["hidden"])}
    rows = []
    for factor in (f for f in FACTORS if f in factors):
        for value in plan["values"][factor]:
            s = dict(default, **{factor: tuple(value) if factor == "hidden" else value})
            rows.append({"id": len(rows), "factor": factor, "value": s[factor], **s, "is_default": s == default})
    return rows


def run_name(n: int, m: int, hidden, steps: int, seed: int, quick: bool) -> str:
    return f"n{n}_m{m}_h{'x'.join(map(str, hidden))}_steps{steps}_seed{seed}" + ("_quick" if quick else "")


def first_trajectories(dataset: MultiTaskDataset, m: int) -> MultiTaskDataset:
    """Every task cut to its first ``m`` trajectories (by ``traj_id``)."""
    tasks = {}
    for k, t in dataset.tasks.items():
        ids = np.unique(t.traj_id)
        if len(ids) < m:
            sys.exit(f"task {k} has only {len(ids)} trajectories, fewer than m = {m}")
        tasks[k] = t.select_trajectories(ids[:m])
    extra = {**dataset.extra, "trajectories_per_task": m}
    return MultiTaskDataset(
        dataset.env, tasks, dict(dataset.task_params), dataset.behaviour, dataset.seed, dataset.source, extra
    )


def steps_per_call(steps: int) -> int:
    for spc in (250, 100, 50, 10, 2):
        if steps % spc == 0:
            return spc
    sys.exit(f"--steps must be a multiple of 2, got {steps}")


def train_config(data: str, n: int, hidden, steps: int, seed: int, options: dict) -> TrainConfig:
    spc = steps_per_call(steps) if steps else 250
    td3 = {k: options[k] for k in ("batch_size",) if k in options}
    cert = {k: options[k] for k in ("cert_samples",) if k in options}
    meta_test = {k: options[k] for k in ("eval_train_tasks", "random_episodes", "num_evals") if k in options}
    return TrainConfig(
        env=ENV,
        env_options={"n_tasks": N_TASKS, "n_train": n},
        data=data,
        steps=steps,
        seed=seed,
        steps_per_call=spc,
        eval_every=steps or spc,
        td3bc=TD3BCConfig(hidden=tuple(hidden), **td3),
        meta_test=MetaTestConfig(**meta_test),
        certificate=CertificateConfig(**cert),
    )


def _comparable(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k != "data"}  # the data may have moved


def get_run(run_dir: Path, cfg: TrainConfig, m: int, full: MultiTaskDataset, family) -> tuple:
    """Train the run (or reuse a finished one); returns its setup on the cut data, the trained
    state, its summary, the training wall time and whether it was reused."""
    marker = {"m_trajectories": m, "n": cfg.env_options["n_train"], "hidden": list(cfg.td3bc.hidden)}
    setup = Setup(cfg, family, first_trajectories(full, m))
    reused = (run_dir / SUMMARY_FILE).exists()
    t0 = time.perf_counter()
    if reused:
        saved = json.loads((run_dir / STUDY_FILE).read_text()) if (run_dir / STUDY_FILE).exists() else {}
        if {k: saved.get(k) for k in marker} != marker:
            sys.exit(
                f"{run_dir}: holds a different setting ({run_dir / STUDY_FILE}); remove it or choose another --out"
            )
        saved_cfg = to_dict(config_from_json(json.loads((run_dir / CONFIG_FILE).read_text())))  # any layout
        if _comparable(saved_cfg) != _comparable(to_dict(cfg)):
            sys.exit(f"{run_dir}: its config differs from this study's setting; remove it or choose another --out")
    else:
        write_json(run_dir / STUDY_FILE, marker)
        train(cfg, run_dir, progress=False, setup=setup, log=lambda s: print("  " + s))
        saved = {**marker, "train_wall_s": round(time.perf_counter() - t0, 1)}
        write_json(run_dir / STUDY_FILE, saved)
    state, _ = load_checkpoint(run_dir / CHECKPOINT_FILE, make_learner(setup).init_state(jax.random.PRNGKey(cfg.seed)))
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    return setup, state, summary, saved.get("train_wall_s"), reused


def n_params(tree) -> int:
    """Means and log-variances of a Gaussian over a network (both twins for the critic)."""
    return 2 * sum(int(leaf.size) for leaf in jax.tree.leaves(tree.mean))


def with_objective(setup: Setup, objective: str, k: int) -> Setup:
    """The run's setup (same data, family and config) adapting with ``objective``; the ``bound``
    objective minimises the per-task certificate at window ``k``, the one it is certified at."""
    cfg = setup.cfg
    if objective == "td3bc" and cfg.meta_test.adapt_objective == "td3bc":
        return setup
    cfg = replace(cfg, meta_test=replace(cfg.meta_test, adapt_objective=objective))
    if objective == "bound":
        cfg = replace(cfg, dataset=replace(cfg.dataset, dgod_window=k))
    return Setup(cfg, setup.family, setup.dataset)


# --------------------------------------------------------------------------------------------
# one record per setting


def _stat(xs, fn) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(fn(xs)) if xs else None


def adaptation_record(cert: dict, returns: np.ndarray) -> dict:
    """One adaptation's certificates: (A) per task, summarised over the meta-test tasks, and (B)."""
    rows = cert["per_task"]
    value = [r["value"] for r in rows]
    held = [r.get("heldout") for r in rows]
    t = cert["transfer"]
    return {
        "meta_test_return": float(np.mean(returns)),
        "meta_test_return_std": float(np.std(returns)),
        "episodes_per_task": int(returns.shape[1]),
        "per_task": {
            "mean": _stat(value, np.mean),
            "max": _stat(value, np.max),
            "heldout_mean": _stat(held, np.mean),
            "heldout_max": _stat(held, np.max),
            "empirical_mean": _stat([r["empirical"] for r in rows], np.mean),
            "kl_mean": _stat([r["kl"] for r in rows], np.mean),
            "m_eff_mean": _stat([r["m_eff"] for r in rows], np.mean),
            "x_star": _stat([r["x_star"] for r in rows], np.mean),
            "heldout_below_bound": cert["heldout_below_bound"],
            "valid": all(r["valid"] for r in rows),
        },
        "transfer": {
            k: t.get(k) for k in ("value", "floor", "per_task_mean", "empirical", "heldout", "n_tasks", "kl", "valid")
        },
        "tasks": [
            {
                k: r.get(k)
                for k in (
                    "task",
                    "value",
                    "empirical",
                    "empirical_upper",
                    "bound_at_estimate",
                    "heldout",
                    "kl",
                    "m_eff",
                    "samples",
                    "x_star",
                    "window",
                    "const",
                    "valid",
                )
            }
            for r in rows
        ],
        "objective_vs_bound": cert["objective_vs_bound"]["adaptation"],
    }


def failed_record(reason: str, returns: np.ndarray) -> dict:
    """An adaptation that could not be certified (its posteriors are not finite)."""
    return {
        "failed": reason,
        "meta_test_return": float(np.mean(returns)),
        "meta_test_return_std": float(np.std(returns)),
        "episodes_per_task": int(returns.shape[1]),
        "per_task": {},
        "transfer": {},
        "tasks": [],
    }


def non_finite_tasks(test, tasks) -> list[int]:
    """The tasks whose adapted actor posterior holds a NaN or an infinity."""
    bad = np.zeros(len(tasks), bool)
    for leaf in jax.tree.leaves(test.adapted.actor.post):
        bad |= ~np.isfinite(np.asarray(leaf)).reshape(len(tasks), -1).all(axis=1)
    return [int(t) for t, b in zip(tasks, bad, strict=False) if b]


def certify(setup: Setup, state, test, key, k: int, args) -> dict | str:
    """``certify_run`` at window ``k``, or why the adaptation cannot be certified."""
    bad = non_finite_tasks(test, setup.test_tasks)
    if bad:
        return (
            f"adapted posteriors not finite on tasks {bad} "
            f"(adapt_objective {setup.cfg.meta_test.adapt_objective}, window {k})"
        )
    return certify_run(setup, state, test, key, window=k, delta=args.delta, grid_size=args.grid_size)


def record(
    row: dict, certs: dict, returns: dict, summary: dict, D: int, D_actor: int, run: str, train_s, reused: bool
) -> dict:
    # Theorem 1 reads the trained state (and, in meta_test_surrogate_in_sample only, the adapted critic)
    first = certs["td3bc"] if not isinstance(certs["td3bc"], str) else certs["bound"]
    paper = first["paper"]
    tight = paper["tightened"]
    return {
        "factor": row["factor"],
        "value": list(row["value"]) if isinstance(row["value"], tuple) else row["value"],
        "is_default": row["is_default"],
        "n": paper["n"],
        "m_trajectories": row["m"],
        "m": paper["m"],
        "k": row["k"],
        "hidden": list(row["hidden"]),
        "D": D,
        "D_actor": D_actor,
        "meta_test_tasks": summary["meta_test"]["tasks"],
        "delta": first["delta"]["total"],
        "epsilon": first["epsilon"],
        "adapt": {
            obj: failed_record(certs[obj], returns[obj])
            if isinstance(certs[obj], str)
            else adaptation_record(certs[obj], returns[obj])
            for obj in OBJECTIVES
        },
        "paper": {
            "value": paper["value"],
            "vacuous": paper["vacuous"],
            **paper["terms"],
            "x_star_s": paper["x_star_s"],
            "x_star_d": paper["x_star_d"],
            "delta": paper["delta"],
            "kl_hyper": paper["kl_hyper"],
            "kl_tasks_sum": paper["kl_tasks_sum"],
            "meta_test_surrogate_in_sample": paper["meta_test_surrogate_in_sample"],
            "loss_range": paper["loss_range"],
            "valid_as_stated": paper["valid_as_stated"],
        },
        "tightened": {
            **tight["terms"],
            "value": tight["value"],
            "vacuous": tight["vacuous"],
            **{k: tight[k] for k in ("lambda", "grid_size", "log_term") if k in tight},
        },
        "meta_train_return": summary.get("meta_train", {}).get("return_mean"),
        "run": run,
        "steps": summary["steps"],
        "train_wall_s": train_s,
        "reused": reused,
    }


# --------------------------------------------------------------------------------------------
# outputs


def _g(x, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def _yn(x) -> str:
    return "-" if x is None else ("yes" if x else "no")


def _setting_cells(r: dict) -> list:
    return [
        r["factor"] + (" *" if r["is_default"] else ""),
        r["n"],
        r["m_trajectories"],
        r["k"],
        "x".join(map(str, r["hidden"])),
    ]


def markdown_tables(records: list[dict]) -> str:
    head = [
        "factor",
        "n",
        "m traj",
        "k",
        "hidden",
        "adapt",
        "per-task mean",
        "per-task max",
        "held-out mean",
        "held-out max",
        "held-out ≤ bound",
        "mean KL(Q‖P)",
        "mean m_eff",
        "transfer",
        "transfer floor",
        "meta-test return",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        for obj in OBJECTIVES:
            a = r["adapt"][obj]
            p, t = a["per_task"], a["transfer"]
            ret = f"{a['meta_test_return']:.4g} ± {a['meta_test_return_std']:.2g}"
            if "failed" in a:
                cells = _setting_cells(r) + [obj, f"not certified: {a['failed']}"] + ["-"] * 9 + [ret]
            else:
                cells = _setting_cells(r) + [
                    obj,
                    _g(p["mean"]),
                    _g(p["max"]),
                    _g(p["heldout_mean"]),
                    _g(p["heldout_max"]),
                    _yn(p["heldout_below_bound"]),
                    _g(p["kl_mean"]),
                    _g(p["m_eff_mean"]),
                    _g(t["value"]),
                    _g(t["floor"]),
                    ret,
                ]
            lines.append("| " + " | ".join(map(str, cells)) + " |")
    head2 = [
        "factor",
        "n",
        "m traj",
        "k",
        "hidden",
        "m",
        "D",
        "X*(S)",
        "KL(HQ‖HP)",
        "Σ E KL(Qi‖P)",
        "empirical",
        "Theorem 1 (paper)",
        "Theorem 1 (tightened)",
        "vacuous p/t",
    ]
    lines2 = ["| " + " | ".join(head2) + " |", "|" + "---|" * len(head2)]
    for r in records:
        p, t = r["paper"], r["tightened"]
        cells = _setting_cells(r) + [
            r["m"],
            r["D"],
            _g(p["x_star_s"]),
            _g(p["kl_hyper"], 6),
            _g(p["kl_tasks_sum"]),
            _g(p["empirical"]),
            _g(p["value"]),
            _g(t["value"]),
            f"{_yn(p['vacuous'])}/{_yn(t['vacuous'])}",
        ]
        lines2.append("| " + " | ".join(map(str, cells)) + " |")
    return (
        "Certificates (A) per task and (B) transfer, after each adaptation:\n\n"
        + "\n".join(lines)
        + "\n\nTheorem 1 of the paper (critic's clipped TD error on the training tasks; not valid as stated):\n\n"
        + "\n".join(lines2)
        + "\n"
    )


def _where(r: dict) -> dict:
    return {
        "n": r["n"],
        "m_trajectories": r["m_trajectories"],
        "k": r["k"],
        "hidden": r["hidden"],
        "factor": r["factor"],
    }


def smallest(records: list[dict]) -> dict:
    """The smallest per-task max and transfer certificate of each adaptation, and whether every
    held-out loss lay below its per-task bound."""
    out = {}
    for obj in OBJECTIVES:
        ok = [r for r in records if "failed" not in r["adapt"][obj]]
        failed = [{**_where(r), "why": r["adapt"][obj]["failed"]} for r in records if "failed" in r["adapt"][obj]]
        if not ok:
            out[obj] = {"per_task_max": None, "transfer": None, "failed": failed}
            continue
        best_task = min(ok, key=lambda r: r["adapt"][obj]["per_task"]["max"])
        best_transfer = min(ok, key=lambda r: r["adapt"][obj]["transfer"]["value"])
        out[obj] = {
            "per_task_max": {"value": best_task["adapt"][obj]["per_task"]["max"], **_where(best_task)},
            "transfer": {
                "value": best_transfer["adapt"][obj]["transfer"]["value"],
                "floor": best_transfer["adapt"][obj]["transfer"]["floor"],
                **_where(best_transfer),
            },
            "failed": failed,
        }
    checks = [
        (r, obj, t)
        for r in records
        for obj in OBJECTIVES
        for t in r["adapt"][obj]["tasks"]
        if t.get("heldout") is not None
    ]
    out["heldout_checks"] = len(checks)
    out["heldout_violations"] = [
        {**_where(r), "adapt": obj, "task": t["task"], "heldout": t["heldout"], "bound": t["value"]}
        for r, obj, t in checks
        if t["heldout"] > t["value"]
    ]
    out["every_heldout_below_bound"] = bool(checks) and not out["heldout_violations"]
    distinct = {(r["n"], r["m_trajectories"], r["k"], tuple(r["hidden"])): r for r in records}  # default once
    gaps = [
        r["adapt"]["td3bc"]["meta_test_return"] - r["adapt"]["bound"]["meta_test_return"] for r in distinct.values()
    ]
    out["return_td3bc_minus_bound"] = {
        "mean": float(np.mean(gaps)),
        "min": float(np.min(gaps)),
        "max": float(np.max(gaps)),
        "bound_better_in": int(sum(g < 0 for g in gaps)),
        "settings": len(gaps),
    }
    return out


def describe_smallest(best: dict) -> str:
    def at(s):
        return f"n = {s['n']}, m = {s['m_trajectories']} trajectories, k = {s['k']}, hidden = {tuple(s['hidden'])}"

    lines = []
    for obj in OBJECTIVES:
        b = best[obj]
        if b["failed"]:
            lines.append(
                f"adapt {obj}: NOT certified in {len(b['failed'])} setting(s): "
                + "; ".join(f"{at(f)}: {f['why']}" for f in b["failed"])
            )
        if b["per_task_max"] is None:
            continue
        lines.append(
            f"adapt {obj}: smallest per-task max {b['per_task_max']['value']:.4g} at {at(b['per_task_max'])}; "
            f"smallest transfer {b['transfer']['value']:.4g} (floor {b['transfer']['floor']:.4g}) at "
            f"{at(b['transfer'])}"
        )
    v = best["heldout_violations"]
    every = "yes" if best["every_heldout_below_bound"] else "no"
    lines.append(
        f"every held-out loss below its per-task bound: {every} "
        f"({best['heldout_checks'] - len(v)} of {best['heldout_checks']} (setting, adaptation, task))"
    )
    g = best["return_td3bc_minus_bound"]
    lines.append(
        f"meta-test return, td3bc minus bound adaptation: mean {g['mean']:.4g} (from {g['min']:.4g} to "
        f"{g['max']:.4g}); the bound adaptation returns more in {g['bound_better_in']} of {g['settings']} "
        f"distinct settings"
    )
    return "\n".join(lines)


def plot(records: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"td3bc": "tab:blue", "bound": "tab:orange"}
    series = [  # (label, getter, style, marker)
        ("per-task mean", lambda a: a["per_task"]["mean"], "-", "o"),
        ("per-task max", lambda a: a["per_task"]["max"], "--", "^"),
        ("held-out mean", lambda a: a["per_task"]["heldout_mean"], ":", "o"),
        ("transfer", lambda a: a["transfer"]["value"], "-.", "s"),
    ]
    fig, axes = plt.subplots(2, 2, figsize=(13, 9.5), sharey=True)
    axes = axes.ravel()
    handles = None
    for ax, factor in zip(axes, FACTORS, strict=False):
        rows = [r for r in records if r["factor"] == factor]
        if not rows:
            ax.set_visible(False)
            continue
        if factor == "hidden":
            xs = [r["hidden"][0] for r in rows]
            ticks = ["x".join(map(str, r["hidden"])) for r in rows]
        else:
            xs = [r["m_trajectories"] if factor == "m" else r[factor] for r in rows]
            ticks = [str(x) for x in xs]
        for obj in OBJECTIVES:
            for label, get, style, marker in series:
                ys = np.array(
                    [
                        np.nan if "failed" in r["adapt"][obj] or get(r["adapt"][obj]) is None else get(r["adapt"][obj])
                        for r in rows
                    ],
                    float,
                )
                wide = obj == "td3bc"  # drawn wide and pale: the two adaptations often lie on top of each other
                ax.plot(
                    xs,
                    ys,
                    style,
                    color=colours[obj],
                    marker=marker,
                    ms=6 if wide else 4,
                    lw=3.5 if wide else 1.4,
                    alpha=0.5 if wide else 1.0,
                    label=f"{label} ({obj})",
                )
        floor = np.array([r["adapt"]["td3bc"]["transfer"].get("floor", np.nan) for r in rows], float)
        ax.plot(xs, floor, "-", color="grey", lw=0.8, label="transfer floor")
        tight = np.array([min(r["tightened"]["value"], 1.0) for r in rows], float)
        ax.plot(xs, tight, "-", color="black", lw=0.8, marker="x", label="Theorem 1 tightened (capped at 1)")
        ax.set_ylim(0, 1.05)
        ax.set_xticks(xs)
        ax.set_xticklabels(ticks)
        ax.set_xlabel(FACTOR_LABELS[factor])
        default = next((r for r in rows if r["is_default"]), None)
        if default is not None:
            ax.axvline(xs[rows.index(default)], color="grey", lw=0.6, ls=":")
        rets = "; ".join(
            f"{obj} " + ", ".join(f"{r['adapt'][obj]['meta_test_return']:.3g}" for r in rows) for obj in OBJECTIVES
        )
        ax.set_title(f"vary {factor} (others at the default)\nmeta-test return: {rets}", fontsize=9)
        ax.grid(True, alpha=0.3)
        handles = ax.get_legend_handles_labels()
    for ax in axes[::2]:
        ax.set_ylabel("certified loss / bound")
    if handles:
        fig.legend(*handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 0.96))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------


def main(argv=None, dataset: MultiTaskDataset | None = None) -> int:
    """``dataset``: Point-Robot-Wind data already in memory (then ``--data`` only labels it)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--data", required=dataset is None, default="", help="Point-Robot-Wind data (our format or the authors' layout)"
    )
    ap.add_argument("--out", required=True, help="study folder: run directories and the outputs")
    ap.add_argument("--steps", type=int, default=None, help="meta-steps per run (default 2000; 200 with --quick)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--delta",
        type=float,
        default=None,
        help="total confidence of the certificates (default: the config's certificate.cert_delta)",
    )
    ap.add_argument("--grid-size", type=int, default=32, help="lambda grid of Theorem 1's tightened form")
    ap.add_argument("--quick", action="store_true", help="smoke test: 2 values per factor, small nets, 200 steps")
    ap.add_argument(
        "--factors",
        default=",".join(FACTORS),
        help=f"comma-separated factors to vary (default all: {','.join(FACTORS)})",
    )
    ap.add_argument(
        "--jax-cache",
        default=None,
        help="JAX's persistent compilation cache (default OUTDIR/jax_cache, "
        "unless one is configured already; '' for none): the certificates recompile otherwise",
    )
    args = ap.parse_args(argv)
    if args.delta is not None and not 0 < args.delta < 1:
        ap.error(f"--delta must be in (0, 1), got {args.delta}")
    factors = [f.strip() for f in args.factors.split(",") if f.strip()]
    if not factors or set(factors) - set(FACTORS):
        ap.error(f"--factors: choose among {', '.join(FACTORS)}, got {args.factors!r}")
    cache = str(Path(args.out) / "jax_cache") if args.jax_cache is None else args.jax_cache
    if cache and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

    plan = QUICK if args.quick else FULL
    steps = plan["steps"] if args.steps is None else args.steps
    out = Path(args.out)
    data = str(Path(args.data).resolve()) if args.data else ""
    rows = settings(plan, factors)
    d = plan["default"]
    t_start = time.perf_counter()

    family = get_family(ENV, n_tasks=N_TASKS, n_train=d["n"])
    full = (
        dataset
        if dataset is not None
        else Setup.build(train_config(data, d["n"], d["hidden"], steps, args.seed, plan["config"])).dataset
    )
    full = full.subset(family.all_tasks)
    trained: dict[tuple, list[dict]] = {}  # one run per (n, m, hidden), certified at every k it is needed
    for row in rows:
        trained.setdefault((row["n"], row["m"], row["hidden"]), []).append(row)
    order = sorted(trained, key=lambda key: key != (d["n"], d["m"], tuple(d["hidden"])))  # default first

    by_row: dict[int, dict] = {}
    meta = {
        "env": ENV,
        "data": data or "(in memory)",
        "steps": steps,
        "seed": args.seed,
        "quick": args.quick,
        "factors": factors,
        "default": {**d, "hidden": list(d["hidden"])},
        "config_overrides": plan["config"],
        "values": {f: [list(v) if isinstance(v, tuple) else v for v in vals] for f, vals in plan["values"].items()},
        "notes": [
            "m: every task (training and meta-test) cut to its first m trajectories, then each meta-test "
            "task split by trajectories into norm / adapt / held-out parts (config section certificate)",
            "k: one trained run certified at several windows (the per-task covers, m_eff, and X*(S))",
            "adapt td3bc: the run's adaptation; adapt bound: each task's actor posterior minimises its "
            "per-task certificate at window k; both from the same trained state, no retraining",
            "per-task and transfer: the actor's certified ramp loss; held-out: that loss on the held-out "
            "trajectories; paper / tightened: Theorem 1 on the critic's clipped TD error (not valid as "
            "stated)",
        ],
    }

    def results(partial: bool) -> dict:
        recs = [by_row[i] for i in sorted(by_row)]
        return {
            **meta,
            "partial": partial,
            "wall_s": round(time.perf_counter() - t_start, 1),
            "smallest": smallest(recs) if recs else None,
            "settings": recs,
        }

    for j, (n, m, hidden) in enumerate(order):
        name = run_name(n, m, hidden, steps, args.seed, args.quick)
        run_dir = out / "runs" / name
        t0 = time.perf_counter()
        print(f"[{j + 1}/{len(order)}] {name}: n = {n}, m = {m} trajectories, hidden = {hidden}", flush=True)
        cfg = train_config(data, n, hidden, steps, args.seed, plan["config"])
        fam = get_family(ENV, **cfg.env_options)
        setup, state, summary, train_s, reused = get_run(run_dir, cfg, m, full, fam)
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed + 4), int(state.step))
        k_adapt, k_cert = jax.random.split(key)
        tasks = setup.test_tasks
        td3bc = with_objective(setup, "td3bc", 0)
        test_td3bc = make_learner(td3bc).meta_test(state, tasks, k_adapt)  # the same for every k
        D, D_actor = n_params(state.critic.prior), n_params(state.actor.prior)
        done: dict[int, dict] = {}
        for row in trained[(n, m, hidden)]:
            k = row["k"]
            if k not in done:
                bound = with_objective(setup, "bound", k)
                test_bound = make_learner(bound).meta_test(state, tasks, k_adapt)
                certs = {
                    "td3bc": certify(td3bc, state, test_td3bc, k_cert, k, args),
                    "bound": certify(bound, state, test_bound, k_cert, k, args),
                }
                for obj, c in certs.items():
                    if isinstance(c, str):
                        print(f"  k = {k}, adapt {obj}: not certified: {c}", flush=True)
                if all(isinstance(c, str) for c in certs.values()):
                    sys.exit(f"{name}: neither adaptation can be certified at k = {k}")
                returns = {"td3bc": np.asarray(test_td3bc.returns), "bound": np.asarray(test_bound.returns)}
                done[k] = {"certs": certs, "returns": returns}
            by_row[row["id"]] = record(
                row, done[k]["certs"], done[k]["returns"], summary, D, D_actor, str(run_dir), train_s, reused
            )
        write_json(out / "bound_study.json", results(partial=j + 1 < len(order)))
        how = (
            f"reused (trained earlier in {train_s:.0f} s)"
            if reused and train_s is not None
            else "reused"
            if reused
            else f"trained in {train_s:.0f} s"
        )
        first = done[trained[(n, m, hidden)][0]["k"]]["returns"]
        print(
            f"  {how}; {time.perf_counter() - t0:.0f} s for this setting in all; meta-test return "
            f"td3bc {np.mean(first['td3bc']):.3f}, bound {np.mean(first['bound']):.3f}",
            flush=True,
        )

    res = results(partial=False)
    tables = markdown_tables(res["settings"])
    best_text = describe_smallest(res["smallest"])
    r0 = res["settings"][0]
    header = (
        f"# Certificate study (Point-Robot-Wind)\n\n"
        f"data `{meta['data']}`, {steps} meta-steps per run, seed {args.seed}{', quick' if args.quick else ''}; "
        f"default setting (*) n = {d['n']}, m = {d['m']} trajectories, k = {d['k']}, "
        f"hidden = {tuple(d['hidden'])}. "
        f"Per-task and transfer certificates bound the actor's certified loss (epsilon = {r0['epsilon']:g}, "
        f"total delta = {r0['delta']:g}) of the meta-test tasks n .. {N_TASKS - 1}; held-out: the same "
        f"loss on each task's held-out trajectories; m_eff: independent units of the adaptation split at "
        f"window k. Two adaptations of the same trained state: td3bc (the run's) and bound (minimises the "
        f"per-task certificate). Meta-test return over {r0['adapt']['td3bc']['episodes_per_task']} episodes "
        f"per task. Theorem 1: the critic's TD error clipped to [0, {r0['paper']['loss_range'][1]:g}], "
        f"'m' transitions per task ({HORIZON} per trajectory), D the critic prior's means and "
        f"log-variances (both twins).\n\n"
    )
    write_text(out / "bound_study.md", header + tables + "\n" + best_text.replace("\n", "\n\n") + "\n")
    plot(
        res["settings"],
        out / "bound_study.png",
        f"Certificates vs one factor at a time (Point-Robot-Wind, {steps} meta-steps, default "
        f"n={d['n']}, m={d['m']} traj, k={d['k']}, hidden={tuple(d['hidden'])})",
    )
    write_json(out / "bound_study.json", res)
    print()
    print(tables)
    print(best_text)
    print(
        f"wall time {res['wall_s']:.0f} s; wrote {out / 'bound_study.json'}, {out / 'bound_study.md'}, "
        f"{out / 'bound_study.png'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
