"""Learners: what the run loop (:mod:`pbomac.running.train`) needs from each algorithm.

A learner builds the initial state (also the template a checkpoint is loaded onto), the
compiled training call, meta-tests a state on a list of tasks (adapt, then roll out), and,
where the algorithm has them, rolls out its per-task policies on the training tasks and
computes the certificates (per-task, transfer, and Theorem 1 for comparison). Every learner
meta-tests on the same data (each test task's adaptation split), with the same normalisation and
adaptation budget (``snap_iter_nums``), so their returns compare.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from pbomac.algos import focal, multitask, td3bc
from pbomac.algos import pbomac as pb
from pbomac.algos.registry import get_algo
from pbomac.data.dataset import MultiTaskDataset
from pbomac.errors import ConfigError
from pbomac.running.rollout import Rollouts, rollout

if TYPE_CHECKING:  # annotations only: Setup builds its learner (no import cycle)
    from pbomac.running.setup import Setup


class MetaTest(NamedTuple):
    """Meta-test rollouts on ``tasks``, the adapted state, and the normalisation and data used."""

    rollouts: Rollouts
    adapted: Any
    stats: td3bc.ObsStats
    data: td3bc.TaskArrays

    @property
    def returns(self):
        return self.rollouts.returns


def seed_from_key(key) -> int:
    """An environment seed drawn from a JAX key."""
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


def offline_adaptation_data(setup: Setup, tasks) -> tuple[td3bc.ObsStats, td3bc.TaskArrays, int]:
    """Each task's adaptation split, normalised with its normaliser split, and ``m = min_i m_i``
    (:meth:`Setup.adaptation_data`); the same for every learner."""
    return setup.adaptation_data(tasks)


def offline_meta_test(setup: Setup, tasks, key, num_evals: int | None, adapt_fn) -> MetaTest:
    """Meta-test ``tasks`` from their offline data: ``adapt_fn(stats, data) -> (policy, adapted)``
    adapts to them, then the policy is rolled out for ``num_evals`` episodes per task."""
    tasks = tuple(tasks)
    stats, data, _ = offline_adaptation_data(setup, tasks)
    policy, adapted = adapt_fn(stats, data)
    rollouts = rollout(
        setup.family, tasks, num_evals or setup.cfg.pbomac.num_evals, policy, seed=seed_from_key(key) + 1
    )
    return MetaTest(rollouts, adapted, stats, data)


class PBOMACLearner:
    """PBOMAC and its ablations (docs/theory.md §5, §6)."""

    def __init__(self, setup: Setup):
        self.setup = setup
        self._adapt_cache: dict = {}

    def init_state(self, key) -> pb.AgentState:
        s = self.setup
        return pb.init_state(key, s.cfg.pbomac, len(s.train_tasks), s.obs_dim, s.act_dim)

    def make_train_fn(self, steps_per_call: int):
        s = self.setup
        return pb.make_train_fn(s.algo, len(s.train_tasks), s.m(s.train_tasks), s.max_action, steps_per_call)

    def _adapt_fn(self, n_new: int, m_new: int):
        if (n_new, m_new) not in self._adapt_cache:
            self._adapt_cache[(n_new, m_new)] = pb.make_adapt_fn(self.setup.algo, n_new, m_new, self.setup.max_action)
        return self._adapt_cache[(n_new, m_new)]

    def _bound_adapt_fn(self, tasks):
        """Adaptation on each task's own per-task certificate (``adapt_objective = "bound"``)."""
        from pbomac.running.certificate import per_task_constants

        if ("bound", tasks) not in self._adapt_cache:
            s = self.setup
            units, consts, _ = per_task_constants(s, tasks)
            self._adapt_cache[("bound", tasks)] = pb.make_bound_adapt_fn(
                s.algo, len(tasks), s.max_action, s.cfg.certificate.cert_epsilon, [u["units"] for u in units], consts
            )
        return self._adapt_cache[("bound", tasks)]

    def meta_test(
        self, state: pb.AgentState, tasks, key, adapt: str | None = None, num_evals: int | None = None
    ) -> MetaTest:
        """Algorithm 2 on ``tasks``: posteriors start at the prior, adapt on the task's offline data
        (or on ``snap_init_steps`` online steps of the prior's mean policy), then the posterior mean
        policy is rolled out for ``num_evals`` episodes."""
        setup = self.setup
        cfg = setup.cfg.pbomac
        adapt = adapt or setup.cfg.adapt
        num_evals = num_evals or cfg.num_evals
        tasks = tuple(tasks)
        seed = seed_from_key(key)
        if adapt == "online":
            stats = td3bc.ObsStats(
                jnp.repeat(setup.prior_stats.mean, len(tasks), 0), jnp.repeat(setup.prior_stats.std, len(tasks), 0)
            )
            prior_policy = td3bc.make_policy(
                td3bc.stack_tasks(state.actor_prior.mean, len(tasks)), stats, setup.max_action
            )
            episodes = max(1, math.ceil(cfg.snap_init_steps / setup.family.horizon))
            online = rollout(setup.family, tasks, episodes, prior_policy, seed=seed, record=True).data
            data = setup.arrays(tasks, stats, MultiTaskDataset(setup.family.id, dict(zip(tasks, online))))
            m = min(len(t) for t in online)
        else:
            stats, data, m = offline_adaptation_data(setup, tasks)
        if adapt == "offline" and setup.algo.adapt_objective == "bound":
            adapted = self._bound_adapt_fn(tasks)(state, data, key)
        else:
            adapted = self._adapt_fn(len(tasks), m)(state, data, key)
        policy = td3bc.make_policy(adapted.actor_post.mean, stats, setup.max_action)
        return MetaTest(rollout(setup.family, tasks, num_evals, policy, seed=seed + 1), adapted, stats, data)

    def train_task_rollouts(self, state: pb.AgentState, num_evals: int, seed: int) -> Rollouts:
        """The meta-trained posteriors themselves on their training tasks."""
        tasks, stats, _ = self.setup.train
        policy = td3bc.make_policy(state.actor_post.mean, stats, self.setup.max_action)
        return rollout(self.setup.family, tasks, num_evals, policy, seed=seed)

    def certificate(self, state: pb.AgentState, test: MetaTest, key, **options) -> dict:
        from pbomac.running.certificate import certify_run

        return certify_run(self.setup, state, test, key, **options)


