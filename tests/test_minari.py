"""Minari export and import: ``pbomac data export DIR --minari NAME`` and ``--data minari:NAME``."""

from __future__ import annotations

import importlib.util
import json
import sys

import numpy as np
import pytest

from pbomac.cli import main
from pbomac.data import load_any, load_every_task
from pbomac.data.dataset import FIELDS, MultiTaskDataset, TaskData
from pbomac.envs import get_family
from pbomac.errors import DatasetError

HAS_MINARI = importlib.util.find_spec("minari") is not None
needs_minari = pytest.mark.skipif(not HAS_MINARI, reason='minari is not installed (pip install "pbomac[minari]")')


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    """Every test writes its Minari datasets under its own tmp dir, never ~/.minari."""
    root = tmp_path / "minari-datasets"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def assert_same(a: MultiTaskDataset, b: MultiTaskDataset) -> None:
    """Every array bit for bit (dtype and shape included) and the metadata."""
    assert sorted(a.tasks) == sorted(b.tasks)
    for k in a.tasks:
        for name in FIELDS:
            x, y = getattr(a.tasks[k], name), getattr(b.tasks[k], name)
            assert x.dtype == y.dtype and x.shape == y.shape, (k, name)
            assert x.tobytes() == y.tobytes(), (k, name)
    assert b.metadata() == json.loads(json.dumps(a.metadata()))


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("pbomac: error: ") and "\n" not in err, err
    return err


@needs_minari
def test_cli_round_trip_is_exact(scripted_data, scripted_data_path, minari_root, capsys):
    import minari

    assert main(["data", "export", str(scripted_data_path), "--minari", "pbomac/prw-test"]) == 0
    assert "--data minari:pbomac/prw-test" in capsys.readouterr().out
    ids = sorted(minari.list_local_datasets(prefix="pbomac/prw-test"))
    assert ids == sorted(f"pbomac/prw-test/task-{k}-v0" for k in scripted_data.tasks)
    assert (minari_root / "pbomac" / "prw-test" / "task-0-v0" / "data" / "metadata.json").is_file()

    family = get_family("point-robot-wind")
    back = load_any("minari:pbomac/prw-test", family)
    assert_same(scripted_data, back)
    assert back.source == "minari:pbomac/prw-test"

    # what a plain Minari user sees: T + 1 observations per episode, continuous, one task each
    task0 = minari.load_dataset("pbomac/prw-test/task-0-v0")
    t = scripted_data.tasks[0]
    assert task0.total_episodes == t.n_trajectories and task0.total_steps == len(t)
    ep = task0[1]
    rows = t.traj_id == 1
    assert ep.observations.shape == (rows.sum() + 1, 2)
    np.testing.assert_array_equal(ep.observations[:-1], t.obs[rows])
    np.testing.assert_array_equal(ep.observations[1:], t.next_obs[rows])
    np.testing.assert_array_equal(ep.truncations, t.timeout[rows])
    block = task0.storage.metadata["pbomac"]
    assert (block["env"], block["task"], block["task_params"]) == ("point-robot-wind", 0, scripted_data.task_params[0])
    assert block["source"] == str(scripted_data_path) and block["behaviour"] == scripted_data.behaviour


def _irregular() -> MultiTaskDataset:
    """A task that no continuous rollout gives: a next_obs break inside a trajectory, steps that
    skip and do not start at 0, non-contiguous trajectory ids, a terminal in the middle of a
    trajectory, a -0.0 where the next obs has 0.0, and a trajectory with neither end flag."""
    rng = np.random.default_rng(3)
    n = 12
    obs = rng.standard_normal((n, 3)).astype(np.float32)
    next_obs = np.roll(obs, -1, axis=0).copy()
    next_obs[4] += 1.0  # break inside trajectory 7
    obs[2, 1] = 0.0
    next_obs[1, 1] = -0.0  # equal as floats, different bits
    traj = np.array([7] * 6 + [2] * 4 + [9] * 2)
    step = np.array([3, 4, 5, 6, 7, 9, 0, 1, 2, 3, 0, 1])
    terminal = np.zeros(n, bool)
    terminal[[2, 9]] = True
    timeout = np.zeros(n, bool)
    timeout[5] = True
    task = TaskData(obs, rng.standard_normal((n, 2)), rng.standard_normal(n), next_obs, terminal, timeout, traj, step)
    return MultiTaskDataset(
        "cheetah-vel",
        {4: task},
        {4: {"goal_velocity": 1.25}},
        behaviour="hand-made",
        seed=None,
        source="memory",
        extra={"note": "irregular", "nested": {"a": [1, 2.5]}},
    )


