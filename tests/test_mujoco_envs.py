"""The MuJoCo benchmarks: spaces, observation layouts, rewards, task conventions, termination."""

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from conftest import OFFICIAL, needs_official
from gymnasium.utils.env_checker import check_env

from pbomac.data import load_any
from pbomac.envs import get_family
from pbomac.envs.half_cheetah import velocity_list
from pbomac.errors import ConfigError

MUJOCO = ("cheetah-vel", "cheetah-dir", "ant-dir")
LAYOUT = {
    "cheetah-vel": (20, np.float32, 6, "cheetah_vel_new_norm"),
    "cheetah-dir": (20, np.float32, 6, "cheetah_dir_new_norm"),
    "ant-dir": (27, np.float64, 8, "ant_dir_norm"),
}


@pytest.mark.parametrize("env_id", MUJOCO)
def test_check_env_and_spaces(env_id):
    fam = get_family(env_id)
    env = fam.make(fam.all_tasks[-1])
    check_env(env.unwrapped, skip_render_check=True)
    obs_dim, dtype, act_dim, _ = LAYOUT[env_id]
    obs, info = env.reset(seed=1)
    assert obs.shape == (obs_dim,) and obs.dtype == dtype and info["task"] == fam.all_tasks[-1]
    assert env.action_space.shape == (act_dim,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert gym.make(fam.gym_id).spec.max_episode_steps == 200


@needs_official(OFFICIAL / "cheetah_dir_new_norm")
@pytest.mark.parametrize("env_id", MUJOCO)
def test_observation_layout_matches_authors_files(env_id):
    obs_dim, dtype, act_dim, folder = LAYOUT[env_id]
    arr = np.load(OFFICIAL / folder / "goal_idx0" / "trj_evalsample0_step800000.npy", allow_pickle=True)
    assert arr[0, 0].shape == (obs_dim,) and arr[0, 0].dtype == dtype and arr[0, 1].shape == (act_dim,)
    ours, _ = get_family(env_id).make(0).reset(seed=0)
    first = np.asarray(arr[0, 0], np.float64)
    if env_id.startswith("cheetah"):
        # reset obs: torso xpos is fresh, (rootx, 0, 0.7 + rootz) with rootx ~ U(-0.1, 0.1)
        for o in (first, ours.astype(np.float64)):
            assert abs(o[17]) <= 0.1 and o[18] == 0 and o[19] == pytest.approx(0.7 + o[0], abs=1e-6)
    else:
        # qpos[2:] starts with torso z = 0.75 +- 0.1 and a near-unit quaternion (noise is not renormalised)
        for o in (first, ours):
            assert 0.65 <= o[0] <= 0.85 and np.linalg.norm(o[1:5]) == pytest.approx(1.0, abs=0.25)


def test_cheetah_torso_position_lags_one_substep():
    env = get_family("cheetah-dir").make(1).unwrapped
    env.reset(seed=0)
    a = np.full(6, 0.5, np.float32)
    twin = mujoco.MjData(env.model)
    twin.qpos[:], twin.qvel[:], twin.ctrl[:] = env.data.qpos, env.data.qvel, a
    obs, *_ = env.step(a)
    for _ in range(env.frame_skip - 1):
        mujoco.mj_step(env.model, twin)
    assert obs[17] == pytest.approx(twin.qpos[0], abs=1e-6)  # lagged: the state before the last sub-step
    assert obs[17] != pytest.approx(env.data.qpos[0], abs=1e-4)
    assert np.allclose(obs[:8], env.data.qpos[1:], atol=1e-6)


def test_velocity_list_is_the_seed_1337_draws():
    first = [
        0.786074,
        0.476052,
        0.834380,
        1.377951,
        0.963002,
        1.555178,
        0.785829,
        2.928256,
        2.198444,
        0.345823,
        1.158825,
        1.885504,
        0.375174,
        2.950646,
        1.329675,
    ]
    assert velocity_list(15) == pytest.approx(first, abs=1e-6)
    assert np.array_equal(velocity_list(100)[:15], velocity_list(15))
    big = get_family("cheetah-vel", n_tasks=100, n_train=80)
    assert big.test_tasks == tuple(range(80, 100))
    assert big.task_params(13)["goal_velocity"] == pytest.approx(2.950646, abs=1e-6)
    fam = get_family("cheetah-vel")
    assert fam.train_tasks == tuple(range(10)) and fam.test_tasks == tuple(range(10, 15))


def _step_from(env, qvel0: float, action):
    env.reset(seed=0)
    qvel = env.data.qvel.copy()
    qvel[0] = qvel0
    env.set_state(env.data.qpos.copy(), qvel)
    return env.step(action)


def test_cheetah_rewards_and_directions():
    zero = np.zeros(6, np.float32)
    back = get_family("cheetah-dir").make(0).unwrapped
    fwd = get_family("cheetah-dir").make(1).unwrapped
    _, r_back, *_, info_b = _step_from(back, 3.0, zero)
    _, r_fwd, *_, info_f = _step_from(fwd, 3.0, zero)
    assert info_f["x_velocity"] > 1 and r_fwd == pytest.approx(info_f["x_velocity"])
    assert r_back == pytest.approx(-info_b["x_velocity"])  # task 0 runs backward
    vel = get_family("cheetah-vel").make(7).unwrapped
    a = np.full(6, 0.3, np.float32)
    _, r, term, trunc, info = _step_from(vel, 1.0, a)
    assert r == pytest.approx(
        -abs(info["x_velocity"] - 2.928256) - 0.05 * float(np.sum(a.astype(np.float64) ** 2)), abs=1e-6
    )
    assert not term and not trunc


def test_cheetah_has_no_termination_and_a_200_step_limit():
    env = get_family("cheetah-vel").make(0)
    env.reset(seed=0)
    for t in range(200):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        assert not term and trunc == (t == 199)


def test_ant_directions_and_survive_bonus():
    zero = np.zeros(8, np.float32)
    fwd = get_family("ant-dir").make(0).unwrapped
    back = get_family("ant-dir").make(1).unwrapped
    _, r_f, term, _, info_f = _step_from(fwd, 2.0, zero)
    _, r_b, _, _, info_b = _step_from(back, 2.0, zero)
    assert not term and info_f["x_velocity"] > 0.5
    assert r_f - 1.0 == pytest.approx(info_f["x_velocity"], abs=1e-9)  # task 0 runs towards +x
    assert r_b - 1.0 == pytest.approx(-info_b["x_velocity"], abs=1e-9)  # task 1 towards -x
    a = np.full(8, 0.5, np.float32)
    _, r, _, _, info = fwd.step(a)
    assert r == pytest.approx(info["x_velocity"] - 0.5 * 8 * 0.25 + 1.0, abs=1e-6)
    assert info["reward_contact"] == 0.0  # contact weight 0 by default (the data's stack)
    heavy = get_family("ant-dir", contact_cost_weight=5e-4).make(0).unwrapped
    heavy.reset(seed=0)
    assert heavy.step(a)[4]["reward_contact"] <= 0.0
    with pytest.raises(ConfigError):
        get_family("ant-dir", n_tasks=3)


def test_ant_terminates_when_unhealthy_and_still_pays_the_bonus():
    env = get_family("ant-dir").make(0).unwrapped
    env.reset(seed=0)
    qpos = env.data.qpos.copy()
    qpos[2] = 1.3  # torso above the healthy range [0.2, 1.0]
    env.set_state(qpos, np.zeros(env.model.nv))
    _, r, term, trunc, info = env.step(np.zeros(8, np.float32))
    assert term and not trunc
    assert r == pytest.approx(info["reward_forward"] + 1.0)
    env.reset(seed=0)
    assert not env.step(np.zeros(8, np.float32))[2]


@needs_official(OFFICIAL / "ant_dir_norm")
@pytest.mark.parametrize("env_id", MUJOCO)
def test_authors_data_loads_for_every_benchmark(env_id):
    obs_dim, _, act_dim, folder = LAYOUT[env_id]
    fam = get_family(env_id)
    ds = load_any(OFFICIAL / folder, fam, obs_dim, act_dim)
    assert sorted(ds.tasks) == list(fam.all_tasks)
    for t in ds.tasks.values():
        assert t.n_trajectories == 50 and t.step.max() == 199
        # the last row of every trajectory is a time-out (200 steps) or a termination (ant only)
        ends = t.terminal | t.timeout
        assert ends.sum() == 50 and (env_id == "ant-dir" or not t.terminal.any())
    if env_id == "cheetah-dir":  # task 0 runs backward in the data
        assert ds.tasks[0].next_obs[:, 8].mean() < -5 < 5 < ds.tasks[1].next_obs[:, 8].mean()
    if env_id == "ant-dir":  # task 0 runs towards +x
        assert ds.tasks[0].next_obs[:, 13].mean() > 2 > -2 > ds.tasks[1].next_obs[:, 13].mean()
