"""Experiments: spec expansion and validation, aggregation across seeds, running through Ray."""

from __future__ import annotations

import copy
import csv
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from pbomac.errors import ConfigError
from pbomac.running import aggregate as agg
from pbomac.running import execution
from pbomac.running import experiment as ex
from tests.conftest import TINY_TRIAL as TINY

REPO = Path(__file__).resolve().parents[1]
PRESET = REPO / "configs" / "point-robot-wind.json"
T975_2 = 4.302652729911275  # Student t quantile 0.975 at 2 degrees of freedom (3 seeds)


def spec(data, **kw) -> dict:
    base = {
        "name": "exp",
        "benchmarks": [{"id": "prw", "config": dict(TINY), "data": str(data)}],
        "algos": ["pbomac"],
        "seeds": [0, 1],
    }
    return {**base, **kw}


# --------------------------------------------------------------------------------------------
# spec expansion


def test_expansion_counts_ids_and_precedence(tmp_path):
    data = tmp_path / "d.npz"
    data.write_bytes(b"")
    s = {  # random_episodes and pbomac.batch_size: fields of the earlier layout, moved on loading
        "name": "grid",
        "base": {"steps_per_call": 50, "eval_every": 100, "random_episodes": 3},
        "benchmarks": [
            {"id": "prw", "config": {"env": "point-robot-wind", "eval_every": 50}, "data": str(data)},
            {"id": "prw-preset", "config": str(PRESET), "data": str(data)},
        ],
        "algos": ["pbomac"],
        "seeds": [0, 1, 2],
        "vary": {"train_task_limit": [2, 5], "pbomac.batch_size": [32, 64]},
        "overrides": {"steps": 500, "steps_per_call": 50},
    }
    trials = ex.expand_spec(s)
    assert len(trials) == 1 * 2 * 2 * 2 * 3
    ids = [t["id"] for t in trials]
    assert len(set(ids)) == len(ids)
    assert ids[0] == "pbomac/prw/tasks=2/batch_size=32/seed0"
    assert ids[-1] == "pbomac/prw-preset/tasks=5/batch_size=64/seed2"
    by_id = {t["id"]: t for t in trials}
    c = by_id["pbomac/prw/tasks=5/batch_size=64/seed1"]["config"]
    assert (c["seed"], c["train_task_limit"], c["td3bc"]["batch_size"]) == (1, 5, 64)
    assert c["data"] == str(data.resolve())
    assert (
        c["steps"] == 500 and c["eval_every"] == 50 and c["meta_test"]["random_episodes"] == 3
    )  # override > bench > base
    p = by_id["pbomac/prw-preset/tasks=2/batch_size=32/seed0"]["config"]
    assert p["td3bc"]["hidden"] == [64, 64] and p["eval_every"] == 1000  # from the preset file
    assert by_id["pbomac/prw/tasks=2/batch_size=32/seed2"]["vary"] == {"train_task_limit": 2, "td3bc.batch_size": 32}
    assert ex.trial_dir("/x", ids[0]) == Path("/x/trials/pbomac/prw/tasks=2/batch_size=32/seed0")


