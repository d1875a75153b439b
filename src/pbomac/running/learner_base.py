"""The learner protocol and what every learner shares (:mod:`pbomac.running.learners` re-exports
these names and builds a run's learner, ``make_learner``).

:class:`Learner` is what the run loop (:mod:`pbomac.running.train`) needs from an algorithm; a
:class:`CertifiedLearner` also computes the certificates of an adaptation. ``_Learner`` is the base
every learner class extends: its setup, the adaptation data of the test tasks (:meth:`_Learner.context`:
offline, online or random) and meta-testing as adaptation then rollouts. The learners themselves
are in :mod:`pbomac.running.certified_learners` (PBOMAC, its latent variant) and
:mod:`pbomac.running.baseline_learners` (FOCAL, multi-task TD3+BC).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple, Protocol, TypeGuard

import jax

from pbomac.algos import td3bc
from pbomac.data.dataset import MultiTaskDataset
from pbomac.running.rollout import Rollouts, random_policy, rollout
from pbomac.sharding import on_devices_of, split_for_network

if TYPE_CHECKING:  # annotations only: the learners read a Setup, Setup imports no learner
    from pbomac.running.setup import Setup


Policy = Callable[[Any, Any], Any]  # ``policy(obs, index) -> actions`` for ``E`` envs at once (NumPy)


class Adaptation(NamedTuple):
    """A state adapted to ``tasks``: the adapted state (PBOMAC: the posteriors; FOCAL: the tasks'
    latents; fine-tuned multi-task TD3+BC: the per-task copies; plain multi-task: ``None``), and
    the normaliser and arrays it adapted on (what the certificate reads)."""

    adapted: Any
    stats: td3bc.ObsStats
    data: td3bc.TaskArrays


class MetaTest(NamedTuple):
    """Meta-test rollouts on ``tasks``, the adapted state, and the normalisation and data used."""

    rollouts: Rollouts
    adapted: Any
    stats: td3bc.ObsStats
    data: td3bc.TaskArrays

    @property
    def returns(self):
        return self.rollouts.returns

    @property
    def adaptation(self) -> Adaptation:
        """The adaptation these rollouts came from."""
        return Adaptation(self.adapted, self.stats, self.data)


class Learner(Protocol):
    """What the run loop needs from an algorithm (``--algo``)."""

    setup: Setup
    certified: ClassVar[bool]  # True: a CertifiedLearner (it has ``certificate``)

    def init_state(self, key) -> Any:
        """The initial state; also the template a checkpoint is loaded onto."""
        ...

    def make_train_fn(self, steps_per_call: int) -> Callable[[Any, td3bc.TaskArrays], tuple[Any, dict]]:
        """``train(state, data) -> (state, metrics)``: ``steps_per_call`` meta-steps in one compiled call."""
        ...

    def adapt(self, state, tasks, key) -> Adaptation:
        """``state`` adapted to ``tasks`` on the context ``meta_test.adapt_data`` names (``"offline"``,
        ``"online"`` or ``"random"``); no rollouts of the adapted policy."""
        ...

    def policy(self, state, adaptation: Adaptation) -> Policy:
        """The adapted policy of ``adaptation``'s tasks."""
        ...

    def meta_test(self, state, tasks, key) -> MetaTest:
        """:meth:`adapt`, then ``meta_test.num_evals`` episodes per task of the adapted policy."""
        ...

    def train_task_rollouts(self, state, num_evals: int, seed: int) -> Rollouts | None:
        """The algorithm's own per-task policies on the training tasks, or ``None`` if it has none."""
        ...

    def gibbs_policy(self, state, adaptation: Adaptation, episodes: int, key) -> Policy | None:
        """The certified (Gibbs) policy of ``adaptation``'s tasks for a rollout of ``episodes`` episodes
        per task: env ``e`` acts with its own draw from its task's posterior (one draw per episode);
        ``None`` for a learner without a posterior."""
        ...

    def summary_blocks(self, state, adaptation: Adaptation, key, returns: dict, note: Callable[[str], None]) -> dict:
        """The learner's own blocks of ``summary.json``, after the shared ones, for ``adaptation`` (of
        the test tasks; ``returns``: its return certificates, ``note`` gets a line per phase): without
        a PAC-Bayes posterior ``return_certificate`` alone, a certified learner's ``bound`` and
        ``objective``."""
        ...


class CertifiedLearner(Learner, Protocol):
    """A learner whose adapted policies have PAC-Bayes certificates (PBOMAC)."""

    def certificate(self, state, adaptation: Adaptation, key, **options) -> dict:
        """Every certificate of ``adaptation`` (of the setup's test tasks) of ``state``
        (:func:`pbomac.running.certificate.certify_run`)."""
        ...

    def objective_summary(self) -> dict:
        """The learner's own objective as trained and adapted (``summary.json``'s ``objective``,
        beside the certificate's ``objective_vs_bound``)."""
        ...


def is_certified(learner: Learner) -> TypeGuard[CertifiedLearner]:
    """Whether ``learner`` computes certificates (its class says so: ``certified = True``)."""
    return learner.certified


def seed_from_key(key) -> int:
    """An environment seed drawn from a JAX key."""
    return int(jax.random.randint(key, (), 0, 2**31 - 1))


