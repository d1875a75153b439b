"""Inputs past the edges of what a run can mean get one-line errors (issue 32): an unbounded step
count, seeds wider than 31 bits, duplicate keys and runaway nesting in JSON files, a symlink loop
as the data path, a malformed device count, and certify's window. All in-process and cheap."""

from __future__ import annotations

import json

import pytest

from pbomac import cli
from pbomac.algos.checks import MAX_SEED
from pbomac.data import resolve_data_ref
from pbomac.errors import ConfigError, DatasetError
from pbomac.running import experiment as ex
from pbomac.running.config import MAX_STEPS, TrainConfig, load_config_file
from pbomac.sharding import ENV_VAR, requested_cpu_devices


def _one_line_error(capsys, argv: list[str], needle: str) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and needle in err, err


def test_step_count_and_seed_have_upper_bounds():
    with pytest.raises(ConfigError, match=f"steps must be <= {MAX_STEPS}"):
        TrainConfig(steps=10**15)
    with pytest.raises(ConfigError, match=f"seed must be <= {MAX_SEED}"):
        TrainConfig(seed=2**64 + 1)
    TrainConfig(steps=MAX_STEPS, seed=MAX_SEED)  # the largest allowed are accepted


def test_cli_bounds_are_one_line(capsys, tmp_path):
    out = str(tmp_path / "x")
    _one_line_error(capsys, ["train", "--steps", str(10**15), "--out", out], "steps must be <=")
    _one_line_error(capsys, ["train", "--seed", str(2**64 + 1), "--out", out], "seed must be <=")
    collect = ["collect", "--env", "point-robot-wind", "--out", out, "--seed", str(2**64)]
    _one_line_error(capsys, collect, "--seed must be in [0, ")
    _one_line_error(capsys, ["certify", str(tmp_path), "--window", "-3"], "dgod_window must be >= -1")
    assert not (tmp_path / "x").exists()  # refused before any folder was made


def test_json_files_refuse_duplicate_keys_and_runaway_nesting(tmp_path):
    dup = tmp_path / "dup.json"
    dup.write_text('{"steps": 10, "td3bc": {"batch_size": 8, "batch_size": 16}}')
    with pytest.raises(ConfigError, match="'batch_size' is given twice"):
        load_config_file(dup)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_config_file(deep)
    spec = tmp_path / "spec.json"
    spec.write_text('{"name": "a", "name": "b"}')
    with pytest.raises(ConfigError, match="given twice"):
        ex.load_spec(spec)


def test_experiment_seeds_are_31_bit(tmp_path):
    s = {
        "name": "e",
        "benchmarks": [{"id": "prw", "config": {"env": "point-robot-wind"}}],
        "algos": ["pbomac"],
        "seeds": [2**40],
    }
    with pytest.raises(ConfigError, match="seeds"):
        ex.validate_spec(s)


def test_a_symlink_loop_as_data_is_a_dataset_error(tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    with pytest.raises(DatasetError, match="cannot resolve"):
        resolve_data_ref(str(loop))
    bench = {"id": "prw", "config": {"env": "point-robot-wind"}, "data": str(loop)}
    with pytest.raises(ConfigError, match="cannot resolve"):
        ex.expand_spec({"name": "e", "benchmarks": [bench], "algos": ["pbomac"], "seeds": [0]})


@pytest.mark.parametrize("value", ["0", "abc", "-2", "99999", "1.5"])
def test_a_malformed_device_count_is_refused(monkeypatch, value):
    monkeypatch.setenv(ENV_VAR, value)
    with pytest.raises(ConfigError, match=ENV_VAR):
        requested_cpu_devices()


def test_a_device_count_is_read(monkeypatch):
    monkeypatch.setenv(ENV_VAR, " 16 ")
    assert requested_cpu_devices() == 16
    monkeypatch.delenv(ENV_VAR)
    assert requested_cpu_devices() >= 1


def test_json_reader_still_reads_plain_objects(tmp_path):
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps({"a": {"b": [1, {"c": 2}]}, "d": 3}))
    assert load_config_file(ok) == {"a": {"b": [1, {"c": 2}]}, "d": 3}


def test_a_refused_run_leaves_no_empty_out_folder(capsys, tmp_path):
    out = tmp_path / "new" / "run"
    missing = str(tmp_path / "no-such-data.npz")
    _one_line_error(capsys, ["train", "--data", missing, "--out", str(out), "--steps", "10"], "no-such-data")
    assert not out.exists() and not out.parent.exists()  # the folders it made, taken back
    kept = tmp_path / "kept"
    (kept / "run").mkdir(parents=True)
    _one_line_error(capsys, ["train", "--data", missing, "--out", str(kept / "run"), "--steps", "10"], "no-such-data")
    assert (kept / "run").is_dir()  # a folder the user made stays


def test_a_failed_write_names_its_file_and_the_lock_does_not_hide_it(tmp_path, monkeypatch):
    import errno
    import os

    from pbomac.io import write_json
    from pbomac.running.train import LOCK_FILE, run_lock

    def too_large(*args, **kwargs):
        raise OSError(errno.EFBIG, os.strerror(errno.EFBIG))

    target = tmp_path / "summary.json"
    monkeypatch.setattr(type(target), "write_text", too_large)
    with pytest.raises(OSError, match=r"File too large \(writing .*summary\.json\)"):
        write_json(target, {"a": 1})
    monkeypatch.undo()
    # the run's folder turns read-only mid-run: the error is the write's, not the lock's
    run = tmp_path / "run"
    run.mkdir()
    monkeypatch.setattr(type(run), "unlink", lambda *a, **k: (_ for _ in ()).throw(PermissionError(13, "denied")))
    with pytest.raises(OSError, match="checkpoint"):
        with run_lock(run):
            raise OSError(errno.EROFS, "Read-only file system (writing checkpoint.npz)")
    monkeypatch.undo()
    assert (run / LOCK_FILE).exists()  # left behind, naming a dead process: the next run takes it over


def test_a_bare_benchmark_id_naming_another_benchmark_is_refused():
    spec = {"name": "x", "algos": ["pbomac"], "seeds": [0]}
    for typo, meant in (
        ("cheetah-vell", "cheetah-vel"),
        ("metaworld-reach", "metaworld-reach"),
        ("ant-dir-latnt", "ant-dir-latent"),
    ):
        with pytest.raises(ConfigError, match=f'give "config": "{meant}"'):
            ex.validate_spec({**spec, "benchmarks": [{"id": typo}]})
    ex.validate_spec({**spec, "benchmarks": [{"id": "prw"}, {"id": "point-robot-wnd"}]})  # the default, by any label


def test_env_options_of_the_wrong_type_are_refused():
    from pbomac.envs import get_family

    for options, message in (
        ({"n_tasks": "abc"}, "n_tasks must be an integer"),
        ({"n_tasks": None}, "n_tasks must be an integer"),
        ({"n_tasks": 12.5}, "n_tasks must be an integer"),
        ({"test_on_train": "yes"}, "test_on_train must be true or false"),
    ):
        with pytest.raises(ConfigError, match=message):
            get_family("point-robot-wind", **options)
    assert get_family("point-robot-wind", n_tasks=20, n_train=16, action_scale=1).n_tasks == 20