def test_expansion_of_algorithms_and_example_specs(tmp_path):
    trials = ex.expand_spec(spec(PRESET, algos=["pbomac", "mt-td3bc"]))
    assert [t["id"] for t in trials] == [
        "pbomac/prw/seed0",
        "pbomac/prw/seed1",
        "mt-td3bc/prw/seed0",
        "mt-td3bc/prw/seed1",
    ]
    assert [t["config"]["algo"] for t in trials] == ["pbomac", "pbomac", "mt-td3bc", "mt-td3bc"]
    folder = REPO / "configs" / "experiments"
    counts = {}
    for path in sorted(folder.glob("*.json")):
        trials = ex.expand_spec(path, data_fn=lambda env: f"/data/{env}", check_paths=False)
        counts[path.stem] = len(trials)
        own = {b["id"] for b in json.loads(path.read_text())["benchmarks"] if b.get("data") == "own"}
        assert all(
            t["config"]["data"] == ("own" if t["benchmark"] in own else f"/data/{t['config']['env']}") for t in trials
        )
    # figure3-cpu: 60 trials, of which the 24 of the selected pairs (pbomac on 5 benchmarks, pretrain-finetune
    # on 3; Fwd-Back's take Half-Cheetah-Vel's choice) wait for their validation trials
    assert counts == {
        "figure3-point-robot-wind": 18,
        "overfitting-point-robot-wind": 27,
        "figure3-mujoco": 36,
        "overfitting-cheetah-vel": 27,
        "figure3-cpu": 36,
        "overfitting-cheetah-vel-100": 54,
        "fwd-back-adaptation": 0,  # every trial waits for the adaptation budget chosen on Half-Cheetah-Vel
        "pbomac-adaptation": 0,  # ... and for PBOMAC's adaptation lambda and start
        "fwd-back-capacity": 0,  # ... and for the network size chosen on Half-Cheetah-Vel
        "few-shot": 300,  # focal and mt-td3bc: 5 benchmarks x 10 contexts x 3 seeds; the others wait for K = 1's choice
        "default-path": 6,  # pbomac-latent and pretrain-finetune x 3 seeds; pbomac waits for its lambda_ratio
    }
    validation = ex.expand_selection(folder / "figure3-cpu.json", data_fn=lambda env: f"/data/{env}", check_paths=False)
    assert len(validation) == 3 + 6 + 2 + 3 and all(t["config"]["validation_tasks"] == 3 for t in validation)
    fwd_back = ex.expand_selection(folder / "fwd-back-adaptation.json", data_fn=str, check_paths=False)
    assert {(t["config"]["algo"], t["config"]["meta_test"]["adapt_steps"]) for t in fwd_back} == {
        (algo, steps) for algo in ("pbomac", "pretrain-finetune") for steps in (2000, 20000)
    }
    lam = ex.expand_selection(folder / "pbomac-adaptation.json", data_fn=str, check_paths=False)
    assert [(t["config"]["meta_test"]["adapt_lambda_ratio"], t["config"]["meta_test"]["adapt_init"]) for t in lam] == [
        (c, init) for c in (64, 2048, 65536) for init in ("prior", "trained-variance")
    ]
    assert len({execution._training_key(t["config"]) for t in lam}) == 1  # one meta-training for the six
    over = ex.expand_spec(folder / "overfitting-point-robot-wind.json", data_fn=str, check_paths=False)
    assert {t["config"]["train_task_limit"] for t in over} == {2, 5, 10}
    assert over[0]["id"] == "pbomac/point-robot-wind/tasks=2/seed0"


def _edit(s: dict, path: str, value):
    s = copy.deepcopy(s)
    keys = path.split(".")
    target = s
    for k in keys[:-1]:
        target = target[int(k)] if isinstance(target, list) else target[k]
    if value is _DELETE:
        del target[keys[-1]]
    else:
        target[keys[-1]] = value
    return s


_DELETE = object()
BAD_SPECS = [
    ("name", _DELETE, "field name"),
    ("name", "a/b", "field name"),
    ("seeds", "0", "field seeds"),
    ("seeds", [0, 0], "field seeds"),
    ("seeds", [], "field seeds"),
    ("algos", [], "field algos"),
    ("algos", ["pbomac", "no-such-algo"], "field algos"),
    ("benchmarks", [], "field benchmarks"),
    ("benchmarks.0.id", "a b", "field benchmarks[0].id"),
    ("benchmarks.0.config", "/no/such/config.json", "field benchmarks[0].config"),
    ("benchmarks.0.data", "/no/such/data.npz", "field benchmarks[0].data"),
    ("benchmarks.0.nonsense", 1, "field benchmarks[0]"),
    ("seed", 3, "unknown field(s) seed"),
    ("vary", {"no_such_field": [1]}, "field vary.no_such_field"),
    ("vary", {"seed": [1, 2]}, "field vary.seed"),
    ("vary", {"steps": []}, "field vary.steps"),
    ("vary", {"pbomac.nope": [1]}, "field vary.pbomac.nope"),
    ("overrides", {"seed": 1}, "field overrides.seed"),
    ("overrides", {"steps": 75}, "trial pbomac/prw/seed0: steps=75"),
    ("overrides", {"bogus": 1}, "trial pbomac/prw/seed0: unknown config field(s) bogus"),
    ("vary", {"train_task_limit": [11]}, "trial pbomac/prw/tasks=11/seed0: train_task_limit=11"),
]


