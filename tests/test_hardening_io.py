"""Hardened edges: every corrupt or impossible input is a one-line ``pbomac: error:`` and a non-zero
exit, never a traceback; ``collect`` neither redoes nor silently overwrites a finished dataset;
written files follow the umask.

The measured cases run the CLI in a subprocess; their variants call :func:`pbomac.cli.main` in
this process, where a traceback would be an uncaught exception."""

import dataclasses
import json
import os
import pickle
import shutil
import stat
import struct
import subprocess
import sys
import zipfile

import jax
import numpy as np
import pytest
from conftest import scripted_dataset

from pbomac.algos.td3bc import TD3BCConfig
from pbomac.checkpoint import save_checkpoint
from pbomac.cli import main
from pbomac.data import FIELDS, save_dataset
from pbomac.data.collect import finished_collection, record_arguments
from pbomac.data.dataset import read_dataset_metadata
from pbomac.errors import RunDirError
from pbomac.io import write_json, write_text
from pbomac.running.config import MetaTestConfig, TrainConfig, to_dict
from pbomac.running.learners import make_learner
from pbomac.running.setup import Setup

TINY_FLAGS = (
    "--steps",
    "50",
    "--steps-per-call",
    "50",
    "--eval-every",
    "50",
    "--hidden",
    "16,16",
    "--batch-size",
    "32",
    "--num-evals",
    "1",
    "--final-episodes",
    "1",
    "--snap-iter-nums",
    "2",
    "--random-episodes",
    "1",
    "--no-progress",
)


def _one_line_error(returncode: int, stderr: str, expect: str) -> str:
    lines = stderr.strip().splitlines()
    assert returncode != 0, stderr
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1 and lines[0].startswith("pbomac: error:"), stderr
    assert expect in lines[0], stderr
    return lines[0]


def cli_fails(*args, expect: str) -> str:
    """Run ``pbomac ARGS`` in a subprocess; it must fail with one ``pbomac: error:`` line holding ``expect``."""
    proc = subprocess.run(
        [sys.executable, "-m", "pbomac.cli", *map(str, args)], capture_output=True, text=True, timeout=600
    )
    return _one_line_error(proc.returncode, proc.stderr, expect)


@pytest.fixture
def main_fails(capsys, monkeypatch):
    """``main(ARGS)`` in this process; it must return non-zero with one ``pbomac: error:`` line."""
    monkeypatch.setenv("PBOMAC_NO_COMPILE_CACHE", "1")

    def run(*args, expect: str) -> str:
        capsys.readouterr()
        code = main([str(a) for a in args])
        return _one_line_error(code, capsys.readouterr().err, expect)

    return run


# --------------------------------------------------------------------------------------------
# inputs: small fake data, a run directory with an untrained checkpoint


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("data")
    save_dataset(scripted_dataset(n_trajectories=2), path / "dataset.npz")
    return path


def fake_official(root, n_tasks=15, n_traj=2, horizon=20):
    """The authors' layout with random Point-Robot-Wind-shaped trajectories (no real data)."""
    rng = np.random.default_rng(0)
    for k in range(n_tasks):
        folder = root / f"goal_idx{k}"
        folder.mkdir(parents=True)
        for n in range(n_traj):
            arr = np.empty((horizon, 4), dtype=object)
            for t in range(horizon):
                arr[t] = [
                    rng.standard_normal(2),
                    rng.uniform(-1, 1, 2),
                    float(rng.standard_normal()),
                    rng.standard_normal(2),
                ]
            np.save(folder / f"trj_evalsample{n}_step800000.npy", arr, allow_pickle=True)
    return root


@pytest.fixture(scope="module")
def run_template(tmp_path_factory, data_dir):
    """A run directory holding only the checkpoint of an untrained PBOMAC state (the flags of TINY_FLAGS)."""
    cfg = TrainConfig(
        env="point-robot-wind",
        data=str(data_dir),
        steps=50,
        seed=0,
        steps_per_call=50,
        eval_every=50,
        td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
        meta_test=MetaTestConfig(random_episodes=1, num_evals=1, final_episodes=1, adapt_steps=2),
    )
    setup = Setup.build(cfg)
    run = tmp_path_factory.mktemp("runs") / "run"
    save_checkpoint(
        run / "checkpoint.npz",
        make_learner(setup).init_state(jax.random.PRNGKey(0)),
        {"step": 0, "config": to_dict(cfg)},
    )
    return run