@needs_minari
def test_irregular_trajectories_round_trip_exactly():
    import minari

    from pbomac.data.minari_io import export_minari, load_minari

    data = _irregular()
    assert export_minari(data, "irregular") == ["irregular/task-4-v0"]
    plain = minari.load_dataset("irregular/task-4-v0")
    # breaks at the next_obs jump (row 4/5), the -0.0 (row 1/2), the step skip (row 5/6 is also a
    # new trajectory), then trajectories 2 and 9: 5 continuous episodes
    assert plain.total_episodes == 5 and plain.total_steps == 12
    for ep in plain.iterate_episodes():
        assert len(ep.observations) == len(ep.actions) + 1
    back = load_minari("irregular", env="cheetah-vel")
    assert_same(data, back)
    assert load_every_task("minari:irregular").tasks[4].step.tolist() == data.tasks[4].step.tolist()


@needs_minari
def test_one_task_and_partial_loads(scripted_data):
    from pbomac.data.minari_io import export_minari

    export_minari(scripted_data.subset([0, 1, 12]), "few")
    family = get_family("point-robot-wind")
    one = load_any("minari:few/task-12-v0", family, partial=True)
    assert sorted(one.tasks) == [12]
    assert one.tasks[12].reward.tobytes() == scripted_data.tasks[12].reward.tobytes()
    assert sorted(load_any("minari:few", family, partial=True).tasks) == [0, 1, 12]
    with pytest.raises(DatasetError, match=r"tasks \[2, .*\] are missing"):
        load_any("minari:few", family)  # not partial: every task of the family
    with pytest.raises(DatasetError, match="for env 'point-robot-wind', not 'cheetah-vel'"):
        load_any("minari:few", get_family("cheetah-vel"), partial=True)


@needs_minari
def test_plain_minari_dataset_is_rejected_in_one_line(capsys):
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    ep = EpisodeBuffer(
        observations=np.zeros((4, 2), np.float32),
        actions=np.zeros((3, 2), np.float32),
        rewards=[0.0, 1.0, 0.0],
        terminations=[False, False, True],
        truncations=[False] * 3,
    )
    with pytest.warns(UserWarning):
        minari.create_dataset_from_buffers("someone/plain-v0", [ep], observation_space=space, action_space=space)
    for name in ("someone/plain-v0", "someone"):
        with pytest.raises(DatasetError, match="is a Minari dataset but not an offline meta-RL dataset") as exc:
            load_any(f"minari:{name}", get_family("point-robot-wind"), partial=True)
        assert "\n" not in str(exc.value)
    assert main(["data", "export", "minari:someone/plain-v0", "--minari", "mine"]) == 2
    assert "not an offline meta-RL dataset" in one_line_error(capsys)
    # the same error where training reads its data
    from pbomac.running.config import config_from_json
    from pbomac.running.setup import Setup

    with pytest.raises(DatasetError, match="not an offline meta-RL dataset"):
        Setup.build(config_from_json({"env": "point-robot-wind", "data": "minari:someone/plain-v0"}))


@needs_minari
def test_cli_errors_are_one_line(scripted_data_path, tmp_path, minari_root, capsys):
    assert main(["data", "export", str(tmp_path / "missing"), "--minari", "x-y"]) == 2
    assert "no such data folder or file" in one_line_error(capsys)
    assert main(["data", "export", "minari:nothing-here", "--minari", "x-y"]) == 2
    assert "no local Minari dataset or namespace" in one_line_error(capsys)
    assert main(["data", "export", str(scripted_data_path), "--minari", "bad name!"]) == 2
    assert "not a valid Minari namespace" in one_line_error(capsys)
    assert main(["data", "export", str(scripted_data_path), "--minari", "taken"]) == 0
    capsys.readouterr()
    before = sorted(p.relative_to(minari_root) for p in minari_root.rglob("*"))
    assert main(["data", "export", str(scripted_data_path), "--minari", "taken"]) == 2
    assert "exists already" in one_line_error(capsys)
    assert sorted(p.relative_to(minari_root) for p in minari_root.rglob("*")) == before  # untouched
    assert main(["data", "export", str(tmp_path), "--minari", "x-y"]) == 2  # a folder with no data
    assert "neither a pbomac dataset folder" in one_line_error(capsys)


@needs_minari
def test_failed_export_leaves_nothing(scripted_data, minari_root):
    from pbomac.data.minari_io import export_minari

    bad = scripted_data.tasks[1]
    reward = bad.reward.copy()
    reward[5] = np.nan
    broken = MultiTaskDataset(
        scripted_data.env,
        {0: scripted_data.tasks[0], 1: TaskData(**{**{n: getattr(bad, n) for n in FIELDS}, "reward": reward})},
    )
    with pytest.raises(DatasetError, match="NaN"):
        export_minari(broken, "new-ns/broken")
    assert not (minari_root / "new-ns").exists()


def test_missing_minari_is_a_one_line_error(scripted_data_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "minari", None)  # import minari raises ImportError
    assert main(["data", "export", str(scripted_data_path), "--minari", "x-y"]) == 2
    assert 'pip install "pbomac[minari]"' in one_line_error(capsys)
    with pytest.raises(DatasetError, match=r'pip install "pbomac\[minari\]"'):
        load_any("minari:x-y", get_family("point-robot-wind"))
