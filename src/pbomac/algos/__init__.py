"""The learning algorithms: PBOMAC, the baselines it is compared with, and their shared parts.

- :mod:`~pbomac.algos.pbomac`: PBOMAC, a Gaussian prior and per-task Gaussian posteriors over
  TD3+BC actor-critics trained on the Theorem-1 objective, and its compiled update;
- :mod:`~pbomac.algos.td3bc`: the TD3+BC losses, as pure functions of network outputs;
- :mod:`~pbomac.algos.certified`: the actor's certified loss and the per-task bound objective;
- :mod:`~pbomac.algos.focal`: FOCAL (context encoder + latent-conditioned TD3+BC);
- :mod:`~pbomac.algos.multitask`: multi-task TD3+BC (with optional per-task fine-tuning);
- :mod:`~pbomac.algos.registry`: the algorithm ids ``pbomac train --algo`` accepts;
- :mod:`~pbomac.algos.sac`: SAC vectorised over tasks, which collects behaviour data
  (:mod:`pbomac.data.collect`).
"""