@pytest.mark.parametrize(
    "path,value,message", BAD_SPECS, ids=[f"{p}={'<deleted>' if v is _DELETE else repr(v)}" for p, v, _ in BAD_SPECS]
)
def test_bad_specs_name_the_field(path, value, message):
    good = spec(PRESET)
    ex.expand_spec(good)  # the unedited spec is valid
    with pytest.raises(ConfigError) as info:
        ex.expand_spec(_edit(good, path, value))
    assert message in str(info.value)


def test_spec_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such experiment spec"):
        ex.expand_spec(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ConfigError, match="invalid JSON"):
        ex.expand_spec(tmp_path / "bad.json")


# --------------------------------------------------------------------------------------------
# aggregation of hand-written run directories

CURVES = {
    0: [(0, 0.0), (50, 1.0), (100, 3.0)],  # seed -> (step, meta-test return) rows
    1: [(0, 1.0), (50, 2.0), (100, 5.0)],
    2: [(0, 2.0), (50, 6.0), (100, 4.0), (150, 9.0)],
}  # step 150: only seed 2, not common
FINAL_TEST, FINAL_GAP = [1.0, 2.0, 4.0], [3.0, 3.0, 6.0]  # per seed


def write_run(run: Path, seed: int, shift: float, with_summary: bool = True):
    run.mkdir(parents=True)
    lines = ["step,critic_loss,meta_test_return,meta_train_return,train_posterior_return"]
    for step, value in CURVES[seed]:
        lines.append(f"{step},,{value + shift},{value + shift + 1},")
        lines.append(f"{step + 25},0.5,,,")  # a training row without evaluation
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    if with_summary:
        test = FINAL_TEST[seed] + shift
        (run / "summary.json").write_text(
            json.dumps(
                {
                    "env": "point-robot-wind",
                    "seed": seed,
                    "steps": 150 if seed == 2 else 100,
                    "algo": "x",
                    "meta_test": {"return_mean": test, "return_std": 0.1},
                    "meta_train": {"return_mean": test + FINAL_GAP[seed], "tasks": [0, 1]},
                    "generalisation_gap": FINAL_GAP[seed],
                    "behaviour": {"return_mean": -1.0 - seed},
                    "random": {"return_mean": -10.0},
                    "bound": {"value": 1.0, "vacuous": False},
                }
            )
        )


@pytest.fixture
def synthetic_experiment(tmp_path):
    exp = tmp_path / "exp"
    s = {
        "name": "exp",
        "benchmarks": [{"id": "prw", "config": {}, "data": ""}],
        "algos": ["pbomac", "mt-td3bc"],
        "seeds": [0, 1, 2],
        "vary": {"train_task_limit": [2, 5]},
    }
    trials = []
    for a, algo in enumerate(s["algos"]):
        for tasks in (2, 5):
            for seed in (0, 1, 2):
                tid = f"{algo}/prw/tasks={tasks}/seed{seed}"
                # (mt-td3bc, 5 tasks) has one finished seed; seeds 1 and 2 stopped before summary.json
                finished = not (algo == "mt-td3bc" and tasks == 5 and seed > 0)
                write_run(ex.trial_dir(exp, tid), seed, shift=10 * a + tasks, with_summary=finished)
                trials.append(
                    {
                        "id": tid,
                        "algo": algo,
                        "benchmark": "prw",
                        "seed": seed,
                        "vary": {"train_task_limit": tasks},
                        "config": {},
                        "dir": f"trials/{tid}",
                        "status": "done" if finished else "failed",
                    }
                )
    (exp / "experiment.json").write_text(json.dumps({"name": "exp", "spec": s, "trials": trials}))
    return exp


