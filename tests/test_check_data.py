"""Re-simulation check of offline data (``pbomac check-data``): the authors' data pass, wrong data fail."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import OFFICIAL, needs_official

from pbomac.cli import main
from pbomac.data import MultiTaskDataset, TaskData, load_official, save_dataset
from pbomac.data.check import (
    DEFAULT_TOLERANCES,
    angle_difference,
    check_dataset,
    family_for_check,
    load_for_check,
    recover_direction,
    recover_goal_velocity,
    recover_heading,
    select_transitions,
)
from pbomac.envs import get_family
from pbomac.errors import ConfigError, DatasetError

FOLDERS = {
    "point-robot-wind": "point_robot_wind_norm",
    "cheetah-vel": "cheetah_vel_new_norm",
    "cheetah-dir": "cheetah_dir_new_norm",
    "ant-dir": "ant_dir_norm",
}
SAMPLE = 400  # transitions per task: two whole 200-step trajectories for the MuJoCo envs


def _perturbed(data: MultiTaskDataset, delta: float, seed: int = 0) -> MultiTaskDataset:
    """``data`` with ``delta * (+-1)`` added to every reward."""
    rng = np.random.default_rng(seed)
    tasks = {}
    for k, t in data.tasks.items():
        r = t.reward + delta * rng.choice([-1.0, 1.0], size=len(t))
        tasks[k] = TaskData(t.obs, t.action, r, t.next_obs, t.terminal, t.timeout, t.traj_id, t.step)
    return MultiTaskDataset(data.env, tasks, data.task_params, "perturbed rewards")


# --------------------------------------------------------------------------------------------
# pure pieces


def test_select_transitions_takes_whole_trajectories_from_the_start(scripted_data):
    task = scripted_data.tasks[0]  # 10 trajectories of 20 steps
    rows = select_transitions(task, 50)
    assert len(rows) == 50 and np.all(np.diff(rows) > 0)
    ids = task.traj_id[rows]
    assert sorted(set(ids)) == [0, 4, 9], "spread over the trajectories"
    for i in set(ids):
        steps = task.step[rows][ids == i]
        assert steps[0] == 0 and np.all(np.diff(steps) == 1)
    assert len(select_transitions(task, None)) == len(task) == len(select_transitions(task, 10_000))


def test_parameter_estimators_invert_the_reward_formulas():
    rng = np.random.default_rng(0)
    v = rng.uniform(-1, 4, 500)
    assert recover_goal_velocity(v, np.abs(v - 1.2345)) == pytest.approx(1.2345, abs=1e-6)
    assert recover_direction(v, -v) == pytest.approx(-1.0)
    vxy = rng.normal(size=(500, 2))
    theta = 2.5
    assert recover_heading(vxy, vxy @ [np.cos(theta), np.sin(theta)]) == pytest.approx(theta)
    assert angle_difference(np.pi, -np.pi + 1e-4) == pytest.approx(1e-4)


def test_scripted_point_robot_data_pass_and_perturbed_rewards_fail(scripted_data, scripted_data_path, tmp_path, capsys):
    fam = family_for_check("point-robot-wind")
    report = check_dataset(fam, scripted_data, limit=100)
    assert report["passed"], report["reason"]
    for row in report["tasks"]:
        assert row["parameter_error"] < 1e-6 and row["reward_residual_median"] < 1e-6
    assert (
        main(
            [
                "check-data",
                "--env",
                "point-robot-wind",
                "--data",
                str(scripted_data_path.parent),
                "--transitions",
                "100",
            ]
        )
        == 0
    )
    assert not (scripted_data_path.parent / "check.json").exists(), "check.json only with --out"
    bad = tmp_path / "bad"
    save_dataset(_perturbed(scripted_data.subset([0, 1, 2]), 1e-3), bad / "dataset.npz")
    capsys.readouterr()
    assert main(["check-data", "--env", "point-robot-wind", "--data", str(bad), "--out", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "3 of 3 tasks above tolerance" in err
    report = json.loads((bad / "check.json").read_text())
    assert report["tasks_checked"] == [0, 1, 2] and not report["passed"]


def test_bad_input_is_a_one_line_error(tmp_path, capsys):
    assert main(["check-data", "--env", "no-such-env", "--data", str(tmp_path)]) == 2
    assert main(["check-data", "--env", "cheetah-vel", "--data", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "unknown env" in err[0] and "no such data folder" in err[1]
    with pytest.raises(ConfigError, match="exactly 2 tasks"):
        family_for_check("ant-dir", 3)
    with pytest.raises(DatasetError, match="neither"):
        load_for_check(tmp_path, get_family("cheetah-vel"))
    fam = family_for_check("cheetah-vel", 5)  # fewer tasks than the default n_train: all train tasks
    assert fam.all_tasks == tuple(range(5))
    assert family_for_check("cheetah-vel", 100).task_params(14)["goal_velocity"] == pytest.approx(1.329675, abs=1e-6)


# --------------------------------------------------------------------------------------------
# the authors' data


@needs_official(OFFICIAL / FOLDERS["point-robot-wind"])
def test_authors_point_robot_data_are_exact():
    fam = family_for_check("point-robot-wind", 20)
    report = check_dataset(fam, load_for_check(OFFICIAL / FOLDERS["point-robot-wind"], fam), limit=SAMPLE)
    assert report["passed"], report["reason"]
    assert report["tasks_checked"] == list(range(20))
    for row in report["tasks"]:
        assert row["reward_residual_p90"] < 1e-6 and row["next_obs_error_median"] < 1e-6
        assert row["parameter_error"] < 1e-8, "wind recovered from s' - s - a equals the task list"


@pytest.mark.parametrize("env", ["cheetah-vel", "cheetah-dir", "ant-dir"])
def test_authors_mujoco_rewards_resimulate(env):
    path = OFFICIAL / FOLDERS[env]
    if not path.is_dir():
        pytest.skip(f"authors' data not found at {path} (set PBOMAC_OFFICIAL_DATA)")
    fam = family_for_check(env)
    data = load_for_check(path, fam)
    report = check_dataset(fam, data, limit=SAMPLE)
    assert report["passed"], report["reason"]
    assert report["tasks_checked"] == list(fam.all_tasks)
    tol = DEFAULT_TOLERANCES[env]
    for row in report["tasks"]:
        assert row["transitions"] == SAMPLE and row["trajectories"] == 2
        assert row["reward_residual_median"] < 1e-2 and row["reward_residual_p90"] < 5e-2
        assert row["parameter_error"] <= tol.param, (row["task"], row["recovered"], row["expected"])
        assert row["expected"] == fam.task_params(row["task"])[row["parameter"]]


@needs_official(OFFICIAL / FOLDERS["cheetah-dir"])
def test_authors_cheetah_dir_with_swapped_directions_fails():
    fam = family_for_check("cheetah-dir")
    data = load_for_check(OFFICIAL / FOLDERS["cheetah-dir"], fam)
    swapped = MultiTaskDataset("cheetah-dir", {0: data.tasks[1], 1: data.tasks[0]})
    report = check_dataset(fam, swapped, limit=200)
    assert not report["passed"]
    for row in report["tasks"]:
        assert row["reward_residual_median"] > 1.0
        assert row["recovered"] == pytest.approx(-row["expected"], abs=0.05)


@needs_official(OFFICIAL / FOLDERS["cheetah-vel"])
def test_cli_exits_1_on_authors_data_with_wrong_rewards(tmp_path):
    fam = get_family("cheetah-vel")
    data = load_official(OFFICIAL / FOLDERS["cheetah-vel"], "cheetah-vel", [3, 7], fam.horizon)
    save_dataset(_perturbed(data, 0.1), tmp_path / "dataset.npz")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pbomac.cli",
            "check-data",
            "--env",
            "cheetah-vel",
            "--data",
            str(tmp_path),
            "--transitions",
            "200",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout.count("FAIL") == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "median reward residual" in lines[0]
