"""The certificates of a trained run (``docs/certificates.md``; docs/theory.md §3, §4.4 and §7).

``certify_run`` returns one dict, written as ``certificate.json`` and as ``summary.json``'s ``bound``:

- ``per_task``: for each meta-test task, the PAC-Bayes-kl bound on the adapted actor posterior's
  expected certified loss (:mod:`pbomac.algos.certified`), with the meta-learned prior ``P``
  frozen (``P`` never saw the task), ``m_eff = K / X*`` independent units from the DGOD cover of
  the task's adaptation split, the Monte-Carlo correction of the Gibbs estimate, and the loss
  measured on the held-out trajectories beside it;
- ``transfer``: the bound on the expected certified loss of a new task drawn from the task
  distribution, the task level in kl form over the meta-test tasks (the hyper-posterior is the
  point mass on the learned prior, chosen without these tasks: ``KL = 0`` plus the choices' cost),
  from the per-task bounds (``value``) and, beside it, from the held-out losses (``heldout_bound``);
- ``return`` (written by the caller, which rolls the policies out: :func:`return_section`): test-set
  bounds on the normalised return of the policies rolled out, per task and for a new task;
- ``covers``: which policy each statement is about;
- ``paper``: Theorem 1 exactly as the seed states it (the critic's clipped TD error; kept for
  comparison, not valid as stated: its targets and normaliser come from the certified data);
- ``delta``: how the confidence is split; ``choices``: every data-dependent choice and its cost;
  ``objective_vs_bound``: where the run's objectives and the bounds differ, exactly.

``X*(S)`` of ``paper`` comes from the training data's window graph and ``X*(D)`` from the task
graph (edgeless: tasks i.i.d. from ``tau``).

This module computes ``per_task``, ``paper`` and ``objective_vs_bound`` and assembles the rest
from the two modules it was split into, whose names it re-exports:
:mod:`pbomac.running.certificate_constants` (the graphs and covers, the split of ``delta``, the
choices' cost, the per-task constants) and :mod:`pbomac.running.certificate_transfer`
(``transfer`` and ``return``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pbomac.algos import certified, td3bc
from pbomac.algos import pbomac as pb
from pbomac.bounds.kl import kl_inverse, monte_carlo_upper
from pbomac.bounds.pac_bayes import expected_kl_posterior_prior, kl_hyper, theorem1, tightened_theorem1
from pbomac.running.certificate_constants import (
    DELTA_SHARES,
    checked_window_cover,
    choices_cost,
    cover_units,
    delta_split,
    per_task_constants,
    sample_x_star,
    task_x_star,
    trajectory_span,
    window_assumption,
    x_star_record,
    x_stars,
)
from pbomac.running.certificate_transfer import (
    RETURN_MEANING,
    heldout_transfer,
    prior_saw_reason,
    return_section,
    transfer_section,
)

__all__ = [  # this module's names, and those of the two it was split into (the constants, transfer and returns)
    "DELTA_SHARES",
    "MEANING",
    "RETURN_MEANING",
    "CertifiedPosterior",
    "certify_run",
    "checked_window_cover",
    "choices_cost",
    "cover_units",
    "delta_split",
    "heldout_difference",
    "heldout_transfer",
    "objective_vs_bound",
    "per_task_constants",
    "per_task_section",
    "prior_saw_reason",
    "return_section",
    "sample_x_star",
    "task_x_star",
    "theorem1_section",
    "trajectory_span",
    "transfer_section",
    "weight_posterior",
    "window_assumption",
    "x_star_record",
    "x_stars",
]

MEANING = (
    "a value v means: with probability at least 1 - delta over the data, on at most a share v of "
    "the expert's states of a task (in expectation over the posterior's weights) does the adapted "
    "policy's action differ from the expert's by epsilon * max_action or more in some coordinate"
)


def theorem1_section(
    setup,
    state: td3bc.TD3State,
    adapted_test: td3bc.TD3State,
    test_data: td3bc.TaskArrays,
    key,
    window: int | None | bool = False,
    delta: float | None = None,
    grid_size: int = 32,
) -> dict:
    """Every term of Theorem 1 (at the training objective's ``lambda_ratio``, also at the paper's
    ``lambda_ratio = 1`` when it differs, and the tightened grid-``lambda`` form) for the critic's
    bounded surrogate loss, with the same surrogate measured on the meta-test tasks' adaptation data
    (in-sample for the adapted posteriors: not a held-out loss)."""
    cfg = setup.cfg.pbomac
    delta = cfg.delta if delta is None else delta
    tasks, _, train_data = setup.training_data
    n, m = len(tasks), setup.m(tasks)
    graph_s, graph_d = x_stars(setup, window)
    xs, xd = graph_s["x_star"], graph_d["x_star"]
    b = setup.cfg.certificate.loss_bound
    surrogate = pb.make_surrogate_fn(setup.cfg.td3bc, setup.max_action, b)
    k1, k2 = jax.random.split(key)
    empirical = float(jnp.mean(surrogate(state, train_data, k1)))
    held_out = float(jnp.mean(surrogate(adapted_test, test_data, k2)))
    kl_hq, ekl = (float(x) for x in _critic_kls(state.critic.post, state.critic.prior, cfg.kappa_prior, cfg.kappa_post))
    c = cfg.lambda_ratio
    paper = theorem1(empirical, kl_hq, ekl, n, m, delta, b, xs, xd, c)
    value = paper.pop("value")
    tight = tightened_theorem1(empirical, kl_hq, ekl, n, m, delta, b, xs, xd, grid_size)
    tight_value = tight["terms"].pop("value")
    return {
        "value": value,
        "terms": paper,
        "vacuous": bool(value > b),
        "lambda_ratio": c,
        **({"paper_lambda": theorem1(empirical, kl_hq, ekl, n, m, delta, b, xs, xd)} if c != 1 else {}),
        "tightened": {**tight, "value": tight_value, "vacuous": bool(tight_value > b)},
        "loss": f"critic squared TD error (Q1(s,a) - y)^2 clipped to [0, {b}], y from the target networks",
        "valid_as_stated": False,
        "why_not_valid": "the TD targets y come from target networks trained on the certified data and the "
        "observation normaliser is fit on it, so the loss is not a fixed function g(h, z)",
        "loss_range": [0.0, b],
        "meta_test_surrogate_in_sample": held_out,
        "kl_hyper": kl_hq,
        "kl_tasks_sum": ekl,
        "n": n,
        "m": m,
        "delta": delta,
        "x_star_s": xs,
        "x_star_d": xd,
        "sample_graph": graph_s,
        "task_graph": graph_d,
        "assumption": f"dependency graphs: X*(S) = {xs:g} ({graph_s['model']}, k = {graph_s['window']}), "
        f"X*(D) = {xd:g} ({graph_d['model']})",
    }


@functools.partial(jax.jit, static_argnums=(2, 3))
def _critic_kls(post, prior, kappa_prior, kappa_post):
    """``(KL(HQ||HP), sum_i E_{P~HQ} KL(Q_i||P))`` of the critics (Theorem 1's inputs), compiled once."""
    kl_hq = kl_hyper(prior.mean, prior.log_var, kappa_prior, kappa_post)
    ekl = jax.vmap(expected_kl_posterior_prior, in_axes=(0, 0, None, None, None))(
        post.mean, post.log_var, prior.mean, prior.log_var, kappa_post
    )
    return kl_hq, jnp.sum(ekl)


_task_kls = jax.jit(jax.vmap(certified.kl_gaussian, in_axes=(0, None)))  # KL(Q_i||P) of every task at once


@functools.lru_cache(maxsize=16)
def _gibbs_fn(samples: int, max_action: float, eps: float):
    """``gibbs(posts, data, i, key)``: the Gibbs losses of task ``i``'s posterior on its real rows of
    ``data`` (one program for every task of a shape: the task is an argument)."""

    def gibbs(posts, data: td3bc.TaskArrays, i, key):
        mask = (jnp.arange(data.obs.shape[1]) < data.size[i]).astype(jnp.float32)
        post = jax.tree.map(lambda x: x[i], posts)
        return jnp.mean(certified.gibbs_losses(post, data.obs[i], data.action[i], mask, key, samples, max_action, eps))

    return jax.jit(gibbs)


class CertifiedPosterior(NamedTuple):
    """What a per-task certificate reads from an adaptation: ``KL(Q_i||P)`` of every task
    (``kls``, shape ``(n,)``), the Gibbs estimate ``gibbs(data, i, key) -> e_hat`` of task ``i``'s
    posterior on the real rows of ``data`` (``cert_samples`` draws from ``Q_i``), and what ``Q``
    is a distribution over (``over``, written into the certificate)."""

    kls: np.ndarray
    gibbs: Callable
    over: str


def weight_posterior(setup, state: td3bc.TD3State, adaptation) -> CertifiedPosterior:
    """PBOMAC's: ``Q_i`` and ``P`` are mean-field Gaussians over the actor's weights."""
    cfg = setup.cfg.certificate
    posts = adaptation.adapted.actor.post
    gibbs = _gibbs_fn(cfg.cert_samples, setup.max_action, cfg.cert_epsilon)
    return CertifiedPosterior(
        np.asarray(_task_kls(posts, state.actor.prior), np.float64),
        lambda data, i, key: float(gibbs(posts, data, i, key)),
        "the actor's weights (mean-field Gaussian)",
    )


def per_task_section(
    setup,
    posterior: CertifiedPosterior,
    tasks,
    key,
    window: int | None | bool = False,
    delta: float | None = None,
    stats: td3bc.ObsStats | None = None,
) -> dict:
    """Certificate (A) for each of ``tasks``, from ``posterior`` (the adapted posteriors' KLs to
    the frozen prior and their Gibbs estimates, :class:`CertifiedPosterior`), with the held-out
    loss, and the split of ``delta`` used. The certified data (each task's offline ``adapt`` split,
    with its ``heldout`` split where ``certify_on`` says so, also after online adaptation) is
    normalised with ``stats``, the normaliser the deployed policy uses (its adaptation's; default
    the ``norm`` split's): any normaliser fixed without the certified splits keeps the loss a fixed
    function ``g(h, z)``."""
    cfg = setup.cfg.certificate
    tasks = tuple(tasks)
    units, consts, split = per_task_constants(setup, tasks, window, delta)
    norm_stats, _, _ = setup.adaptation_data(tasks)
    stats = norm_stats if stats is None else stats
    data = setup.arrays(tasks, stats, setup.part(tasks, "certified"))
    heldout = setup.arrays(tasks, stats, setup.part(tasks, "heldout")) if cfg.heldout_fraction > 0 else None
    seen = setup.meta_trained_on_certified
    data, heldout = data._replace(dgod=None), heldout._replace(dgod=None) if heldout is not None else None
    rows = []
    for i, (task, u, const) in enumerate(zip(tasks, units, consts, strict=True)):
        kl = float(posterior.kls[i])
        k_adapt, k_held = jax.random.split(jax.random.fold_in(key, task))
        estimate = float(posterior.gibbs(data, i, k_adapt))
        terms = cfg.cert_samples * int(data.size[i])  # an independent draw per row and pass
        upper = monte_carlo_upper(estimate, terms, split["per_task_monte_carlo"])
        at_estimate = kl_inverse(estimate, (kl + const) / u["units"])
        value = kl_inverse(upper, (kl + const) / u["units"])
        row = {
            "task": int(task),
            "value": value,
            "empirical": estimate,
            "empirical_upper": upper,
            "bound_at_estimate": at_estimate,
            "kl": kl,
            "m_eff": u["units"],
            "samples": u["samples"],
            "x_star": u["x_star"],
            "window": u["window"],
            "log_xi": u["log_xi"],
            "const": const,
            "cert_samples": cfg.cert_samples,
            "mc_terms": terms,
        }
        if heldout is not None:
            row["heldout"] = float(posterior.gibbs(heldout, i, k_held))
            row["heldout_rows"] = int(heldout.size[i])
        reasons = []
        if task in seen:
            reasons.append("the prior was meta-trained on this task's data")
        elif setup.split(task).norm is None:
            reasons.append("no normaliser split: the observation normaliser is fit on the certified data")
        assumption = window_assumption(u["window"], u["trajectory_span"])
        row["valid"] = not reasons and assumption is None
        if assumption is not None:
            row["assumption"] = assumption
            row["valid_under_assumption"] = not reasons
            reasons.append(assumption)
        if reasons:
            row["why_not_valid"] = "; ".join(reasons)
        rows.append(row)
    return {"tasks": rows, "delta": split, "posterior_over": posterior.over}


def objective_vs_bound(setup, per_task_tasks: list[dict], window: int | None | bool = False) -> dict:
    """Where the run's objectives and the certified expressions differ, exactly."""
    algo, c, cfg = setup.pbomac, setup.cfg.certificate, setup.cfg
    x_cert = setup.sample_x_star["x_star"]
    meta = {
        "certified_expression": "Theorem 1 (section paper) at lambda = lambda_ratio n m / X*(S)",
        "objective_x_star_s": algo.x_star_s,
        "certificate_x_star_s": x_cert,
        "objective_lambda_ratio": algo.lambda_ratio,
        "sampler": cfg.dataset.sampler,
        "meta_schedule": list(algo.meta_schedule),
        "same": bool(algo.x_star_s == x_cert and not algo.meta_schedule and algo.task_kl_term and algo.meta_kl_term),
        "differences": [],
    }
    if algo.x_star_s != x_cert:
        meta["differences"].append(
            f"the objective weighs the sample level with X*(S) = {algo.x_star_s:g}, "
            f"the certificate with X*(S) = {x_cert:g} (the objective's lambda is "
            f"{x_cert / algo.x_star_s:g} times the certified one)"
        )
    if algo.meta_schedule:
        meta["differences"].append(
            f"the objective multiplies the meta complexity by beta_t, halved at steps "
            f"{list(algo.meta_schedule)}; the bound has beta = 1"
        )
    meta["differences"].append(
        "the objective's loss is the unclipped TD3+BC loss; the paper section certifies the clipped TD error"
    )
    if cfg.meta_test.adapt_objective == "bound":
        units = [r["m_eff"] for r in per_task_tasks]
        adapt: dict[str, Any] = {
            "objective": "bound",
            "same": True,
            "expression": "kl^-1(e_hat(Q), (KL(Q||P) + const_i) / m_eff_i), the same m_eff_i, const_i "
            "and epsilon as per_task",
            "differences": [
                f"the objective estimates e_hat on minibatches of {cfg.td3bc.batch_size} rows of the "
                f"adaptation split with one local-reparameterisation draw per row; the certificate "
                f"uses every row with {c.cert_samples} independent weight draws per row, then adds the "
                f"Monte-Carlo correction over their cert_samples * rows terms (empirical_upper)"
            ]
            + heldout_difference(cfg),
            "m_eff": units,
        }
        trained_window = cfg.dataset.window
        if window is not False and window != trained_window:
            adapt["same"] = False
            adapt["differences"].append(
                f"the adaptation used the dependency window {trained_window} (None: whole "
                f"trajectories), the certificate the window {window}"
            )
    else:
        kl_weight = algo.x_star_s / setup.adapt_pbomac.lambda_ratio
        adapt = {
            "objective": "td3bc",
            "same": False,
            "differences": [
                f"adaptation minimises the TD3+BC losses + {kl_weight:g} KL(Q||P) / m (m = "
                f"transitions of the adaptation split) for actor and critic; the certificate is "
                f"kl^-1(e_hat, (KL + const) / m_eff) for the actor's certified loss "
                f"(adapt_objective 'bound' makes them the same)"
            ],
        }
    return {"meta_training": meta, "adaptation": adapt}


def heldout_difference(cfg) -> list[str]:
    """What the bound adaptation does not see of ``certify_on = "adapt+heldout"``."""
    if cfg.certificate.certify_on != "adapt+heldout":
        return []
    return [
        "the certificate also counts the held-out trajectories (certify_on adapt+heldout), which the "
        "adaptation does not read; the objective uses their m_eff_i and const_i"
    ]


def certify_run(
    setup,
    state: td3bc.TD3State,
    adaptation,
    key,
    window: int | None | bool = False,
    delta: float | None = None,
    grid_size: int = 32,
    posterior: CertifiedPosterior | None = None,
) -> dict:
    """Every section of ``certificate.json`` for ``adaptation`` (an
    :class:`~pbomac.running.learners.Adaptation` of ``setup.test_tasks``, what ``learner.adapt``
    returns, or a ``MetaTest``, which carries the same fields: the adapted posteriors
    ``adapted`` and the adaptation arrays ``data``) of ``state``."""
    cfg = setup.cfg.certificate
    delta = cfg.cert_delta if delta is None else delta
    tasks = tuple(setup.test_tasks)
    k_paper, k_task = jax.random.split(key)
    split = delta_split(delta, len(tasks))
    if posterior is None:  # PBOMAC's weight posteriors, and Theorem 1 over them
        posterior = weight_posterior(setup, state, adaptation)
        paper = theorem1_section(
            setup, state, adaptation.adapted, adaptation.data, k_paper, window, split["paper"], grid_size
        )
    else:
        paper = None
    choices, cost = choices_cost(setup, tasks)
    per_task = per_task_section(setup, posterior, tasks, k_task, window, delta, adaptation.stats)["tasks"]
    saw = sorted(set(tasks) & set(setup.train_tasks))  # a prior split read is enough to void the task level
    transfer = transfer_section(
        per_task, len(tasks), split["transfer_task_level"], cost, split["transfer_heldout"], prior_saw=saw
    )
    held = [r for r in per_task if "heldout" in r]
    out = {
        "loss": (
            f"certified loss of the actor: clip((d - eps/2) / (eps/2), 0, 1), d = ||pi(s) - a||_inf / "
            f"max_action, eps = {cfg.cert_epsilon} (between 1{{d >= eps}} and 1{{d > eps/2}}); Gibbs "
            f"posterior over {posterior.over}"
        ),
        "posterior_over": posterior.over,
        "cert_samples": cfg.cert_samples,
        "meaning": MEANING,
        "epsilon": cfg.cert_epsilon,
        "per_task": per_task,
        "transfer": transfer,
        "heldout_below_bound": all(r["heldout"] <= r["value"] for r in held) if held else None,
        "paper": paper,
        "covers": {
            "per_task": f"the Gibbs policy of each adapted posterior Q_i: weights over {posterior.over} "
            "drawn from Q_i (the certified loss is the expectation over the draw at every state)",
            "transfer": "the same Gibbs policies, adapted from the prior on a new task of the distribution",
            **({"paper": "the critic posteriors (Theorem 1's loss), not a policy"} if paper is not None else {}),
        },
        "delta": split,
        "choices": choices,
        "splits": {
            "norm_fraction": cfg.norm_fraction,
            "heldout_fraction": cfg.heldout_fraction,
            "split_seed": cfg.split_seed,
            "certified_on": cfg.certify_on,
            "by": "trajectories, fixed before training",
        },
        "objective_vs_bound": objective_vs_bound(setup, per_task, window),
        "adapt_objective": setup.cfg.meta_test.adapt_objective,
    }
    if paper is None:
        del out["paper"]
    return out
