import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import POINT_ROBOT_DATA, needs_official

from pbomac.data import load_any, load_dataset, load_official, save_dataset
from pbomac.envs import get_family
from pbomac.errors import DatasetError


def test_round_trip(tmp_path, scripted_data):
    path = save_dataset(scripted_data, tmp_path / "d.npz")
    back = load_dataset(path, obs_dim=2, act_dim=2, env="point-robot-wind")
    assert sorted(back.tasks) == sorted(scripted_data.tasks)
    for k, t in scripted_data.tasks.items():
        for name in ("obs", "action", "reward", "next_obs", "terminal", "timeout", "traj_id", "step"):
            assert np.array_equal(getattr(back.tasks[k], name), getattr(t, name)), name
    assert back.task_params[3]["wind"] == pytest.approx(scripted_data.task_params[3]["wind"])
    assert back.behaviour == scripted_data.behaviour
    assert not list(tmp_path.glob("*.tmp")), "atomic write left a temporary file"


def test_with_starts_repeated_counts_each_trajectorys_start_again(scripted_data):
    """Rows of ``step < steps`` appear ``1 + copies`` times, every other row once, fields kept aligned."""
    task = next(iter(scripted_data.tasks.values()))
    more = task.with_starts_repeated(steps=3, copies=2)
    starts = int(np.sum(task.step < 3))
    assert starts == 3 * task.n_trajectories and len(more) == len(task) + 2 * starts
    assert np.array_equal(more.obs[: len(task)], task.obs)
    for name in ("obs", "action", "reward", "traj_id", "step"):
        tail = getattr(more, name)[len(task) :]
        assert np.array_equal(tail, np.concatenate([getattr(task, name)[task.step < 3]] * 2))
    assert len(task.with_starts_repeated(steps=3, copies=0)) == len(task)


def test_load_any_selects_family_tasks(scripted_data_path):
    fam = get_family("point-robot-wind")
    ds = load_any(scripted_data_path.parent, fam, 2, 2)
    assert sorted(ds.tasks) == list(fam.all_tasks)


def test_errors_name_the_file(tmp_path, scripted_data):
    fam = get_family("point-robot-wind")
    path = save_dataset(scripted_data, tmp_path / "d.npz")
    with pytest.raises(DatasetError, match="no such dataset"):
        load_dataset(tmp_path / "missing.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(DatasetError, match="truncated.npz"):
        load_dataset(truncated)
    with pytest.raises(DatasetError, match="expected \\(N, 3\\)"):
        load_dataset(path, obs_dim=3)
    with pytest.raises(DatasetError, match="not 'cheetah-vel'"):
        load_dataset(path, env="cheetah-vel")
    few = save_dataset(scripted_data.subset([0, 1, 2]), tmp_path / "few.npz")
    with pytest.raises(DatasetError, match="tasks .* missing"):
        load_any(few, fam, 2, 2)
    bad = scripted_data.tasks[0]
    obs = bad.obs.copy()
    obs[5, 1] = np.nan
    nan_ds = type(scripted_data)(
        "point-robot-wind",
        {0: type(bad)(obs, bad.action, bad.reward, bad.next_obs, bad.terminal, bad.timeout, bad.traj_id, bad.step)},
    )
    with pytest.raises(DatasetError, match="NaN"):
        load_dataset(save_dataset(nan_ds, tmp_path / "nan.npz"))


def _official_copy(tmp_path, tasks=range(15)):
    root = tmp_path / "official"
    for k in tasks:
        shutil.copytree(POINT_ROBOT_DATA / f"goal_idx{k}", root / f"goal_idx{k}")
    return root


@needs_official()
def test_official_loader_layout():
    fam = get_family("point-robot-wind")
    ds = load_any(POINT_ROBOT_DATA, fam, 2, 2)
    assert sorted(ds.tasks) == list(range(15))
    t = ds.tasks[10]
    assert t.obs.shape == (1000, 2) and t.action.shape == (1000, 2)
    assert t.n_trajectories == 50 and t.step.max() == 19
    assert t.timeout.sum() == 50 and not t.terminal.any()
    assert np.array_equal(t.done(terminal_at_timeout=True), t.timeout)
    assert ds.mean_return(fam.test_tasks) == pytest.approx(-2.317, abs=2e-3)


@needs_official()
def test_official_loader_errors(tmp_path):
    fam = get_family("point-robot-wind")
    root = _official_copy(tmp_path)
    f = root / "goal_idx3" / "trj_evalsample7_step800000.npy"
    good = f.read_bytes()
    f.write_bytes(good[: len(good) // 2])
    with pytest.raises(DatasetError, match="trj_evalsample7_step800000.npy"):
        load_any(root, fam, 2, 2)
    arr = np.load(POINT_ROBOT_DATA / "goal_idx3" / "trj_evalsample7_step800000.npy", allow_pickle=True)
    arr[4, 1] = np.zeros(3)
    np.save(f, arr, allow_pickle=True)
    with pytest.raises(DatasetError, match="trj_evalsample7.*rows do not stack"):
        load_any(root, fam, 2, 2)
    for row in arr:
        row[1] = np.zeros(3)
    np.save(f, arr, allow_pickle=True)
    with pytest.raises(DatasetError, match="trj_evalsample7.*column 'action' has shape \\(20, 3\\)"):
        load_any(root, fam, 2, 2)
    arr = np.load(POINT_ROBOT_DATA / "goal_idx3" / "trj_evalsample7_step800000.npy", allow_pickle=True)
    arr[2, 2] = np.nan
    np.save(f, arr, allow_pickle=True)
    with pytest.raises(DatasetError, match="NaN"):
        load_any(root, fam, 2, 2)
    shutil.rmtree(root / "goal_idx12")
    with pytest.raises(DatasetError, match="\\[12\\] are missing"):
        load_official(root, "point-robot-wind", range(15), 20, 2, 2)


@needs_official()
def test_cli_reports_dataset_error_in_one_line(tmp_path):
    root = _official_copy(tmp_path, tasks=range(12))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pbomac.cli",
            "train",
            "--env",
            "point-robot-wind",
            "--data",
            str(root),
            "--out",
            str(tmp_path / "run"),
            "--steps",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pbomac: error:") and "missing" in lines[0], proc.stderr