@pytest.fixture
def run(tmp_path, run_template):
    return shutil.copytree(run_template, tmp_path / "run")


def flip_last_byte(npz, member):
    """Flip the last byte of ``member`` of an uncompressed zip: its CRC no longer matches."""
    with zipfile.ZipFile(npz) as zf:
        info = zf.getinfo(member)
    raw = bytearray(npz.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
    raw[info.header_offset + 30 + name_len + extra_len + info.compress_size - 1] ^= 0xFF
    npz.write_bytes(bytes(raw))


# --------------------------------------------------------------------------------------------
# the authors' .npy files


@pytest.mark.parametrize("command", ["train", "check-data"])
def test_truncated_authors_file(tmp_path, command):
    root = fake_official(tmp_path / "official")
    f = root / "goal_idx3" / "trj_evalsample1_step800000.npy"
    f.write_bytes(f.read_bytes()[:1500])
    args = (
        ["train", "--env", "point-robot-wind", "--data", root, "--out", tmp_path / "run", *TINY_FLAGS]
        if command == "train"
        else ["check-data", "--env", "point-robot-wind", "--data", root]
    )
    line = cli_fails(*args, expect="trj_evalsample1_step800000.npy: unreadable or truncated")
    assert "goal_idx3" in line


def _ragged(arr):
    arr[4, 1] = np.zeros(3)
    return arr


def _nan_reward(arr):
    arr[2, 2] = np.nan
    return arr


@pytest.mark.parametrize(
    "damage, expect",
    [
        (lambda f, arr: f.write_bytes(os.urandom(800)), "unreadable or truncated"),
        (lambda f, arr: f.write_bytes(b""), "unreadable or truncated"),
        (lambda f, arr: f.write_bytes(pickle.dumps({"not": "an array"})), "not a .npy array file"),
        (lambda f, arr: np.save(f, arr[:, :3], allow_pickle=True), "shape (T, 4)"),
        (lambda f, arr: np.save(f, _ragged(arr), allow_pickle=True), "rows do not stack"),
        (lambda f, arr: np.save(f, _nan_reward(arr), allow_pickle=True), "NaN"),
    ],
    ids=["garbage", "empty", "pickled-dict", "three-columns", "ragged", "nan"],
)
def test_damaged_authors_file(tmp_path, main_fails, damage, expect):
    root = fake_official(tmp_path / "official", n_tasks=3)
    f = root / "goal_idx1" / "trj_evalsample0_step800000.npy"
    damage(f, np.load(f, allow_pickle=True))
    line = main_fails("check-data", "--env", "point-robot-wind", "--data", root, expect=expect)
    assert "trj_evalsample0_step800000.npy" in line


# --------------------------------------------------------------------------------------------
# our dataset .npz


def _write_npz(path, arrays: dict, metadata=None):
    if metadata is not None:
        arrays = {**arrays, "metadata": np.array(metadata if isinstance(metadata, str) else json.dumps(metadata))}
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _write_npy(path, array):
    with open(path, "wb") as fh:
        np.save(fh, array)


def _good_arrays():
    data = scripted_dataset(n_trajectories=1, tasks=[0, 1])
    arrays = {f"task{k}/{name}": getattr(t, name) for k, t in data.tasks.items() for name in FIELDS}
    return arrays, data.metadata()


def _without(d, key):
    return {k: v for k, v in d.items() if k != key}


def _with(d, key, value):
    return {**d, key: value}


@pytest.mark.parametrize(
    "make, expect",
    [
        (lambda p, a, m: p.write_bytes(_write_npz(p, a, m).read_bytes()[:1500]), "unreadable or truncated"),
        (lambda p, a, m: flip_last_byte(_write_npz(p, a, m), "task1/obs.npy"), "unreadable or truncated"),
        (lambda p, a, m: p.write_text("not a dataset"), "not an .npz archive"),
        (lambda p, a, m: _write_npy(p, np.zeros(3)), "not an .npz archive"),
        (lambda p, a, m: _write_npz(p, a), "no metadata"),
        (lambda p, a, m: _write_npz(p, a, "{not json"), "invalid metadata (not JSON"),
        (lambda p, a, m: _write_npz(p, a, [1, 2]), "invalid metadata (not a JSON object)"),
        (lambda p, a, m: _write_npz(p, a, _with(m, "tasks", ["zero"])), "list of integer task ids"),
        (lambda p, a, m: _write_npz(p, a, _without(m, "env")), "needs an env id"),
        (lambda p, a, m: _write_npz(p, a, _with(m, "format_version", 7)), "format version 7"),
        (lambda p, a, m: _write_npz(p, _without(a, "task1/reward"), m), "task 1 lacks field(s) ['reward']"),
        (lambda p, a, m: _write_npz(p, _with(a, "task0/obs", a["task0/obs"][:, 0]), m), "'obs' has shape (20,)"),
        (lambda p, a, m: _write_npz(p, _with(a, "task0/reward", a["task0/obs"]), m), "'reward' has shape (20, 2)"),
        (lambda p, a, m: _write_npz(p, _with(a, "task0/action", a["task0/action"][:-1]), m), "expected 20 rows"),
        (lambda p, a, m: _write_npz(p, _with(a, "task0/next_obs", np.zeros((20, 3))), m), "'next_obs' has shape"),
        (lambda p, a, m: _write_npz(p, _with(a, "task1/step", np.array(["x"] * 20)), m), "wrong type"),
        (lambda p, a, m: _write_npz(p, _with(a, "task1/reward", np.full(20, np.nan)), m), "'reward' contains NaN"),
    ],
    ids=[
        "truncated",
        "bad-crc",
        "text",
        "npy",
        "no-metadata",
        "metadata-not-json",
        "metadata-list",
        "task-ids",
        "no-env",
        "version",
        "missing-field",
        "obs-1d",
        "reward-2d",
        "rows",
        "next-obs-dim",
        "strings",
        "nan",
    ],
)
def test_damaged_dataset(tmp_path, main_fails, make, expect):
    arrays, meta = _good_arrays()
    path = tmp_path / "dataset.npz"
    make(path, arrays, meta)
    line = main_fails("check-data", "--env", "point-robot-wind", "--data", path, expect=expect)
    assert str(path) in line


def test_damaged_dataset_in_train(tmp_path):
    arrays, meta = _good_arrays()
    path = _write_npz(tmp_path / "dataset.npz", _with(arrays, "task1/reward", np.full(20, np.inf)), meta)
    cli_fails(
        "train",
        "--env",
        "point-robot-wind",
        "--data",
        path,
        "--out",
        tmp_path / "run",
        *TINY_FLAGS,
        expect="contains NaN or inf",
    )


# --------------------------------------------------------------------------------------------
# checkpoints


def _truncate(path):
    path.write_bytes(path.read_bytes()[:3000])


def _not_a_zip(path):
    path.write_text("hello\n")


CORRUPTIONS = {"truncated": (_truncate, "corrupt or truncated"), "not-a-zip": (_not_a_zip, "not a zip archive")}


@pytest.mark.parametrize("command", ["certify", "evaluate", "train"])
def test_bad_crc_checkpoint(run, command, data_dir):
    flip_last_byte(run / "checkpoint.npz", "leaf00000.npy")  # the metadata still reads
    args = (
        [command, run]
        if command != "train"
        else ["train", "--env", "point-robot-wind", "--data", data_dir, "--out", run, *TINY_FLAGS]
    )
    line = cli_fails(*args, expect=f"{run / 'checkpoint.npz'}: corrupt or truncated checkpoint")
    assert "Bad CRC-32" in line and "delete it" in line


@pytest.mark.parametrize("corruption", ["truncated", "not-a-zip"])
@pytest.mark.parametrize("command", ["certify", "evaluate", "train"])
def test_unreadable_checkpoint(run, main_fails, command, corruption, data_dir):
    damage, expect = CORRUPTIONS[corruption]
    damage(run / "checkpoint.npz")
    args = (
        [command, run]
        if command != "train"
        else ["train", "--env", "point-robot-wind", "--data", data_dir, "--out", run, *TINY_FLAGS]
    )
    line = main_fails(*args, expect=expect)
    assert str(run / "checkpoint.npz") in line and "delete it" in line


def test_checkpoint_without_metadata_or_of_another_version(run, main_fails):
    ckpt = run / "checkpoint.npz"
    with open(ckpt, "wb") as fh:
        np.savez(fh, leaf00000=np.zeros(2))
    main_fails("certify", run, expect="corrupt or truncated checkpoint")
    with open(ckpt, "wb") as fh:
        np.savez(fh, metadata=np.array(json.dumps({"checkpoint_version": 9, "n_leaves": 0})))
    main_fails("evaluate", run, expect="checkpoint version 9 is not one of (1, 2, 3)")


# --------------------------------------------------------------------------------------------
# config files and run directories


@pytest.mark.parametrize(
    "content, expect",
    [
        ('{"steps": 5,', "invalid JSON"),
        ("[1, 2]", "holds one JSON object, not list"),
        (b"\xff\xfe\x00binary", "not a text file"),
        (None, "cannot read the config file"),
    ],
    ids=["invalid-json", "list", "binary", "directory"],
)
def test_bad_config_file(tmp_path, main_fails, data_dir, content, expect):
    config = tmp_path / "config.json"
    if content is None:
        config.mkdir()
    elif isinstance(content, bytes):
        config.write_bytes(content)
    else:
        config.write_text(content)
    main_fails("train", "--config", config, "--data", data_dir, "--out", tmp_path / "run", expect=expect)


def test_resume_with_invalid_config_json(run, main_fails, data_dir):
    (run / "config.json").write_text('{"env": ')
    main_fails(
        "train",
        "--env",
        "point-robot-wind",
        "--data",
        data_dir,
        "--out",
        run,
        *TINY_FLAGS,
        expect=f"{run / 'config.json'}: invalid JSON",
    )


@pytest.mark.parametrize(
    "name, content, expect",
    [
        ("summary.json", "{oops", "invalid JSON"),
        ("summary.json", "3", "holds one JSON object"),
        ("metrics.csv", "step,loss\n50,abc\n", "unreadable metrics"),
        ("metrics.csv", "step,loss\ninf,1.0\n", "unreadable metrics"),
        ("metrics.csv", "step,loss\n50,1.0,7\n", "unreadable metrics"),
    ],
    ids=["summary-invalid", "summary-number", "metrics-text", "metrics-inf-step", "metrics-extra-field"],
)
def test_evaluate_with_a_damaged_run_file(run, main_fails, name, content, expect):
    (run / name).write_text(content)
    assert str(run / name) in main_fails("evaluate", run, expect=expect)


def test_not_a_run_directory(tmp_path, main_fails):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "summary.json").write_text("{}")
    main_fails("certify", tmp_path, expect="not a run directory (no checkpoint.npz)")
    main_fails("evaluate", tmp_path / "missing", expect="not a run directory")


