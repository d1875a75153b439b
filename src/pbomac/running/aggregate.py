"""Aggregates of an experiment folder (:mod:`pbomac.running.experiment`) across seeds.

Only finished trials (``summary.json`` present) count; nothing is rerun. A group is one
(benchmark, algorithm, vary point); its seeds give

* learning curves: the ``metrics.csv`` rows with a ``meta_test_return`` (and
  ``meta_train_return``), mean and 95% interval at every step all its seeds evaluated;
* final numbers from each ``summary.json``: meta-test and meta-train return, their gap
  (meta-train - meta-test), the behaviour data's and the random policy's returns, and the
  normalised score ``(meta-test - random) / (behaviour - random)`` of each seed (random 0, data 1;
  :func:`pbomac.running.scores.normalised_score`, ``None`` without a finite non-zero spread).

Intervals are Student-t 95% intervals of the mean across seeds,
``t.ppf(0.975, k - 1) * std(ddof=1) / sqrt(k)`` for k seeds; with one seed there is no
interval (half-width 0: the interval is the point itself, and the tables say so).

Files written into the experiment folder: ``results.md``, ``results.csv``, ``curves.png`` (one
panel per benchmark, meta-test return over meta-steps, one line per algorithm with its shaded
interval, as in the paper's Figure 3) and, when the spec varies ``train_task_limit``,
``overfitting.png`` (meta-train return, meta-test return and gap over the number of training tasks).
``results.md`` ends with how the settings were chosen: the validation grid search recorded under
``experiment.json``'s ``"selection"`` (also written as ``selection.csv``), or the benchmark's preset.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Sequence, cast

import numpy as np

from pbomac.errors import RunDirError
from pbomac.io import atomic_path, read_json_object, write_text
from pbomac.running.records import Summary, TrialRecord
from pbomac.running.scores import normalised_score

EXPERIMENT_FILE, METRICS_FILE, SUMMARY_FILE = "experiment.json", "metrics.csv", "summary.json"
RESULTS_MD, RESULTS_CSV, CURVES_PNG, OVERFITTING_PNG = "results.md", "results.csv", "curves.png", "overfitting.png"
SELECTION_CSV = "selection.csv"
TASKS_KEY = "train_task_limit"
ONE_SEED_NOTE = "1 seed: no interval (the point itself)"


# --------------------------------------------------------------------------------------------
# statistics


def mean_ci(values) -> dict:
    """Mean and 95% Student-t half-width across seeds: ``{"mean", "ci95", "lo", "hi", "n", "note"}``.

    ``None`` values are dropped; no values give ``mean None``; one value gives half-width 0."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    k = len(x)
    if k == 0:
        return {"mean": None, "ci95": None, "lo": None, "hi": None, "n": 0, "note": "no finished seeds"}
    mean = float(x.mean())
    if k == 1:
        return {"mean": mean, "ci95": 0.0, "lo": mean, "hi": mean, "n": 1, "note": ONE_SEED_NOTE}
    half = float(stats.t.ppf(0.975, k - 1) * x.std(ddof=1) / math.sqrt(k))
    return {"mean": mean, "ci95": half, "lo": mean - half, "hi": mean + half, "n": k, "note": ""}


def read_curve(run_dir: str | Path, column: str = "meta_test_return") -> list[tuple[int, float]]:
    """``(step, value)`` of the ``metrics.csv`` rows where ``column`` is filled in."""
    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [
        (int(float(r["step"])), float(r[column]))
        for r in rows
        if r.get(column) not in (None, "") and r.get("step") not in (None, "")
    ]


def curve_stats(curves: list[list[tuple[int, float]]]) -> dict:
    """Mean and 95% interval across ``curves`` at the steps all non-empty curves share:
    ``{"step", "mean", "ci95", "lo", "hi", "n"}`` (lists, one entry per step)."""
    tables = [dict(c) for c in curves if c]
    out: dict[str, Any] = {"step": [], "mean": [], "ci95": [], "lo": [], "hi": [], "n": len(tables)}
    if not tables:
        return out
    common = sorted(set.intersection(*(set(c) for c in tables)))
    for step in common:
        s = mean_ci([c[step] for c in tables])
        out["step"].append(step)
        for key in ("mean", "ci95", "lo", "hi"):
            out[key].append(s[key])
    return out


