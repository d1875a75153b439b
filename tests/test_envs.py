import gymnasium as gym
import numpy as np
import pytest
from conftest import POINT_ROBOT_DATA, needs_official
from gymnasium.utils.env_checker import check_env

from pbomac.envs import FAMILIES, get_family
from pbomac.envs.point_robot_wind import wind_list
from pbomac.errors import ConfigError


def test_registered_and_check_env():
    env = gym.make("pbomac/point-robot-wind-v0", task=3)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.task == 3


def test_wind_list_matches_authors_draws():
    winds = wind_list(15, 20)
    assert winds[0] == pytest.approx([-0.0237975325, 0.0260171774], abs=1e-10)
    assert winds[10] == pytest.approx([-0.01137, -0.03147], abs=1e-5)
    # the y-components depend on the number of draws (BENCHMARKS.md 2.1)
    assert wind_list(15, 15)[0, 1] != pytest.approx(winds[0, 1])
    assert np.array_equal(wind_list(15, 15)[:, 0], winds[:, 0])


def test_dynamics_reward_and_horizon():
    env = gym.make("pbomac/point-robot-wind-v0", task=0)
    obs, _ = env.reset(seed=0)
    assert np.array_equal(obs, [0.0, 0.0])
    w = wind_list()[0]
    obs, r, term, trunc, _ = env.step(np.array([0.5, -0.25], np.float32))
    assert obs == pytest.approx([0.5 + w[0], -0.25 + w[1]], abs=1e-7)
    assert r == pytest.approx(-np.linalg.norm(obs - [1.0, 0.0]))
    for _t in range(19):
        assert not (term or trunc)
        obs, r, term, trunc, _ = env.step(np.zeros(2, np.float32))
    assert trunc and not term


def test_action_scale_option():
    fam = get_family("point-robot-wind", action_scale=0.1)
    env = fam.make(2)
    env.reset(seed=0)
    obs, *_ = env.step(np.ones(2, np.float32))
    assert obs == pytest.approx(0.1 + wind_list()[2], abs=1e-7)


def test_paper_split_disjoint():
    fam = get_family("point-robot-wind")
    assert fam.train_tasks == tuple(range(10)) and fam.test_tasks == tuple(range(10, 15))
    assert not set(fam.train_tasks) & set(fam.test_tasks)
    with pytest.raises(ConfigError):
        get_family("point-robot-wind", n_train=15)
    with pytest.raises(ConfigError):
        get_family("no-such-env")
    assert "point-robot-wind" in FAMILIES


@needs_official()
def test_env_reproduces_every_authors_transition():
    """Every transition of the authors' Point-Robot-Wind data (all 20 tasks) to 1e-9."""
    fam = get_family("point-robot-wind", n_tasks=20, n_train=10)
    worst = 0.0
    for k in range(20):
        env = fam.make(k).unwrapped
        for f in sorted((POINT_ROBOT_DATA / f"goal_idx{k}").glob("trj_*.npy")):
            arr = np.load(f, allow_pickle=True)
            env.reset(seed=0)
            assert np.array_equal(np.asarray(arr[0, 0], float), [0.0, 0.0])
            for t, (s, a, r, s2) in enumerate(arr):
                env.set_state(np.asarray(s, float), t)
                nxt, rew, *_ = env.step(np.asarray(a, np.float64))
                worst = max(worst, np.abs(nxt - np.asarray(s2, float)).max(), abs(rew - float(r)))
    assert worst < 1e-9, worst


def test_recorded_rollouts_are_contiguous_trajectories():
    from pbomac.running.rollout import random_policy, rollout

    fam = get_family("point-robot-wind")
    returns, success, data = rollout(fam, [10, 11], 3, random_policy(2, seed=0), seed=0, record=True)
    assert success is None  # Point-Robot-Wind has no success flag
    assert returns.shape == (2, 3)
    for t, r in zip(data, returns, strict=True):
        assert len(t) == 60 and list(t.step[:20]) == list(range(20)) and t.n_trajectories == 3
        same = t.traj_id[1:] == t.traj_id[:-1]
        assert np.array_equal(t.obs[1:][same], t.next_obs[:-1][same])  # s_{t+1} of one row is s of the next
        assert np.array_equal(t.obs[t.step == 0], np.zeros((3, 2)))
        assert t.trajectory_returns() == pytest.approx(r)
        assert t.timeout.sum() == 3 and not t.terminal.any()