def test_mean_ci_hand_computed():
    s = agg.mean_ci([1.0, 2.0, 4.0])
    half = T975_2 * math.sqrt(7 / 3) / math.sqrt(3)
    assert s["mean"] == pytest.approx(7 / 3) and s["ci95"] == pytest.approx(half)
    assert (s["lo"], s["hi"], s["n"]) == (pytest.approx(7 / 3 - half), pytest.approx(7 / 3 + half), 3)
    one = agg.mean_ci([5.0])
    assert (one["mean"], one["ci95"], one["lo"], one["hi"]) == (5.0, 0.0, 5.0, 5.0)
    assert "1 seed" in one["note"]
    assert agg.mean_ci([None])["mean"] is None


def test_aggregation_of_synthetic_runs(synthetic_experiment):
    exp = synthetic_experiment
    result = agg.aggregate_experiment(exp)
    groups = {(g["algo"], g["vary"]["train_task_limit"]): g for g in result["groups"]}
    assert list(groups) == [("pbomac", 2), ("pbomac", 5), ("mt-td3bc", 2), ("mt-td3bc", 5)]
    assert result["finished"] == 10 and len(result["unfinished"]) == 2

    g = groups[("pbomac", 2)]  # shift 2
    curve = g["stats"]["curve"]
    assert curve["step"] == [0, 50, 100] and curve["n"] == 3
    for step_i, values in enumerate(([0, 1, 2], [1, 2, 6], [3, 5, 4])):
        m = sum(values) / 3 + 2
        sd = math.sqrt(sum((v + 2 - m) ** 2 for v in values) / 2)
        assert curve["mean"][step_i] == pytest.approx(m)
        assert curve["ci95"][step_i] == pytest.approx(T975_2 * sd / math.sqrt(3))
    assert g["stats"]["train_curve"]["mean"] == pytest.approx([m + 1 for m in curve["mean"]])
    assert g["stats"]["meta_test"]["mean"] == pytest.approx(7 / 3 + 2)
    assert g["stats"]["meta_test"]["ci95"] == pytest.approx(T975_2 * math.sqrt(7 / 3) / math.sqrt(3))
    assert g["stats"]["gap"]["mean"] == pytest.approx(4.0)
    assert g["stats"]["gap"]["ci95"] == pytest.approx(T975_2 * math.sqrt(3) / math.sqrt(3))
    assert g["stats"]["meta_train"]["mean"] == pytest.approx(7 / 3 + 2 + 4)
    assert g["stats"]["behaviour"]["mean"] == pytest.approx(-2.0)
    assert g["stats"]["final_step"] == 100

    lone = groups[("mt-td3bc", 5)]  # shift 15, seed 0 only
    assert lone["n_seeds"] == 1 and len(lone["missing"]) == 2
    assert lone["stats"]["meta_test"] == {
        "mean": 16.0,
        "ci95": 0.0,
        "lo": 16.0,
        "hi": 16.0,
        "n": 1,
        "note": agg.ONE_SEED_NOTE,
    }
    assert lone["stats"]["curve"]["mean"] == [15.0, 16.0, 18.0]

    with open(exp / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["algo"], r["train_task_limit"], r["train_tasks"], r["n_seeds"]) for r in rows] == [
        ("pbomac", "2", "2", "3"),
        ("pbomac", "5", "5", "3"),
        ("mt-td3bc", "2", "2", "3"),
        ("mt-td3bc", "5", "5", "1"),
    ]
    assert float(rows[0]["meta_test_mean"]) == pytest.approx(7 / 3 + 2)
    assert float(rows[0]["gap_ci95"]) == pytest.approx(T975_2)
    assert rows[3]["n_missing"] == "2" and rows[3]["note"] == agg.ONE_SEED_NOTE
    md = (exp / "results.md").read_text()
    assert f"| prw | pbomac | 2 | 3 | {7 / 3 + 2:.2f} ± {T975_2 * math.sqrt(7 / 9):.2f} |" in md
    assert "| prw | mt-td3bc | 5 | 1 (2 unfinished) | 16.00 (1 seed) |" in md
    assert set(result["files"]) == {"results.md", "results.csv", "curves.png", "overfitting.png"}
    for name in ("curves.png", "overfitting.png"):
        assert (exp / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_aggregation_without_vary_has_no_overfitting_figure(synthetic_experiment):
    exp = synthetic_experiment
    doc = json.loads((exp / "experiment.json").read_text())
    doc["spec"].pop("vary")
    doc["trials"] = [dict(t, vary={}) for t in doc["trials"] if "tasks=2" in t["id"]]
    (exp / "experiment.json").write_text(json.dumps(doc))
    result = agg.aggregate_experiment(exp)
    assert result["files"] == ["results.md", "results.csv", "curves.png"]
    assert [(r["algo"], r["n_seeds"]) for r in result["rows"]] == [("pbomac", 3), ("mt-td3bc", 3)]
    assert "train_tasks" not in result["rows"][0]


# --------------------------------------------------------------------------------------------
# running: in-process, and through Ray


def fake_trial(config: dict, out: str) -> dict:
    """Writes a finished run directory at once (no training)."""
    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config))
    (run / "metrics.csv").write_text(f"step,meta_test_return\n0,0\n50,{config['seed']}\n")
    summary = {
        "env": config["env"],
        "seed": config["seed"],
        "steps": 50,
        "meta_test": {"return_mean": float(config["seed"])},
        "behaviour": {"return_mean": 1.0},
        "random": {"return_mean": -1.0},
    }
    (run / "summary.json").write_text(json.dumps(summary))
    return summary


