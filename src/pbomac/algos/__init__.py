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
- (the SAC experts that collect behaviour data are :mod:`pbomac.data.sac`, beside the collection)
  (:mod:`pbomac.data.collect`).
"""
