"""Normalised scores and the "How settings were chosen" section of the experiment aggregate (no training)."""

from __future__ import annotations

import csv
import json
import math

import pytest

from pbomac.running import aggregate as agg
from pbomac.running.records import Summary
from pbomac.running.scores import METRICS, normalised_score

T975_1 = 12.706204736174707  # scipy.stats.t.ppf(0.975, 1)
NORMALISED_HEAD = "normalised (random 0, data 1)"


def write_summary(run, seed, test, behaviour, random, train=None):
    run.mkdir(parents=True)
    summary = {
        "seed": seed,
        "steps": 100,
        "meta_test": {"return_mean": test},
        "behaviour": {"return_mean": behaviour},
        "random": {"return_mean": random},
    }
    if train is not None:
        summary["meta_train"] = {"return_mean": train}
    (run / "summary.json").write_text(json.dumps(summary))


def selection(chosen=8, missing=()):
    return {
        "metric": "meta_test_return",
        "sense": "max",
        "validation_tasks": 3,
        "groups": [
            {
                "algo": "pbomac",
                "benchmark": "prw",
                "grid": {"pbomac.lambda_ratio": [1, 8, 64]},
                "chosen": None if chosen is None else {"pbomac.lambda_ratio": chosen},
                "validation_task_ids": [7, 8, 9],
                "scores": [
                    {"point": {"pbomac.lambda_ratio": 1}, "mean": -1.23, "seeds": 1, "missing": []},
                    {"point": {"pbomac.lambda_ratio": 8}, "mean": -0.5, "seeds": 1, "missing": []},
                    {"point": {"pbomac.lambda_ratio": 64}, "mean": None, "seeds": 0, "missing": list(missing)},
                ],
            }
        ],
        "trials": [],
    }


def write_experiment(exp, with_selection):
    """Two algorithms on one benchmark, two seeds each: pbomac (tuned) and mt-td3bc (preset)."""
    finals = {
        ("pbomac", 0): (-4.0, -2.0, -10.0),
        ("pbomac", 1): (-6.0, -2.0, -10.0),  # normalised 0.75, 0.5
        ("mt-td3bc", 0): (-8.0, -2.0, -10.0),
        ("mt-td3bc", 1): (-7.0, -4.0, -10.0),
    }
    trials = []
    for (algo, seed), (test, behaviour, random) in finals.items():
        tid = f"{algo}/prw/seed{seed}"
        write_summary(exp / "trials" / tid, seed, test, behaviour, random)
        trials.append(
            {
                "id": tid,
                "algo": algo,
                "benchmark": "prw",
                "seed": seed,
                "vary": {},
                "config": {},
                "dir": f"trials/{tid}",
            }
        )
    spec = {"name": "exp", "benchmarks": [{"id": "prw"}], "algos": ["pbomac", "mt-td3bc"], "seeds": [0, 1]}
    doc = {"name": "exp", "spec": spec, "trials": trials}
    if with_selection:
        doc["selection"] = selection()
    (exp / "experiment.json").write_text(json.dumps(doc))


def test_normalised_score_per_seed_and_across_seeds(tmp_path):
    write_summary(tmp_path / "s0", 0, test=-4.0, behaviour=-2.0, random=-10.0, train=-3.0)  # 6 / 8 = 0.75
    write_summary(tmp_path / "s1", 1, test=-6.0, behaviour=-4.0, random=-10.0)  # 4 / 6 = 2 / 3
    per_seed = [0.75, 2 / 3]
    assert agg._final(Summary.read(tmp_path / "s0" / "summary.json"))["normalised"] == pytest.approx(0.75)
    stats = agg.group_stats([tmp_path / "s0", tmp_path / "s1"])
    mean = sum(per_seed) / 2
    sd = math.sqrt(sum((v - mean) ** 2 for v in per_seed))  # ddof=1 with 2 values
    assert stats["normalised"]["mean"] == pytest.approx(mean)
    assert stats["normalised"]["ci95"] == pytest.approx(T975_1 * sd / math.sqrt(2))
    assert stats["normalised"]["n"] == 2
    # not the ratio of the means: (-5 + 10) / (-3 + 10) = 5 / 7
    assert stats["normalised"]["mean"] != pytest.approx(5 / 7)