# --------------------------------------------------------------------------------------------
# numeric flags of certify and evaluate


def test_certify_delta_out_of_range(run):
    cli_fails(
        "certify", run, "--delta", "5", expect="cert_delta must be a finite number in (0, 1) (a confidence), got 5.0"
    )


@pytest.mark.parametrize(
    "args, expect",
    [
        (("certify", "--delta", "0"), "cert_delta must be a finite number in (0, 1)"),
        (("certify", "--cert-delta", "nan"), "cert_delta must be a finite number in (0, 1)"),
        (("certify", "--grid-size", "0"), "grid_size must be >= 1"),
        (("certify", "--cert-samples", "0"), "cert_samples must be >= 1"),
        (("certify", "--cert-epsilon", "7"), "cert_epsilon must be a finite number in (0, 2]"),
        (("certify", "--certify-on", "all"), "certify_on must be one of adapt, adapt+heldout"),
        (("certify", "--norm-fraction", "0.9"), "norm_fraction + heldout_fraction must be < 1"),
        (("evaluate", "--num-evals", "0"), "num_evals must be >= 1"),
        (("evaluate", "--final-episodes", "0"), "final_episodes must be >= 1"),
        (("evaluate", "--adapt-steps", "-1"), "adapt_steps must be >= 0"),
        (("evaluate", "--adapt", "somewhere"), "adapt_data must be one of offline, online, random"),
        (("evaluate", "--cert-epsilon", "-1"), "cert_epsilon must be a finite number in (0, 2]"),
        (("evaluate", "--heldout-fraction", "0", "--certify-on", "adapt+heldout"), "needs a held-out split"),
    ],
)
def test_bad_numeric_flag(run, main_fails, args, expect):
    main_fails(args[0], run, *args[1:], expect=expect)