def failing_trial(config: dict, out: str) -> dict:
    """fake_trial, except that seed 1 fails."""
    if config["seed"] == 1:
        raise RuntimeError(f"trial with seed {config['seed']} fails on purpose")
    return fake_trial(config, out)


def test_in_process_run_skips_finished_and_checks_configs(tmp_path):
    calls = []

    def counting(config, out):
        calls.append(config["seed"])
        return fake_trial(config, out)

    s = spec(PRESET, seeds=[0, 1, 2])
    records = ex.run_experiment(s, tmp_path, trial_fn=counting, ray_mode=False, progress=False)
    assert sorted(calls) == [0, 1, 2] and [r["status"] for r in records] == ["done"] * 3
    assert ex.failed(records) == []
    records = ex.run_experiment(s, tmp_path, trial_fn=counting, ray_mode=False, progress=False)
    assert len(calls) == 3 and [r["status"] for r in records] == ["skipped"] * 3
    # one more seed: only that one runs
    records = ex.run_experiment(
        {**s, "seeds": [0, 1, 2, 3]}, tmp_path, trial_fn=counting, ray_mode=False, progress=False
    )
    assert calls[3:] == [3] and [r["status"] for r in records] == ["skipped"] * 3 + ["done"]
    # a finished trial whose config differs from the spec's is an error, not a cached result
    changed = _edit(s, "benchmarks.0.config.meta_test.random_episodes", 7)
    records = ex.run_experiment(changed, tmp_path, trial_fn=counting, ray_mode=False, progress=False)
    assert len(calls) == 4 and all(
        r["status"] == "failed" and "meta_test.random_episodes" in r["error"] for r in records
    )
    doc = json.loads((tmp_path / "exp" / "experiment.json").read_text())
    assert [t["status"] for t in doc["trials"]] == ["failed"] * 3


@pytest.fixture
def ray_session(one_ray_at_a_time):
    """A local Ray (2 CPUs) whose workers share the tests' JAX compilation cache."""
    import jax

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache))
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


