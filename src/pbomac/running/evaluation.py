"""Meta-test evaluations and the final summary: ``evaluate_state`` (training's evaluations and
the curve's points), the final episodes of the mean and Gibbs policies, the random and behaviour
baselines, the return certificates and ``summarize`` (``summary.json``: the shared blocks, then the
learner's own, :meth:`~pbomac.running.learners.Learner.summary_blocks`)."""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np
from tqdm.auto import tqdm

from pbomac.errors import PbomacError
from pbomac.running.certificate import return_section
from pbomac.running.config import TrainConfig
from pbomac.running.learners import Learner, seed_from_key
from pbomac.running.rollout import random_policy, rollout
from pbomac.running.streams import stream_key, stream_seed


class NonFiniteError(PbomacError):
    """Training or evaluation produced a NaN or an infinity."""


def say(log, message: str) -> None:
    """``log(message)`` without tearing an active progress bar."""
    with tqdm.external_write_mode():
        log(message)


def same_tasks(setup) -> bool:
    """Whether the run meta-tests on exactly its meta-training tasks (Fwd-Back's protocol)."""
    return list(setup.train_tasks) == list(setup.test_tasks)


def evaluate_state(learner: Learner, state, key, log=None) -> dict:
    """Meta-test rollouts on the test tasks and, if configured, on the training tasks, plus the
    algorithm's own per-task policies on the training tasks (where it has them); ``log`` gets a
    line before each part."""
    note = (lambda message: say(log, message)) if log else (lambda message: None)  # noqa: E731
    setup = learner.setup
    episodes = setup.cfg.meta_test.num_evals
    how = f"adapting ({setup.cfg.meta_test.adapt_data} data), then {episodes} episodes per task"
    k_test, k_train, k_post = jax.random.split(key, 3)
    note(f"  meta-testing the {len(setup.test_tasks)} test tasks: {how}")
    out: dict[str, Any] = {"meta_test": learner.meta_test(state, setup.test_tasks, k_test)}
    if setup.cfg.meta_test.eval_train_tasks:
        if same_tasks(setup):  # the same adaptation and rollouts again would only redraw them
            note("  the training tasks are the test tasks: their meta-test serves both")
            out["meta_train"] = out["meta_test"].rollouts
        else:
            note(f"  meta-testing the {len(setup.train_tasks)} training tasks: {how}")
            out["meta_train"] = learner.meta_test(state, setup.train_tasks, k_train).rollouts
        trained = learner.train_task_rollouts(state, episodes, seed_from_key(k_post))
        if trained is not None:
            out["train_posterior"] = trained
    return out


def _eval_key(cfg: TrainConfig, step: int):
    return stream_key(cfg.seed, "evaluation", step)


def _mean(x) -> float:
    return float(np.mean(x))


# the metrics columns _eval_values writes (retest keeps a trained run's other columns)
EVAL_COLUMNS = ("meta_test_return", "meta_test_success", "meta_train_return", "train_posterior_return")


def _eval_values(ev: dict) -> dict:
    values = {"meta_test_return": _mean(ev["meta_test"].returns)}
    if ev["meta_test"].rollouts.success is not None:
        values["meta_test_success"] = _mean(ev["meta_test"].rollouts.success)
    if "meta_train" in ev:
        values["meta_train_return"] = _mean(ev["meta_train"].returns)
    if "train_posterior" in ev:
        values["train_posterior_return"] = _mean(ev["train_posterior"].returns)
    return values


def protocol(setup) -> str:
    """How a run's meta-test tasks relate to its meta-training tasks (summary.json's ``protocol``)."""
    if setup.cfg.validation_tasks:
        return (
            f"validation: meta-test tasks {list(setup.test_tasks)} are the last {setup.cfg.validation_tasks} "
            f"training tasks, held out of meta-training; for choosing settings, not for reporting"
        )
    if setup.family.test_on_train:
        return "meta-test tasks = meta-train tasks (the paper's protocol for this benchmark)"
    return "meta-test tasks disjoint from meta-train tasks"


def _block(rollouts, tasks) -> dict:
    returns = rollouts.returns
    block = {
        "return_mean": _mean(returns),
        "return_std": float(np.std(returns)),
        "per_task": {str(k): float(r) for k, r in zip(tasks, returns.mean(axis=1), strict=True)},
        "tasks": list(tasks),
        "episodes_per_task": int(returns.shape[1]),
    }
    if rollouts.success is not None:
        block["success_rate"] = _mean(rollouts.success)
        block["per_task_success"] = {
            str(k): float(r) for k, r in zip(tasks, rollouts.success.mean(axis=1), strict=True)
        }
    return block


# constants folded into an evaluation (or certify) key: the final episodes of the mean policy, the
# Gibbs policy's weight draws and its episodes, each a stream of its own
FINAL_EPISODES_FOLD, GIBBS_FOLD = 0x66696E, 0x676962
MEAN_POLICY = "the mean policy of each adapted posterior (deterministic; the one meta_test reports)"
GIBBS_POLICY = "the Gibbs policy: each episode acts with its own draw from the task's adapted posterior"