# --------------------------------------------------------------------------------------------
# --out under a regular file


@pytest.mark.parametrize("command", ["train", "collect"])
def test_out_under_a_file(tmp_path, data_dir, command):
    (tmp_path / "afile").write_text("x")
    extra = (
        ["--data", data_dir, *TINY_FLAGS]
        if command == "train"
        else ["--budget", "10", "--trajectories", "1", "--no-progress"]
    )
    cli_fails(
        command,
        "--env",
        "point-robot-wind",
        "--out",
        tmp_path / "afile" / "out",
        *extra,
        expect=f"{tmp_path / 'afile'} is a file, not a folder",
    )


def test_out_is_a_file(tmp_path, main_fails, data_dir):
    afile = tmp_path / "afile"
    afile.write_text("x")
    main_fails("collect", "--env", "point-robot-wind", "--out", afile, "--budget", "10", expect="is a file")
    main_fails(
        "train", "--env", "point-robot-wind", "--data", data_dir, "--out", afile, *TINY_FLAGS, expect="is a file"
    )
    main_fails("check-data", "--env", "point-robot-wind", "--data", data_dir, "--out", afile / "x", expect="is a file")
    assert afile.read_text() == "x"


def test_bad_collect_flags(tmp_path, main_fails):
    for flags, expect in (
        (("--budget", "0"), "--budget must be >= 1"),
        (("--trajectories", "-2"), "--trajectories must be >= 1"),
        (("--envs-per-task", "0"), "--envs-per-task must be >= 1"),
        (("--action-noise", "-1"), "--action-noise must be a finite number >= 0"),
        (("--hidden", "64,x"), "--hidden must be comma-separated positive integers"),
        (("--hidden", "0"), "--hidden must be comma-separated positive integers"),
        (("--hidden", "8", "--expert", "scripted"), "the scripted expert has no network"),
    ):
        main_fails("collect", "--env", "point-robot-wind", "--out", tmp_path / "c", *flags, expect=expect)


