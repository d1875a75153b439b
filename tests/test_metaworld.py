"""MetaWorld task families (Reach, Door-Close, Drawer-Open) and the scripted-expert collection."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

pytest.importorskip("metaworld")

from pbomac.algos.td3bc import TD3BCConfig
from pbomac.data import load_dataset  # noqa: E402
from pbomac.data.scripted import collect_scripted, scripted_policy  # noqa: E402
from pbomac.envs import get_family  # noqa: E402
from pbomac.envs.metaworld_tasks import _SPECS, MAX_PATH_LENGTH  # noqa: E402
from pbomac.errors import ConfigError  # noqa: E402
from pbomac.running.config import MetaTestConfig

IDS = ["metaworld-reach", "metaworld-door-close", "metaworld-drawer-open"]

# The appendix's ranges (C.4); every task goal must lie inside them.
APPENDIX_GOAL_RANGES = {
    "metaworld-reach": ((-0.1, 0.8, 0.05), (0.1, 0.9, 0.3)),
    "metaworld-door-close": ((0.2, 0.65, 0.1499), (0.3, 0.75, 0.1501)),
    "metaworld-drawer-open": ((-0.5, 0.40, 0.05), (0.5, 1.0, 0.5)),
}


def _goals(family, tasks):
    return [tuple(family.task_params(k)["goal"]) for k in tasks]


@pytest.mark.parametrize("env_id", IDS)
def test_family_builds_with_metaworld_spaces(env_id):
    family = get_family(env_id)
    assert family.horizon == MAX_PATH_LENGTH == 500
    assert family.train_tasks == tuple(range(10)) and family.test_tasks == tuple(range(10, 15))
    env = family.make(3)
    obs, info = env.reset(seed=0)
    assert obs.shape == (39,) and obs.dtype == np.float64
    assert env.observation_space.shape == (39,) and env.observation_space.dtype == np.float64
    assert env.action_space.shape == (4,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    np.testing.assert_array_equal(obs[-3:], 0.0)  # goal hidden, as in ML1
    np.testing.assert_allclose(env.unwrapped.target, family.task_params(3)["goal"])
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs.shape == (39,) and obs.dtype == np.float64 and isinstance(reward, float)
    assert not terminated and not truncated and "success" in info
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_task_lists_disjoint_reproducible_and_in_the_appendix_ranges(env_id):
    family = get_family(env_id)
    train, test = _goals(family, family.train_tasks), _goals(family, family.test_tasks)
    assert len(set(train + test)) == len(train) + len(test)  # disjoint, no duplicates
    assert _goals(get_family(env_id), family.all_tasks) == train + test
    assert _goals(get_family(env_id, n_tasks=30, n_train=20), range(15)) == train + test  # prefix-stable
    assert _goals(get_family(env_id, seed=4321), family.all_tasks) != train + test
    low, high = APPENDIX_GOAL_RANGES[env_id]
    assert np.all(np.array(train + test) >= low) and np.all(np.array(train + test) <= high)
    params = family.task_params(0)
    assert set(params) == {"object", "goal"} and all(isinstance(x, float) for x in params["goal"])


@pytest.mark.parametrize("env_id", IDS)
def test_reset_spaces_are_metaworlds(env_id):
    import metaworld

    name = get_family(env_id).ENV_NAME
    space = metaworld.ALL_V3_ENVIRONMENTS[name]()._random_reset_space
    np.testing.assert_array_equal(space.low, _SPECS[name]["low"])
    np.testing.assert_array_equal(space.high, _SPECS[name]["high"])


def test_reach_tasks_keep_metaworlds_puck_goal_distance():
    family = get_family("metaworld-reach", n_tasks=50, n_train=40)
    for k in family.all_tasks:
        p = family.task_params(k)
        assert np.linalg.norm(np.subtract(p["object"][:2], p["goal"][:2])) >= 0.15


def test_success_is_metaworlds_flag():
    family = get_family("metaworld-reach", horizon=150)
    env = family.make(0)
    policy = scripted_policy(family)
    obs, _ = env.reset(seed=0)
    hits = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the scripted policy's "Constant(s) may be too high"
        for _ in range(family.horizon):
            obs, _, terminated, truncated, info = env.step(policy.get_action(env.unwrapped.expert_obs(obs)))
            assert info["success"] == float(info["obj_to_target"] <= 0.05)  # MetaWorld's reach criterion
            hits.append(info["success"])
            if terminated or truncated:
                break
    assert truncated and len(hits) == family.horizon and any(hits)
    obs, _ = env.reset(seed=0)
    for _ in range(family.horizon):
        obs, _, _, truncated, info = env.step(np.zeros(4))
        assert not info["success"]
    assert truncated
    env.close()


def test_bad_input_raises_config_error(tmp_path):
    with pytest.raises(ConfigError):
        get_family("metaworld-reach", n_train=15)
    with pytest.raises(ConfigError):
        get_family("metaworld-door-close", horizon=0)
    with pytest.raises(ConfigError):
        get_family("metaworld-drawer-open", no_such_option=1)
    family = get_family("metaworld-reach")
    with pytest.raises(ConfigError):
        family.task_params(15)
    with pytest.raises(ConfigError):
        family.make(-1)
    with pytest.raises(ConfigError):
        collect_scripted(family, tmp_path, tasks=[99])
    with pytest.raises(ConfigError):
        collect_scripted(family, tmp_path, action_noise=-0.1)
    with pytest.raises(ConfigError):
        collect_scripted(family, tmp_path, n_trajectories=0)
    with pytest.raises(ConfigError):
        collect_scripted(get_family("point-robot-wind"), tmp_path)


def test_tiny_scripted_collection_round_trips(tmp_path):
    family = get_family("metaworld-drawer-open", horizon=25)
    dataset = collect_scripted(family, tmp_path, n_trajectories=2, action_noise=0.1, seed=3, tasks=[12])
    back = load_dataset(tmp_path / "dataset.npz", obs_dim=39, act_dim=4, env="metaworld-drawer-open")
    task = back.tasks[12]
    assert sorted(back.tasks) == [12] and len(task) == 2 * 25 and task.n_trajectories == 2
    assert task.timeout.sum() == 2 and not task.terminal.any() and task.timeout[24] and task.timeout[-1]
    assert np.all(np.abs(task.action) <= 1.0)
    np.testing.assert_allclose(task.obs[1:25], task.next_obs[:24])
    assert back.task_params[12] == family.task_params(12)
    assert "scripted expert" in back.behaviour and "0.1" in back.behaviour
    assert back.extra["action_noise"] == 0.1 and back.extra["scripted_expert"]
    assert set(back.extra["success_rate"]) == {"12"} and 0.0 <= back.extra["success_rate"]["12"] <= 1.0
    np.testing.assert_allclose(task.reward, dataset.tasks[12].reward)
    again = collect_scripted(family, tmp_path / "again", n_trajectories=2, action_noise=0.1, seed=3, tasks=[12])
    np.testing.assert_array_equal(again.tasks[12].action, dataset.tasks[12].action)  # fixed per seed


def test_cli_collects_metaworld_with_the_scripted_expert(tmp_path):
    from pbomac.cli import main
    from pbomac.data import load_dataset
    from pbomac.envs import get_family

    assert get_family("metaworld-reach", horizon=20).horizon == 20
    assert (
        main(
            [
                "collect",
                "--env",
                "metaworld-reach",
                "--out",
                str(tmp_path),
                "--trajectories",
                "1",
                "--action-noise",
                "0.2",
            ]
        )
        == 0
    )
    ds = load_dataset(tmp_path / "dataset.npz")
    assert ds.env == "metaworld-reach" and sorted(ds.tasks) == list(range(15))
    assert ds.extra["scripted_expert"] and ds.extra["action_noise"] == 0.2
    assert ds.obs_dim == 39 and ds.act_dim == 4


def test_rollout_success_rates_come_from_metaworlds_flag():
    """Batched rollouts report per-episode success (MetaWorld's flag at any step): a proportional
    controller to each task's (hidden) goal succeeds on Reach, standing still does not."""
    from pbomac.running.rollout import rollout

    family = get_family("metaworld-reach", horizon=60)
    tasks = [0, 11]
    goals = np.array([family.task_params(k)["goal"] for k in tasks])

    def to_goal(obs, index):
        a = np.zeros((len(obs), 4))
        a[:, :3] = np.clip(10 * (goals[index] - obs[:, :3]), -1, 1)
        return a

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        good = rollout(family, tasks, 2, to_goal, seed=0)
        still = rollout(family, tasks, 2, lambda obs, index: np.zeros((len(obs), 4)), seed=0)
    assert good.success.shape == (2, 2) and good.success.min() == 1.0
    assert still.success.max() == 0.0
    assert good.returns.mean() > still.returns.mean()


def test_summary_reports_success_rates(tmp_path):
    """A tiny PBOMAC run on MetaWorld: meta-test, behaviour and random blocks carry success rates."""
    from pbomac.running.config import TrainConfig
    from pbomac.running.train import train

    options = {"n_tasks": 4, "n_train": 2, "horizon": 30}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        collect_scripted(get_family("metaworld-reach", **options), tmp_path / "data", n_trajectories=2, seed=0)
        cfg = TrainConfig(
            env="metaworld-reach",
            env_options=options,
            data=str(tmp_path / "data"),
            steps=50,
            steps_per_call=50,
            eval_every=50,
            td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
            meta_test=MetaTestConfig(random_episodes=2, num_evals=2, final_episodes=2, adapt_steps=4),
        )
        summary = train(cfg, tmp_path / "run", progress=False)
    for block in ("meta_test", "meta_train", "random"):
        assert 0.0 <= summary[block]["success_rate"] <= 1.0
        assert set(summary[block]["per_task_success"]) == {str(k) for k in summary[block]["tasks"]}
    assert 0.0 <= summary["behaviour"]["success_rate"] <= 1.0
    assert "meta_test_success" in open(tmp_path / "run" / "metrics.csv").readline()
