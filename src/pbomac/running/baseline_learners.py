"""The learners without a PAC-Bayes posterior, the baselines: FOCAL (:class:`FocalLearner`) and
multi-task TD3+BC, optionally fine-tuned per test task (:class:`MultitaskLearner`). Their summary
blocks are the return certificates alone (``_Learner.summary_blocks``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pbomac.algos import focal, multitask, td3bc
from pbomac.running.learner_base import Adaptation, Policy, _jit_init, _Learner

if TYPE_CHECKING:  # annotations only: the learners read a Setup, Setup imports no learner
    from pbomac.running.setup import Setup


class FocalLearner(_Learner):
    """FOCAL: meta-test infers each task's latent from its offline transitions; no fine-tuning.
    One policy for all training tasks: its meta-train rollouts are its training-task returns."""

    def __init__(self, setup: Setup):
        super().__init__(setup)
        self._encode = focal.make_encode_fn(setup.cfg.focal)

    def init_state(self, key) -> td3bc.TD3State:
        s = self.setup
        return _jit_init(focal.init_state, key, s.cfg.focal, s.cfg.td3bc, s.obs_dim, s.act_dim)

    def make_train_fn(self, steps_per_call: int):
        s = self.setup
        return focal.make_train_fn(s.cfg.focal, s.cfg.td3bc, len(s.train_tasks), s.max_action, steps_per_call)

    def adapt(self, state: td3bc.TD3State, tasks, key) -> Adaptation:
        """Each task's latent ``z`` inferred from its context (:meth:`context`)."""
        tasks = tuple(tasks)
        state, context = self.placed_context(state, tasks, key)
        return Adaptation(self._encode(state, context.data, key), context.stats, context.data)

    def context_policy(self, state: td3bc.TD3State, n_tasks: int, stats: td3bc.ObsStats) -> Policy:
        """The policy at the latent space's origin ``z = 0`` (FOCAL has no prior over ``z``)."""
        z = np.zeros((n_tasks, self.setup.cfg.focal.latent_dim), np.float32)
        return focal.make_policy(state, z, stats, self.setup.max_action)

    def policy(self, state: td3bc.TD3State, adaptation: Adaptation) -> Policy:
        return focal.make_policy(state, adaptation.adapted, adaptation.stats, self.setup.max_action)


class MultitaskLearner(_Learner):
    """Multi-task TD3+BC (``mt-td3bc``), optionally fine-tuned per test task (``pretrain-finetune``)."""

    def __init__(self, setup: Setup, finetune: bool):
        super().__init__(setup)
        self.finetune = finetune
        steps = setup.cfg.meta_test.adapt_steps
        self._finetune = multitask.make_finetune_fn(setup.cfg.td3bc, setup.max_action, steps) if finetune else None

    def init_state(self, key) -> multitask.MultitaskState:
        s = self.setup
        return _jit_init(multitask.init_state, key, s.cfg.td3bc, s.obs_dim, s.act_dim)

    def make_train_fn(self, steps_per_call: int):
        return multitask.make_train_fn(self.setup.cfg.td3bc, self.setup.max_action, steps_per_call)

    def adapt(self, state: multitask.MultitaskState, tasks, key) -> Adaptation:
        """Per-task copies fine-tuned on each task's context (``pretrain-finetune``, :meth:`context`),
        or no adaptation (``None``, ``mt-td3bc``: the context only sets the normaliser)."""
        tasks = tuple(tasks)
        state, context = self.placed_context(state, tasks, key)
        adapted = None
        if self.finetune:
            assert self._finetune is not None  # built in __init__ whenever finetune is set
            adapted = self._finetune(state, context.data, key)
        return Adaptation(adapted, context.stats, context.data)

    def context_policy(self, state: multitask.MultitaskState, n_tasks: int, stats: td3bc.ObsStats) -> Policy:
        """The multi-task actor."""
        return td3bc.make_policy(td3bc.stack_tasks(state.actor, n_tasks), stats, self.setup.max_action)

    def policy(self, state: multitask.MultitaskState, adaptation: Adaptation) -> Policy:
        n_tasks = adaptation.data.size.shape[0]
        actors = adaptation.adapted.actor if self.finetune else td3bc.stack_tasks(state.actor, n_tasks)
        return td3bc.make_policy(actors, adaptation.stats, self.setup.max_action)