# --------------------------------------------------------------------------------------------
# collect: progress lines, no redo, no silent overwrite


def _collect(out, *flags):
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pbomac.cli",
            "collect",
            "--env",
            "point-robot-wind",
            "--out",
            str(out),
            "--trajectories",
            "1",
            "--no-progress",
            *flags,
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_collect_refuses_to_redo_or_overwrite(tmp_path):
    out = tmp_path / "c"
    first = _collect(out, "--budget", "40")
    assert first.returncode == 0, first.stderr
    for phase in (
        "training SAC experts: 15 point-robot-wind tasks x 1 envs, 40 env steps per task",
        "recording 1 trajectories per task",
        f"writing {out / 'dataset.npz'}",
    ):
        assert phase in first.stdout, first.stdout
    dataset = out / "dataset.npz"
    before = (dataset.stat().st_mtime_ns, dataset.read_bytes())

    same = _collect(out, "--budget", "40")
    assert same.returncode == 0, same.stderr
    assert "already collected with these arguments" in same.stdout and "training SAC" not in same.stdout
    assert (dataset.stat().st_mtime_ns, dataset.read_bytes()) == before

    other = _collect(out, "--budget", "60", "--seed", "3")
    line = _one_line_error(other.returncode, other.stderr, "collected with other arguments")
    assert "--budget: 40 in the dataset, 60 now" in line and "--seed: 0 in the dataset, 3 now" in line
    assert "--force" in line and (dataset.stat().st_mtime_ns, dataset.read_bytes()) == before

    forced = _collect(out, "--budget", "60", "--seed", "3", "--force")
    assert forced.returncode == 0, forced.stderr
    assert "training SAC experts" in forced.stdout
    assert _collect(out, "--budget", "60", "--seed", "3").returncode == 0

    narrow = _collect(out, "--budget", "60", "--seed", "3", "--hidden", "16,8")
    line = _one_line_error(narrow.returncode, narrow.stderr, "collected with other arguments")
    assert "--hidden: [64, 64] in the dataset, [16, 8] now" in line
    assert _collect(out, "--budget", "60", "--seed", "3", "--hidden", "16,8", "--force").returncode == 0
    stored = read_dataset_metadata(dataset)["extra"]["collect_arguments"]["sac_config"]
    assert stored["hidden"] == [16, 8] and stored["init_temperature"] == 0.1  # the family's other defaults kept


