"""Half-Cheetah-Vel and Half-Cheetah-Fwd-Back (BENCHMARKS.md 2.3, 2.4, 9.1).

Gymnasium's ``HalfCheetah-v5`` physics (``half_cheetah.xml``, frame skip 5, dt 0.05, reset noise
0.1) with the authors' observation and rewards:

* observation (20, float32): ``[qpos[1:9], qvel[0:9], xpos_torso]``. ``xpos_torso`` is
  ``data.xpos`` of the torso read right after the simulation step, which lags ``qpos`` by one
  physics sub-step (fresh after a reset), exactly as in the data-generating stack.
* forward velocity ``v = (qpos0' - qpos0) / dt`` and control cost ``0.05 ||a||^2``;
  Half-Cheetah-Vel: ``r = -|v - v_k| - 0.05 ||a||^2`` with ``v_k`` the k-th draw of ``U(0, 3)``
  from a legacy NumPy RNG seeded with 1337 (the first 15 are the same for any task count);
  Half-Cheetah-Fwd-Back: ``r = d_k v - 0.05 ||a||^2`` with ``d = (-1, +1)``: task 0 runs
  backward, task 1 forward.
* no termination; the time limit (200) is Gymnasium's ``TimeLimit``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

from pbomac.envs.family import TaskFamily

CTRL_COST_WEIGHT = 0.05
VELOCITY_SEED = 1337
VELOCITY_HIGH = 3.0
DIRECTIONS = (-1.0, 1.0)
OBS_DIM = 20


@lru_cache(maxsize=8)
def _velocities(n_tasks: int) -> np.ndarray:
    v = np.random.RandomState(VELOCITY_SEED).uniform(0.0, VELOCITY_HIGH, n_tasks)
    v.setflags(write=False)
    return v


def velocity_list(n_tasks: int = 15) -> np.ndarray:
    """The target velocities ``v_0 .. v_{n_tasks-1}`` (seed-1337 draws from ``U(0, 3)``)."""
    if n_tasks < 1:
        raise ValueError(f"n_tasks must be >= 1, got {n_tasks}")
    return _velocities(n_tasks).copy()


class _TaskCheetahEnv(HalfCheetahEnv):
    """HalfCheetah-v5 with the authors' 20-dim observation; subclasses define the forward term."""

    def __init__(self, task: int = 0, n_tasks: int = 2, **kwargs):
        if not 0 <= task < n_tasks:
            raise ValueError(f"task must be in [0, {n_tasks}), got {task}")
        self.task = int(task)
        kwargs.setdefault("ctrl_cost_weight", CTRL_COST_WEIGHT)
        super().__init__(**kwargs)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self._torso = self.model.body("torso").id

    def forward_reward(self, velocity: float) -> float:
        raise NotImplementedError

    def _get_obs(self):
        return np.concatenate([self.data.qpos[1:], self.data.qvel, self.data.xpos[self._torso]]).astype(np.float32)

    def step(self, action):
        x_before = self.data.qpos[0]
        self.do_simulation(action, self.frame_skip)
        velocity = (self.data.qpos[0] - x_before) / self.dt
        forward = self.forward_reward(velocity)
        ctrl = float(self.control_cost(np.asarray(action, np.float64)))  # float64 (NumPy 2 keeps float32)
        info = {
            "task": self.task,
            "x_position": self.data.qpos[0],
            "x_velocity": velocity,
            "reward_forward": forward,
            "reward_ctrl": -ctrl,
        }
        return self._get_obs(), float(forward - ctrl), False, False, info

    def _get_reset_info(self):
        return {"task": self.task, "x_position": self.data.qpos[0]}

    def set_state_from_observation(self, obs, x: float = 0.0) -> None:
        """Place the model in the state an observation describes (``rootx = x``; the dynamics
        and the rewards do not depend on it). Used to re-simulate logged transitions."""
        obs = np.asarray(obs, dtype=np.float64)
        self.set_state(np.concatenate([[x], obs[:8]]), obs[8:17])


class CheetahVelEnv(_TaskCheetahEnv):
    """Half-Cheetah-Vel task ``k``: track the target velocity ``v_k``."""

    def __init__(self, task: int = 0, n_tasks: int = 15, **kwargs):
        self.goal_velocity = float(velocity_list(n_tasks)[task]) if 0 <= task < n_tasks else 0.0
        super().__init__(task=task, n_tasks=n_tasks, **kwargs)

    def forward_reward(self, velocity: float) -> float:
        return -abs(velocity - self.goal_velocity)


class CheetahDirEnv(_TaskCheetahEnv):
    """Half-Cheetah-Fwd-Back task ``k``: run in direction ``d_k`` (task 0 backward, task 1 forward)."""

    def __init__(self, task: int = 0, n_tasks: int = 2, **kwargs):
        super().__init__(task=task, n_tasks=n_tasks, **kwargs)
        self.direction = DIRECTIONS[self.task]

    def forward_reward(self, velocity: float) -> float:
        return self.direction * velocity


@dataclass(frozen=True)
class CheetahVelFamily(TaskFamily):
    """The paper's split: 15 tasks, 0-9 meta-train, 10-14 meta-test. ``n_tasks=100, n_train=80``
    is the authors' larger configuration (same first 15 velocities)."""

    id: str = "cheetah-vel"
    n_tasks: int = 15
    n_train: int = 10
    horizon: int = 200

    def env_kwargs(self) -> dict:
        return {"n_tasks": self.n_tasks}

    def task_params(self, task: int) -> dict:
        return {"goal_velocity": float(velocity_list(self.n_tasks)[task])}


@dataclass(frozen=True)
class CheetahDirFamily(TaskFamily):
    """Two tasks (0 backward, 1 forward), meta-tested on the training tasks (the paper's protocol)."""

    FIXED_N_TASKS: ClassVar[int | None] = 2
    id: str = "cheetah-dir"
    n_tasks: int = 2
    n_train: int = 2
    horizon: int = 200
    test_on_train: bool = True

    def env_kwargs(self) -> dict:
        return {"n_tasks": 2}

    def task_params(self, task: int) -> dict:
        return {"direction": DIRECTIONS[task]}