def random_baseline(setup, tasks=None):
    """The uniform random policy's :class:`~pbomac.running.rollout.Rollouts` on ``tasks`` (default
    the test tasks): ``meta_test.random_episodes`` episodes each, from its own streams (the same
    episodes in ``summarize`` and ``pbomac certify``)."""
    cfg = setup.cfg
    return rollout(
        setup.family,
        setup.test_tasks if tasks is None else tasks,
        cfg.meta_test.random_episodes,
        random_policy(setup.act_dim, stream_seed(cfg.seed, "random_actions"), -setup.max_action, setup.max_action),
        seed=stream_seed(cfg.seed, "random_policy"),
    )


def behaviour_returns(setup, tasks=None) -> np.ndarray:
    """The behaviour data's mean trajectory return of each of ``tasks`` (default the test tasks)."""
    return np.array([setup.dataset.tasks[k].trajectory_returns().mean() for k in tasks or setup.test_tasks])


def mean_policy_rollouts(learner: Learner, state, adaptation, tasks, episodes: int, key):
    """``episodes`` episodes per task of ``adaptation``'s mean policy (``learner.policy``), env seed
    from ``key`` folded with :data:`FINAL_EPISODES_FOLD`."""
    seed = seed_from_key(jax.random.fold_in(key, FINAL_EPISODES_FOLD))
    return rollout(learner.setup.family, tasks, episodes, learner.policy(state, adaptation), seed=seed)


def gibbs_rollouts(learner: Learner, state, adaptation, tasks, episodes: int, key):
    """``episodes`` episodes per task of ``adaptation``'s Gibbs policy (``learner.gibbs_policy``: each
    episode acts with its own posterior draw), weights and env seed from ``key`` folded with
    :data:`GIBBS_FOLD`; ``None`` for a learner without a posterior."""
    gibbs_policy = getattr(learner, "gibbs_policy", None)
    if gibbs_policy is None:
        return None
    k_draw, k_env = jax.random.split(jax.random.fold_in(key, GIBBS_FOLD))
    policy = gibbs_policy(state, adaptation, episodes, k_draw)
    if policy is None:
        return None
    return rollout(learner.setup.family, tasks, episodes, policy, seed=seed_from_key(k_env))


def policy_returns(mean, gibbs) -> dict:
    """``{name: (returns, what the policy is)}`` of the policies rolled out, for :func:`return_section`."""
    out = {"mean_policy": (mean.returns, MEAN_POLICY)}
    if gibbs is not None:
        out["gibbs_policy"] = (gibbs.returns, GIBBS_POLICY)
    return out


def certify_returns(learner: Learner, state, adaptation, key, log=None) -> dict:
    """The return certificates of ``adaptation`` (of the test tasks) for ``pbomac certify``: the
    mean policy's and (where the learner has one) the Gibbs policy's ``meta_test.final_episodes``
    episodes per task, from ``key`` (:func:`mean_policy_rollouts`, :func:`gibbs_rollouts`), against
    the random baseline of :func:`random_baseline` and the behaviour data's returns."""
    setup = learner.setup
    tasks, episodes = tuple(setup.test_tasks), setup.cfg.meta_test.final_episodes
    if log:
        say(log, f"return certificates: {episodes} episodes of the adapted policies on each of the {len(tasks)} tasks")
    mean = mean_policy_rollouts(learner, state, adaptation, tasks, episodes, key)
    gibbs = gibbs_rollouts(learner, state, adaptation, tasks, episodes, key)
    rand = random_baseline(setup)
    return return_section(setup, policy_returns(mean, gibbs), rand.returns.mean(axis=1), behaviour_returns(setup))


