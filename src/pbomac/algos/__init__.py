"""The learning algorithms: PBOMAC, the baselines it is compared with, and the TD3+BC core they share.

- :mod:`~pbomac.algos.td3bc`: the core: tasks' data on device and their minibatches, the deterministic
  actor and twin critics, the TD3+BC losses, Adam with the staircase schedule, and one TD3 cycle
  (``policy_freq`` critic steps, one actor step, the soft target updates) under ``lax.scan``;
- :mod:`~pbomac.algos.pbomac`: PBOMAC, a Gaussian prior and per-task Gaussian posteriors over the
  actor-critic, trained by the core's cycle on the Theorem-1 objective (the complexity terms);
- :mod:`~pbomac.algos.focal`: FOCAL, a context encoder whose latent conditions the core's actor-critic;
- :mod:`~pbomac.algos.multitask`: multi-task TD3+BC (the core as it is), with optional per-task
  fine-tuning;
- :mod:`~pbomac.algos.certified`: the actor's certified loss and the per-task bound objective;
- :mod:`~pbomac.algos.checks`: the validators of the algorithms' configs;
- :mod:`~pbomac.algos.registry`: the algorithm ids ``pbomac train --algo`` accepts;

Each algorithm takes only its config sections: :class:`~pbomac.algos.td3bc.TD3BCConfig` (the core),
:class:`~pbomac.algos.pbomac.PBOMACConfig` (the PAC-Bayes objective) and
:class:`~pbomac.algos.focal.FocalConfig`; meta-test adaptation takes its step budget as an argument.
The SAC experts that collect behaviour data live beside the collection, in :mod:`pbomac.data.sac`.
"""
