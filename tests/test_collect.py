"""SAC vectorised over tasks, and expert-data collection with checkpoint/resume."""

from dataclasses import dataclass

import gymnasium as gym
import jax
import numpy as np
import pytest

from pbomac.data import load_dataset, sac
from pbomac.data.collect import CHECKPOINT_FILE, DEFAULT_BUDGETS, REPORT_FILE, collect
from pbomac.data.sac_experts import episode_quotas
from pbomac.envs import get_family
from pbomac.envs.family import TaskFamily
from pbomac.envs.vector import make_vector_env
from pbomac.errors import ConfigError
from pbomac.running.rollout import rollout

TINY = sac.SACConfig(hidden=(32, 32), batch_size=32, updates_per_call=10)


def _random_batch(rng, n_tasks, n_steps, batch_size, obs_dim, act_dim):
    return {
        "obs": rng.normal(size=(n_tasks, n_steps, batch_size, obs_dim)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n_tasks, n_steps, batch_size, act_dim)).astype(np.float32),
        "reward": rng.normal(size=(n_tasks, n_steps, batch_size)).astype(np.float32),
        "next_obs": rng.normal(size=(n_tasks, n_steps, batch_size, obs_dim)).astype(np.float32),
        "done": (rng.uniform(size=(n_tasks, n_steps, batch_size)) < 0.1).astype(np.float32),
    }


