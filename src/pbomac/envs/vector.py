"""One Gymnasium vector env over a task family's tasks x copies.

Sub-env ``i`` of :func:`make_vector_env` is copy ``i % copies`` of task ``tasks[i // copies]``
(task-major order). Every sub-env is ``family.make(task)`` with a time limit of
``family.horizon`` (added when ``make`` does not already set exactly that limit). The vector env
auto-resets in ``SAME_STEP`` mode by default: a step that ends an episode returns the next
episode's first observation, and the last observation of the finished one in
``info["final_obs"][i]``; :func:`step_observations` puts those back in place.

With ``max_episodes``, sub-env ``i`` runs that many episodes and then idles (see
:class:`EpisodeLimit`), so fixed per-env quotas of episodes cost no simulation beyond them.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import cast

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorEnv
from gymnasium.wrappers import TimeLimit

from pbomac.errors import ConfigError


class EpisodeLimit(gym.Wrapper):
    """Runs ``n`` episodes, then idles: ``reset`` and ``step`` return the last observation (reward
    0, neither terminated nor truncated) without touching the simulator.

    The first ``reset`` always resets the env, so ``n = 0`` gives an env that idles from the start.
    Idle steps never end an episode, so a vector env does not auto-reset an idle sub-env."""

    def __init__(self, env: gym.Env, n: int):
        super().__init__(env)
        if n < 0:
            raise ConfigError(f"EpisodeLimit: n must be >= 0, got {n}")
        self.n, self.finished, self._last = int(n), 0, None

    @property
    def idle(self) -> bool:
        return self.finished >= self.n and self._last is not None

    def reset(self, *, seed=None, options=None):
        if self.idle:
            return self._last, {}
        obs, info = self.env.reset(seed=seed, options=options)
        self._last = obs
        return obs, info

    def step(self, action):
        if self.finished >= self.n:
            return self._last, 0.0, False, False, {}
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last = obs
        if terminated or truncated:
            self.finished += 1
        return obs, reward, terminated, truncated, info


def _make_one(family, task: int, max_episodes: int | None) -> gym.Env:
    env = family.make(task)
    if getattr(env.spec, "max_episode_steps", None) != family.horizon:
        env = TimeLimit(env, family.horizon)
    if max_episodes is not None:
        env = EpisodeLimit(env, max_episodes)
    return env


def make_vector_env(
    family,
    tasks: Sequence[int],
    copies: int = 1,
    *,
    asynchronous: bool = False,
    max_episodes: int | Sequence[int] | np.ndarray | None = None,
    autoreset_mode: AutoresetMode = AutoresetMode.SAME_STEP,
    context: str | None = "spawn",
) -> VectorEnv:
    """A vector env of ``len(tasks) * copies`` sub-envs, copy-minor (see the module docstring).

    ``max_episodes`` (one int for all, or one per sub-env) caps the episodes each sub-env runs.
    ``asynchronous`` runs the sub-envs in worker processes (``AsyncVectorEnv`` with the
    multiprocessing ``context``; ``spawn`` is safe in a process that has started JAX threads,
    and, as for any spawned process, a calling script needs the ``if __name__ == "__main__"``
    guard); otherwise they step one after another in this process (``SyncVectorEnv``).
    """
    tasks = [int(k) for k in tasks]
    if not tasks or copies < 1:
        raise ConfigError(
            f"vector env: needs at least one task and copies >= 1, got {len(tasks)} tasks, copies={copies}"
        )
    n = len(tasks) * copies
    limits: list[int | None]
    if max_episodes is None or np.ndim(max_episodes) == 0:
        limits = [cast("int | None", max_episodes)] * n
    else:
        limits = [int(m) for m in cast("Sequence[int] | np.ndarray", max_episodes)]
        if len(limits) != n:
            raise ConfigError(f"vector env: max_episodes needs one entry per sub-env ({n}), got {len(limits)}")
    fns = [partial(_make_one, family, tasks[i // copies], limits[i]) for i in range(n)]
    try:
        if asynchronous:
            return AsyncVectorEnv(fns, context=context, autoreset_mode=autoreset_mode)
        return SyncVectorEnv(fns, autoreset_mode=autoreset_mode)
    except RuntimeError as exc:
        if "space" not in str(exc):
            raise
        raise ConfigError(f"{family.id}: tasks cannot share one vector env ({exc})") from exc


def step_observations(obs: np.ndarray, done: np.ndarray, info: dict) -> np.ndarray:
    """The observations each sub-env reached by the step, ``(N, ...)``: ``obs`` with the final
    observations of the episodes that ended (``done``) put back in place of the reset ones."""
    next_obs = np.array(obs, copy=True)
    if np.any(done):
        final = info.get("final_obs")
        if final is None:  # NEXT_STEP / DISABLED modes return the final observation itself
            return next_obs
        for i in np.flatnonzero(done):
            next_obs[i] = final[i]
    return next_obs


def step_info(info: dict, key: str, done: np.ndarray, default: float = 0.0) -> np.ndarray:
    """``info[key]`` of the step for every sub-env, ``(N,)`` floats: for the episodes that ended
    (``done``) from ``info["final_info"]`` (SAME_STEP autoreset replaces their info with the reset's);
    ``default`` where a sub-env reported no value."""
    out = np.full(len(done), default, dtype=float)
    for source, rows in ((info, ~done), (info.get("final_info", {}), done)):
        if key in source:
            mask = source.get("_" + key, np.ones(len(done), bool)) & rows
            out[mask] = np.asarray(source[key], float)[mask]
    return out
