"""Ant-Fwd-Back (BENCHMARKS.md 2.5, 9.2).

Gymnasium's ``Ant-v5`` physics (``ant.xml``, frame skip 5, dt 0.05, reset noise 0.1, health
termination when any state entry is non-finite or the torso height ``qpos[2]`` leaves
``[0.2, 1.0]``) with the authors' observation and reward:

* observation (27, float64): ``[qpos[2:15], qvel[0:14]]``, no contact forces.
* task ``k`` has heading ``theta_k = (0, pi)[k]`` (task 0 runs towards +x, task 1 towards -x) and
  reward ``r = (dp_xy / dt) . (cos theta_k, sin theta_k) - 0.5 ||a||^2 - w_c sum clip(cfrc_ext, -1, 1)^2 + 1``
  where ``p`` is the torso's ``xpos`` read before and after the step (it lags ``qpos`` by one
  sub-step after a step, fresh after a reset), the survive bonus 1 is paid on every step
  including the terminating one, and the contact weight ``w_c`` is 0 by default (the
  data-generating stack never computed contact forces; 5e-4 is the code's intent).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv

from pbomac.envs.family import TaskFamily
from pbomac.errors import ConfigError

HEADINGS = (0.0, np.pi)
SURVIVE_REWARD = 1.0
CTRL_COST_WEIGHT = 0.5
OBS_DIM = 27


class AntDirEnv(AntEnv):
    """Ant-Fwd-Back task ``k`` (0: +x, 1: -x)."""

    def __init__(self, task: int = 0, n_tasks: int = 2, contact_cost_weight: float = 0.0, **kwargs):
        if not 0 <= task < n_tasks or n_tasks != 2:
            raise ValueError(f"ant-dir has tasks 0 and 1, got task={task}, n_tasks={n_tasks}")
        self.task = int(task)
        self.heading = HEADINGS[self.task]
        self.direction = np.array([np.cos(self.heading), np.sin(self.heading)])
        super().__init__(
            ctrl_cost_weight=CTRL_COST_WEIGHT,
            contact_cost_weight=contact_cost_weight,
            healthy_reward=SURVIVE_REWARD,
            include_cfrc_ext_in_observation=False,
            **kwargs,
        )
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64)
        self._torso = self.model.body("torso").id

    def step(self, action):
        xy_before = self.data.xpos[self._torso, :2].copy()
        self.do_simulation(action, self.frame_skip)
        xy_velocity = (self.data.xpos[self._torso, :2] - xy_before) / self.dt
        forward = float(xy_velocity @ self.direction)
        ctrl = float(self.control_cost(np.asarray(action, np.float64)))  # float64 (NumPy 2 keeps float32)
        contact = float(self.contact_cost) if self._contact_cost_weight else 0.0
        reward = forward - ctrl - contact + SURVIVE_REWARD
        terminated = not self.is_healthy
        info = {
            "task": self.task,
            "x_position": self.data.qpos[0],
            "y_position": self.data.qpos[1],
            "x_velocity": xy_velocity[0],
            "y_velocity": xy_velocity[1],
            "reward_forward": forward,
            "reward_ctrl": -ctrl,
            "reward_contact": -contact,
            "reward_survive": SURVIVE_REWARD,
        }
        return self._get_obs(), float(reward), bool(terminated), False, info

    def _get_reset_info(self):
        return {"task": self.task, "x_position": self.data.qpos[0], "y_position": self.data.qpos[1]}

    def set_state_from_observation(self, obs, xy=(0.0, 0.0)) -> None:
        """Place the model in the state an observation describes (torso ``x, y = xy``; the dynamics
        and the rewards do not depend on them). Used to re-simulate logged transitions."""
        obs = np.asarray(obs, dtype=np.float64)
        self.set_state(np.concatenate([np.asarray(xy, np.float64), obs[:13]]), obs[13:27])


@dataclass(frozen=True)
class AntDirFamily(TaskFamily):
    """Two tasks (0 forward, 1 backward), meta-tested on the training tasks (the paper's protocol)."""

    FIXED_N_TASKS: ClassVar[int | None] = 2
    id: str = "ant-dir"
    n_tasks: int = 2
    n_train: int = 2
    horizon: int = 200
    test_on_train: bool = True
    contact_cost_weight: float = 0.0

    def __post_init__(self):
        if self.contact_cost_weight < 0:
            raise ConfigError(f"{self.id}: contact_cost_weight must be >= 0, got {self.contact_cost_weight}")
        super().__post_init__()

    def env_kwargs(self) -> dict:
        return {"n_tasks": 2, "contact_cost_weight": self.contact_cost_weight}

    def task_params(self, task: int) -> dict:
        return {"heading": HEADINGS[task]}
