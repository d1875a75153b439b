"""Learners: what the run loop (:mod:`pbomac.running.train`) needs from each algorithm.

Every learner implements :class:`Learner`: it builds the initial state (also the template a
checkpoint is loaded onto) and the compiled training call, adapts a state to a list of tasks
(:meth:`Learner.adapt`: the adaptation only), meta-tests it (:meth:`Learner.meta_test`: adapt,
then roll out the adapted policy) and, where the algorithm has them, rolls out its per-task
policies on the training tasks. A :class:`CertifiedLearner` (PBOMAC: ``certified = True``) also
computes the certificates of an adaptation (per-task, transfer, and Theorem 1 for comparison).
Each learner reports its own blocks of ``summary.json`` (:meth:`Learner.summary_blocks`).
Every learner meta-tests on the same data (each test task's adaptation split), with the same
normalisation and adaptation budget (``meta_test.adapt_steps``), so their returns compare.

The caller builds a run's learner once, ``learner = make_learner(setup)``; the
:class:`~pbomac.running.setup.Setup` it reads is a passive record of the run's data.

This module is the learners' public face: the protocol and the base every learner extends are in
:mod:`pbomac.running.learner_base`, the learners in :mod:`pbomac.running.certified_learners`
(PBOMAC, ``pbomac-latent``) and :mod:`pbomac.running.baseline_learners` (FOCAL, multi-task
TD3+BC); their names are re-exported here (``from pbomac.running.learners import PBOMACLearner``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pbomac.algos.registry import get_algo
from pbomac.running.baseline_learners import FocalLearner, MultitaskLearner
from pbomac.running.certified_learners import LatentLearner, PBOMACLearner, _CertifiedLearner, _draw_weights_per_episode
from pbomac.running.learner_base import (
    Adaptation,
    CertifiedLearner,
    Context,
    Learner,
    MetaTest,
    Policy,
    _compiled_adaptation,
    _jit_init,
    _Learner,
    is_certified,
    offline_adaptation_data,
    seed_from_key,
)

if TYPE_CHECKING:  # annotations only: the learners read a Setup, Setup imports no learner
    from pbomac.running.setup import Setup

__all__ = [  # the protocol and shared base (learner_base), the learners (certified_learners, baseline_learners)
    "Adaptation",
    "CertifiedLearner",
    "Context",
    "FocalLearner",
    "LatentLearner",
    "Learner",
    "MetaTest",
    "MultitaskLearner",
    "PBOMACLearner",
    "Policy",
    "_CertifiedLearner",
    "_Learner",
    "_compiled_adaptation",
    "_draw_weights_per_episode",
    "_jit_init",
    "is_certified",
    "make_learner",
    "offline_adaptation_data",
    "seed_from_key",
]


def make_learner(setup: Setup) -> Learner:
    """The learner of ``setup.cfg.algo``; build it once per run."""
    spec = get_algo(setup.cfg.algo)
    if spec.learner == "pbomac":
        return PBOMACLearner(setup)
    if spec.learner == "latent":
        return LatentLearner(setup)
    if spec.learner == "focal":
        return FocalLearner(setup)
    return MultitaskLearner(setup, finetune=spec.finetune)