def test_failing_trial_is_recorded_and_others_finish(tmp_path, one_ray_at_a_time):
    """run_experiment starts its own local Ray here (and shuts it down)."""
    import ray

    assert not ray.is_initialized()
    s = spec(PRESET, seeds=[0, 1, 2])
    # failing_trial lives in this test module, which Ray workers cannot import: ship it by value
    ray.cloudpickle.register_pickle_by_value(__import__(failing_trial.__module__))
    records = ex.run_experiment(s, tmp_path, num_cpus=2, trial_fn=failing_trial, progress=False)
    assert not ray.is_initialized()
    status = {r["id"]: r["status"] for r in records}
    assert status == {"pbomac/prw/seed0": "done", "pbomac/prw/seed1": "failed", "pbomac/prw/seed2": "done"}
    bad = ex.failed(records)
    assert [r["id"] for r in bad] == ["pbomac/prw/seed1"] and "fails on purpose" in bad[0]["error"]
    exp = tmp_path / "exp"
    doc = json.loads((exp / "experiment.json").read_text())
    assert [t["status"] for t in doc["trials"]] == ["done", "failed", "done"]
    assert doc["counts"] == {"done": 2, "failed": 1}
    assert "fails on purpose" in (exp / "trials/pbomac/prw/seed1" / ex.LOG_FILE).read_text()
    assert not (exp / "trials/pbomac/prw/seed1/summary.json").exists()
    rows = list(csv.DictReader(open(exp / "results.csv")))
    assert [(r["n_seeds"], r["n_missing"]) for r in rows] == [("2", "1")]
    assert float(rows[0]["meta_test_mean"]) == pytest.approx(1.0)  # seeds 0 and 2


def test_tiny_experiment_through_ray(tmp_path, ray_session, scripted_data_path):
    s = spec(scripted_data_path, name="tiny")
    records = ex.run_experiment(s, tmp_path, num_cpus=2, progress=False)
    exp = tmp_path / "tiny"
    assert [(r["id"], r["status"]) for r in records] == [("pbomac/prw/seed0", "done"), ("pbomac/prw/seed1", "done")]
    runs = [exp / "trials" / "pbomac" / "prw" / f"seed{k}" for k in (0, 1)]
    for k, run in enumerate(runs):
        summary = json.loads((run / "summary.json").read_text())
        assert summary["seed"] == k and summary["steps"] == 50
        assert json.loads((run / "config.json").read_text())["data"] == str(Path(scripted_data_path).resolve())
        assert "finished: meta-test return" in (run / ex.LOG_FILE).read_text()
    doc = json.loads((exp / "experiment.json").read_text())
    assert [t["status"] for t in doc["trials"]] == ["done", "done"]
    rows = list(csv.DictReader(open(exp / "results.csv")))
    assert len(rows) == 1 and rows[0]["n_seeds"] == "2" and rows[0]["final_step"] == "50"
    assert (exp / "curves.png").is_file()

    mtimes = [(run / "summary.json").stat().st_mtime_ns for run in runs]

    def must_not_run(config, out):
        raise AssertionError("a finished trial was submitted again")

    again = ex.run_experiment(s, tmp_path, trial_fn=must_not_run, progress=False)
    assert [r["status"] for r in again] == ["skipped", "skipped"]
    assert [(run / "summary.json").stat().st_mtime_ns for run in runs] == mtimes
    doc = json.loads((exp / "experiment.json").read_text())
    assert [t["status"] for t in doc["trials"]] == ["skipped", "skipped"]