def _final(summary: Summary) -> dict:
    test, train = summary.meta_test.return_mean, summary.meta_train.return_mean
    behaviour, random = summary.behaviour.return_mean, summary.random.return_mean
    gap, worst = summary.generalisation_gap, summary.meta_test.worst_task
    if gap is None and test is not None and train is not None:
        gap = train - test
    return {
        "meta_test": test,
        "meta_train": train,
        "gap": gap,
        "behaviour": behaviour,
        "random": random,
        "normalised": normalised_score(test, behaviour, random),
        "worst": worst,
        "worst_normalised": normalised_score(worst, behaviour, random),
        "steps": summary.steps,
        "n_train_tasks": len(summary.meta_train.tasks or ()) or None,
    }


def group_stats(run_dirs: list[str | Path]) -> dict:
    """Everything aggregated over one group's finished run directories."""
    summaries = [Summary.read(Path(d) / SUMMARY_FILE) for d in run_dirs]
    finals = [_final(s) for s in summaries]
    out: dict[str, Any] = {
        "seeds": [s.seed for s in summaries],
        "curve": curve_stats([read_curve(d) for d in run_dirs]),
        "train_curve": curve_stats([read_curve(d, "meta_train_return") for d in run_dirs]),
    }
    for key in ("meta_test", "meta_train", "gap", "behaviour", "random", "normalised", "worst", "worst_normalised"):
        out[key] = mean_ci([f[key] for f in finals])
    steps = [f["steps"] for f in finals if f["steps"] is not None]
    out["final_step"] = min(steps) if steps else None
    counts = [f["n_train_tasks"] for f in finals if f["n_train_tasks"]]
    out["n_train_tasks"] = counts[0] if counts else None
    return out


# --------------------------------------------------------------------------------------------
# grouping the trials of an experiment


def _vary_key(vary: dict, keys: list[str]) -> tuple:
    return tuple(json.dumps(vary.get(k), sort_keys=True) for k in keys)


def aggregate_trials(trials: Sequence[TrialRecord], exp_dir: str | Path, spec: dict | None = None) -> dict:
    """Group ``trials`` (the records of ``experiment.json``) and aggregate their finished runs;
    ``spec`` is ``experiment.json``'s echo of the spec as given.

    Returns ``{"groups": [...], "rows": [...], "vary_keys": [...], "finished": n, "unfinished": [ids]}``;
    the groups keep the spec's benchmark, algorithm and vary order."""
    exp_dir = Path(exp_dir)
    spec = spec or {}
    vary_keys = list((spec.get("vary") or {}).keys()) or sorted({k for t in trials for k in t.vary})
    groups: dict[tuple, dict] = {}
    unfinished = []
    for t in trials:
        key = (t.benchmark, t.algo, _vary_key(t.vary, vary_keys))
        g = groups.setdefault(
            key,
            {
                "benchmark": t.benchmark,
                "algo": t.algo,
                "vary": {k: t.vary.get(k) for k in vary_keys},
                "dirs": [],
                "missing": [],
            },
        )
        run = exp_dir / t.dir
        if (run / SUMMARY_FILE).is_file():
            g["dirs"].append(run)
        else:
            g["missing"].append(t.id)
            unfinished.append(t.id)
    out_groups = []
    for g in groups.values():
        stats = group_stats(g["dirs"]) if g["dirs"] else None
        out_groups.append(
            {
                "benchmark": g["benchmark"],
                "algo": g["algo"],
                "vary": g["vary"],
                "n_seeds": len(g["dirs"]),
                "missing": g["missing"],
                "stats": stats,
                "dirs": [str(d.relative_to(exp_dir)) for d in g["dirs"]],
            }
        )
    bench_order = [b["id"] for b in spec.get("benchmarks", [])]
    algo_order = list(spec.get("algos", []))

    def order(g):
        b = bench_order.index(g["benchmark"]) if g["benchmark"] in bench_order else len(bench_order)
        a = algo_order.index(g["algo"]) if g["algo"] in algo_order else len(algo_order)
        v = tuple(
            (spec.get("vary") or {}).get(k, []).index(g["vary"][k])
            if g["vary"][k] in (spec.get("vary") or {}).get(k, [])
            else 0
            for k in vary_keys
        )
        return (b, g["benchmark"], a, g["algo"], v)

    out_groups.sort(key=order)
    return {
        "groups": out_groups,
        "rows": table_rows(out_groups, vary_keys),
        "vary_keys": vary_keys,
        "finished": sum(g["n_seeds"] for g in out_groups),
        "unfinished": unfinished,
    }


