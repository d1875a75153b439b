"""The certificate's statements about returns and about a new task: transfer (B), the task level
in kl form over the meta-test tasks from their per-task bounds (:func:`transfer_section`) or their
held-out losses (:func:`heldout_transfer`), and the return certificates (C) of the policies rolled
out (:func:`return_section`; docs/certificates.md).
"""

from __future__ import annotations

import math

import numpy as np

from pbomac.bounds.kl import kl_inverse
from pbomac.bounds.returns import chernoff_kl_upper, return_certificate
from pbomac.running.certificate_constants import choices_cost, delta_split


def transfer_section(
    per_task: list[dict],
    n_tasks: int,
    delta_task_level: float,
    hyper_kl: float,
    delta_heldout: float | None = None,
    prior_saw=(),
) -> dict:
    """Certificate (B): ``er <= kl^-1(mean_i u_i, (ln K + ln(1/delta_t)) / n)`` over ``n`` tasks the
    prior never saw, ``u_i`` their per-task certificates (all holding at once) and ``ln K =
    hyper_kl`` the cost of choosing the prior among ``K`` candidates: the hyper-posterior is the
    point mass on the prior, so the task level is the one-sided Chernoff bound in kl form for ``n``
    i.i.d. losses in [0, 1] (Hoeffding 1963), with a union bound over the candidates.

    With ``delta_heldout`` and every row's held-out loss, also ``heldout_bound``: ``er <=
    kl^-1(mean_i heldout_i, (ln K + ln(1/delta_h)) / n)`` (:func:`heldout_transfer`). Both are
    ``valid: false`` when meta-training read any data of the tasks (``prior_saw``, even a prior
    split only: the per-task bounds may then hold, but the tasks are not independent of the prior)."""
    n = n_tasks
    mean_u = float(np.mean([r["value"] for r in per_task]))
    c = (hyper_kl + math.log(1 / delta_task_level)) / n
    saw = prior_saw_reason(prior_saw)
    reasons = list(dict.fromkeys([*([saw] if saw else []), *(r["why_not_valid"] for r in per_task if not r["valid"])]))
    out = {
        "value": kl_inverse(mean_u, c),
        "per_task_mean": mean_u,
        "empirical": float(np.mean([r["empirical"] for r in per_task])),
        "n_tasks": n,
        "kl": hyper_kl,
        "floor": kl_inverse(0.0, c),
        "delta": delta_task_level,
        "valid": not reasons,
        "hyper_prior": "point mass on the meta-learned prior, fixed before these tasks were seen "
        "(KL = the choices' ln(candidates) only)",
        "form": "kl^-1(mean per-task bound, (ln K + ln(1/delta)) / n_tasks): Chernoff in kl form over the tasks",
    }
    if reasons:
        out["why_not_valid"] = "; ".join(reasons)
    if all("heldout" in r for r in per_task):
        out["heldout"] = float(np.mean([r["heldout"] for r in per_task]))
        if delta_heldout is not None:
            out["heldout_bound"] = heldout_transfer(per_task, n, delta_heldout, hyper_kl, prior_saw)
    return out


def prior_saw_reason(prior_saw) -> str | None:
    """Why a task-level (transfer) statement over tasks ``prior_saw`` (those of the certified tasks
    meta-training read, any split) is not valid, or ``None``."""
    if not len(prior_saw):
        return None
    return (
        f"the prior was meta-trained on data of the test tasks {sorted(int(t) for t in prior_saw)}: "
        "they are not independent of it, as a transfer bound needs"
    )


