"""Task families: a benchmark's tasks, its train/test split, and how to build one task's env."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import ClassVar, cast

import gymnasium as gym

from pbomac.errors import ConfigError


@dataclass(frozen=True)
class TaskFamily:
    """Base of every benchmark's task family.

    Subclasses set ``id`` (the benchmark id; the Gymnasium id is ``pbomac/<id>-v0``),
    ``n_tasks``, ``n_train`` and ``horizon``, and implement :meth:`env_kwargs` and
    :meth:`task_params`. By default tasks ``0 .. n_train-1`` meta-train and the rest meta-test;
    families whose protocol meta-tests on the training tasks set ``test_on_train``.
    """

    FIXED_N_TASKS: ClassVar[int | None] = None  # benchmarks with a fixed task list (e.g. two directions)
    HAS_SUCCESS: ClassVar[bool] = False  # the env reports ``info["success"]`` (MetaWorld)

    id: str = ""
    n_tasks: int = 1
    n_train: int = 1
    horizon: int = 1
    test_on_train: bool = False

    def __post_init__(self):
        if self.FIXED_N_TASKS is not None and self.n_tasks != self.FIXED_N_TASKS:
            raise ConfigError(f"{self.id}: has exactly {self.FIXED_N_TASKS} tasks, got n_tasks={self.n_tasks}")
        if not 1 <= self.n_train <= self.n_tasks:
            raise ConfigError(f"{self.id}: n_train must be in [1, n_tasks={self.n_tasks}], got {self.n_train}")
        if not self.test_on_train and self.n_train == self.n_tasks:
            raise ConfigError(f"{self.id}: no meta-test tasks left (n_train == n_tasks == {self.n_tasks})")
        train, test = set(self.train_tasks), set(self.test_tasks)
        if not self.test_on_train:
            assert not train & test, f"{self.id}: train and test tasks overlap: {sorted(train & test)}"

    @property
    def gym_id(self) -> str:
        return f"pbomac/{self.id}-v0"

    @property
    def train_tasks(self) -> tuple[int, ...]:
        return tuple(range(self.n_train))

    @property
    def test_tasks(self) -> tuple[int, ...]:
        if self.test_on_train:
            return self.train_tasks
        return tuple(range(self.n_train, self.n_tasks))

    @property
    def all_tasks(self) -> tuple[int, ...]:
        return tuple(sorted(set(self.train_tasks) | set(self.test_tasks)))

    def env_kwargs(self) -> dict:
        raise NotImplementedError

    def task_params(self, task: int) -> dict:
        raise NotImplementedError

    def spaces(self) -> tuple[int, int, float]:
        """Observation dim, action dim and the action bound of the family's environments."""
        env = self.make(self.all_tasks[0])
        try:
            obs_shape = cast(tuple[int, ...], env.observation_space.shape)
            box = cast(gym.spaces.Box, env.action_space)
            return obs_shape[0], box.shape[0], float(box.high[0])
        finally:
            env.close()

    def make(self, task: int) -> gym.Env:
        """Build task ``task``'s environment through Gymnasium (time limit ``horizon``)."""
        return gym.make(self.gym_id, task=task, max_episode_steps=self.horizon, **self.env_kwargs())

    def with_options(self, **options) -> "TaskFamily":
        """A copy with some fields replaced, e.g. ``n_tasks`` or ``action_scale``."""
        names = {f.name for f in fields(self)} - {"id"}
        unknown = set(options) - names
        if unknown:
            raise ConfigError(f"{self.id}: unknown env option(s) {sorted(unknown)}; known: {sorted(names)}")
        for name, value in options.items():
            _check_option_type(self.id, name, getattr(self, name), value)
        return replace(self, **options)

    def with_n_tasks(self, n_tasks: int | None) -> "TaskFamily":
        """A copy with ``n_tasks`` tasks (``None``: this family); when they leave no meta-test
        task, every task is a training task (the split does not matter to a data reader)."""
        if n_tasks is None or n_tasks == self.n_tasks:
            return self
        if n_tasks < 1:
            raise ConfigError(f"--n-tasks must be >= 1, got {n_tasks}")
        options = {"n_tasks": n_tasks}
        if self.n_train >= n_tasks:
            options.update(n_train=n_tasks, test_on_train=True)
        return self.with_options(**options)


def _check_option_type(family: str, name: str, default, value) -> None:
    """An env option has its default's type (an integer where the default is one, a number for a
    float, a flag for a bool, a string for a string), or a one-line :class:`ConfigError`."""
    import numbers

    if isinstance(default, bool):
        ok, what = isinstance(value, bool), "true or false"
    elif isinstance(default, numbers.Integral):
        ok, what = isinstance(value, numbers.Integral) and not isinstance(value, bool), "an integer"
    elif isinstance(default, numbers.Real):
        ok, what = isinstance(value, numbers.Real) and not isinstance(value, bool), "a number"
    elif isinstance(default, str):
        ok, what = isinstance(value, str), "a string"
    else:
        return
    if not ok:
        raise ConfigError(f"{family}: env option {name} must be {what}, got {value!r}")
