"""The typed records of an experiment (spec, benchmarks, select blocks, trials): strict loading,
one-line errors, and JSON identical to the dict form ``experiment.json`` always held (no training)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pbomac.errors import ConfigError, RunDirError
from pbomac.running import aggregate as agg
from pbomac.running import experiment as ex
from pbomac.running.records import Returns, Summary, TrialRecord, TrialStatus, UnchosenPair
from pbomac.running.scores import METRICS

REPO = Path(__file__).resolve().parents[1]
PRESET = str(REPO / "configs" / "point-robot-wind.json")


def record_json(**kw) -> dict:
    out = {
        "id": "pbomac/prw/seed0",
        "algo": "pbomac",
        "benchmark": "prw",
        "seed": 0,
        "vary": {"train_task_limit": 2},
        "config": {"algo": "pbomac", "seed": 0},
        "dir": "trials/pbomac/prw/seed0",
        "status": "skipped",
        "error": None,
        "seconds": None,
    }
    return {**out, **kw}


def test_trial_records_round_trip_to_identical_json():
    done = record_json(status="done", seconds=1.5, meta_test_return=-3.25)
    selected = record_json(selected={"pbomac.lambda_ratio": 8})
    selected = {k: selected[k] for k in ("id", "algo", "benchmark", "seed", "vary", "config", "selected")} | {
        k: selected[k] for k in ("dir", "status", "error", "seconds")
    }
    failed = record_json(status="failed", error="RuntimeError: on purpose", seconds=0)
    for data in (record_json(), done, selected, failed):
        rec = TrialRecord.from_json(data)
        assert json.dumps(rec.to_json()) == json.dumps(data)  # same keys, same order, same values
        assert TrialRecord.from_json(json.loads(json.dumps(rec.to_json()))) == rec
    rec = TrialRecord.from_json(done)
    assert rec.status is TrialStatus.DONE and rec.status == "done" and rec["status"] == "done"
    assert rec.seconds == 1.5 and rec.meta_test_return == -3.25
    assert "selected" not in rec and "selected" in TrialRecord.from_json(selected)
    assert TrialRecord.from_json(failed).seconds == 0  # an integer number of seconds is a number too


def test_meta_test_return_is_written_for_a_trial_done_in_this_call_only():
    rec = TrialRecord.from_json(record_json(status="done", meta_test_return=None))
    assert rec.to_json()["meta_test_return"] is None
    assert "meta_test_return" not in TrialRecord.from_json(record_json(status="failed", error="x")).to_json()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"status": "finished"}, "unknown trial status 'finished'; known: pending, done, skipped, failed, interrupted"),
        ({"status": 3}, "unknown trial status 3"),
        ({"colour": "red"}, "unknown config field(s) colour"),
        ({"seed": "zero"}, "seed: expected an integer"),
        ({"seconds": "long"}, "seconds: expected float or null"),
        ({"error": 7}, "error: expected str or null"),
        ({"selected": [1]}, "selected: expected dict or null"),
        ({"vary": None}, "vary: expected an object"),
        ({"seconds": True}, "seconds: expected float or null, got True"),
        ({"status": None}, "status: unknown trial status None"),
    ],
)
def test_a_bad_trial_record_is_a_one_line_error(change, message):
    with pytest.raises(RunDirError) as info:
        TrialRecord.from_json(record_json(**change), "trials[3]", RunDirError)
    text = str(info.value)
    assert message in text and "trials[3]" in text and "\n" not in text


def test_a_trial_record_without_its_folder_is_refused():
    data = record_json()
    del data["dir"]
    with pytest.raises(ConfigError, match="dir") as info:
        TrialRecord.from_json(data)
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="expected a JSON object"):
        TrialRecord.from_json(["not", "a", "record"])


def test_the_spec_is_typed_with_its_defaults():
    raw = {
        "name": "typed",
        "benchmarks": [{"id": "prw", "config": PRESET, "data": "/d"}, {"id": "cd", "config": {"env": "cheetah-dir"}}],
        "algos": ["pbomac", "mt-td3bc"],
        "seeds": [0, 1],
        "vary": {"pbomac.batch_size": [32, 64]},  # a field of the earlier layout: varies td3bc.batch_size
        "select": {"vary": {"pbomac.lambda_ratio": [1, 8]}, "validation_tasks": 3, "apply_to": ["cd"]},
        "_note": "keys with a leading underscore are ignored",
    }
    spec = ex.validate_spec(raw)
    assert isinstance(spec, ex.ExperimentSpec) and ex.validate_spec(spec) is spec
    assert (spec.name, spec.algos, spec.seeds, spec.description, spec.path) == (
        "typed",
        ("pbomac", "mt-td3bc"),
        (0, 1),
        "",
        "",
    )
    assert spec.vary == {"td3bc.batch_size": [32, 64]} and spec.base == {} and spec.overrides == {}
    assert [type(b) for b in spec.benchmarks] == [ex.Benchmark, ex.Benchmark]
    assert spec.benchmarks[1] == ex.Benchmark("cd", {"env": "cheetah-dir"})
    (block,) = spec.select
    assert block == ex.SelectBlock(
        vary={"pbomac.lambda_ratio": [1, 8]},
        validation_tasks=3,
        metric="meta_test_return",
        seeds=(0,),
        algos=("pbomac", "mt-td3bc"),
        benchmarks=("prw",),
        apply_to=("cd",),
    )
    assert raw["select"] == {"vary": {"pbomac.lambda_ratio": [1, 8]}, "validation_tasks": 3, "apply_to": ["cd"]}
    # a bare benchmark has no config (the default one), and the dict view says so
    bare = ex.validate_spec({**raw, "benchmarks": [{"id": "prw"}], "select": None, "vary": None})
    assert bare.benchmarks[0].config is None and bare.benchmarks[0].get("config") is None and bare.select == ()
    file_spec = ex.experiment_spec("figure3-point-robot-wind")
    assert file_spec.path.endswith("figure3-point-robot-wind.json") and file_spec.benchmark_ids == ["point-robot-wind"]


@pytest.mark.parametrize(
    "change, message",
    [
        ({"colour": "red"}, "experiment spec: unknown field(s) colour; known: name, description, base"),
        ({"benchmarks": [{"id": "prw", "colour": 1}]}, "experiment spec field benchmarks[0]: unknown key(s) colour"),
        ({"select": {"vary": {"seed": [1]}, "validation_tasks": 1}}, "'seed' cannot be varied"),
        ({"select": {"vary": {"steps": [1]}, "validation_tasks": 1, "when": 1}}, "select: unknown key(s) when"),
        ({"seeds": [0, "1"]}, "experiment spec field seeds: expected a non-empty list of integers"),
    ],
)
def test_a_bad_spec_is_a_one_line_error(change, message):
    raw = {"name": "bad", "benchmarks": [{"id": "prw", "config": PRESET}], "algos": ["pbomac"], "seeds": [0]}
    with pytest.raises(ConfigError) as info:
        ex.validate_spec({**raw, **change})
    assert message in str(info.value) and "\n" not in str(info.value)


def test_the_typed_spec_reads_its_records_strictly():
    """The spec's records load through the configs' strict loader (validate_spec checks first and
    keeps its own messages; this is the loader behind it): paths name the record in its list."""
    from pbomac.running.spec import _typed_spec

    raw = {"name": "t", "algos": ["pbomac"], "seeds": [0], "benchmarks": [{"id": "prw"}]}
    assert _typed_spec(raw).benchmarks == (ex.Benchmark("prw"),)
    for change, message in (
        (
            {"benchmarks": [{"id": "prw"}, {"id": "cd", "config": 3}]},
            "benchmarks[1].config: expected dict or str or null",
        ),
        ({"benchmarks": [{"config": "x"}]}, "missing config field(s) benchmarks[0].id"),
        ({"select": [{"vary": {}, "validation_tasks": "3"}]}, "missing config field(s) select[0].metric"),
        ({"seeds": [0, "1"]}, "config field seeds[1]: expected an integer, got '1'"),
        ({"base": 3}, "config field base: expected dict or str, got 3"),
    ):
        with pytest.raises(ConfigError) as info:
            _typed_spec({**raw, **change})
        text = str(info.value)
        assert text.startswith("experiment spec: ") and message in text and "\n" not in text, text


def test_expanded_trials_are_typed_and_serialise_as_before(tmp_path):
    raw = {
        "name": "e",
        "benchmarks": [{"id": "prw", "config": PRESET, "data": str(tmp_path)}],
        "algos": ["pbomac"],
        "seeds": [0],
        "vary": {"train_task_limit": [2, 5]},
    }
    trials = ex.expand_spec(raw)
    assert [type(t) for t in trials] == [ex.Trial, ex.Trial]
    assert [list(t.to_json()) for t in trials] == [["id", "algo", "benchmark", "seed", "vary", "config"]] * 2
    assert trials[1].vary == {"train_task_limit": 5} and trials[1].config["train_task_limit"] == 5
    assert trials[0]["id"] == trials[0].id == "pbomac/prw/tasks=2/seed0"


def synthetic(config: dict, out: str) -> dict:
    summary = {
        "seed": config["seed"],
        "meta_test": {"return_mean": float(config["train_task_limit"])},
        "behaviour": {"return_mean": 10.0},
        "random": {"return_mean": 0.0},
    }
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "config.json").write_text(json.dumps(config))
    (Path(out) / "summary.json").write_text(json.dumps(summary))
    if config["seed"] == 1:
        raise RuntimeError("fails on purpose")
    return summary


def test_experiment_json_records_read_back_as_written(tmp_path):
    raw = {
        "name": "rt",
        "benchmarks": [{"id": "prw", "config": PRESET, "data": str(tmp_path)}],
        "algos": ["pbomac"],
        "seeds": [0, 1],
        "vary": {"train_task_limit": [2, 5]},
    }
    records = ex.run_experiment(raw, tmp_path / "out", trial_fn=synthetic, ray_mode=False, progress=False)
    assert [r.status for r in records] == [TrialStatus.DONE, TrialStatus.FAILED] * 2
    assert [r.id for r in ex.failed(records)] == ["pbomac/prw/tasks=2/seed1", "pbomac/prw/tasks=5/seed1"]
    doc = json.loads((tmp_path / "out" / "rt" / "experiment.json").read_text())
    assert doc["spec"] == raw and doc["counts"] == {"done": 2, "failed": 2}
    assert [TrialRecord.from_json(t).to_json() for t in doc["trials"]] == doc["trials"]
    assert [r.to_json() for r in records] == doc["trials"]
    assert doc["trials"][0]["meta_test_return"] == 2.0 and "meta_test_return" not in doc["trials"][1]
    again = ex.run_experiment(raw, tmp_path / "out", trial_fn=synthetic, ray_mode=False, progress=False)
    assert [r.status for r in again] == [TrialStatus.SKIPPED] * 4  # a failed trial left its summary.json


def test_an_unchosen_pair_is_a_failed_record():
    pair = UnchosenPair("pbomac", "prw")
    assert (pair.id, pair.status, pair["error"]) == ("pbomac/prw", TrialStatus.FAILED, pair.error)
    assert ex.failed([pair]) == [pair]


def test_aggregation_refuses_a_damaged_record_in_one_line(tmp_path):
    exp = tmp_path / "exp"
    exp.mkdir()
    doc = {"name": "exp", "spec": {}, "trials": [record_json(status="finished")]}
    (exp / "experiment.json").write_text(json.dumps(doc))
    with pytest.raises(RunDirError) as info:
        agg.aggregate_experiment(exp)
    assert "trials[0]" in str(info.value) and "unknown trial status 'finished'" in str(info.value)
    assert "\n" not in str(info.value)


def test_a_summary_is_read_for_the_fields_experiments_use():
    data = {
        "env": "point-robot-wind",
        "seed": 2,
        "steps": 100,
        "algo": "pbomac",  # the file holds more than the experiment reads: left alone
        "meta_test": {"return_mean": -4.0, "return_std": 0.1, "tasks": [40, 41]},
        "meta_train": {"return_mean": -3},
        "behaviour": {"return_mean": -2.0},
        "random": {"return_mean": -10.0},
        "bound": {"paper": {"value": 3.0}, "per_task": [{"task": 40, "value": 0.25}, {"task": 41, "value": 0.5}]},
    }
    s = Summary.from_json(data)
    assert (s.env, s.seed, s.steps, s.generalisation_gap) == ("point-robot-wind", 2, 100, None)
    assert s.meta_test == Returns(-4.0, (40, 41)) and s.meta_train == Returns(-3, None)
    assert s.per_task_bounds == (0.25, 0.5)
    assert METRICS["per_task_bound"][1](s) == 0.5 and METRICS["meta_test_return"][1](s) == -4.0
    assert METRICS["normalised_return"][1](s) == pytest.approx(0.75)
    assert agg._final(s)["gap"] == 1.0  # meta-train - meta-test when the summary has no gap
    empty = Summary.from_json({"bound": None})  # a learner without a certificate
    assert empty.meta_test == Returns() and empty.per_task_bounds == () and METRICS["per_task_bound"][1](empty) is None


@pytest.mark.parametrize(
    "change, message",
    [
        ({"meta_test": {"return_mean": "high"}}, "meta_test.return_mean: expected float or null"),
        ({"meta_test": [1]}, "meta_test: expected an object"),
        ({"seed": 1.5}, "seed: expected int or null"),
        ({"bound": {"per_task": [{"value": "x"}]}}, "bound.per_task[0].value: expected float or null"),
        ({"meta_train": {"tasks": 3}}, "meta_train.tasks: expected a list"),
        ({"random": {"return_mean": True}}, "random.return_mean: expected float or null, got True"),
        ({"bound": 3}, "config field bound: expected an object, got 3"),
        ({"bound": {"per_task": [1]}}, "config field bound.per_task[0]: expected an object, got 1"),
    ],
)
def test_a_damaged_summary_is_a_one_line_run_dir_error(tmp_path, change, message):
    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"meta_test": {"return_mean": 1.0}, **change}))
    with pytest.raises(RunDirError) as info:
        Summary.read(path)
    assert message in str(info.value) and str(path) in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(RunDirError, match="no such run summary"):
        Summary.read(tmp_path / "missing.json")