def test_collect_refuses_a_dataset_of_unknown_arguments(tmp_path, main_fails):
    save_dataset(scripted_dataset(n_trajectories=1, tasks=[0]), tmp_path / "dataset.npz")
    main_fails(
        "collect",
        "--env",
        "point-robot-wind",
        "--out",
        tmp_path,
        "--budget",
        "10",
        expect="collection arguments are not recorded; pass --force",
    )
    (tmp_path / "dataset.npz").write_bytes(b"PK\x03\x04 broken")
    main_fails(
        "collect",
        "--env",
        "point-robot-wind",
        "--out",
        tmp_path,
        "--budget",
        "10",
        expect="unreadable or truncated dataset",
    )


def test_recorded_arguments_of_another_collector(tmp_path):
    data = scripted_dataset(n_trajectories=1, tasks=[0])
    path = save_dataset(data, tmp_path / "dataset.npz")
    arguments = {
        "expert": "scripted",
        "env": "point-robot-wind",
        "seed": 0,
        "trajectories": 1,
        "action_noise": 0.1,
        "tasks": (0,),
    }
    record_arguments(dataclasses.replace(data, source=str(path)), arguments)
    assert finished_collection(tmp_path, arguments).tasks.keys() == {0}
    with pytest.raises(RunDirError, match="--action-noise: 0.1 in the dataset, 0.2 now"):
        finished_collection(tmp_path, {**arguments, "action_noise": 0.2})
    assert finished_collection(tmp_path, {**arguments, "seed": 1}, force=True) is None


# --------------------------------------------------------------------------------------------
# written files follow the umask


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o002])
def test_written_files_follow_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
        write_text(tmp_path / "b.txt", "x")
        save_dataset(scripted_dataset(n_trajectories=1, tasks=[0]), tmp_path / "d.npz")
        save_checkpoint(tmp_path / "c.npz", {"w": np.zeros(3)}, {"step": 0})
        write_json(tmp_path / "a.json", {"x": 2})  # replacing a file as well
    finally:
        os.umask(old)
    for name in ("a.json", "b.txt", "d.npz", "c.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~umask, name
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.txt", "c.npz", "d.npz"]


def test_checkpoint_leaves_load_by_name(tmp_path):
    """Checkpoints since version 2 name every leaf by its path in the state: two same-shaped fields that
    swap places in the code still load into the right ones, a renamed field is refused by name,
    and a version-1 checkpoint (leaves by position) still loads."""
    from typing import NamedTuple

    from pbomac.checkpoint import load_checkpoint, save_checkpoint

    class Before(NamedTuple):
        actor: np.ndarray
        critic: np.ndarray

    class After(NamedTuple):  # the same fields, swapped
        critic: np.ndarray
        actor: np.ndarray

    class Renamed(NamedTuple):
        actor: np.ndarray
        critics: np.ndarray

    path = tmp_path / "checkpoint.npz"
    save_checkpoint(path, Before(np.full(3, 1.0), np.full(3, 2.0)), {"step": 1})
    state, meta = load_checkpoint(path, After(np.zeros(3), np.zeros(3)))
    assert meta["checkpoint_version"] == 3 and meta["leaf_paths"] == [".actor", ".critic"]
    assert float(state.actor[0]) == 1.0 and float(state.critic[0]) == 2.0
    with pytest.raises(RunDirError, match=r"missing \.critics; not in the config \.critic"):
        load_checkpoint(path, Renamed(np.zeros(3), np.zeros(3)))
    legacy = tmp_path / "legacy.npz"
    meta1 = {"checkpoint_version": 1, "n_leaves": 2, "step": 1}
    with open(legacy, "wb") as fh:
        np.savez(fh, leaf00000=np.full(3, 1.0), leaf00001=np.full(3, 2.0), metadata=np.array(json.dumps(meta1)))
    state, _ = load_checkpoint(legacy, Before(np.zeros(3), np.zeros(3)))
    assert float(state.critic[0]) == 2.0