class FocalLearner:
    """FOCAL: meta-test infers each task's latent from its offline transitions; no fine-tuning."""

    def __init__(self, setup: Setup):
        self.setup = setup
        self._encode = focal.make_encode_fn(setup.cfg.focal)

    def init_state(self, key) -> focal.FocalState:
        s = self.setup
        return focal.init_state(key, s.cfg.focal, s.algo, s.obs_dim, s.act_dim)

    def make_train_fn(self, steps_per_call: int):
        s = self.setup
        return focal.make_train_fn(s.cfg.focal, s.algo, len(s.train_tasks), s.max_action, steps_per_call)

    def meta_test(self, state: focal.FocalState, tasks, key, adapt=None, num_evals=None) -> MetaTest:
        def encode(stats, data):
            z = self._encode(state, data, key)
            return focal.make_policy(state, z, stats, self.setup.max_action), z

        return offline_meta_test(self.setup, tasks, key, num_evals, encode)

    def train_task_rollouts(self, state, num_evals: int, seed: int) -> None:
        return None  # one policy for all tasks: the meta-train rollouts are its training-task returns


class MultitaskLearner:
    """Multi-task TD3+BC (``mt-td3bc``), optionally fine-tuned per test task (``pretrain-finetune``)."""

    def __init__(self, setup: Setup, finetune: bool):
        self.setup = setup
        self.finetune = finetune
        self._finetune = multitask.make_finetune_fn(setup.algo, setup.max_action) if finetune else None

    def init_state(self, key) -> multitask.MultitaskState:
        s = self.setup
        return multitask.init_state(key, s.algo, s.obs_dim, s.act_dim)

    def make_train_fn(self, steps_per_call: int):
        return multitask.make_train_fn(self.setup.algo, self.setup.max_action, steps_per_call)

    def meta_test(self, state: multitask.MultitaskState, tasks, key, adapt=None, num_evals=None) -> MetaTest:
        def finetune(stats, data):
            adapted = self._finetune(state, data, key) if self.finetune else None
            actors = adapted.actor if self.finetune else td3bc.stack_tasks(state.actor, data.size.shape[0])
            return td3bc.make_policy(actors, stats, self.setup.max_action), adapted

        return offline_meta_test(self.setup, tasks, key, num_evals, finetune)

    def train_task_rollouts(self, state, num_evals: int, seed: int) -> None:
        return None


def make_learner(setup: Setup):
    """The learner of ``setup.cfg.algo``."""
    spec = get_algo(setup.cfg.algo)
    if spec.learner == "pbomac":
        return PBOMACLearner(setup)
    if setup.cfg.adapt != "offline":
        raise ConfigError(f"--adapt {setup.cfg.adapt}: only PBOMAC adapts online; {spec.id} adapts offline")
    if spec.learner == "focal":
        return FocalLearner(setup)
    return MultitaskLearner(setup, finetune=spec.finetune)