def test_a_meta_test_grid_meta_trains_once(tmp_path, scripted_data_path):
    """Trials differing in ``meta_test`` only share one meta-training: the second meta-tests the
    first's final state, and ends exactly as the same trial trained from scratch."""
    s = spec(scripted_data_path, name="grid", seeds=[0], vary={"meta_test.adapt_steps": [4, 12]})
    records = ex.run_experiment(s, tmp_path, ray_mode=False, progress=False)
    assert [r["status"] for r in records] == ["done", "done"], [r["error"] for r in records]
    first, second = (tmp_path / "grid/trials/pbomac/prw" / f"adapt_steps={k}/seed0" for k in (4, 12))
    assert "training" in (first / ex.LOG_FILE).read_text()
    assert f"on the meta-training of {first}" in (second / ex.LOG_FILE).read_text()
    shared = json.loads((second / "summary.json").read_text())
    assert shared["meta_trained_by"] == str(first) and shared["meta_test"]["adapt_steps"] == 12

    alone = spec(scripted_data_path, name="alone", seeds=[0], overrides={"meta_test": {"adapt_steps": 12}})
    assert [r["status"] for r in ex.run_experiment(alone, tmp_path, ray_mode=False, progress=False)] == ["done"]
    scratch = json.loads((tmp_path / "alone/trials/pbomac/prw/seed0/summary.json").read_text())
    assert shared["meta_test"] == scratch["meta_test"] and shared["random"] == scratch["random"]
    assert [b["value"] for b in shared["bound"]["per_task"]] == [b["value"] for b in scratch["bound"]["per_task"]]
    assert shared["meta_test"] != json.loads((first / "summary.json").read_text())["meta_test"]
    rows = list(csv.DictReader(open(second / "metrics.csv")))
    assert rows[-1]["meta_test_return"] and not rows[0]["meta_test_return"] and rows[0]["step"] == "0"


def test_aggregate_only_rebuilds_the_records_from_the_trial_folders(tmp_path, scripted_data_path):
    """``--aggregate-only`` does not trust experiment.json, which a run of part of the spec may have
    written last: it finds every finished trial of the spec, and runs none."""
    from pbomac import cli

    s = spec(scripted_data_path, name="agg", seeds=[0, 1])
    ex.run_experiment(s, tmp_path, trial_fn=fake_trial, ray_mode=False, progress=False)
    ex.run_experiment({**s, "seeds": [0]}, tmp_path, trial_fn=fake_trial, ray_mode=False, progress=False)
    exp = tmp_path / "agg"
    assert [t["id"] for t in json.loads((exp / "experiment.json").read_text())["trials"]] == ["pbomac/prw/seed0"]
    (tmp_path / "agg.json").write_text(json.dumps({**s, "seeds": [0, 1, 2]}))
    assert cli.main(["experiment", str(tmp_path / "agg.json"), "--out", str(tmp_path), "--aggregate-only"]) == 0
    doc = json.loads((exp / "experiment.json").read_text())
    assert [(t["id"], t["status"]) for t in doc["trials"]] == [
        ("pbomac/prw/seed0", "skipped"),
        ("pbomac/prw/seed1", "skipped"),
        ("pbomac/prw/seed2", "pending"),
    ]
    assert not (exp / "trials/pbomac/prw/seed2").exists()
    rows = list(csv.DictReader(open(exp / "results.csv")))
    assert [(r["n_seeds"], r["n_missing"]) for r in rows] == [("2", "1")]


@pytest.mark.slow  # a second Ray run (the fast suite has one); the in-process grid test is fast
def test_a_meta_test_grid_through_ray(tmp_path, ray_session, scripted_data_path):
    s = spec(scripted_data_path, name="raygrid", seeds=[0], vary={"meta_test.adapt_steps": [4, 8]})
    records = ex.run_experiment(s, tmp_path, num_cpus=2, progress=False)
    assert [r["status"] for r in records] == ["done", "done"], [r["error"] for r in records]
    trials = tmp_path / "raygrid/trials/pbomac/prw"
    shared = json.loads((trials / "adapt_steps=8/seed0/summary.json").read_text())
    assert shared["meta_trained_by"] == str(trials / "adapt_steps=4/seed0")