def test_vmapped_update_changes_every_task_and_metrics_are_finite():
    state = sac.init(jax.random.PRNGKey(0), 3, 4, 2, TINY)
    assert state.params["actor"][0]["w"].shape == (3, 4, 32)
    assert state.params["critic"][0]["w"].shape == (3, 2, 6, 32)  # tasks, twin critics, in, out
    # tasks are initialised independently
    assert not np.allclose(state.params["actor"][0]["w"][0], state.params["actor"][0]["w"][1])
    batch = _random_batch(np.random.default_rng(0), 3, 5, 32, 4, 2)
    new, metrics = sac.update(state, batch, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(new.step, [5, 5, 5])
    for name in ("actor", "critic", "log_alpha"):
        for old_leaf, new_leaf in zip(
            jax.tree.leaves(state.params[name]), jax.tree.leaves(new.params[name]), strict=True
        ):
            for t in range(3):
                assert not np.allclose(old_leaf[t], new_leaf[t]), name
    # targets move slowly towards the critics: θ̄ = (1-τ) θ̄ + τ θ
    old_t, new_t = state.target_critic[0]["w"], new.target_critic[0]["w"]
    assert 0 < float(np.abs(new_t - old_t).max()) < float(np.abs(new.params["critic"][0]["w"] - old_t).max())
    for name, value in metrics.items():
        assert value.shape == (3,), name
        assert np.all(np.isfinite(value)), name


def test_act_is_in_the_unit_box_and_deterministic_mode_is_repeatable():
    state = sac.init(jax.random.PRNGKey(0), 2, 3, 2, TINY)
    obs = np.random.default_rng(0).normal(size=(2, 7, 3)).astype(np.float32) * 10
    a = np.asarray(sac.act(state.params, obs, jax.random.PRNGKey(1), deterministic=False))
    b = np.asarray(sac.act(state.params, obs, jax.random.PRNGKey(2), deterministic=False))
    assert a.shape == (2, 7, 2) and np.all(np.abs(a) <= 1)
    assert not np.allclose(a, b)
    d1 = sac.act(state.params, obs, jax.random.PRNGKey(1), deterministic=True)
    d2 = sac.act(state.params, obs, jax.random.PRNGKey(2), deterministic=True)
    np.testing.assert_array_equal(d1, d2)


def _check_dataset(path, tasks, n_traj, horizon, obs_dim=2, act_dim=2):
    data = load_dataset(path, obs_dim=obs_dim, act_dim=act_dim, env="point-robot-wind")
    assert sorted(data.tasks) == list(tasks)
    family = get_family("point-robot-wind")
    for k in tasks:
        task = data.tasks[k]
        assert data.task_params[k] == family.task_params(k)
        assert len(task) == n_traj * horizon
        assert task.obs.shape == task.next_obs.shape == (n_traj * horizon, obs_dim)
        assert task.action.shape == (n_traj * horizon, act_dim)
        np.testing.assert_array_equal(task.traj_id, np.repeat(np.arange(n_traj), horizon))
        np.testing.assert_array_equal(task.step, np.tile(np.arange(horizon), n_traj))
        np.testing.assert_array_equal(task.timeout, task.step == horizon - 1)
        assert not task.terminal.any()
        np.testing.assert_array_equal(task.obs[task.step == 0], 0.0)  # episodes start at the origin
        # consecutive transitions chain within a trajectory
        inner = task.step[1:] > 0
        np.testing.assert_allclose(task.obs[1:][inner], task.next_obs[:-1][inner])
    assert "SAC" in data.behaviour and data.seed == 0
    return data


def test_tiny_collection_writes_a_valid_dataset_and_is_seeded(tmp_path):
    family = get_family("point-robot-wind")
    kwargs = dict(
        seed=0,
        env_steps=120,
        n_trajectories=3,
        envs_per_task=2,
        progress=False,
        tasks=(0, 3, 7),
        config=TINY,
        warmup_steps=40,
    )
    dataset, report = collect(family, tmp_path / "a", **kwargs)
    data = _check_dataset(tmp_path / "a" / "dataset.npz", (0, 3, 7), 3, family.horizon)
    assert (tmp_path / "a" / REPORT_FILE).exists()
    assert not (tmp_path / "a" / CHECKPOINT_FILE).exists()
    assert report["env_steps_per_task"] == 120 and report["gradient_steps_per_task"] > 0
    assert set(report["per_task"]) == {"0", "3", "7"}
    for k in (0, 3, 7):
        returns = data.tasks[k].trajectory_returns()
        assert report["per_task"][str(k)]["mean_return"] == pytest.approx(returns.mean())
        assert report["per_task"][str(k)]["std_return"] == pytest.approx(returns.std())
        np.testing.assert_array_equal(dataset.tasks[k].action, data.tasks[k].action)

    again, _ = collect(family, tmp_path / "b", **kwargs)
    other, _ = collect(family, tmp_path / "c", **{**kwargs, "seed": 1})
    for k in (0, 3, 7):
        np.testing.assert_array_equal(again.tasks[k].action, dataset.tasks[k].action)
        assert not np.allclose(other.tasks[k].action, dataset.tasks[k].action)


class _Stop(Exception):
    pass


def test_killed_collection_resumes_from_its_checkpoint(tmp_path):
    family = get_family("point-robot-wind")
    kwargs = dict(
        seed=0,
        env_steps=160,
        n_trajectories=2,
        progress=False,
        tasks=(1, 2),
        config=TINY,
        warmup_steps=40,
        checkpoint_every=0.25,
    )
    _, full = collect(family, tmp_path / "full", **kwargs)

    def kill(env_steps_done):
        if env_steps_done == 100:  # checkpoints were written at 40, 80 steps
            raise _Stop

    with pytest.raises(_Stop):
        collect(family, tmp_path / "run", callback=kill, **kwargs)
    assert (tmp_path / "run" / CHECKPOINT_FILE).exists()
    assert not (tmp_path / "run" / "dataset.npz").exists()

    with pytest.raises(ConfigError, match="other arguments"):
        collect(family, tmp_path / "run", **{**kwargs, "seed": 5})

    _, report = collect(family, tmp_path / "run", **kwargs)
    assert report["resumed_from_env_step"] == 80
    assert report["gradient_steps_per_task"] == full["gradient_steps_per_task"]
    assert report["env_steps_per_task"] == 160
    assert not (tmp_path / "run" / CHECKPOINT_FILE).exists()
    _check_dataset(tmp_path / "run" / "dataset.npz", (1, 2), 2, family.horizon)


# --- a generic family: early termination and an action box other than [-1, 1] -----------------


class _LineEnv(gym.Env):
    """1-D walk ``x' = x + (a - 0.5) + drift`` with ``a`` in the box ``[-0.5, 1.5]``, reward
    ``-|x' - 1|``; terminates on reaching ``x' >= 1``."""

    def __init__(self, task):
        self.task = task
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)
        self.action_space = gym.spaces.Box(-0.5, 1.5, (1,), np.float32)
        self.x = 0.0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.1, 0.1))
        return np.array([self.x]), {}

    def step(self, action):
        assert self.action_space.contains(np.asarray(action, np.float32)), action
        self.x += float(action[0]) - 0.5 + 0.1 * self.task
        return np.array([self.x]), -abs(self.x - 1.0), self.x >= 1.0, False, {}


