"""Probe: a one-step task family whose best action is known in closed form (a test fixture).

Task ``k`` hides a target ``g_k`` on the circle of radius ``radius``, at the angle
``theta_k = 2 pi frac(k phi)`` (``phi = (sqrt 5 - 1) / 2``, the golden-ratio sequence, so any run
of consecutive tasks is spread around the circle and the training tasks' targets average out
near the origin). An episode is one step: the start state ``s ~ U(-start_range, start_range)^2``
(the env's seeded generator) is the observation, the action ``a in [-1, 1]^2`` moves the point to
``s' = s + a``, the reward is ``-||s' - g_k||^2`` and the episode terminates.

The optimal action is ``a*(s) = g_k - s`` (return 0); ``radius + start_range <= 1`` keeps it
inside the action bound. The observation does not reveal the task, so a policy shared by all
tasks (the untrained prior, or one multi-task policy) cannot be optimal: only adapting to a task's
data can find ``g_k``. A uniform random action scores ``-(||s - g_k||^2 + 2/3)`` in expectation.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from pbomac.envs.family import TaskFamily
from pbomac.errors import ConfigError

GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def probe_target(task: int, radius: float = 0.6) -> np.ndarray:
    """Task ``task``'s hidden target ``g_k = radius (cos theta_k, sin theta_k)``."""
    theta = 2.0 * math.pi * ((task * GOLDEN) % 1.0)
    return radius * np.array([math.cos(theta), math.sin(theta)])


def optimal_action(state, task: int, radius: float = 0.6) -> np.ndarray:
    """The best action ``a*(s) = g_k - s`` in state(s) ``state`` (shape ``(..., 2)``)."""
    return probe_target(task, radius) - np.asarray(state, dtype=np.float64)


class ProbeEnv(gym.Env):
    """One probe task: observe ``s``, act ``a``, reward ``-||s + a - g_k||^2``, terminate."""

    metadata = {"render_modes": []}

    def __init__(self, task: int = 0, n_tasks: int = 12, radius: float = 0.6, start_range: float = 0.3):
        if not 0 <= task < n_tasks:
            raise ValueError(f"task must be in [0, {n_tasks}), got {task}")
        self.task = int(task)
        self.target = probe_target(task, radius)
        self.start_range = float(start_range)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._state = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = self.np_random.uniform(-self.start_range, self.start_range, 2)
        return self._state.copy(), {"task": self.task}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._state = self._state + a
        reward = -float(np.sum(np.square(self._state - self.target)))
        return self._state.copy(), reward, True, False, {"task": self.task}


@dataclass(frozen=True)
class ProbeFamily(TaskFamily):
    """12 probe tasks, 0-7 meta-train, 8-11 meta-test; one step each."""

    id: str = "probe"
    n_tasks: int = 12
    n_train: int = 8
    horizon: int = 1
    radius: float = 0.6
    start_range: float = 0.3

    def __post_init__(self):
        for name in ("radius", "start_range"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 <= float(value) <= 1:
                raise ConfigError(f"{self.id}: {name} must be a number in [0, 1], got {value!r}")
        if self.radius + self.start_range > 1:
            raise ConfigError(
                f"{self.id}: radius + start_range must be <= 1 (the optimal action g - s stays in [-1, 1]^2), "
                f"got {self.radius} + {self.start_range}"
            )
        if self.horizon != 1:
            raise ConfigError(f"{self.id}: episodes are one step long (horizon 1), got horizon={self.horizon!r}")
        super().__post_init__()

    def env_kwargs(self) -> dict:
        return {"n_tasks": self.n_tasks, "radius": self.radius, "start_range": self.start_range}

    def task_params(self, task: int) -> dict:
        return {"target": probe_target(task, self.radius).tolist()}