def test_every_algorithm_runs_through_the_runner(tmp_path, scripted_data_path):
    """All registered algorithms, one seed each, a tiny budget, in-process: every trial finishes
    with a summary of its own algorithm and the table has one row per algorithm."""
    from pbomac.algos.registry import ALGORITHMS

    s = spec(
        scripted_data_path,
        name="all",
        algos=list(ALGORITHMS),
        seeds=[0],
        overrides={"focal": {"latent_dim": 4, "encoder_hidden": [16, 16], "context_size": 16}},
    )
    records = ex.run_experiment(s, tmp_path, ray_mode=False, progress=False)
    assert [r["status"] for r in records] == ["done"] * len(ALGORITHMS), [r["error"] for r in records]
    for algo in ALGORITHMS:
        summary = json.loads((tmp_path / "all" / "trials" / algo / "prw" / "seed0" / "summary.json").read_text())
        assert summary["algo"] == algo and np.isfinite(summary["meta_test"]["return_mean"])
        assert ("bound" in summary) == algo.startswith("pbomac")
    rows = list(csv.DictReader(open(tmp_path / "all" / "results.csv")))
    assert sorted(r["algo"] for r in rows) == sorted(ALGORITHMS)


def test_empty_data_means_the_default_dataset(tmp_path, monkeypatch, scripted_data_path):
    """``"data": ""``: the cached expert data, else the authors' folder, else a clear error
    (never an implicit hour-long MuJoCo collection)."""
    monkeypatch.setenv("PBOMAC_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("PBOMAC_OFFICIAL_DATA", raising=False)
    s = spec("", benchmarks=[{"id": "cd", "config": {**TINY, "env": "cheetah-dir"}, "data": ""}])
    with pytest.raises(ConfigError, match=r"benchmarks\[0\]\.data.*pbomac collect --env cheetah-dir"):
        ex.expand_spec(s)
    official = tmp_path / "official" / "cheetah_dir_new_norm"
    official.mkdir(parents=True)
    monkeypatch.setenv("PBOMAC_OFFICIAL_DATA", str(official.parent))
    assert {t["config"]["data"] for t in ex.expand_spec(s)} == {str(official)}
    cached = tmp_path / "cache" / "data" / "cheetah-dir"
    cached.mkdir(parents=True)
    (cached / "dataset.npz").write_bytes(Path(scripted_data_path).read_bytes())
    assert {t["config"]["data"] for t in ex.expand_spec(s)} == {str(cached)}


def test_own_data_is_the_cached_collection_and_never_collected(tmp_path, monkeypatch, scripted_data_path):
    """``"data": "own"`` (the ``-own`` presets): our collected data in the cache, whatever else is
    there; missing, a clear error naming the collect command (in a spec, a train config, a Setup)."""
    from pbomac.presets import config_path
    from pbomac.running.config import config_from_json, load_config_file
    from pbomac.running.setup import dataset_path

    monkeypatch.setenv("PBOMAC_CACHE", str(tmp_path / "cache"))
    official = tmp_path / "official" / "cheetah_dir_new_norm"
    official.mkdir(parents=True)
    monkeypatch.setenv("PBOMAC_OFFICIAL_DATA", str(official.parent))  # not taken for "own"
    s = spec("", benchmarks=[{"id": "cd", "config": {**TINY, "env": "cheetah-dir"}, "data": "own"}])
    cached = tmp_path / "cache" / "data" / "cheetah-dir"
    expect = rf"benchmarks\[0\]\.data.*no cheetah-dir data of our own.*pbomac collect --env cheetah-dir --out {cached}"
    with pytest.raises(ConfigError, match=expect):
        ex.expand_spec(s)
    preset = config_from_json(load_config_file(config_path("cheetah-dir-own")))
    assert preset.data == "own" and preset.env == "cheetah-dir"
    with pytest.raises(ConfigError, match="pbomac collect --env cheetah-dir"):
        dataset_path(preset)
    cached.mkdir(parents=True)
    (cached / "dataset.npz").write_bytes(Path(scripted_data_path).read_bytes())
    assert {t["config"]["data"] for t in ex.expand_spec(s)} == {"own"}  # resolved on each worker
    assert dataset_path(preset) == str(cached)
