"""Point-Robot-Wind families of many tasks: winds, the scripted expert, its cached default data,
and the 200-task preset."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import scripted_dataset

from pbomac.data import load_any, load_dataset, save_dataset, scripted_point
from pbomac.data.cache import SCRIPTED_POINT_SETTINGS, cache_dir, default_dataset_for, point_robot_cache_name
from pbomac.data.scripted_point import collect_scripted_point, expert_action
from pbomac.envs import get_family
from pbomac.envs.point_robot_wind import wind_list
from pbomac.errors import ConfigError, DatasetError
from pbomac.running.config import TrainConfig, from_dict, load_config_file

PRESET = Path(__file__).resolve().parents[1] / "configs" / "point-robot-wind-200.json"
BIG = {"n_tasks": 200, "n_train": 160, "n_wind_draws": 200}
SMALL = {"n_tasks": 30, "n_train": 24, "n_wind_draws": 30}  # a cheap non-default family for the cache tests


def test_200_task_family_builds_and_makes_envs():
    fam = get_family("point-robot-wind", **BIG)
    assert fam.n_tasks == 200 and len(fam.train_tasks) == 160 and len(fam.test_tasks) == 40
    assert fam.train_tasks == tuple(range(160)) and fam.test_tasks == tuple(range(160, 200))
    winds = wind_list(200, 200)
    for k in (0, 57, 199):
        env = fam.make(k)
        assert env.spec.id == "pbomac/point-robot-wind-v0" and env.spec.max_episode_steps == 20
        assert env.unwrapped.task == k and np.array_equal(env.unwrapped.wind, winds[k])
        assert fam.task_params(k) == {"wind": winds[k].tolist(), "goal": [1.0, 0.0]}
        obs, _ = env.reset(seed=0)
        obs, r, term, trunc, _ = env.step(np.array([0.5, -0.5], np.float32))
        assert np.allclose(obs, [0.5, -0.5] + winds[k], atol=1e-12) and not (term or trunc)
        env.close()
    # the same env straight through gym.make with the family's kwargs
    env = gym.make(fam.gym_id, task=199, **fam.env_kwargs())
    assert np.array_equal(env.unwrapped.wind, winds[199])
    assert fam.spaces() == (2, 2, 1.0)


def test_too_few_wind_draws_is_a_config_error():
    with pytest.raises(ConfigError, match="n_wind_draws >= n_tasks"):
        get_family("point-robot-wind", n_tasks=200, n_train=160)
    with pytest.raises(ConfigError, match="action_scale"):
        get_family("point-robot-wind", action_scale=0.0)


def test_first_15_winds_differ_from_the_15_task_familys_in_y_only():
    old = np.array([get_family("point-robot-wind").task_params(k)["wind"] for k in range(15)])
    new = np.array([get_family("point-robot-wind", **BIG).task_params(k)["wind"] for k in range(15)])
    assert np.array_equal(old[:, 0], new[:, 0])  # x: the first 15 of the same stream
    assert np.all(old[:, 1] != new[:, 1])  # y: draws 20-34 vs 200-214 of the stream
    # the 20-draw list's y-components are the 200-draw list's x-components 20-34
    assert np.array_equal(old[:, 1], wind_list(200, 200)[20:35, 0])
    assert np.all(np.abs(wind_list(200, 200)) <= 0.05)


@pytest.fixture(scope="module")
def big_sample(tmp_path_factory):
    fam = get_family("point-robot-wind", **BIG)
    out = tmp_path_factory.mktemp("prw200")
    return fam, collect_scripted_point(fam, out, n_trajectories=8, tasks=[0, 3, 57, 199]), out


def test_expert_data_resimulate_exactly_in_the_env(big_sample):
    fam, data, out = big_sample
    loaded = load_dataset(out / "dataset.npz", obs_dim=2, act_dim=2, env="point-robot-wind")
    assert sorted(loaded.tasks) == [0, 3, 57, 199]
    assert loaded.extra["scripted_expert"] and loaded.extra["n_tasks"] == 200
    assert loaded.extra["n_wind_draws"] == 200 and loaded.extra["action_noise"] == 0.1
    assert loaded.extra["n_trajectories"] == 8 and "noise std 0.1" in loaded.behaviour
    for k, task in loaded.tasks.items():
        assert loaded.task_params[k] == fam.task_params(k)
        assert len(task) == 8 * 20 and task.n_trajectories == 8
        env = fam.make(k)
        for i in range(len(task)):
            if task.step[i] == 0:
                obs, _ = env.reset()
            assert np.array_equal(np.float32(obs), task.obs[i])
            obs, r, term, trunc, _ = env.step(task.action[i])
            assert np.array_equal(np.float32(obs), task.next_obs[i]) and np.float32(r) == task.reward[i]
            assert term == task.terminal[i] and trunc == task.timeout[i] == (task.step[i] == 19)
        env.close()


def test_expert_is_noisy_one_step_optimal(big_sample):
    fam, data, _ = big_sample
    task = data.tasks[57]
    wind = np.array(fam.task_params(57)["wind"])
    resid = task.action - expert_action(task.obs.astype(np.float64), wind)
    assert 0.07 < resid.std() < 0.11 and np.all(np.abs(task.action) <= 1)
    assert np.allclose(expert_action([0.5, 0.2], wind), np.clip([0.5, -0.2] - wind, -1, 1))


def test_expert_return_far_above_random(big_sample):
    fam, data, _ = big_sample
    rng = np.random.default_rng(0)
    for k in (0, 57, 199):
        env = fam.make(k)
        rand = []
        for _ in range(20):
            env.reset()
            total, done = 0.0, False
            while not done:
                _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
                total, done = total + r, term or trunc
            rand.append(total)
        expert = data.tasks[k].trajectory_returns().mean()
        assert expert > -3.5 and expert > np.mean(rand) + 10, (k, expert, np.mean(rand))


def test_task_data_do_not_depend_on_the_other_tasks(tmp_path):
    fam = get_family("point-robot-wind", **BIG)
    alone = collect_scripted_point(fam, tmp_path / "a", n_trajectories=4, tasks=[3], seed=7).tasks[3]
    many = collect_scripted_point(fam, tmp_path / "b", n_trajectories=4, tasks=range(6), seed=7).tasks[3]
    other = collect_scripted_point(fam, tmp_path / "c", n_trajectories=4, tasks=[3], seed=8).tasks[3]
    for name in ("obs", "action", "reward", "next_obs", "terminal", "timeout", "traj_id", "step"):
        assert np.array_equal(getattr(alone, name), getattr(many, name)), name
    assert not np.array_equal(alone.action, other.action)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_trajectories": 0}, "n_trajectories"),
        ({"n_trajectories": 2.5}, "n_trajectories"),
        ({"action_noise": -0.1}, "action_noise"),
        ({"action_noise": "lots"}, "action_noise"),
        ({"seed": -1}, "seed"),
        ({"tasks": [0, 30]}, "tasks"),
        ({"tasks": [1, 1]}, "tasks"),
        ({"tasks": []}, "tasks"),
    ],
)
def test_bad_arguments_raise_config_error(tmp_path, kwargs, match):
    with pytest.raises(ConfigError, match=match):
        collect_scripted_point(get_family("point-robot-wind", **SMALL), tmp_path, **kwargs)
    assert not (tmp_path / "dataset.npz").exists()


def test_only_point_robot_families(tmp_path):
    with pytest.raises(ConfigError, match="point-robot-wind family"):
        collect_scripted_point(get_family("cheetah-dir"), tmp_path)


def test_cache_folder_names():
    name = lambda **o: point_robot_cache_name(get_family("point-robot-wind", **o))  # noqa: E731
    assert name() is None and name(n_train=12) is None and name(test_on_train=True, n_train=15) is None
    assert name(**BIG) == "point-robot-wind-200"
    assert name(n_tasks=200, n_train=100, n_wind_draws=200) == "point-robot-wind-200"
    assert name(n_tasks=200, n_train=160, n_wind_draws=300) == "point-robot-wind-200-n_wind_draws300"
    assert name(n_tasks=18, n_train=10) == "point-robot-wind-18"
    assert name(n_wind_draws=15) == "point-robot-wind-15-n_wind_draws15"
    assert name(action_scale=0.1) == "point-robot-wind-15-action_scale0.1"
    assert name(**SMALL, action_scale=0.1, horizon=30) == "point-robot-wind-30-action_scale0.1-horizon30"


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PBOMAC_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("PBOMAC_OFFICIAL_DATA", raising=False)
    return tmp_path / "cache"


def _no_collection(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("collected again")

    monkeypatch.setattr(scripted_point, "collect_scripted_point", fail)


def test_default_dataset_for_collects_once_and_caches(cache, monkeypatch):
    logs = []
    path = default_dataset_for("point-robot-wind", SMALL, progress=False, log=logs.append)
    assert Path(path) == cache_dir() / "data" / "point-robot-wind-30" and len(logs) == 1
    fam = get_family("point-robot-wind", **SMALL)
    data = load_any(path, fam, 2, 2)
    n_traj = SCRIPTED_POINT_SETTINGS["n_trajectories"]
    assert sorted(data.tasks) == list(range(30)) and all(len(t) == n_traj * 20 for t in data.tasks.values())
    assert data.extra["n_trajectories"] == n_traj and data.extra["action_noise"] == 0.1
    mtime = (Path(path) / "dataset.npz").stat().st_mtime_ns
    _no_collection(monkeypatch)
    # a different split of the same tasks trains on the same data
    assert default_dataset_for("point-robot-wind", {**SMALL, "n_train": 10}, log=logs.append) == path
    assert (Path(path) / "dataset.npz").stat().st_mtime_ns == mtime and len(logs) == 1
    from pbomac.running.setup import Setup

    setup = Setup.build(TrainConfig(env_options=SMALL, data=path))
    assert setup.train_tasks == tuple(range(24)) and setup.family.test_tasks == tuple(range(24, 30))


def test_mismatching_scripted_cache_is_recollected(cache):
    folder = cache / "data" / "point-robot-wind-30"
    other = get_family("point-robot-wind", n_tasks=30, n_train=24, n_wind_draws=40)  # other y-winds
    collect_scripted_point(other, folder, n_trajectories=SCRIPTED_POINT_SETTINGS["n_trajectories"])
    logs = []
    path = default_dataset_for("point-robot-wind", SMALL, progress=False, log=logs.append)
    assert Path(path) == folder and "re-collecting" in logs[0] and "n_wind_draws=40" in logs[0]
    meta = load_dataset(folder / "dataset.npz")
    assert (
        meta.extra["n_wind_draws"] == 30 and meta.extra["n_trajectories"] == SCRIPTED_POINT_SETTINGS["n_trajectories"]
    )
    assert meta.task_params[5] == get_family("point-robot-wind", **SMALL).task_params(5)
    # too few tasks (e.g. a partial collection) is re-collected as well
    collect_scripted_point(get_family("point-robot-wind", **SMALL), folder, n_trajectories=2, tasks=[0, 1])
    logs.clear()
    default_dataset_for("point-robot-wind", SMALL, progress=False, log=logs.append)
    assert "re-collecting" in logs[0] and len(load_dataset(folder / "dataset.npz").tasks) == 30


def test_foreign_or_unreadable_cache_is_rejected(cache, monkeypatch):
    folder = cache / "data" / "point-robot-wind-30"
    folder.mkdir(parents=True)
    _no_collection(monkeypatch)
    save_dataset(scripted_dataset(n_trajectories=1), folder / "dataset.npz")  # 15 tasks, not ours
    with pytest.raises(DatasetError, match="do not match the 30-task point-robot-wind family"):
        default_dataset_for("point-robot-wind", SMALL, log=lambda *_: None)
    (folder / "dataset.npz").write_bytes(b"not a zip file")
    with pytest.raises(DatasetError, match="unreadable cached dataset"):
        default_dataset_for("point-robot-wind", SMALL, log=lambda *_: None)


def test_default_family_and_other_envs_keep_default_dataset(cache, monkeypatch):
    _no_collection(monkeypatch)
    default = cache / "data" / "point-robot-wind"
    default.mkdir(parents=True)
    (default / "dataset.npz").write_bytes(b"")  # default_dataset only looks for the file
    assert default_dataset_for("point-robot-wind", {}) == str(default)
    assert default_dataset_for("point-robot-wind", {"n_train": 12}) == str(default)
    with pytest.raises(ConfigError, match="pbomac collect --env cheetah-dir"):
        default_dataset_for("cheetah-dir", {})
    with pytest.raises(ConfigError, match="unknown env option"):
        default_dataset_for("point-robot-wind", {"n_taskz": 3})


def test_200_task_preset():
    raw = load_config_file(PRESET)
    assert "data" not in raw
    cfg = from_dict(TrainConfig, raw)
    assert cfg.env == "point-robot-wind" and cfg.env_options == BIG and cfg.meta_test.eval_train_tasks is False
    assert cfg.td3bc.hidden == (64, 64) and cfg.steps == 4000 and cfg.eval_every == 1000
    assert cfg.steps % cfg.steps_per_call == 0
    fam = get_family(cfg.env, **cfg.env_options)
    assert len(fam.train_tasks) == 160 and len(fam.test_tasks) == 40
    assert point_robot_cache_name(fam) == "point-robot-wind-200"
    assert json.loads(PRESET.read_text())["env_options"]["n_wind_draws"] == 200


def test_concurrent_runs_collect_the_default_data_once(cache, monkeypatch):
    """Two runs needing the same uncached data at once (threads here, processes alike: a file lock):
    one collects, the other waits and reads it."""
    import threading
    import time
    from concurrent.futures import ThreadPoolExecutor

    calls, original = [], scripted_point.collect_scripted_point
    started = threading.Event()

    def slow(*args, **kwargs):
        calls.append(1)
        started.set()
        time.sleep(1.0)  # the other run arrives while this one collects
        return original(*args, **kwargs)

    monkeypatch.setattr(scripted_point, "collect_scripted_point", slow)
    logs = []

    def run(delay):
        if delay:
            started.wait(30)
        return default_dataset_for("point-robot-wind", SMALL, progress=False, log=logs.append)

    with ThreadPoolExecutor(2) as pool:
        paths = list(pool.map(run, [0, 1]))
    assert paths[0] == paths[1] and len(calls) == 1
    assert any("waiting for another collection" in line for line in logs)
    assert len(load_dataset(Path(paths[0]) / "dataset.npz").tasks) == 30


def test_four_processes_share_one_cache(cache):
    """Four processes that need the same uncached data at once (as four `pbomac experiment` runs
    sharing one PBOMAC_CACHE do): one collects, the others wait on the lock; every one reads the
    same file, equal to a collection made alone."""
    import hashlib
    import os
    import subprocess
    import sys

    code = (
        "from pbomac.data.cache import default_dataset_for as d; "
        f"print(d('point-robot-wind', {SMALL!r}, progress=False, log=lambda m: print('LOG', m)))"
    )
    env = {**os.environ, "PBOMAC_CACHE": str(cache)}
    procs = [
        subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env) for _ in range(4)
    ]
    outs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0, 0]
    paths = {o.strip().splitlines()[-1] for o in outs}
    assert len(paths) == 1
    assert sum("LOG collecting" in o for o in outs) == 1  # one collection; the others waited or found it
    shared = hashlib.sha256((Path(paths.pop()) / "dataset.npz").read_bytes()).hexdigest()
    alone = cache.parent / "alone"
    collect_scripted_point(get_family("point-robot-wind", **SMALL), alone, progress=False, **SCRIPTED_POINT_SETTINGS)
    assert hashlib.sha256((alone / "dataset.npz").read_bytes()).hexdigest() == shared


@pytest.mark.slow  # four whole experiments at once: 10.5 min on 2 cores beside other jobs (session 26)
def test_four_experiments_share_one_cache(cache, tmp_path):
    """Four `pbomac experiment` processes started together on one PBOMAC_CACHE (uncached default
    data, empty compile cache), two into one output folder and two into folders of their own:
    one collection, every process exits 0, every trial finishes once per folder, and each trial's
    numbers are equal to those of the same spec run alone."""
    import os
    import subprocess
    import sys

    from tests.conftest import TINY_TRIAL

    spec = {
        "name": "shared",
        "benchmarks": [{"id": "prw", "config": {**TINY_TRIAL, "env_options": SMALL}, "data": ""}],
        "algos": ["pbomac", "mt-td3bc"],
        "seeds": [0, 1],
    }
    path = tmp_path / "shared.json"
    path.write_text(json.dumps(spec))
    env = {**os.environ, "PBOMAC_CACHE": str(cache)}
    outs = [tmp_path / "one", tmp_path / "one", tmp_path / "two", tmp_path / "three"]
    cmd = [sys.executable, "-m", "pbomac.cli", "experiment", str(path), "--local", "--no-progress", "--out"]
    procs = [
        subprocess.Popen(cmd + [str(o)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        for o in outs
    ]
    logs = [p.communicate(timeout=1200)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0, 0], "\n\n".join(logs)
    assert sum(log.count("collecting") for log in logs) <= 1, "\n\n".join(logs)

    def results(root: Path) -> dict:
        found = sorted((root / "shared" / "trials").rglob("summary.json"))
        assert len(found) == 4
        return {str(f.parent.relative_to(root)): json.loads(f.read_text())["meta_test"]["per_task"] for f in found}

    alone = tmp_path / "alone"
    subprocess.run(cmd + [str(alone)], check=True, env=env, capture_output=True, timeout=1200)
    expected = results(alone)
    for root in (tmp_path / "one", tmp_path / "two", tmp_path / "three"):
        assert results(root) == expected
