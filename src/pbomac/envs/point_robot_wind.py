"""Point-Robot-Wind (BENCHMARKS.md 2.1).

A point at ``s`` in the plane moves by its action plus a task-specific wind,
``s' = s + action_scale * a + w_k``, and is rewarded ``-||s' - g||`` with the goal fixed at
``g = (1, 0)``. Episodes start at ``(0, 0)`` and last ``horizon = 20`` steps.

The winds are the authors' list: a private legacy NumPy RNG seeded with 1337 draws
``wx = U(-0.05, 0.05, N)`` and then ``wy = U(-0.05, 0.05, N)`` with ``N = n_wind_draws = 20``
(the y-components depend on ``N``; 20 matches the shipped data), and task ``k`` has
``w_k = (wx[k], wy[k])``.

Larger families draw more winds from the same distribution: ``n_tasks`` tasks need
``n_wind_draws >= n_tasks``, e.g. ``get_family("point-robot-wind", n_tasks=200, n_train=160,
n_wind_draws=200)``. Their x-components extend the 20-draw list (the first 20 are the same), while
every y-component differs from the 20-draw one, since the ``wy`` draws start after ``N`` ``wx``
draws.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from functools import lru_cache

import gymnasium as gym
import numpy as np

from pbomac.envs.family import TaskFamily
from pbomac.errors import ConfigError

GOAL = np.array([1.0, 0.0])
WIND_LIMIT = 0.05
WIND_SEED = 1337


@lru_cache(maxsize=8)
def _winds(n_wind_draws: int) -> np.ndarray:
    rng = np.random.RandomState(WIND_SEED)
    wx = rng.uniform(-WIND_LIMIT, WIND_LIMIT, n_wind_draws)
    wy = rng.uniform(-WIND_LIMIT, WIND_LIMIT, n_wind_draws)
    winds = np.stack([wx, wy], axis=1)
    winds.setflags(write=False)
    return winds


def wind_list(n_tasks: int = 15, n_wind_draws: int = 20) -> np.ndarray:
    """The winds ``w_0 .. w_{n_tasks-1}``, shape ``(n_tasks, 2)``."""
    if not 1 <= n_tasks <= n_wind_draws:
        raise ValueError(f"n_tasks must be in [1, n_wind_draws={n_wind_draws}], got {n_tasks}")
    return _winds(n_wind_draws)[:n_tasks].copy()


class PointRobotWindEnv(gym.Env):
    """One Point-Robot-Wind task. The agent acts in ``[-1, 1]^2``; the env moves by
    ``action_scale * a`` (1.0 matches the authors' data, 0.1 is FOCAL's variant)."""

    metadata = {"render_modes": []}

    def __init__(
        self, task: int = 0, n_tasks: int = 15, n_wind_draws: int = 20, action_scale: float = 1.0, horizon: int = 20
    ):
        if not 0 <= task < n_tasks:
            raise ValueError(f"task must be in [0, {n_tasks}), got {task}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.task = int(task)
        self.wind = wind_list(n_tasks, n_wind_draws)[task]
        self.action_scale = float(action_scale)
        self.horizon = int(horizon)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._state = np.zeros(2)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = np.zeros(2)
        self._t = 0
        return self._state.copy(), {"task": self.task}

    def set_state(self, state: np.ndarray, t: int = 0) -> None:
        """Place the robot at ``state`` (used to re-simulate logged transitions)."""
        self._state = np.asarray(state, dtype=np.float64).copy()
        self._t = int(t)

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._state = self._state + self.action_scale * a + self.wind
        self._t += 1
        reward = -float(np.linalg.norm(self._state - GOAL))
        truncated = self._t >= self.horizon
        return self._state.copy(), reward, False, truncated, {"task": self.task}


@dataclass(frozen=True)
class PointRobotWindFamily(TaskFamily):
    """The paper's split: 15 tasks, 0-9 meta-train, 10-14 meta-test."""

    id: str = "point-robot-wind"
    n_tasks: int = 15
    n_train: int = 10
    n_wind_draws: int = 20
    action_scale: float = 1.0
    horizon: int = 20

    def __post_init__(self):
        # checked here so that a bad option fails when the family is built, with a one-line
        # ConfigError, not later inside gym.make
        if (
            isinstance(self.n_wind_draws, bool)
            or not isinstance(self.n_wind_draws, numbers.Integral)
            or self.n_wind_draws < self.n_tasks
        ):
            raise ConfigError(
                f"{self.id}: n_tasks={self.n_tasks} needs n_wind_draws >= n_tasks (an integer), "
                f"got n_wind_draws={self.n_wind_draws!r}"
            )
        if (
            isinstance(self.action_scale, bool)
            or not isinstance(self.action_scale, numbers.Real)
            or not math.isfinite(self.action_scale)
            or self.action_scale <= 0
        ):
            raise ConfigError(f"{self.id}: action_scale must be a finite number > 0, got {self.action_scale!r}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, numbers.Integral) or self.horizon < 1:
            raise ConfigError(f"{self.id}: horizon must be an integer >= 1, got {self.horizon!r}")
        super().__post_init__()

    def env_kwargs(self) -> dict:
        return {
            "n_tasks": self.n_tasks,
            "n_wind_draws": self.n_wind_draws,
            "action_scale": self.action_scale,
            "horizon": self.horizon,
        }

    def task_params(self, task: int) -> dict:
        wx, wy = wind_list(self.n_tasks, self.n_wind_draws)[task]
        return {"wind": [float(wx), float(wy)], "goal": GOAL.tolist()}
