"""MetaWorld Reach, Door-Close and Drawer-Open as offline meta-RL task families (BENCHMARKS.md 2.8,
appendix C.4).

Each task is one MetaWorld v3 environment (``reach-v3``, ``door-close-v3``, ``drawer-open-v3``)
with its per-task randomisation frozen, set through :meth:`SawyerXYZEnv.set_task` on a task built
from ``metaworld.ML1`` task data (goal hidden from the observation, as in ML1) whose
``rand_vec`` is replaced by ours.

Task lists. MetaWorld varies a task only through the vector ``_get_state_rand_vec`` draws
uniformly from the class's ``_random_reset_space``; the appendix's quoted ranges are MetaWorld
class constants (its ``goal_space``). We draw the vectors ourselves: a private
``np.random.RandomState(seed)`` (``seed = 1234``, the paper's) draws ``n_tasks`` vectors in order,
``uniform(low, high)`` over the reset space below; tasks ``0 .. n_train-1`` meta-train, the rest
meta-test (one sequence, so the lists are disjoint, fixed per seed, and the first tasks do not
depend on ``n_tasks``). The mapping onto the appendix:

* Reach: vector = (puck xyz, goal xyz) in ``(-0.1, 0.6, 0.02)..(0.1, 0.7, 0.02)`` x
  ``(-0.1, 0.8, 0.05)..(0.1, 0.9, 0.3)`` -- the goal range is exactly the appendix's; a draw is
  rejected and redrawn while the puck-goal xy distance is < 0.15 (MetaWorld's own rule).
* Door-Close: vector = door position in ``(0, 0.85, 0.15)..(0.1, 0.95, 0.15)``; MetaWorld sets the
  target to door + (0.2, -0.2, 0), so the targets are uniform on the appendix's range
  ``(0.2, 0.65, 0.1499)..(0.3, 0.75, 0.1501)`` (z = 0.15).
* Drawer-Open: vector = drawer position in ``(-0.1, 0.9, 0)..(0.1, 0.9, 0)``; target = drawer +
  (0, -0.36, 0.09). The appendix's range is the Sawyer hand/goal box
  ``(-0.5, 0.4, 0.05)..(0.5, 1, 0.5)``, which MetaWorld never samples a drawer from (a drawer there
  would float or leave the table); every target above lies inside it.

Defaults (the appendix's Table 6 is not available): 15 tasks, 10 meta-train / 5 meta-test (as the
paper's other randomised benchmarks), horizon 500 = MetaWorld's ``max_path_length`` (the
MetaWorld env's own limit is set to ``horizon``). MetaWorld never terminates; ``info["success"]``
is MetaWorld's flag. Observations are MetaWorld's 39 float64 values (goal entries zero unless
``goal_observable``), actions ``Box(-1, 1, (4,))``, rewards MetaWorld's (v2 reward functions).
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from pbomac.envs.family import TaskFamily
from pbomac.errors import ConfigError

TASK_SEED = 1234
MAX_PATH_LENGTH = 500
OBS_DIM = 39
ACT_DIM = 4

# Per benchmark: MetaWorld env name, reset-space bounds (the class's _random_reset_space), and how
# the object and goal positions follow from a drawn vector.
_SPECS: dict[str, dict[str, Any]] = {
    "reach-v3": {
        "low": (-0.1, 0.6, 0.02, -0.1, 0.8, 0.05),
        "high": (0.1, 0.7, 0.02, 0.1, 0.9, 0.3),
        "object": lambda v: v[:3],
        "goal": lambda v: v[3:],
        "accept": lambda v: np.linalg.norm(v[:2] - v[3:5]) >= 0.15,
    },
    "door-close-v3": {
        "low": (0.0, 0.85, 0.15),
        "high": (0.1, 0.95, 0.15),
        "object": lambda v: v,
        "goal": lambda v: v + np.array([0.2, -0.2, 0.0]),
        "accept": lambda v: True,
    },
    "drawer-open-v3": {
        "low": (-0.1, 0.9, 0.0),
        "high": (0.1, 0.9, 0.0),
        "object": lambda v: v,
        "goal": lambda v: v + np.array([0.0, -0.36, 0.09]),
        "accept": lambda v: True,
    },
}


@lru_cache(maxsize=32)
def _rand_vecs(env_name: str, n_tasks: int, seed: int) -> np.ndarray:
    spec = _SPECS[env_name]
    rng = np.random.RandomState(seed)
    low, high = np.array(spec["low"]), np.array(spec["high"])
    vecs: list[np.ndarray] = []
    while len(vecs) < n_tasks:
        v = rng.uniform(low, high, size=low.size)
        if spec["accept"](v):
            vecs.append(v)
    table = np.array(vecs)
    table.setflags(write=False)
    return table


def task_vectors(env_name: str, n_tasks: int, seed: int = TASK_SEED) -> np.ndarray:
    """The ``rand_vec`` of tasks ``0 .. n_tasks-1``, shape ``(n_tasks, d)``."""
    if env_name not in _SPECS:
        raise ConfigError(f"unknown MetaWorld env {env_name!r}; supported: {', '.join(sorted(_SPECS))}")
    if n_tasks < 1:
        raise ConfigError(f"{env_name}: n_tasks must be >= 1, got {n_tasks}")
    return _rand_vecs(env_name, int(n_tasks), int(seed)).copy()


@lru_cache(maxsize=8)
def _ml1(env_name: str):
    import metaworld

    return metaworld.ML1(env_name, seed=TASK_SEED)


def metaworld_task(env_name: str, rand_vec: np.ndarray, goal_observable: bool = False):
    """A ``metaworld.Task`` with ML1's task data for ``env_name`` and ``rand_vec`` frozen in."""
    from metaworld.types import Task

    template = _ml1(env_name).train_tasks[0]
    data = pickle.loads(template.data)
    data["rand_vec"] = np.asarray(rand_vec, dtype=np.float64).copy()
    data["partially_observable"] = not goal_observable
    return Task(env_name=env_name, data=pickle.dumps(data))