@dataclass(frozen=True)
class _LineFamily(TaskFamily):
    id: str = "line-test"
    n_tasks: int = 2
    n_train: int = 1
    horizon: int = 12

    def make(self, task):
        return _LineEnv(task)

    def task_params(self, task):
        return {"drift": 0.1 * task}


def test_generic_family_with_termination_and_scaled_actions(tmp_path):
    dataset, report = collect(
        _LineFamily(),
        tmp_path,
        seed=3,
        env_steps=150,
        n_trajectories=6,
        envs_per_task=3,
        progress=False,
        config=TINY,
        warmup_steps=50,
    )
    data = load_dataset(tmp_path / "dataset.npz", obs_dim=1, act_dim=1, env="line-test")
    assert data.task_params == {0: {"drift": 0.0}, 1: {"drift": 0.1}}
    for task in data.tasks.values():
        assert task.n_trajectories == 6
        assert np.all((task.action >= -0.5) & (task.action <= 1.5))
        last = np.r_[task.traj_id[1:] != task.traj_id[:-1], True]
        # every trajectory ends exactly once, by termination or by the horizon, never both
        np.testing.assert_array_equal(task.terminal | task.timeout, last)
        assert not (task.terminal & task.timeout).any()
        np.testing.assert_array_equal(task.terminal, last & (task.next_obs[:, 0] >= 1.0))
        assert task.step.max() < 12
        np.testing.assert_array_equal(task.step[task.timeout], 11)
    assert any(t.terminal.any() for t in data.tasks.values())
    assert any(t.timeout.any() for t in data.tasks.values())
    assert report["env_steps_per_task"] == 150


def test_vector_env_is_task_major_and_episode_limits_idle_the_envs():
    family = _LineFamily()
    venv = make_vector_env(family, (1, 0), 3, max_episodes=[1, 0, 2, 1, 1, 1])
    assert venv.num_envs == 6
    assert [venv.envs[i].unwrapped.task for i in range(6)] == [1, 1, 1, 0, 0, 0]
    obs, _ = venv.reset(seed=list(range(6)))
    finished = np.zeros(6, dtype=int)
    for _ in range(3 * family.horizon):
        obs, reward, term, trunc, info = venv.step(np.full((6, 1), 1.5, np.float32))
        finished += term | trunc
    np.testing.assert_array_equal(finished, [1, 0, 2, 1, 1, 1])
    venv.close()
    np.testing.assert_array_equal(episode_quotas(7, 3), [3, 2, 2])
    with pytest.raises(ConfigError, match="one entry per sub-env"):
        make_vector_env(family, (0, 1), 2, max_episodes=[1, 1, 1])


def test_rollout_runs_exactly_one_episode_per_env_with_early_termination():
    family = _LineFamily()
    policy = lambda obs, index: np.where(index[:, None] == 0, 1.5, 0.45).astype(np.float32)
    returns, _, data = rollout(family, [0, 1], 4, policy, seed=0, record=True)
    assert returns.shape == (2, 4)
    # task 0 moves by +1 per step and terminates within 2 steps; task 1 moves by 0.05 and times out
    for task, r in zip(data, returns, strict=True):
        last = np.r_[task.traj_id[1:] != task.traj_id[:-1], True]
        assert task.n_trajectories == 4
        np.testing.assert_array_equal(task.terminal | task.timeout, last)
        assert task.trajectory_returns() == pytest.approx(r)
    assert data[0].terminal.sum() == 4 and len(data[0]) <= 8
    assert len(data[1]) == 4 * family.horizon and data[1].timeout.sum() == 4


@pytest.mark.parametrize("env_id", ["cheetah-vel", "cheetah-dir", "ant-dir"])
def test_mujoco_benchmarks_have_default_budgets(env_id):
    budget = DEFAULT_BUDGETS[env_id]
    assert budget["env_steps"] >= 10 * budget["warmup_steps"] > 0
    assert isinstance(budget["config"], sac.SACConfig)