def heldout_transfer(per_task: list[dict], n_tasks: int, delta: float, hyper_kl: float, prior_saw=()) -> dict:
    """The transfer risk bounded from the held-out losses directly: each row's ``heldout`` (the
    Gibbs loss of ``Q_i`` on trajectories of task ``i`` that neither the prior nor ``Q_i`` saw) is,
    given ``Q_i``, an unbiased estimate of ``e_i(Q_i)`` in [0, 1], and the tasks are i.i.d., so the
    ``heldout_i`` are i.i.d. with mean ``er``: ``er <= kl^-1(mean_i heldout_i, (ln K + ln(1/delta))
    / n)`` (Chernoff in kl form). It reads no dependency model within trajectories (an expectation
    needs none), so a window assumption leaves it valid."""
    values = [r["heldout"] for r in per_task]
    c = (hyper_kl + math.log(1 / delta)) / n_tasks
    # valid unless a row fails for a reason other than the window assumption
    saw = prior_saw_reason(prior_saw)
    reasons = list(
        dict.fromkeys(
            [
                *([saw] if saw else []),
                *(
                    r["why_not_valid"].removesuffix("; " + r.get("assumption", ""))
                    for r in per_task
                    if not (r["valid"] or r.get("valid_under_assumption"))
                ),
            ]
        )
    )
    out = {
        "value": chernoff_kl_upper(values, delta, hyper_kl),
        "heldout_mean": float(np.mean(values)),
        "n_tasks": n_tasks,
        "kl": hyper_kl,
        "floor": kl_inverse(0.0, c),
        "delta": delta,
        "valid": not reasons,
        "form": "kl^-1(mean held-out Gibbs loss, (ln K + ln(1/delta)) / n_tasks): Chernoff in kl form over the tasks",
    }
    if reasons:
        out["why_not_valid"] = "; ".join(reasons)
    return out


RETURN_MEANING = (
    "lower: with probability at least 1 - delta, the policy's expected normalised return "
    "clip((R - R_random) / (R_data - R_random), 0, 1) on the task (transfer: on a new task of the "
    "distribution, after adaptation) is at least lower; so is the probability that an episode's "
    "return exceeds R_random"
)


def return_section(setup, policies: dict, r_random, r_data, delta: float | None = None) -> dict:
    """Certificate (C), the return certificates of the policies rolled out on ``setup.test_tasks``:
    ``policies`` maps a name (``"mean_policy"``, ``"gibbs_policy"``) to ``(returns, covers)``, the
    returns of shape ``(n_tasks, N)`` and what the policy is; ``r_random`` / ``r_data`` are the
    random policy's and the behaviour data's mean return of each task, fixed before the episodes
    (:func:`pbomac.bounds.returns.return_certificate`). The ``return_per_task`` and
    ``return_transfer`` shares of ``delta`` are divided equally over the policies; the transfer
    statement pays the choices' ``ln K`` and holds only for tasks the prior never saw."""
    cfg = setup.cfg.certificate
    tasks = tuple(setup.test_tasks)
    split = delta_split(cfg.cert_delta if delta is None else delta, len(tasks))
    _, cost = choices_cost(setup, tasks)
    k = len(policies)
    d_task, d_transfer = split["return_per_task"] / k, split["return_transfer"] / k
    seen = sorted(set(tasks) & set(setup.train_tasks))
    out = {
        "meaning": RETURN_MEANING,
        "policies": list(policies),
        "r_random": {str(t): float(r) for t, r in zip(tasks, r_random, strict=True)},
        "r_data": {str(t): float(r) for t, r in zip(tasks, r_data, strict=True)},
        "baselines": "R_random: the uniform random policy's mean return over its own episodes (random_episodes); "
        "R_data: the behaviour data's mean trajectory return; neither reads the evaluation episodes",
        "delta": {"per_task": d_task, "transfer": d_transfer, "policies": k},
    }
    for name, (returns, covers) in policies.items():
        section = return_certificate(returns, tasks, r_random, r_data, d_task, d_transfer, cost)
        section["covers"] = covers
        section["transfer"]["valid"] = not seen
        if seen:
            section["transfer"]["why_not_valid"] = prior_saw_reason(seen)
        out[name] = section
    return out
