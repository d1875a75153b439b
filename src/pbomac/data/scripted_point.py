"""Scripted-expert data for Point-Robot-Wind families of any size.

The dynamics ``s' = s + c clip(a, -1, 1) + w_k`` (``c`` the family's ``action_scale``) let one
step reach the goal ``g`` whenever ``|g - s - w_k| <= c`` per coordinate, so the expert plays the
one-step optimal action

    ``a* = clip((g - s - w_k) / c, -1, 1)``

and logs ``a = clip(a* + action_noise * N(0, I), -1, 1)`` (stored as float32, and the env is
stepped with exactly the stored action). Every episode is rolled out in the family's Gymnasium
env (``family.make(k)``), starts at ``(0, 0)`` and lasts ``family.horizon`` steps (the env never
terminates, so each trajectory's last row has ``timeout = True``). Task ``k`` draws its noise from
``np.random.default_rng([seed, k])``, so a task's data do not depend on which other tasks are
collected. 200 tasks x 50 trajectories x 20 steps take a few seconds on 2 cores.
"""

from __future__ import annotations

import numbers
from typing import cast

import numpy as np

from pbomac.data.dataset import MultiTaskDataset, TaskData
from pbomac.envs.point_robot_wind import GOAL, PointRobotWindFamily, wind_list
from pbomac.errors import ConfigError

EXPERT_NAME = "point-robot-wind one-step optimal"
# family fields the data depend on (the train/test split does not change them)
DATA_FIELDS = ("n_tasks", "n_wind_draws", "action_scale", "horizon")


def expert_action(state, wind, action_scale: float = 1.0) -> np.ndarray:
    """The noiseless expert's action ``clip((g - s - w) / action_scale, -1, 1)``."""
    return np.clip(
        (GOAL - np.asarray(state, dtype=np.float64) - np.asarray(wind, dtype=np.float64)) / action_scale, -1.0, 1.0
    )


def family_signature(family: PointRobotWindFamily) -> dict:
    """What a dataset of ``family`` must agree on: the data-relevant options and every wind."""
    sig = {name: getattr(family, name) for name in DATA_FIELDS}
    sig["action_scale"] = float(sig["action_scale"])
    sig["winds"] = wind_list(family.n_tasks, family.n_wind_draws).tolist()
    return sig


def _check_args(family, n_trajectories, action_noise, seed, tasks) -> tuple[float, list[int]]:
    if not isinstance(family, PointRobotWindFamily):
        raise ConfigError(
            f"the scripted Point-Robot-Wind expert needs a point-robot-wind family, "
            f"got {getattr(family, 'id', family)!r}"
        )
    if isinstance(n_trajectories, bool) or not isinstance(n_trajectories, numbers.Integral) or n_trajectories < 1:
        raise ConfigError(f"n_trajectories must be a positive integer, got {n_trajectories!r}")
    try:
        noise = float(action_noise)
    except (TypeError, ValueError):
        noise = float("nan")
    if isinstance(action_noise, bool) or not np.isfinite(noise) or noise < 0:
        raise ConfigError(f"action_noise must be a finite number >= 0, got {action_noise!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    tasks = list(family.all_tasks if tasks is None else tasks)
    bad = [
        k
        for k in tasks
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or not 0 <= cast(int, k) < family.n_tasks
    ]
    if bad or not tasks or len(set(tasks)) != len(tasks):
        raise ConfigError(f"{family.id}: tasks must be distinct indices in [0, {family.n_tasks}), got {tasks}")
    return noise, [int(k) for k in tasks]


def _collect_task(family: PointRobotWindFamily, k: int, n_trajectories: int, noise: float, seed: int) -> TaskData:
    h = family.horizon
    wind = wind_list(family.n_tasks, family.n_wind_draws)[k]
    rng = np.random.default_rng([seed, k])
    eps = rng.standard_normal((n_trajectories, h, 2))
    n = n_trajectories * h
    obs = np.empty((n, 2))
    act = np.empty((n, 2), dtype=np.float32)
    rew = np.empty(n)
    nxt = np.empty((n, 2))
    term = np.zeros(n, dtype=bool)
    tout = np.zeros(n, dtype=bool)
    env = family.make(k)
    try:
        i = 0
        for traj in range(n_trajectories):
            s, _ = env.reset(seed=seed + traj)
            for t in range(h):
                a = np.clip(expert_action(s, wind, family.action_scale) + noise * eps[traj, t], -1.0, 1.0)
                a = a.astype(np.float32)
                s2, r, terminated, truncated, _ = env.step(a)
                obs[i], act[i], rew[i], nxt[i] = s, a, r, s2
                term[i], tout[i] = terminated, truncated and not terminated
                i += 1
                s = s2
                if terminated or truncated:
                    break
            if i != (traj + 1) * h or not (terminated or truncated):
                raise RuntimeError(f"{family.id} task {k}: an episode did not last exactly horizon={h} steps")
    finally:
        env.close()
    return TaskData(
        obs=obs,
        action=act,
        reward=rew,
        next_obs=nxt,
        terminal=term,
        timeout=tout,
        traj_id=np.repeat(np.arange(n_trajectories), h),
        step=np.tile(np.arange(h), n_trajectories),
    )


def collect_scripted_point(
    family: PointRobotWindFamily,
    out_dir,
    n_trajectories: int = 50,
    action_noise: float = 0.1,
    seed: int = 0,
    tasks=None,
    progress: bool = False,
) -> MultiTaskDataset:
    """Roll out the scripted expert ``n_trajectories`` times on each task of ``family`` (all of
    its tasks by default) and write ``out_dir/dataset.npz`` atomically; returns the dataset."""
    noise, tasks = _check_args(family, n_trajectories, action_noise, seed, tasks)
    from tqdm.auto import tqdm

    records = {}
    for k in tqdm(tasks, disable=not progress, unit="task", desc=f"{family.id} scripted expert"):
        records[k] = _collect_task(family, k, int(n_trajectories), noise, int(seed))
    returns = {str(k): float(records[k].trajectory_returns().mean()) for k in tasks}
    behaviour = (
        f"Point-Robot-Wind scripted expert: one-step optimal action clip((g - s - w_k) / action_scale, "
        f"-1, 1) plus Gaussian action noise std {noise} (clipped to [-1, 1]), {int(n_trajectories)} "
        f"trajectories per task, {family.n_tasks}-task family with n_wind_draws={family.n_wind_draws}"
    )
    extra = {
        "behaviour_policy": EXPERT_NAME,
        "scripted_expert": True,
        "action_noise": noise,
        "n_trajectories": int(n_trajectories),
        **family_signature(family),
        "n_train": family.n_train,
        "goal": GOAL.tolist(),
        "return_mean": returns,
        "mean_return": float(np.mean(list(returns.values()))),
    }
    from pbomac.data.scripted import write_expert_dataset

    return write_expert_dataset(family, out_dir, records, behaviour, int(seed), extra)