def test_normalised_score_is_none_without_a_spread():
    assert agg.normalised_score(1.0, 3.0, 3.0) is None
    assert agg.normalised_score(1.0, None, 0.0) is None
    assert agg.normalised_score(None, 1.0, 0.0) is None
    assert agg.normalised_score(1.0, math.inf, 0.0) is None
    assert (
        agg._final(
            Summary.from_json(
                {"meta_test": {"return_mean": 1.0}, "behaviour": {"return_mean": 2.0}, "random": {"return_mean": 2.0}}
            )
        )["normalised"]
        is None
    )
    assert agg._final(Summary.from_json({"meta_test": {"return_mean": 1.0}}))["normalised"] is None
    assert agg.normalised_score(5.0, 10.0, 0.0) == pytest.approx(0.5)


def test_the_normalised_return_metric_is_the_same_score_with_the_same_guard():
    """A select block's ``normalised_return`` is :func:`scores.normalised_score` of the summary: no
    value (the validation trial counts as missing) without a finite non-zero data-random gap."""
    value_of = METRICS["normalised_return"][1]

    def summary(test, behaviour, random):
        return Summary.from_json(
            {
                "meta_test": {"return_mean": test},
                "behaviour": {"return_mean": behaviour},
                "random": {"return_mean": random},
            }
        )

    assert agg.normalised_score is normalised_score
    assert value_of(summary(-4.0, -2.0, -10.0)) == pytest.approx(0.75)
    assert value_of(summary(1.0, 3.0, 3.0)) is None  # a zero gap: no division by it
    assert value_of(summary(1.0, math.inf, 0.0)) is None
    assert value_of(summary(math.nan, 1.0, 0.0)) is None
    assert value_of(Summary.from_json({"meta_test": {"return_mean": 1.0}})) is None


def test_results_markdown_and_csv_have_the_normalised_score(tmp_path):
    exp = tmp_path / "exp"
    write_experiment(exp, with_selection=False)
    result = agg.aggregate_experiment(exp)
    md = (exp / "results.md").read_text()
    head = next(line for line in md.splitlines() if line.startswith("| benchmark"))
    cells = [c.strip() for c in head.strip("|").split("|")]
    assert cells[cells.index("meta-test return") + 1] == NORMALISED_HEAD
    assert "(meta-test - random) / (behaviour - random)" in md
    half = T975_1 * math.sqrt(2 * 0.125**2) / math.sqrt(2)
    assert f"| prw | pbomac | 2 | -5.00 ± {T975_1 * 1.0:.2f} | {0.625:.2f} ± {half:.2f} |" in md
    row = result["rows"][0]
    assert row["normalised_mean"] == pytest.approx(0.625) and row["normalised_ci95"] == pytest.approx(half)
    with open(exp / "results.csv") as fh:
        columns = next(csv.reader(fh))
    assert columns.index("normalised_mean") == columns.index("meta_test_ci95") + 1
    assert "normalised_ci95" in agg.CSV_COLUMNS


def test_selection_markdown_marks_the_chosen_point_and_lists_untuned_groups():
    groups = [
        {"benchmark": "prw", "algo": "pbomac"},
        {"benchmark": "prw", "algo": "mt-td3bc"},
        {"benchmark": "cheetah", "algo": "pbomac"},
    ]
    md = agg.selection_markdown(selection(), groups)
    assert md.startswith("## How settings were chosen")
    assert "`pbomac.lambda_ratio` in {1, 8, 64}" in md and "max" in md and "`meta_test_return`" in md
    assert "7, 8, 9" in md and "the last 3 training tasks, never meta-trained on in the validation runs" in md
    assert "| 8 | -0.50 | 1 | **chosen** |" in md
    assert "| 1 | -1.23 | 1 |  |" in md and "| 64 | n/a | 0 |  |" in md
    assert "not yet chosen" not in md
    untuned = next(line for line in md.splitlines() if "not tuned in this experiment" in line)
    assert "prw / mt-td3bc" in untuned and "cheetah / pbomac" in untuned and "prw / pbomac" not in untuned
    assert "as configured in the benchmark's preset" in untuned


