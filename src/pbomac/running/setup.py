"""A run's benchmark, data and device arrays, shared by every algorithm's learner.

:class:`Setup` is a passive record: the config, the task family, the dataset and what is derived
from them (task lists, splits, statistics, device arrays, the PBOMAC config as trained). It builds
no learner; the caller does, once per run (:func:`pbomac.running.learners.make_learner`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from typing import NamedTuple, cast

import numpy as np

from pbomac.algos import pbomac as pb
from pbomac.algos import td3bc
from pbomac.algos.registry import get_algo
from pbomac.data import is_own_ref, load_any
from pbomac.data.cache import default_dataset_for, own_dataset
from pbomac.data.dataset import MultiTaskDataset, TaskData
from pbomac.data.splits import TaskSplit, split_task
from pbomac.dgod import WindowCover, WindowGraph, window_graph, window_members
from pbomac.envs import get_family
from pbomac.envs.family import TaskFamily
from pbomac.errors import ConfigError, DatasetError
from pbomac.running.certificate import checked_window_cover, x_star_record
from pbomac.running.config import TrainConfig


class TrainingData(NamedTuple):
    """The meta-training tasks, their observation statistics and their padded device arrays."""

    tasks: tuple[int, ...]
    stats: td3bc.ObsStats
    arrays: td3bc.TaskArrays


def dataset_path(cfg: TrainConfig) -> str:
    """Where ``cfg``'s data are: ``cfg.data``, our own collected data for ``own``, or the benchmark's default."""
    if is_own_ref(cfg.data):
        return own_dataset(cfg.env, progress=False)
    return cfg.data or default_dataset_for(cfg.env, cfg.env_options, progress=False)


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
            needed = run_tasks(cfg, family)
            path = dataset_path(cfg)
            dataset = load_any(path, family, obs_dim, act_dim, partial=True)
            if cfg.test_data:
                test = load_any(cfg.test_data, family, obs_dim, act_dim, partial=True)
                test = test.subset(_present(test, needed[1], cfg.test_data, "meta-test"))
                keep = [k for k in dataset.tasks if k not in set(needed[1])]
                dataset = merge_datasets(dataset.subset(keep), test)
            _present(dataset, needed[0], path, "meta-training")
            _present(dataset, needed[1], path, "meta-test")
            dataset = dataset.subset(sorted(set(needed[0]) | set(needed[1])))
        setup = cls(cfg, family, dataset)
        if cfg.meta_test.task_prior != "none":
            check_task_priors(setup)
        if cfg.meta_test.adapt_trajectories:  # refused before training, not at the first evaluation
            for task in setup.test_tasks:
                setup.split(task)
        return setup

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

    def stats(self, tasks, dataset: MultiTaskDataset | None = None) -> td3bc.ObsStats:
        """The observation statistics of ``tasks``: each task's own in ``dataset`` (default what
        meta-training reads), or with ``dataset.normaliser = "pooled"`` :attr:`pooled_stats` for each."""
        tasks = tuple(tasks)
        if self.cfg.dataset.normaliser == "pooled":
            return td3bc.repeat_stats(self.pooled_stats, len(tasks))
        return td3bc.obs_stats(self.training_dataset if dataset is None else dataset, tasks)

    @cached_property
    def pooled_stats(self) -> td3bc.ObsStats:
        """The meta-training tasks' observations taken together (one row; ``dataset.normaliser =
        "pooled"``: training data only, so no split of a meta-test task is read)."""
        return td3bc.pooled_obs_stats(self.training_dataset, self.train_tasks)

    @cached_property
    def training_dataset(self) -> MultiTaskDataset:
        """What meta-training reads: the dataset, with each task that is also a meta-test task cut to
        its ``prior`` split when ``dataset.prior_fraction > 0`` (the certified splits unseen)."""
        shared = self.prior_split_tasks
        if not shared:
            return self.dataset
        # prior_fraction > 0 here, so every shared task's split has a prior part
        parts = {k: (cast(TaskData, self.split(k).prior) if k in shared else t) for k, t in self.dataset.tasks.items()}
        return replace(self.dataset, tasks=parts)

    @property
    def prior_split_tasks(self) -> frozenset[int]:
        """The tasks meta-training reads only through their ``prior`` split."""
        if self.cfg.dataset.prior_fraction <= 0:
            return frozenset()
        return frozenset(self.train_tasks) & frozenset(self.test_tasks)

    @property
    def meta_trained_on_certified(self) -> frozenset[int]:
        """The training tasks whose certified splits meta-training read (their certificates are not valid)."""
        return frozenset(self.train_tasks) - self.prior_split_tasks

    def arrays(
        self, tasks, stats: td3bc.ObsStats, dataset: MultiTaskDataset | None = None, cover=None
    ) -> td3bc.TaskArrays:
        """Device arrays of ``tasks`` (of ``dataset``, default the setup's), with the DGOD
        sub-datasets when the sampler is ``"dgod"``: from ``cover`` (a ``(graph, cover)`` pair of
        these tasks, if already built), else from their window graph."""
        d, dataset = self.cfg.dataset, dataset or self.dataset
        members = None
        if d.sampler == "dgod":
            graph, known = cover or (window_graph(dataset, d.window, tasks), None)
            members = window_members(graph, known)
        return td3bc.task_arrays(dataset, tasks, stats, d.terminal_at_timeout, members)

    @cached_property
    def sample_cover(self) -> tuple[WindowGraph, WindowCover]:
        """The training tasks' dependency graph under ``dataset.dgod_window`` and its checked optimal
        fractional cover, built once per run: the DGOD sampler's sub-datasets, the objective's
        ``X*(S)`` and the certificate's read it."""
        return checked_window_cover(self.training_dataset, self.train_tasks, self.cfg.dataset.window)

    @cached_property
    def sample_x_star(self) -> dict:
        """``X*(S)`` of :attr:`sample_cover`, with the graph's size (the paper section's ``sample_graph``)."""
        return x_star_record(*self.sample_cover)

    @cached_property
    def pbomac(self) -> pb.PBOMACConfig:
        """``cfg.pbomac`` as trained: the algorithm's switches (``--algo``) applied, and with the
        DGOD sampler ``X*(S)`` of the objective set to the training data's fractional chromatic
        number under the window model."""
        cfg = replace(self.cfg.pbomac, **get_algo(self.cfg.algo).pbomac_overrides)
        if self.cfg.dataset.sampler != "dgod":
            return cfg
        x_star = self.sample_x_star["x_star"]
        return replace(cfg, x_star_s=x_star)

    @property
    def adapt_pbomac(self) -> pb.PBOMACConfig:
        """:attr:`pbomac` as adaptation uses it: ``c = meta_test.adapt_lambda_ratio`` where that is set
        (ours), else the training ``lambda_ratio`` (the paper's Algorithm 2)."""
        c = self.cfg.meta_test.adapt_lambda_ratio
        return replace(self.pbomac, lambda_ratio=c) if c else self.pbomac

    def split(self, task: int) -> TaskSplit:
        """Task ``task``'s trajectories split into normaliser / adaptation / held-out parts
        (``certificate`` section of the config; fixed by the split seed alone), the adaptation part
        cut to its first ``meta_test.adapt_trajectories`` trajectories where that is set."""
        cache = self.__dict__.setdefault("_splits", {})
        if task not in cache:
            c = self.cfg.certificate
            prior = self.cfg.dataset.prior_fraction if task in self.prior_split_tasks else 0.0
            cache[task] = split_task(
                self.dataset.tasks[task],
                task,
                c.norm_fraction,
                c.heldout_fraction,
                c.split_seed,
                prior,
                self.cfg.meta_test.adapt_trajectories,
            )
        return cache[task]

    def part(self, tasks, name: str) -> MultiTaskDataset:
        """The ``name`` part (``"norm"``, ``"adapt"``, ``"heldout"``) of ``tasks``' splits as a dataset;
        ``"norm"`` falls back to ``"adapt"`` where the normaliser split is empty. ``"certified"``: what
        the per-task certificates are computed on, the ``adapt`` part, with the ``heldout`` part where
        ``certificate.certify_on`` is ``"adapt+heldout"`` (valid: a PAC-Bayes bound holds for every
        ``Q``, also one fitted on a subset of its data)."""
        if name == "certified":
            if self.cfg.certificate.certify_on == "adapt":
                return self.part(tasks, "adapt")
            adapt, held = self.part(tasks, "adapt"), self.part(tasks, "heldout")
            ids = {
                k: np.concatenate([np.unique(adapt.tasks[k].traj_id), np.unique(held.tasks[k].traj_id)]) for k in tasks
            }
            return self._dataset_of(tasks, {k: self.dataset.tasks[k].select_trajectories(ids[k]) for k in tasks})
        parts = {}
        for k in tasks:
            split = self.split(k)
            parts[k] = getattr(split, name) if getattr(split, name) is not None or name != "norm" else split.adapt
        if any(v is None for v in parts.values()):
            raise ConfigError(f"no {name} split: set certificate.heldout_fraction > 0")
        return self._dataset_of(tasks, parts)

    def _dataset_of(self, tasks, parts: dict) -> MultiTaskDataset:
        """``parts`` (task -> :class:`TaskData`) as a dataset with the setup's metadata."""
        return MultiTaskDataset(
            self.dataset.env,
            parts,
            {k: self.dataset.task_params.get(k, {}) for k in tasks},
            self.dataset.behaviour,
            self.dataset.seed,
            self.dataset.source,
            self.dataset.extra,
        )

    def adaptation_data(self, tasks) -> tuple[td3bc.ObsStats, td3bc.TaskArrays, int]:
        """What a new task adapts on: its ``adapt`` split, normalised with statistics of its ``norm``
        split (or the training tasks' pooled statistics, ``dataset.normaliser = "pooled"``), and
        ``m = min_i m_i`` of the adaptation splits."""
        tasks = tuple(tasks)
        adapt = self.part(tasks, "adapt")
        stats = self.stats(tasks, self.part(tasks, "norm"))
        return stats, self.arrays(tasks, stats, adapt), min(len(adapt.tasks[k]) for k in tasks)

    def m(self, tasks) -> int:
        """Samples per task in the bound: ``m = min_i m_i`` (of what meta-training reads)."""
        return min(len(self.training_dataset.tasks[k]) for k in tasks)

    @property
    def train_tasks(self) -> tuple[int, ...]:
        """The meta-training tasks: the family's, or its first ``train_task_limit``."""
        return run_tasks(self.cfg, self.family)[0]

    @property
    def test_tasks(self) -> tuple[int, ...]:
        """The meta-test tasks: ``test_tasks`` of the config, or the family's (for benchmarks that
        meta-test on their training tasks: those used)."""
        return run_tasks(self.cfg, self.family)[1]

    @cached_property
    def training_data(self) -> TrainingData:
        """The meta-training tasks, their statistics and device arrays (what training calls take; the
        DGOD sub-datasets from :attr:`sample_cover`, the run's one graph of these tasks)."""
        tasks = self.train_tasks
        stats = self.stats(tasks)
        cover = self.sample_cover if self.cfg.dataset.sampler == "dgod" else None
        return TrainingData(tasks, stats, self.arrays(tasks, stats, self.training_dataset, cover=cover))

    @cached_property
    def prior_stats(self) -> td3bc.ObsStats:
        """Normalisation for tasks without offline data (online adaptation): the training tasks' average."""
        stats = self.training_data.stats
        return td3bc.ObsStats(stats.mean.mean(0, keepdims=True), stats.std.mean(0, keepdims=True))


def parse_tasks(spec: str, n_tasks: int, name: str = "test_tasks") -> tuple[int, ...]:
    """``"A-B"`` (inclusive), ``"a,b,c"`` or both (``"0-29,50-79"``) as task indices of a family of
    ``n_tasks`` tasks (``name``: the field, for the error)."""
    try:
        tasks = []
        for part in spec.split(","):
            a, _, b = part.strip().partition("-")
            tasks += list(range(int(a), int(b) + 1)) if b else [int(a)]
    except ValueError:
        raise ConfigError(f"{name} must look like 'A-B' or 'a,b,c', got {spec!r}") from None
    bad = [k for k in tasks if not 0 <= k < n_tasks]
    if bad or not tasks or len(set(tasks)) != len(tasks):
        raise ConfigError(f"{name} {spec!r}: need distinct tasks in [0, {n_tasks}), got {tasks}")
    return tuple(tasks)


def run_tasks(cfg: TrainConfig, family: TaskFamily) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """``(meta-training tasks, meta-test tasks)`` of a run. With ``validation_tasks = K`` the last
    ``K`` of the family's training tasks are the meta-test tasks and are never meta-trained on;
    ``train_task_limit`` then counts among the remaining ones. ``train_tasks`` picks the training
    tasks among the family's (never its meta-test tasks)."""
    train = family.train_tasks
    if cfg.train_tasks:
        picked = parse_tasks(cfg.train_tasks, family.n_tasks, "train_tasks")
        outside = sorted(set(picked) - set(train))
        if outside:
            raise ConfigError(f"train_tasks {cfg.train_tasks!r}: tasks {outside} are not training tasks of {cfg.env}")
        train = picked
    held = cfg.validation_tasks
    if held:
        if held >= len(train):
            raise ConfigError(
                f"validation_tasks={held} leaves none of the {len(train)} training tasks of {cfg.env} to meta-train on"
            )
        train, validation = train[:-held], train[-held:]
    limit = cfg.train_task_limit
    if limit > len(train):
        raise ConfigError(
            f"train_task_limit={limit} exceeds the {len(train)} training tasks of {cfg.env}"
            + (f" left after {held} validation tasks" if held else "")
        )
    train = train[:limit] if limit else train
    if held:
        return train, validation
    if cfg.test_tasks:
        test = parse_tasks(cfg.test_tasks, family.n_tasks)
        overlap = sorted(set(test) & set(train))
        if overlap and not family.test_on_train:
            raise ConfigError(f"test_tasks {cfg.test_tasks!r} overlap the meta-training tasks ({overlap})")
        return train, test
    return train, (train if family.test_on_train else family.test_tasks)


def merge_datasets(a: MultiTaskDataset, b: MultiTaskDataset) -> MultiTaskDataset:
    """The tasks of ``a`` and ``b`` (``b`` wins where both hold a task)."""
    return MultiTaskDataset(
        a.env,
        {**a.tasks, **b.tasks},
        {**a.task_params, **b.task_params},
        a.behaviour,
        a.seed,
        f"{a.source} + {b.source}",
        a.extra,
    )


def _present(dataset: MultiTaskDataset, tasks, path, role: str) -> tuple[int, ...]:
    missing = [k for k in tasks if k not in dataset.tasks]
    if missing:
        raise DatasetError(
            f"{path}: the {role} task(s) {task_span(missing)} are missing; name data that hold them "
            f"(for meta-test tasks kept elsewhere: pbomac evaluate RUN --data DIR --test-tasks A-B)"
        )
    return tuple(tasks)


def task_span(tasks) -> str:
    """``"10-14"`` for three or more consecutive task ids, else ``"3,7"`` (sorted)."""
    tasks = sorted(tasks)
    if len(tasks) > 2 and tasks == list(range(tasks[0], tasks[-1] + 1)):
        return f"{tasks[0]}-{tasks[-1]}"
    return ",".join(map(str, tasks))


def check_task_priors(setup: Setup) -> None:
    """``meta_test.task_prior = "norm"`` is pbomac-latent's, with the bound adaptation, and needs a
    normaliser split on every test task (the prior's data: no certificate counts it)."""
    cfg = setup.cfg
    if cfg.algo != "pbomac-latent":
        raise ConfigError(f"meta_test.task_prior is pbomac-latent's (per-task priors over z), not {cfg.algo}'s")
    if cfg.meta_test.adapt_objective != "bound":
        raise ConfigError("meta_test.task_prior 'norm' needs meta_test.adapt_objective 'bound'")
    if cfg.meta_test.adapt_data != "offline":
        raise ConfigError(
            f"meta_test.task_prior 'norm' reads the task's offline data; a {cfg.meta_test.adapt_data} context has none"
        )
    missing = [k for k in setup.test_tasks if setup.split(k).norm is None]
    if missing:
        raise ConfigError(
            f"meta_test.task_prior 'norm' fits each test task's prior on its normaliser split, and tasks {missing} "
            f"have none (certificate.norm_fraction {cfg.certificate.norm_fraction}, or too few trajectories)"
        )