class Context(NamedTuple):
    """What test tasks adapt on: the normaliser, the device arrays, ``m`` (rows of the smallest
    task) and, for a context collected in the environment, its dataset (``None``: each task's
    offline adaptation split, whose constants the setup holds)."""

    stats: td3bc.ObsStats
    data: td3bc.TaskArrays
    m: int
    collected: MultiTaskDataset | None


def offline_adaptation_data(setup: Setup, tasks) -> tuple[td3bc.ObsStats, td3bc.TaskArrays, int]:
    """Each task's adaptation split, normalised with its normaliser split, and ``m = min_i m_i``
    (:meth:`Setup.adaptation_data`); the same for every learner. The data are split over the
    devices by task (:mod:`pbomac.sharding`, for networks where that pays), and adaptation with them."""
    stats, data, m = setup.adaptation_data(tasks)
    return stats, split_for_network(data, len(tuple(tasks)), setup.cfg.td3bc.hidden), m


class _Learner:
    """What every learner shares: its setup and meta-testing as adaptation, then rollouts."""

    certified: ClassVar[bool] = False

    def __init__(self, setup: Setup):
        self.setup = setup

    def adapt(self, state, tasks, key) -> Adaptation:
        raise NotImplementedError

    def policy(self, state, adaptation: Adaptation) -> Policy:
        raise NotImplementedError

    def context_policy(self, state, n_tasks: int, stats: td3bc.ObsStats) -> Policy:
        """The learner's policy before any adaptation (what collects an ``"online"`` context)."""
        raise NotImplementedError

    def placed_context(self, state, tasks, key) -> tuple[Any, Context]:
        """:meth:`context`, and ``state`` on its data's devices (what every adaptation starts from:
        the test tasks may be split over other devices than the training tasks)."""
        context = self.context(state, tasks, key)
        return on_devices_of(state, context.data, len(tuple(tasks))), context

    def context(self, state, tasks, key) -> Context:
        """The adaptation data of ``tasks`` (``meta_test.adapt_data``):
        ``"offline"``, each task's adaptation split (:func:`offline_adaptation_data`); ``"online"``,
        episodes of :meth:`context_policy`; ``"random"``, episodes of the uniform random policy (no
        knowledge of the task). A collected context has ``meta_test.adapt_trajectories`` episodes
        per task (0: ``ceil(online_steps / horizon)``), environment seed ``seed_from_key(key)``, and
        is normalised with the training tasks' average (:attr:`Setup.prior_stats`: the deployed
        policy sees no offline data of the task)."""
        setup, mt = self.setup, self.setup.cfg.meta_test
        source, tasks = mt.adapt_data, tuple(tasks)
        if source == "offline":
            return Context(*offline_adaptation_data(setup, tasks), None)
        stats = td3bc.repeat_stats(setup.prior_stats, len(tasks))
        episodes = mt.adapt_trajectories or max(1, math.ceil(mt.online_steps / setup.family.horizon))
        seed = seed_from_key(key)
        if source == "online":
            policy = self.context_policy(state, len(tasks), stats)
        else:
            policy = random_policy(setup.act_dim, seed, -setup.max_action, setup.max_action)
        recorded = rollout(setup.family, tasks, episodes, policy, seed=seed, record=True).data
        collected = MultiTaskDataset(setup.family.id, dict(zip(tasks, recorded, strict=True)))
        data = setup.arrays(tasks, stats, collected)
        return Context(stats, data, min(len(t) for t in recorded), collected)

    def meta_test(self, state, tasks, key) -> MetaTest:
        """:meth:`adapt` with ``key``, then ``meta_test.num_evals`` episodes per task of the adapted policy
        (environment seed ``seed_from_key(key) + 1``)."""
        tasks = tuple(tasks)
        adaptation = self.adapt(state, tasks, key)
        episodes = self.setup.cfg.meta_test.num_evals
        policy = self.policy(state, adaptation)
        rollouts = rollout(self.setup.family, tasks, episodes, policy, seed=seed_from_key(key) + 1)
        return MetaTest(rollouts, *adaptation)

    def train_task_rollouts(self, state, num_evals: int, seed: int) -> Rollouts | None:
        return None

    def gibbs_policy(self, state, adaptation: Adaptation, episodes: int, key) -> Policy | None:
        return None

    def summary_blocks(self, state, adaptation: Adaptation, key, returns: dict, note: Callable[[str], None]) -> dict:
        return {"return_certificate": returns}  # no PAC-Bayes bound: the return certificates alone


def _jit_init(init_fn, key, *static):
    """``init_fn(key, *static)`` as one compiled program (``static``: configs and sizes), rather than
    one small XLA program per eager op of the initialisation (dozens, about 3 s before the first
    step); the persistent compilation cache keeps it across runs. JAX's in-memory caches are keyed
    on the function object, so a fresh ``partial`` lets the executable go with it after its one call
    instead of staying for the rest of the run (about 45 MB at hidden (64, 64), benchmarks/README.md
    "Memory")."""
    once = jax.jit(functools.partial(init_fn), static_argnums=tuple(range(1, 1 + len(static))))
    return once(key, *static)


def _compiled_adaptation(cache: dict, key, collected: MultiTaskDataset | None, build: Callable[[], Any]):
    """``build()``'s adaptation program, kept in ``cache`` under ``key`` for the offline split; a
    collected context's constants (its cover) are its own, so its program is built anew."""
    if collected is not None:
        return build()
    if key not in cache:
        cache[key] = build()
    return cache[key]
