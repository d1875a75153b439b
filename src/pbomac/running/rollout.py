"""Batched policy rollouts over many tasks and episodes at once.

One Gymnasium env per (task, episode); at every time step one batched policy call acts in all
of them. Used for evaluation (mean policies of adapted posteriors), the random baseline and
online adaptation data.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from pbomac.data.dataset import TaskData
from pbomac.envs.family import TaskFamily


def rollout(family: TaskFamily, tasks, episodes: int, policy: Callable[[np.ndarray, np.ndarray], np.ndarray],
            seed: int = 0, record: bool = False):
    """Run ``episodes`` episodes in each of ``tasks``.

    ``policy(obs, env_task_index)`` maps raw observations ``(E, obs_dim)`` of all ``E`` envs and
    each env's index into ``tasks`` to actions ``(E, act_dim)``. Returns the episode returns,
    shape ``(len(tasks), episodes)``, and, with ``record``, one :class:`TaskData` per task.
    """
    tasks = list(tasks)
    envs = [family.make(k) for k in tasks for _ in range(episodes)]
    index = np.repeat(np.arange(len(tasks)), episodes)
    obs = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(envs)])
    active = np.ones(len(envs), dtype=bool)
    returns = np.zeros(len(envs))
    logs = [[] for _ in envs] if record else None
    while active.any():
        actions = np.asarray(policy(obs, index))
        for i in np.flatnonzero(active):
            next_obs, reward, terminated, truncated, _ = envs[i].step(actions[i])
            returns[i] += reward
            if record:
                logs[i].append((obs[i].copy(), actions[i], reward, next_obs, terminated, truncated and not terminated))
            obs[i] = next_obs
            if terminated or truncated:
                active[i] = False
    for env in envs:
        env.close()
    returns = returns.reshape(len(tasks), episodes)
    if not record:
        return returns
    data = [TaskData.from_episodes(logs[j * episodes:(j + 1) * episodes]) for j in range(len(tasks))]
    return returns, data


def random_policy(act_dim: int, seed: int = 0, low: float = -1.0, high: float = 1.0):
    """Uniform random actions in ``[low, high]^act_dim``."""
    rng = np.random.default_rng(seed)
    return lambda obs, index: rng.uniform(low, high, (len(obs), act_dim))
