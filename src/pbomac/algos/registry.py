"""The algorithms ``pbomac train --algo ID`` trains, and what each comparison isolates.

Every algorithm reads the same offline data through the same pipeline (per-task observation
normalisation, the same TD3+BC actor-critic and hyperparameters from the ``td3bc`` config
section) and is meta-tested the same way (adaptation budget ``adapt_steps`` on each test
task's offline data, ``num_evals`` episodes of the resulting deterministic policy), so a
difference in return comes from the one thing the algorithm changes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pbomac.errors import ConfigError


@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm id, the learner that trains it, and the PBOMAC switches it sets."""

    id: str
    learner: str  # "pbomac", "latent", "focal" or "multitask" (see pbomac.running.learners)
    summary: str  # one line for ``pbomac algos``
    isolates: str  # what comparing it with PBOMAC shows
    pbomac_overrides: dict = field(default_factory=dict)
    finetune: bool = False  # multitask learner: fine-tune on each test task at meta-test


ALGORITHMS: dict[str, AlgoSpec] = {
    spec.id: spec
    for spec in (
        AlgoSpec(
            "pbomac",
            "pbomac",
            "PBOMAC: prior and per-task Gaussian posteriors trained on the Theorem 1 bound",
            "the full method",
        ),
        AlgoSpec(
            "pbomac-no-task-kl",
            "pbomac",
            "PBOMAC without the task-complexity term E KL(Q_i||P)/(n m), in training and adaptation",
            "the posterior-to-prior coupling: without it the prior learns nothing from the tasks, so "
            "meta-test adapts an untrained prior (transfer through the learned prior)",
            {"task_kl_term": False},
        ),
        AlgoSpec(
            "pbomac-no-meta-kl",
            "pbomac",
            "PBOMAC without the meta-complexity term beta_t (...)(KL(HQ||HP) + ln 2/delta)",
            "the hyper-prior regularisation of the prior (small gradients at kappa_p = 2000; "
            "the bound still reports the term)",
            {"meta_kl_term": False},
        ),
        AlgoSpec(
            "pbomac-no-bound",
            "pbomac",
            "PBOMAC with both complexity terms off: independent Gaussian TD3+BC per task",
            "the whole PAC-Bayes objective (what remains is per-task Bayesian TD3+BC and an untrained prior)",
            {"task_kl_term": False, "meta_kl_term": False},
        ),
        AlgoSpec(
            "pbomac-latent",
            "latent",
            "PBOMAC on a task latent: shared TD3+BC networks on [s, z], a meta-learned Gaussian prior P(z) "
            "and per-task posteriors Q_i(z); meta-test fits Q(z) with the networks frozen",
            "where the PAC-Bayes posterior lives: a few nats over z (certifiable on MuJoCo) against "
            "hundreds over every weight",
        ),
        AlgoSpec(
            "mt-td3bc",
            "multitask",
            "multi-task TD3+BC: one deterministic policy trained on all training tasks, no adaptation",
            "meta-learning itself: one policy for all tasks, task identity only through the per-task "
            "observation normalisation",
        ),
        AlgoSpec(
            "pretrain-finetune",
            "multitask",
            "multi-task TD3+BC pre-trained on all tasks, fine-tuned on each test task's data for adapt_steps steps",
            "the PAC-Bayes prior against plain pre-training as the starting point of the same adaptation budget",
            finetune=True,
        ),
        AlgoSpec(
            "focal",
            "focal",
            "FOCAL (Li et al. 2021): distance-metric context encoder + latent-conditioned TD3+BC",
            "task inference from context (a metric-learned latent) against PBOMAC's per-task posteriors",
        ),
    )
}


def get_algo(algo_id: str) -> AlgoSpec:
    try:
        return ALGORITHMS[algo_id]
    except KeyError:
        raise ConfigError(f"unknown algorithm {algo_id!r}; known: {', '.join(ALGORITHMS)}") from None
