"""A run's benchmark, data and device arrays, shared by every algorithm's learner."""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

from pbomac.algos import pbomac as pb
from pbomac.algos.registry import get_algo
from pbomac.data import load_any
from pbomac.data.cache import default_dataset_for
from pbomac.data.dataset import MultiTaskDataset
from pbomac.data.splits import TaskSplit, split_task
from pbomac.envs import get_family
from pbomac.envs.family import TaskFamily
from pbomac.errors import ConfigError
from pbomac.running.certificate import sample_x_star
from pbomac.running.config import TrainConfig


@dataclass
class Setup:
    """A benchmark, its data and the device arrays training and meta-testing need."""

    cfg: TrainConfig
    family: TaskFamily
    dataset: MultiTaskDataset

    @classmethod
    def build(cls, cfg: TrainConfig, dataset: MultiTaskDataset | None = None) -> "Setup":
        family = get_family(cfg.env, **cfg.env_options)
        if dataset is None:
            obs_dim, act_dim, _ = family.spaces()
            dataset = load_any(cfg.data or default_dataset_for(cfg.env, cfg.env_options, progress=False), family, obs_dim, act_dim)
        return cls(cfg, family, dataset)

    @cached_property
    def spaces(self) -> tuple[int, int, float]:
        return self.family.spaces()

    @property
    def obs_dim(self) -> int:
        return self.spaces[0]

    @property
    def act_dim(self) -> int:
        return self.spaces[1]

    @property
    def max_action(self) -> float:
        return self.spaces[2]

    def stats(self, tasks) -> pb.ObsStats:
        return pb.obs_stats(self.dataset, tasks)

    def arrays(self, tasks, stats: pb.ObsStats, dataset: MultiTaskDataset | None = None) -> pb.TaskArrays:
        """Device arrays of ``tasks`` (of ``dataset``, default the setup's), with the DGOD
        sub-datasets when the sampler is ``"dgod"``."""
        cfg = self.cfg.pbomac
        dgod_k = pb.dgod_window(cfg) if cfg.sampler == "dgod" else False
        return pb.task_arrays(dataset or self.dataset, tasks, stats, cfg.terminal_at_timeout, dgod_k)

    @cached_property
    def algo(self) -> pb.PBOMACConfig:
        """The PBOMAC config as trained: the algorithm's switches (``--algo``) applied, and with
        the DGOD sampler ``X*(S)`` of the objective set to the training data's fractional
        chromatic number under the window model."""
        cfg = replace(self.cfg.pbomac, **get_algo(self.cfg.algo).pbomac_overrides)
        if cfg.sampler != "dgod":
            return cfg
        x_star = sample_x_star(self.dataset, self.train_tasks, pb.dgod_window(cfg))["x_star"]
        return replace(cfg, x_star_s=x_star)

    def split(self, task: int) -> TaskSplit:
        """Task ``task``'s trajectories split into normaliser / adaptation / held-out parts
        (``certificate`` section of the config; fixed by the split seed alone)."""
        cache = self.__dict__.setdefault("_splits", {})
        if task not in cache:
            c = self.cfg.certificate
            cache[task] = split_task(self.dataset.tasks[task], task, c.norm_fraction, c.heldout_fraction, c.split_seed)
        return cache[task]

    def part(self, tasks, name: str) -> MultiTaskDataset:
        """The ``name`` part (``"norm"``, ``"adapt"``, ``"heldout"``) of ``tasks``' splits as a dataset;
        ``"norm"`` falls back to ``"adapt"`` where the normaliser split is empty."""
        parts = {}
        for k in tasks:
            split = self.split(k)
            parts[k] = getattr(split, name) if getattr(split, name) is not None or name != "norm" else split.adapt
        if any(v is None for v in parts.values()):
            raise ConfigError(f"no {name} split: set certificate.heldout_fraction > 0")
        return MultiTaskDataset(self.dataset.env, parts, {k: self.dataset.task_params.get(k, {}) for k in tasks},
                                self.dataset.behaviour, self.dataset.seed, self.dataset.source, self.dataset.extra)

    def adaptation_data(self, tasks) -> tuple[pb.ObsStats, pb.TaskArrays, int]:
        """What a new task adapts on: its ``adapt`` split, normalised with statistics of its ``norm``
        split, and ``m = min_i m_i`` of the adaptation splits."""
        tasks = tuple(tasks)
        adapt = self.part(tasks, "adapt")
        stats = pb.obs_stats(self.part(tasks, "norm"), tasks)
        return stats, self.arrays(tasks, stats, adapt), min(len(adapt.tasks[k]) for k in tasks)

    def m(self, tasks) -> int:
        """Samples per task in the bound: ``m = min_i m_i``."""
        return min(len(self.dataset.tasks[k]) for k in tasks)

    @property
    def train_tasks(self) -> tuple[int, ...]:
        """The meta-training tasks: the family's, or its first ``train_task_limit``."""
        tasks = self.family.train_tasks
        limit = self.cfg.train_task_limit
        if limit > len(tasks):
            raise ConfigError(f"train_task_limit={limit} exceeds the {len(tasks)} training tasks of {self.cfg.env}")
        return tasks[:limit] if limit else tasks

    @property
    def test_tasks(self) -> tuple[int, ...]:
        """The meta-test tasks (for benchmarks that meta-test on their training tasks: those used)."""
        return self.train_tasks if self.family.test_on_train else self.family.test_tasks

    @cached_property
    def learner(self):
        """The algorithm's learner (``cfg.algo``, see :mod:`pbomac.running.learners`)."""
        from pbomac.running.learners import make_learner

        return make_learner(self)

    @cached_property
    def train(self):
        tasks = self.train_tasks
        stats = self.stats(tasks)
        return tasks, stats, self.arrays(tasks, stats)

    @cached_property
    def prior_stats(self) -> pb.ObsStats:
        """Normalisation for tasks without offline data (online adaptation): the training tasks' average."""
        stats = self.train[1]
        return pb.ObsStats(stats.mean.mean(0, keepdims=True), stats.std.mean(0, keepdims=True))