def summarize(
    learner: Learner,
    state,
    throughput: dict,
    log=print,
    evaluation: dict | None = None,
) -> dict:
    """Final meta-test of ``state`` with every baseline and the return certificates, then the
    learner's own blocks (:meth:`~pbomac.running.learners.Learner.summary_blocks`: a certified
    learner's PAC-Bayes bounds and objective); ``log`` gets a line per phase, and a NaN or an
    infinity in it raises :class:`NonFiniteError`. ``evaluation`` is training's last :func:`evaluate_state` of
    this very state (the curve's last point), reused so that the run is adapted once at its end;
    without it the state is evaluated here. The test tasks' final episodes
    (``meta_test.final_episodes``) are the evaluation's own where its episode count agrees, else
    rolled out again from the same adaptation; a learner with a Gibbs policy rolls that out too."""
    setup = learner.setup
    cfg = setup.cfg
    step = int(state.step)
    _, k_bound = jax.random.split(stream_key(cfg.seed, "certificate", step))
    key = _eval_key(cfg, step)  # the key of training's evaluation at this step: the same adaptation
    if evaluation is None:
        say(log, f"final evaluation at step {step}")
        ev = evaluate_state(learner, state, key, log=log)
    else:
        say(log, f"final evaluation at step {step}: the last training evaluation's adaptation")
        ev = evaluation
    test = ev["meta_test"]
    tasks = tuple(setup.test_tasks)
    final = cfg.meta_test.final_episodes
    if test.returns.shape[1] != final:
        say(log, f"  the adapted mean policy: {final} final episodes on each of the {len(tasks)} test tasks")
        test = test._replace(rollouts=mean_policy_rollouts(learner, state, test.adaptation, tasks, final, key))
    gibbs = gibbs_rollouts(learner, state, test.adaptation, tasks, final, key)
    if gibbs is not None:
        say(log, f"  the Gibbs policy (a posterior draw per episode): {final} episodes on each test task")
    say(log, f"  random policy: {cfg.meta_test.random_episodes} episodes on each of the {len(tasks)} test tasks")
    rand = random_baseline(setup)
    behaviour = behaviour_returns(setup)
    summary: dict[str, Any] = {
        "env": cfg.env,
        "seed": cfg.seed,
        "steps": int(state.step),
        "algo": cfg.algo,
        "data": cfg.data,
        "protocol": protocol(setup),
        "meta_test": {
            **_block(test.rollouts, setup.test_tasks),
            "adapt": cfg.meta_test.adapt_data,
            "adapt_steps": cfg.meta_test.adapt_steps,
            "adapt_trajectories": cfg.meta_test.adapt_trajectories,
            "role": "validation" if cfg.validation_tasks else "test",
            "policy": MEAN_POLICY,
        },
    }
    if gibbs is not None:
        summary["meta_test"]["gibbs"] = {**_block(gibbs, setup.test_tasks), "policy": GIBBS_POLICY}
    if "meta_train" in ev:
        # the training tasks' rollouts are the evaluation's (its num_evals episodes), unless they are the test tasks
        summary["meta_train"] = _block(test.rollouts if same_tasks(setup) else ev["meta_train"], setup.train_tasks)
        if same_tasks(setup):
            summary["meta_train"]["note"] = "the training tasks are the test tasks: the meta-test's rollouts"
        if "train_posterior" in ev:
            summary["meta_train"]["posterior_return_mean"] = _mean(ev["train_posterior"].returns)
        summary["generalisation_gap"] = summary["meta_train"]["return_mean"] - summary["meta_test"]["return_mean"]
    summary["behaviour"] = {
        "return_mean": float(behaviour.mean()),
        "return_std": float(behaviour.std()),
        "tasks": list(setup.test_tasks),
        "source": setup.dataset.behaviour,
    }
    rates = setup.dataset.extra.get("success_rate")
    if isinstance(rates, dict) and all(str(k) in rates for k in setup.test_tasks):  # the test tasks' data
        summary["behaviour"]["success_rate"] = _mean([rates[str(k)] for k in setup.test_tasks])
    summary["random"] = _block(rand, setup.test_tasks)
    returns = return_section(setup, policy_returns(test.rollouts, gibbs), rand.returns.mean(axis=1), behaviour)
    # the learner's own blocks: a certified learner's bound and objective, else the return certificates alone
    summary.update(learner.summary_blocks(state, test.adaptation, k_bound, returns, lambda m: say(log, m)))
    summary["throughput"] = throughput
    check_summary(summary)
    return summary


def check_summary(summary: dict) -> None:
    """Raise :class:`NonFiniteError` if a value of ``summary`` (but its throughput) is not finite."""
    bad = first_non_finite({k: v for k, v in summary.items() if k != "throughput"})
    if bad:
        raise NonFiniteError(
            f"the evaluation at step {summary.get('steps')} gave {bad[0]} = {bad[1]}; no summary or certificate written"
        )


def first_non_finite(tree, path: str = "") -> tuple[str, float] | None:
    """``(dotted path, value)`` of the first NaN or infinity in nested dicts and lists, or ``None``."""
    items = tree.items() if isinstance(tree, dict) else enumerate(tree) if isinstance(tree, (list, tuple)) else ()
    for k, v in items:
        where = f"{path}.{k}" if path else str(k)
        if isinstance(v, (dict, list, tuple)):
            found = first_non_finite(v, where)
            if found:
                return found
        elif isinstance(v, (float, np.floating)) and not math.isfinite(v):
            return where, float(v)
    return None


def final_scalars(summary: dict) -> dict:
    """The final evaluation's headline numbers (TensorBoard tags ``final/...``)."""
    test, bound = summary["meta_test"], summary.get("bound") or {}
    per_task = [r["value"] for r in bound.get("per_task", []) if "value" in r]
    values = {
        "final/meta_test_return": test.get("return_mean"),
        "final/meta_test_return_gibbs": test.get("gibbs", {}).get("return_mean"),
        "final/per_task_certificate_max": max(per_task) if per_task else None,
        "final/transfer_certificate": bound.get("transfer", {}).get("value"),
    }
    return {k: v for k, v in values.items() if v is not None}