def _train_tasks(group: dict) -> int | None:
    """The number of meta-training tasks of a group with a ``train_task_limit`` (0: all of them)."""
    if TASKS_KEY not in group["vary"]:
        return None
    limit = group["vary"][TASKS_KEY]
    if limit:
        return int(limit)
    return (group["stats"] or {}).get("n_train_tasks")


CSV_COLUMNS = (
    "n_seeds",
    "n_missing",
    "final_step",
    "meta_test_mean",
    "meta_test_ci95",
    "normalised_mean",
    "normalised_ci95",
    "worst_mean",
    "worst_ci95",
    "worst_normalised_mean",
    "worst_normalised_ci95",
    "meta_train_mean",
    "meta_train_ci95",
    "gap_mean",
    "gap_ci95",
    "behaviour_mean",
    "random_mean",
    "note",
)


def table_rows(groups: list[dict], vary_keys: list[str]) -> list[dict]:
    """One flat row per group (the CSV's columns)."""
    rows = []
    for g in groups:
        s = g["stats"] or {}
        row = {"benchmark": g["benchmark"], "algo": g["algo"]}
        row.update({k: g["vary"].get(k) for k in vary_keys})
        if TASKS_KEY in vary_keys:
            row["train_tasks"] = _train_tasks(g)
        row.update(n_seeds=g["n_seeds"], n_missing=len(g["missing"]), final_step=s.get("final_step"))
        for key in ("meta_test", "normalised", "worst", "worst_normalised", "meta_train", "gap"):
            block = s.get(key) or {}
            row[f"{key}_mean"], row[f"{key}_ci95"] = block.get("mean"), block.get("ci95")
        for key in ("behaviour", "random"):
            row[f"{key}_mean"] = (s.get(key) or {}).get("mean")
        row["note"] = ONE_SEED_NOTE if g["n_seeds"] == 1 else ("no finished seeds" if g["n_seeds"] == 0 else "")
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# tables


def _fmt(mean, ci=None, n=None) -> str:
    if mean is None:
        return "n/a"
    if ci is None:
        return f"{mean:.2f}"
    if n == 1:
        return f"{mean:.2f} (1 seed)"
    return f"{mean:.2f} ± {ci:.2f}"


def results_markdown(rows: list[dict], vary_keys: list[str], title: str = "") -> str:
    extra = [k for k in vary_keys if k != TASKS_KEY] + (["train_tasks"] if TASKS_KEY in vary_keys else [])
    names = {"train_tasks": "meta-training tasks"}
    head = [
        "benchmark",
        "algorithm",
        *[names.get(k, k) for k in extra],
        "seeds",
        "meta-test return",
        "normalised (random 0, data 1)",
        "worst task: return (normalised)",
        "meta-train return",
        "gap (train - test)",
        "behaviour",
        "random",
    ]
    lines = [
        f"# {title}\n" if title else "",
        "Final returns (each run's summary.json): mean ± half-width of the 95% Student-t "
        "interval across seeds; with 1 seed there is no interval. Gap = meta-train - meta-test "
        "return, per seed. Normalised = (meta-test - random) / (behaviour - random) from each seed's "
        "own summary.json (random policy 0, behaviour data 1), then mean ± 95% interval across seeds. "
        "Worst task: each seed's lowest per-task meta-test return (normalised as above), then mean ± "
        "95% interval across seeds.\n",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for r in rows:
        n = r["n_seeds"]
        seeds = f"{n}" + (f" ({r['n_missing']} unfinished)" if r["n_missing"] else "")
        cells = [
            r["benchmark"],
            r["algo"],
            *[("all" if k == "train_tasks" and r[k] is None else str(r[k])) for k in extra],
            seeds,
            _fmt(r["meta_test_mean"], r["meta_test_ci95"], n),
            _fmt(r["normalised_mean"], r["normalised_ci95"], n),
            f"{_fmt(r['worst_mean'], r['worst_ci95'], n)} "
            f"({_fmt(r['worst_normalised_mean'], r['worst_normalised_ci95'], n)})",
            _fmt(r["meta_train_mean"], r["meta_train_ci95"], n),
            _fmt(r["gap_mean"], r["gap_ci95"], n),
            _fmt(r["behaviour_mean"]),
            _fmt(r["random_mean"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(line for line in lines if line != "") + "\n"


def results_csv(rows: list[dict]) -> str:
    columns = list(rows[0]) if rows else ["benchmark", "algo", *CSV_COLUMNS]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns)
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if r.get(k) is None else r[k]) for k in columns})
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# how the settings were chosen (``experiment.json``'s "selection")


