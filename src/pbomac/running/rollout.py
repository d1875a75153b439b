"""Batched policy rollouts over many tasks and episodes at once.

One sub-env of a Gymnasium vector env (:func:`pbomac.envs.vector.make_vector_env`) per (task,
episode), each running exactly one episode; at every time step one batched policy call acts in
all of them. Used for evaluation (mean policies of adapted posteriors), the random baseline and
online adaptation data.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import numpy as np

from pbomac.data.dataset import TaskData
from pbomac.envs.family import TaskFamily
from pbomac.envs.vector import make_vector_env, step_info, step_observations


class Rollouts(NamedTuple):
    """Episode returns and success flags, shapes ``(len(tasks), episodes)``, and the recorded data."""

    returns: np.ndarray
    success: np.ndarray | None  # 1.0 if the env's ``info["success"]`` was set at any step
    data: list[TaskData] | None = None  # one TaskData per task (``record=True``)


def rollout(
    family: TaskFamily,
    tasks,
    episodes: int,
    policy: Callable[[np.ndarray, np.ndarray], np.ndarray],
    seed: int = 0,
    record: bool = False,
    asynchronous: bool = False,
):
    """Run ``episodes`` episodes in each of ``tasks``.

    ``policy(obs, env_task_index)`` maps raw observations ``(E, obs_dim)`` of all ``E`` envs and
    each env's index into ``tasks`` to actions ``(E, act_dim)``; envs whose episode has ended
    ignore their actions. Env ``i`` is reset with seed ``seed + i``. Returns :class:`Rollouts`:
    ``success`` is ``None`` for families without a success flag (``family.HAS_SUCCESS``).
    """
    tasks = list(tasks)
    venv = make_vector_env(family, tasks, episodes, max_episodes=1, asynchronous=asynchronous)
    n = venv.num_envs
    index = np.repeat(np.arange(len(tasks)), episodes)
    active = np.ones(n, dtype=bool)
    returns = np.zeros(n)
    success = np.zeros(n)
    logs: list[list[Any]] | None = [[] for _ in range(n)] if record else None
    try:
        obs, _ = venv.reset(seed=[seed + i for i in range(n)])  # type: ignore[arg-type]  # one seed per sub-env
        while active.any():
            actions = np.asarray(policy(obs, index))
            step_obs, reward, terminated, truncated, info = venv.step(actions)
            done = terminated | truncated
            next_obs = step_observations(step_obs, done, info)
            returns[active] += reward[active]
            if family.HAS_SUCCESS:
                success[active] = np.maximum(success[active], step_info(info, "success", done)[active])
            if record:
                assert logs is not None
                for i in np.flatnonzero(active):
                    logs[i].append(
                        (
                            obs[i],
                            actions[i],
                            float(reward[i]),
                            next_obs[i],
                            bool(terminated[i]),
                            bool(truncated[i] and not terminated[i]),
                        )
                    )
            active &= ~done
            obs = step_obs
    finally:
        venv.close()
    shape = (len(tasks), episodes)
    data = None
    if record:
        assert logs is not None
        data = [TaskData.from_episodes(logs[j * episodes : (j + 1) * episodes]) for j in range(len(tasks))]
    return Rollouts(returns.reshape(shape), success.reshape(shape) if family.HAS_SUCCESS else None, data)


def random_policy(act_dim: int, seed: int = 0, low: float = -1.0, high: float = 1.0):
    """Uniform random actions in ``[low, high]^act_dim``."""
    rng = np.random.default_rng(seed)
    return lambda obs, index: rng.uniform(low, high, (len(obs), act_dim))