def test_selection_markdown_reports_unfinished_and_missing_selection():
    md = agg.selection_markdown(selection(chosen=None, missing=["val/pbomac/prw/lr=64/seed0"]), [])
    assert "not yet chosen (validation trials unfinished: val/pbomac/prw/lr=64/seed0)" in md
    assert "**chosen**" not in md and "not tuned" not in md
    # old experiments: only the untuned line
    md = agg.selection_markdown(None, [{"benchmark": "prw", "algo": "pbomac"}])
    assert md.startswith("## How settings were chosen")
    assert "prw / pbomac: as configured in the benchmark's preset; not tuned in this experiment." in md
    assert "###" not in md
    assert agg.selection_markdown(None, []) == ""


def test_aggregate_experiment_writes_selection_csv_only_with_a_selection(tmp_path):
    old = tmp_path / "old"
    write_experiment(old, with_selection=False)
    result = agg.aggregate_experiment(old)
    assert "selection.csv" not in result["files"] and not (old / "selection.csv").exists()
    md = (old / "results.md").read_text()
    assert "## How settings were chosen" in md and "###" not in md
    assert "prw / pbomac, prw / mt-td3bc: as configured" in md

    new = tmp_path / "new"
    write_experiment(new, with_selection=True)
    result = agg.aggregate_experiment(new)
    assert result["files"][:3] == ["results.md", "results.csv", "selection.csv"]
    with open(new / "selection.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["benchmark"], r["algo"], r["pbomac.lambda_ratio"], r["seeds"], r["chosen"]) for r in rows] == [
        ("prw", "pbomac", "1", "1", "false"),
        ("prw", "pbomac", "8", "1", "true"),
        ("prw", "pbomac", "64", "0", "false"),
    ]
    assert float(rows[0]["mean"]) == pytest.approx(-1.23) and rows[2]["mean"] == ""
    md = (new / "results.md").read_text()
    assert md.index("| benchmark") < md.index("## How settings were chosen") < md.index("### prw, pbomac")
    assert "**chosen**" in md and "prw / mt-td3bc: as configured" in md and "prw / pbomac:" not in md


def test_the_worst_task_is_each_seeds_lowest_per_task_return_then_averaged(tmp_path):
    write_summary(tmp_path / "s0", 0, test=-4.0, behaviour=-2.0, random=-10.0)
    write_summary(tmp_path / "s1", 1, test=-5.0, behaviour=-2.0, random=-10.0)
    for run, per_task in (("s0", {"10": -2.0, "11": -6.0}), ("s1", {"10": -4.0, "11": -3.0})):
        path = tmp_path / run / "summary.json"
        summary = json.loads(path.read_text())
        summary["meta_test"]["per_task"] = per_task
        path.write_text(json.dumps(summary))
    stats = agg.group_stats([tmp_path / "s0", tmp_path / "s1"])
    assert stats["worst"]["mean"] == pytest.approx(-5.0)  # -6 (task 11) and -4 (task 10), not a task's mean
    assert stats["worst_normalised"]["mean"] == pytest.approx((4 / 8 + 6 / 8) / 2)
    row = agg.table_rows(
        [{"benchmark": "prw", "algo": "pbomac", "vary": {}, "n_seeds": 2, "missing": [], "stats": stats}], []
    )[0]
    md = agg.results_markdown([row], [])
    assert "worst task: return (normalised)" in md and f"| -5.00 ± {T975_1 * 1.0:.2f} (0.62 ± " in md
    # a summary without per-task returns (or with one that is not a number) has no worst task
    write_summary(tmp_path / "s2", 2, test=-4.0, behaviour=-2.0, random=-10.0)
    assert agg._final(Summary.read(tmp_path / "s2" / "summary.json"))["worst"] is None
    path = tmp_path / "s0" / "summary.json"
    summary = json.loads(path.read_text())
    summary["meta_test"]["per_task"] = {"10": -2.0, "11": "lost"}
    path.write_text(json.dumps(summary))
    assert Summary.read(path).meta_test.worst_task is None