def _show(value) -> str:
    return value if isinstance(value, str) else json.dumps(value)


def _point(point: dict) -> str:
    return ", ".join(f"`{k}={_show(v)}`" for k, v in point.items())


def _selection_group_markdown(g: dict, metric: str, sense: str, k_default) -> list[str]:
    if g.get("applied_from"):
        chosen = g.get("chosen")
        return [
            f"### {g['benchmark']}, {g['algo']}\n",
            f"No tasks to validate on here: takes the choice made on {g['applied_from']}, "
            + (f"{_point(chosen)}.\n" if chosen is not None else "not yet chosen.\n"),
        ]
    keys = list(g.get("grid", {}))
    ids = list(g.get("validation_task_ids") or [])
    k = len(ids) or k_default
    grid = "; ".join(
        f"`{key}` in {{{', '.join(_show(v) for v in values)}}}" for key, values in g.get("grid", {}).items()
    )
    lines = [
        f"### {g['benchmark']}, {g['algo']}\n",
        f"Grid: {grid}. Chosen by the {sense} of the mean `{metric}` across seeds on validation tasks "
        f"{', '.join(str(i) for i in ids) or 'n/a'} (the last {k} training tasks, never meta-trained on "
        f"in the validation runs).\n",
    ]
    chosen = g.get("chosen")
    head = [*keys, f"mean {metric}", "seeds", "chosen"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for score in g.get("scores", []):
        point = score.get("point", {})
        mark = "**chosen**" if chosen is not None and point == chosen else ""
        cells = [_show(point.get(key)) for key in keys] + [_fmt(score.get("mean")), str(score.get("seeds", 0)), mark]
        lines.append("| " + " | ".join(cells) + " |")
    if chosen is None:
        missing = [str(t) for score in g.get("scores", []) for t in score.get("missing", [])]
        lines.append(f"\nnot yet chosen (validation trials unfinished: {', '.join(missing) or 'unknown'})\n")
    else:
        lines.append(f"\nChosen: {_point(chosen)}.\n")
    return lines


def selection_markdown(selection: dict | None, groups: list[dict]) -> str:
    """The "How settings were chosen" section of results.md: each validation grid search of ``selection``
    (``experiment.json``'s ``"selection"``, ``None`` when there was none) and the (benchmark, algorithm)
    pairs of the final ``groups`` that were not tuned. Empty when there is nothing to say."""
    selection = selection or {}
    sel_groups = selection.get("groups", [])
    metric, sense = selection.get("metric", "meta_test_return"), selection.get("sense", "max")
    lines = []
    for g in sel_groups:  # each group may carry its own block's metric
        lines += _selection_group_markdown(
            g,
            g.get("metric", metric),
            g.get("sense", sense),
            g.get("validation_tasks", selection.get("validation_tasks")),
        )
    tuned = {(g["benchmark"], g["algo"]) for g in sel_groups}
    untuned = [p for p in dict.fromkeys((g["benchmark"], g["algo"]) for g in groups) if p not in tuned]
    if untuned:
        pairs = ", ".join(f"{b} / {a}" for b, a in untuned)
        lines.append(f"Settings of {pairs}: as configured in the benchmark's preset; not tuned in this experiment.\n")
    if not lines:
        return ""
    return "## How settings were chosen\n\n" + "\n".join(lines) + "\n"


def selection_csv(selection: dict) -> str:
    """One row per selection group and grid point: benchmark, algo, each grid key, mean, seeds, chosen."""
    groups = selection.get("groups", [])
    keys = list(dict.fromkeys(k for g in groups for k in g.get("grid", {})))
    buf = io.StringIO()
    writer = csv.DictWriter(
        buf,
        fieldnames=["benchmark", "algo", "chosen_on", *keys, "mean", "seeds", "chosen"],
        restval="",
        extrasaction="ignore",
    )
    writer.writeheader()
    for g in groups:
        chosen = g.get("chosen")
        for score in g.get("scores", []):
            point = score.get("point", {})
            writer.writerow(
                {
                    "benchmark": g["benchmark"],
                    "algo": g["algo"],
                    "chosen_on": g.get("applied_from", g["benchmark"]),
                    **{k: _show(v) for k, v in point.items()},
                    "mean": "" if score.get("mean") is None else score["mean"],
                    "seeds": score.get("seeds", 0),
                    "chosen": "true" if chosen is not None and point == chosen else "false",
                }
            )
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _label(g: dict, skip: tuple = ()) -> str:
    parts = [g["algo"]] + [f"{'tasks' if k == TASKS_KEY else k}={v}" for k, v in g["vary"].items() if k not in skip]
    return " ".join(parts)


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    _plt().close(fig)


def plot_curves(groups: list[dict], path: str | Path, title: str = "") -> bool:
    """Figure-3 style: a panel per benchmark, meta-test return over meta-steps, a line per
    algorithm (and vary point) with its shaded 95% interval; the y axis covers the evaluations after
    the first (untrained) one and the behaviour return. False if nothing to plot."""
    plt = _plt()
    groups = [g for g in groups if g["stats"] and g["stats"]["curve"]["step"]]
    if not groups:
        return False
    benches = list(dict.fromkeys(g["benchmark"] for g in groups))
    labels = list(dict.fromkeys(_label(g) for g in groups))
    colors = {lab: plt.get_cmap("tab10")(i % 10) for i, lab in enumerate(labels)}
    ncols = min(3, len(benches))
    nrows = math.ceil(len(benches) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 3.8 * nrows), dpi=110, squeeze=False)
    for ax, bench in zip(axes.flat, benches, strict=False):  # the grid may have spare cells
        baselines: dict[str, float] = {}
        trained: list[float] = []
        for g in (g for g in groups if g["benchmark"] == bench):
            c, lab = g["stats"]["curve"], _label(g)
            ax.plot(c["step"], c["mean"], "-o", markersize=3, color=colors[lab], label=f"{lab} (n={c['n']})")
            if c["n"] > 1:
                ax.fill_between(c["step"], c["lo"], c["hi"], color=colors[lab], alpha=0.2, lw=0)
            trained += [v for v in c["lo"][1:] + c["hi"][1:] + c["mean"][1:] if v is not None and math.isfinite(v)]
            for key in ("behaviour", "random"):
                if g["stats"][key]["mean"] is not None:
                    baselines.setdefault(key, g["stats"][key]["mean"])
        for key, color in (("behaviour", "tab:green"), ("random", "tab:red")):
            if key in baselines:
                name = "behaviour data" if key == "behaviour" else "random policy"
                ax.axhline(
                    baselines[key], ls="--", lw=1, color=color, alpha=0.7, label=f"{name} ({baselines[key]:.3g})"
                )
        if trained:  # zoom on the trained part: the untrained first evaluations can be far off
            lo, hi = (
                min(trained + [baselines.get("behaviour", trained[0])]),
                max(trained + [baselines.get("behaviour", trained[0])]),
            )
            pad = 0.1 * (hi - lo) or 1.0
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_title(bench)
        ax.set_xlabel("meta-steps")
        ax.set_ylabel("meta-test return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(benches) :]:
        ax.set_visible(False)
    fig.suptitle((title + "\n" if title else "") + "mean and 95% interval over seeds", fontsize=9)
    fig.tight_layout()
    _save(fig, Path(path))
    return True


def plot_overfitting(groups: list[dict], path: str | Path, title: str = "") -> bool:
    """Meta-train return, meta-test return and their gap over the number of training tasks,
    a row per benchmark, a line per algorithm (error bars: 95% intervals). False if nothing to plot."""
    plt = _plt()
    groups = [g for g in groups if g["stats"] and TASKS_KEY in g["vary"] and _train_tasks(g) is not None]
    if not groups:
        return False
    benches = list(dict.fromkeys(g["benchmark"] for g in groups))
    fig, axes = plt.subplots(len(benches), 3, figsize=(14, 3.6 * len(benches)), dpi=110, squeeze=False)
    labels = list(dict.fromkeys(_label(g, skip=(TASKS_KEY,)) for g in groups))
    colors = {lab: plt.get_cmap("tab10")(i % 10) for i, lab in enumerate(labels)}
    for row, bench in zip(axes, benches, strict=True):
        for lab in labels:
            members = sorted(
                (g for g in groups if g["benchmark"] == bench and _label(g, skip=(TASKS_KEY,)) == lab),
                key=lambda g: cast(int, _train_tasks(g)),  # not None: the groups were filtered on it
            )
            if not members:
                continue
            x = [_train_tasks(g) for g in members]
            for ax, key in zip(row, ("meta_train", "meta_test", "gap"), strict=True):
                pts = [
                    (xi, g["stats"][key])
                    for xi, g in zip(x, members, strict=True)
                    if g["stats"][key]["mean"] is not None
                ]
                if pts:
                    ax.errorbar(
                        [p[0] for p in pts],
                        [p[1]["mean"] for p in pts],
                        yerr=[p[1]["ci95"] for p in pts],
                        fmt="-o",
                        capsize=3,
                        markersize=4,
                        color=colors[lab],
                        label=lab,
                    )
        ticks = sorted({cast(int, _train_tasks(g)) for g in groups if g["benchmark"] == bench})
        for ax, name in zip(
            row, ("meta-train return", "meta-test return", "gap (meta-train - meta-test)"), strict=True
        ):
            ax.set_xticks(ticks)
            ax.set_title(f"{bench}: {name}", fontsize=9)
            ax.set_xlabel("meta-training tasks")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        row[2].axhline(0.0, color="k", lw=0.8)
    fig.suptitle((title + ": " if title else "") + "meta-overfitting, mean and 95% interval across seeds", fontsize=10)
    fig.tight_layout()
    _save(fig, Path(path))
    return True


# --------------------------------------------------------------------------------------------
# the whole experiment folder


def load_experiment(exp_dir: str | Path) -> dict:
    """``experiment.json`` of an experiment folder."""
    return read_json_object(
        Path(exp_dir) / EXPERIMENT_FILE, "experiment record (not an experiment folder?)", RunDirError
    )


def experiment_trials(exp: dict) -> list[TrialRecord]:
    """The trial records of ``experiment.json``'s dict ``exp``, read strictly (a damaged record is a
    one-line :class:`~pbomac.errors.RunDirError` naming it)."""
    trials = exp.get("trials", [])
    if not isinstance(trials, list):
        raise RunDirError(f"experiment record trials: expected a list, got {type(trials).__name__}")
    return [TrialRecord.from_json(t, f"trials[{i}]", RunDirError) for i, t in enumerate(trials)]


def aggregate_experiment(exp_dir: str | Path) -> dict:
    """Aggregate the experiment folder ``exp_dir`` (``OUT_ROOT/NAME``) from its files alone:
    writes results.md, results.csv, curves.png, (with a ``train_task_limit`` vary) overfitting.png and
    (with a ``"selection"`` in experiment.json) selection.csv.

    Returns :func:`aggregate_trials`'s dict plus ``"files"`` (the names written)."""
    exp_dir = Path(exp_dir)
    exp = load_experiment(exp_dir)
    spec = exp.get("spec", {})
    name = exp.get("name", exp_dir.name)
    result = aggregate_trials(experiment_trials(exp), exp_dir, spec)
    selection = exp.get("selection")
    md = results_markdown(result["rows"], result["vary_keys"], f"Experiment {name}")
    section = selection_markdown(selection, result["groups"])
    write_text(exp_dir / RESULTS_MD, md + ("\n" + section if section else ""))
    write_text(exp_dir / RESULTS_CSV, results_csv(result["rows"]))
    files = [RESULTS_MD, RESULTS_CSV]
    if selection:
        write_text(exp_dir / SELECTION_CSV, selection_csv(selection))
        files.append(SELECTION_CSV)
    if plot_curves(result["groups"], exp_dir / CURVES_PNG, name):
        files.append(CURVES_PNG)
    if TASKS_KEY in result["vary_keys"] and plot_overfitting(result["groups"], exp_dir / OVERFITTING_PNG, name):
        files.append(OVERFITTING_PNG)
    result["files"] = files
    return result