def _check_mujoco_dataset(path, env_id, tasks, n_traj, obs_dim, act_dim):
    family = get_family(env_id)
    data = load_dataset(path, obs_dim=obs_dim, act_dim=act_dim, env=env_id)
    assert sorted(data.tasks) == list(tasks)
    for k in tasks:
        task = data.tasks[k]
        assert data.task_params[k] == family.task_params(k)
        assert task.obs.dtype == task.next_obs.dtype == np.float32 and task.obs.shape[1] == obs_dim
        assert task.n_trajectories == n_traj
        last = np.r_[task.traj_id[1:] != task.traj_id[:-1], True]
        np.testing.assert_array_equal(task.terminal | task.timeout, last)
        inner = task.step[1:] > 0
        np.testing.assert_array_equal(task.obs[1:][inner], task.next_obs[:-1][inner])
        assert np.all(np.abs(task.action) <= 1)
    assert data.extra["sac_config"]["hidden"] == list(TINY.hidden) and "SAC" in data.behaviour
    return data


def test_tiny_cheetah_dir_collection_is_valid_and_resumes(tmp_path):
    family = get_family("cheetah-dir")
    kwargs = dict(
        seed=0,
        env_steps=400,
        n_trajectories=2,
        envs_per_task=2,
        progress=False,
        config=TINY,
        warmup_steps=100,
        checkpoint_every=0.25,
    )
    _, full = collect(family, tmp_path / "full", **kwargs)
    data = _check_mujoco_dataset(tmp_path / "full" / "dataset.npz", "cheetah-dir", (0, 1), 2, 20, 6)
    for task in data.tasks.values():  # no termination: 200-step trajectories
        assert len(task) == 2 * 200 and task.timeout.sum() == 2 and not task.terminal.any()
        np.testing.assert_array_equal(task.step, np.tile(np.arange(200), 2))
    assert data.task_params == {0: {"direction": -1.0}, 1: {"direction": 1.0}}
    rates = full["throughput"]
    assert rates["env_steps_per_s"] > 0 and rates["gradient_steps_per_s_per_task"] > 0
    assert full["gradient_steps_per_task"] == (400 - 100) // 10 * 10

    def kill(env_steps_done):
        if env_steps_done == 260:  # checkpoints every 100 steps
            raise _Stop

    with pytest.raises(_Stop):
        collect(family, tmp_path / "run", callback=kill, **kwargs)
    assert (tmp_path / "run" / CHECKPOINT_FILE).exists()
    _, report = collect(family, tmp_path / "run", **kwargs)
    assert report["resumed_from_env_step"] == 200
    assert report["gradient_steps_per_task"] == full["gradient_steps_per_task"]
    assert not (tmp_path / "run" / CHECKPOINT_FILE).exists()
    _check_mujoco_dataset(tmp_path / "run" / "dataset.npz", "cheetah-dir", (0, 1), 2, 20, 6)


def test_ant_dir_collection_in_worker_processes_matches_the_synchronous_one(tmp_path):
    family = get_family("ant-dir")
    # random warm-up only (no SAC update to compile for ant-dir's shapes): the env side is tested
    kwargs = dict(seed=1, env_steps=150, n_trajectories=3, progress=False, config=TINY, warmup_steps=150)
    sync, _ = collect(family, tmp_path / "sync", **kwargs)
    asyn, report = collect(family, tmp_path / "async", asynchronous=True, **kwargs)
    assert report["asynchronous"]
    _check_mujoco_dataset(tmp_path / "async" / "dataset.npz", "ant-dir", (0, 1), 3, 27, 8)
    for k in (0, 1):
        np.testing.assert_array_equal(sync.tasks[k].obs, asyn.tasks[k].obs)
        np.testing.assert_array_equal(sync.tasks[k].action, asyn.tasks[k].action)


@pytest.mark.slow
def test_sac_experts_beat_the_random_policy_on_point_robot_wind(tmp_path):
    family = get_family("point-robot-wind")
    tasks = (0, 7, 12)
    _, report = collect(family, tmp_path, seed=0, n_trajectories=20, tasks=tasks, progress=False)
    rng = np.random.default_rng(0)
    random_returns = []
    for k in tasks:
        env = family.make(k)
        for _ in range(20):
            env.reset()
            done, ret = False, 0.0
            while not done:
                _, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 2))
                ret += r
                done = term or trunc
            random_returns.append(ret)
    random_mean = float(np.mean(random_returns))
    for k in tasks:
        assert report["per_task"][str(k)]["mean_return"] > random_mean + 15, (report["per_task"], random_mean)
        assert report["per_task"][str(k)]["mean_return"] > -6.0, report["per_task"]