class MetaWorldTaskEnv(gym.Env):
    """One MetaWorld task: the wrapped MetaWorld env with task ``task``'s vector frozen."""

    metadata = {"render_modes": []}
    ENV_NAME: ClassVar[str] = ""

    def __init__(
        self,
        task: int = 0,
        n_tasks: int = 15,
        seed: int = TASK_SEED,
        horizon: int = MAX_PATH_LENGTH,
        goal_observable: bool = False,
    ):
        if not 0 <= task < n_tasks:
            raise ConfigError(f"{self.ENV_NAME}: task must be in [0, {n_tasks}), got {task}")
        if horizon < 1:
            raise ConfigError(f"{self.ENV_NAME}: horizon must be >= 1, got {horizon}")
        self.task = int(task)
        self.rand_vec = task_vectors(self.ENV_NAME, n_tasks, seed)[task]
        ml1 = _ml1(self.ENV_NAME)
        self.mw_env = ml1.train_classes[self.ENV_NAME]()
        self.mw_env.set_task(metaworld_task(self.ENV_NAME, self.rand_vec, goal_observable))
        self.mw_env.max_path_length = int(horizon)
        self.horizon = int(horizon)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)

    @property
    def target(self) -> np.ndarray:
        """The task's goal position (MetaWorld's ``_target_pos``, set at reset)."""
        return np.array(self.mw_env._target_pos, dtype=np.float64)

    def expert_obs(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` with the goal entries filled in, as MetaWorld's scripted policies expect."""
        obs = np.array(obs, dtype=np.float64)
        obs[-3:] = self.target
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.mw_env.reset()
        return np.asarray(obs, dtype=np.float64), {**info, "task": self.task}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self.mw_env.step(a)
        return (
            np.asarray(obs, dtype=np.float64),
            float(reward),
            bool(terminated),
            bool(truncated),
            {**info, "task": self.task},
        )

    def close(self):
        self.mw_env.close()


class MetaWorldReachEnv(MetaWorldTaskEnv):
    ENV_NAME = "reach-v3"


class MetaWorldDoorCloseEnv(MetaWorldTaskEnv):
    ENV_NAME = "door-close-v3"


class MetaWorldDrawerOpenEnv(MetaWorldTaskEnv):
    ENV_NAME = "drawer-open-v3"


@dataclass(frozen=True)
class MetaWorldFamily(TaskFamily):
    """A MetaWorld benchmark: ``n_tasks`` seed-``seed`` tasks, the first ``n_train`` meta-train."""

    ENV_NAME: ClassVar[str] = ""
    HAS_SUCCESS: ClassVar[bool] = True
    n_tasks: int = 15
    n_train: int = 10
    horizon: int = MAX_PATH_LENGTH
    seed: int = TASK_SEED
    goal_observable: bool = False

    def __post_init__(self):
        for name in ("n_tasks", "n_train", "horizon", "seed"):
            if not isinstance(getattr(self, name), (int, np.integer)) or isinstance(getattr(self, name), bool):
                raise ConfigError(f"{self.id}: {name} must be an integer, got {getattr(self, name)!r}")
        if self.horizon < 1:
            raise ConfigError(f"{self.id}: horizon must be >= 1, got {self.horizon}")
        if not isinstance(self.goal_observable, bool):
            raise ConfigError(f"{self.id}: goal_observable must be true or false, got {self.goal_observable!r}")
        super().__post_init__()

    def env_kwargs(self) -> dict:
        return {
            "n_tasks": self.n_tasks,
            "seed": self.seed,
            "horizon": self.horizon,
            "goal_observable": self.goal_observable,
        }

    def _check_task(self, task: int) -> None:
        if not 0 <= task < self.n_tasks:
            raise ConfigError(f"{self.id}: task must be in [0, {self.n_tasks}), got {task}")

    def task_params(self, task: int) -> dict:
        self._check_task(task)
        spec = _SPECS[self.ENV_NAME]
        v = task_vectors(self.ENV_NAME, self.n_tasks, self.seed)[task]
        return {"object": [float(x) for x in spec["object"](v)], "goal": [float(x) for x in spec["goal"](v)]}

    def make(self, task: int) -> gym.Env:
        self._check_task(task)
        return super().make(task)


@dataclass(frozen=True)
class MetaWorldReachFamily(MetaWorldFamily):
    ENV_NAME: ClassVar[str] = "reach-v3"
    id: str = "metaworld-reach"


@dataclass(frozen=True)
class MetaWorldDoorCloseFamily(MetaWorldFamily):
    ENV_NAME: ClassVar[str] = "door-close-v3"
    id: str = "metaworld-door-close"


@dataclass(frozen=True)
class MetaWorldDrawerOpenFamily(MetaWorldFamily):
    ENV_NAME: ClassVar[str] = "drawer-open-v3"
    id: str = "metaworld-drawer-open"
