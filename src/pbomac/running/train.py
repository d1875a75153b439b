"""Meta-training, meta-testing and the run directory.

A run directory holds ``config.json`` (the resolved config), ``metrics.csv`` (losses, every
complexity term and evaluation returns over steps), ``checkpoint.npz`` (what ``evaluate``
reloads and a killed run resumes from), ``curve.png`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.errors import RunDirError
from pbomac.io import write_json, write_text
from pbomac.running.config import TrainConfig, config_from_json, to_dict
from pbomac.running.learners import seed_from_key
from pbomac.running.rollout import random_policy, rollout
from pbomac.running.setup import Setup

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE = "config.json", "metrics.csv", "checkpoint.npz"
SUMMARY_FILE, CURVE_FILE = "summary.json", "curve.png"
EVAL_COLUMNS = ("meta_test_return", "meta_train_return", "train_posterior_return")


def evaluate_state(setup: Setup, state, key, adapt: str | None = None, num_evals: int | None = None) -> dict:
    """Meta-test rollouts on the test tasks and, if configured, on the training tasks, plus the
    algorithm's own per-task policies on the training tasks (where it has them)."""
    k_test, k_train, k_post = jax.random.split(key, 3)
    learner = setup.learner
    out = {"meta_test": learner.meta_test(state, setup.test_tasks, k_test, adapt, num_evals)}
    if setup.cfg.eval_train_tasks:
        out["meta_train"] = learner.meta_test(state, setup.train_tasks, k_train, adapt, num_evals).rollouts
        trained = learner.train_task_rollouts(state, num_evals or setup.cfg.pbomac.num_evals, seed_from_key(k_post))
        if trained is not None:
            out["train_posterior"] = trained
    return out


# --------------------------------------------------------------------------------------------
# metrics log


class MetricsLog:
    """Rows of metrics kept in memory and rewritten atomically to ``metrics.csv``."""

    def __init__(self, path: Path, rows: list[dict] | None = None):
        self.path = path
        self.rows = rows or []

    @classmethod
    def load(cls, path: Path, max_step: int) -> "MetricsLog":
        if not path.exists():
            return cls(path)
        with open(path, newline="") as fh:
            rows = [{k: (float(v) if v not in ("", None) else None) for k, v in row.items()}
                    for row in csv.DictReader(fh)]
        return cls(path, [r for r in rows if r["step"] is not None and r["step"] <= max_step])

    def append(self, row: dict) -> None:
        self.rows.append(row)

    def update_last(self, values: dict) -> None:
        self.rows[-1].update(values)

    def write(self) -> None:
        columns = ["step"]
        for row in self.rows:
            columns += [k for k in row if k not in columns]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=columns)
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in columns})
        write_text(self.path, buf.getvalue())


# --------------------------------------------------------------------------------------------
# training


def _resolved(cfg: TrainConfig) -> dict:
    d = to_dict(cfg)
    d["data"] = str(Path(cfg.data).resolve()) if cfg.data else ""
    return d


def _same_run(a: dict, b: dict) -> bool:
    strip = lambda d: {k: v for k, v in d.items() if k != "steps"}  # noqa: E731
    return strip(a) == strip(b)


def _eval_key(cfg: TrainConfig, step: int):
    return jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), step)


def _mean(x) -> float:
    return float(np.mean(x))


def _eval_values(ev: dict) -> dict:
    values = {"meta_test_return": _mean(ev["meta_test"].returns)}
    if ev["meta_test"].rollouts.success is not None:
        values["meta_test_success"] = _mean(ev["meta_test"].rollouts.success)
    if "meta_train" in ev:
        values["meta_train_return"] = _mean(ev["meta_train"].returns)
    if "train_posterior" in ev:
        values["train_posterior_return"] = _mean(ev["train_posterior"].returns)
    return values


def train(cfg: TrainConfig, out: str | Path, progress: bool = True, setup: Setup | None = None,
          log=print) -> dict:
    """Meta-train into run directory ``out`` (resuming from its checkpoint), meta-test, and
    write ``summary.json``; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    resolved = _resolved(cfg)
    ckpt_path = out / CHECKPOINT_FILE
    if (out / CONFIG_FILE).exists() and ckpt_path.exists():
        previous = json.loads((out / CONFIG_FILE).read_text())
        if not _same_run(previous, resolved):
            raise RunDirError(f"{out}: holds a run with a different config; choose another --out or remove it")
    setup = setup or Setup.build(cfg)
    _, _, train_data = setup.train
    template = setup.learner.init_state(jax.random.PRNGKey(cfg.seed))
    state, metrics, start = template, MetricsLog(out / METRICS_FILE), 0
    if ckpt_path.exists():
        state, meta = load_checkpoint(ckpt_path, template)
        start = int(meta["step"])
        metrics = MetricsLog.load(out / METRICS_FILE, start)
        log(f"resuming {out} from step {start}")
    write_json(out / CONFIG_FILE, resolved)
    train_fn = setup.learner.make_train_fn(cfg.steps_per_call)
    timed_steps, timed_seconds, first_call = 0, 0.0, True
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress, unit="step", dynamic_ncols=True,
               desc=f"{cfg.algo} {cfg.env}")
    step = start
    if start == 0 and cfg.steps > 0 and not metrics.rows:  # the curve starts at the untrained prior
        metrics.append({"step": 0, **_eval_values(evaluate_state(setup, state, _eval_key(cfg, 0)))})
    while step < cfg.steps:
        t0 = time.perf_counter()
        state, call_metrics = train_fn(state, train_data)
        jax.block_until_ready(state)
        dt = time.perf_counter() - t0
        if not first_call:
            timed_steps, timed_seconds = timed_steps + cfg.steps_per_call, timed_seconds + dt
        first_call = False
        step = int(state.step)
        row = {"step": step, **{k: float(v) for k, v in call_metrics.items()},
               "steps_per_s": cfg.steps_per_call / dt}
        metrics.append(row)
        metrics.write()  # losses visible while training
        bar.update(cfg.steps_per_call)
        if step % cfg.eval_every == 0 or step >= cfg.steps:
            values = _eval_values(evaluate_state(setup, state, _eval_key(cfg, step)))
            metrics.update_last(values)
            bar.set_postfix({k.replace("_return", ""): f"{v:.2f}" for k, v in values.items()})
            metrics.write()
            save_checkpoint(ckpt_path, state, {"step": step, "config": resolved})
    bar.close()
    if step == start and not ckpt_path.exists():  # zero-step run: still leave a checkpoint
        save_checkpoint(ckpt_path, state, {"step": step, "config": resolved})
    metrics.write()
    throughput = {"steps_per_s": timed_steps / timed_seconds if timed_seconds else None,
                  "timed_steps": timed_steps, "device": jax.devices()[0].device_kind,
                  "note": "compiled meta-steps per second, first (compiling) call excluded"}
    summary = summarize(setup, state, throughput)
    finish_run(out, summary, metrics)
    return summary


def protocol(setup) -> str:
    """How a run's meta-test tasks relate to its meta-training tasks (summary.json's ``protocol``)."""
    if setup.cfg.validation_tasks:
        return (f"validation: meta-test tasks {list(setup.test_tasks)} are the last {setup.cfg.validation_tasks} "
                f"training tasks, held out of meta-training; for choosing settings, not for reporting")
    if setup.family.test_on_train:
        return "meta-test tasks = meta-train tasks (the paper's protocol for this benchmark)"
    return "meta-test tasks disjoint from meta-train tasks"


def _block(rollouts, tasks) -> dict:
    returns = rollouts.returns
    block = {"return_mean": _mean(returns), "return_std": float(np.std(returns)),
             "per_task": {str(k): float(r) for k, r in zip(tasks, returns.mean(axis=1))},
             "tasks": list(tasks), "episodes_per_task": int(returns.shape[1])}
    if rollouts.success is not None:
        block["success_rate"] = _mean(rollouts.success)
        block["per_task_success"] = {str(k): float(r) for k, r in zip(tasks, rollouts.success.mean(axis=1))}
    return block


def summarize(setup: Setup, state, throughput: dict, adapt: str | None = None,
              num_evals: int | None = None) -> dict:
    """Final meta-test of ``state`` with every baseline and, for PBOMAC, the bound."""
    cfg = setup.cfg
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 2), int(state.step))
    k_eval, k_bound = jax.random.split(key)
    ev = evaluate_state(setup, state, k_eval, adapt, num_evals)
    test = ev["meta_test"]
    fam = setup.family
    rand = rollout(fam, setup.test_tasks, cfg.random_episodes, random_policy(setup.act_dim, cfg.seed,
                   -setup.max_action, setup.max_action), seed=cfg.seed + 3)
    behaviour = np.array([setup.dataset.tasks[k].trajectory_returns().mean() for k in setup.test_tasks])
    summary = {
        "env": cfg.env, "seed": cfg.seed, "steps": int(state.step), "algo": cfg.algo,
        "data": cfg.data,
        "protocol": protocol(setup),
        "meta_test": {**_block(test.rollouts, setup.test_tasks), "adapt": adapt or cfg.adapt,
                      "adapt_steps": cfg.pbomac.snap_iter_nums,
                      "role": "validation" if cfg.validation_tasks else "test"},
    }
    if "meta_train" in ev:
        summary["meta_train"] = _block(ev["meta_train"], setup.train_tasks)
        if "train_posterior" in ev:
            summary["meta_train"]["posterior_return_mean"] = _mean(ev["train_posterior"].returns)
        summary["generalisation_gap"] = summary["meta_train"]["return_mean"] - summary["meta_test"]["return_mean"]
    summary["behaviour"] = {"return_mean": float(behaviour.mean()), "return_std": float(behaviour.std()),
                            "tasks": list(setup.test_tasks), "source": setup.dataset.behaviour}
    rates = setup.dataset.extra.get("success_rate")
    if isinstance(rates, dict) and all(str(k) in rates for k in setup.test_tasks):  # the test tasks' data
        summary["behaviour"]["success_rate"] = _mean([rates[str(k)] for k in setup.test_tasks])
    summary["random"] = _block(rand, setup.test_tasks)
    if hasattr(setup.learner, "certificate"):
        summary["bound"] = setup.learner.certificate(state, test, k_bound)
        summary["objective"] = {"sampler": setup.algo.sampler, "x_star_s": setup.algo.x_star_s,
                                "x_star_d": setup.algo.x_star_d, "lambda_ratio": setup.algo.lambda_ratio,
                                "task_complexity": setup.algo.task_complexity,
                                "meta_complexity": setup.algo.meta_complexity,
                                "adapt_objective": setup.algo.adapt_objective,
                                "vs_bound": summary["bound"]["objective_vs_bound"]}
    summary["throughput"] = throughput
    return summary


def finish_run(out: Path, summary: dict, metrics: MetricsLog) -> None:
    write_json(out / SUMMARY_FILE, summary)
    from pbomac.running.plot import plot_curve

    plot_curve(metrics.rows, summary, out / CURVE_FILE)


def load_run(run: str | Path, data: str | None = None, adapt_steps: int | None = None,
             test_tasks: str | None = None, adapt_objective: str | None = None,
             certificate: dict | None = None) -> tuple[Setup, object, dict]:
    """Rebuild a run's setup and its checkpointed state from the run directory alone
    (``data``: the dataset's new path, or with ``test_tasks`` the data holding those meta-test
    tasks; ``adapt_steps``: another meta-test adaptation budget)."""
    run = Path(run)
    if not (run / CHECKPOINT_FILE).exists():
        raise RunDirError(f"{run}: not a run directory (no {CHECKPOINT_FILE})")
    meta = read_checkpoint_metadata(run / CHECKPOINT_FILE)
    cfg = config_from_json(meta["config"])
    if test_tasks:
        cfg = replace(cfg, test_tasks=test_tasks, test_data=data or "")
    elif data:
        cfg = replace(cfg, data=data)
    if adapt_steps is not None:
        cfg = replace(cfg, pbomac=replace(cfg.pbomac, snap_iter_nums=adapt_steps))
    if adapt_objective is not None:
        cfg = replace(cfg, pbomac=replace(cfg.pbomac, adapt_objective=adapt_objective))
    if certificate:  # post-hoc certificate settings: epsilon, posterior draws, choices added after training
        extra = tuple(certificate.get("choices", ()))
        rest = {k: v for k, v in certificate.items() if k != "choices" and v is not None}
        cfg = replace(cfg, certificate=replace(cfg.certificate, **rest, choices=cfg.certificate.choices + extra))
    setup = Setup.build(cfg)
    state, meta = load_checkpoint(run / CHECKPOINT_FILE, setup.learner.init_state(jax.random.PRNGKey(cfg.seed)))
    return setup, state, meta


def evaluate_run(run: str | Path, adapt: str | None = None, num_evals: int | None = None,
                 data: str | None = None, adapt_steps: int | None = None, test_tasks: str | None = None,
                 adapt_objective: str | None = None, certificate: dict | None = None) -> dict:
    """Reload a run's checkpoint, meta-test (and certify) it again and rewrite ``summary.json``;
    with ``test_tasks`` (held in ``data``, or in the run's own data) the meta-test runs on those
    tasks instead, and with an ``adapt_objective`` other than the run's it adapts that way: both
    write ``RUN/<test-TASKS>[-]<adapt-OBJECTIVE>/summary.json`` and ``certificate.json`` instead."""
    run = Path(run)
    setup, state, _ = load_run(run, data, adapt_steps, test_tasks, adapt_objective, certificate)
    trained = config_from_json(read_checkpoint_metadata(run / CHECKPOINT_FILE)["config"])
    other = [f"test-{test_tasks.replace(',', '_')}"] if test_tasks else []
    if adapt_objective and adapt_objective != trained.pbomac.adapt_objective:
        other.append(f"adapt-{adapt_objective}")
    epsilon = (certificate or {}).get("cert_epsilon")
    if epsilon is not None and epsilon != trained.certificate.cert_epsilon:
        other.append(f"eps{epsilon:g}")
    previous = {}
    if (run / SUMMARY_FILE).exists():
        previous = json.loads((run / SUMMARY_FILE).read_text())
    summary = summarize(setup, state, previous.get("throughput", {}), adapt, num_evals)
    metrics = MetricsLog.load(run / METRICS_FILE, int(state.step))
    out = run
    if other:
        out = run / "-".join(other)
        out.mkdir(exist_ok=True)
        summary["test_data"] = setup.cfg.test_data or setup.cfg.data
        if "bound" in summary:
            write_json(out / "certificate.json", summary["bound"])
    finish_run(out, summary, metrics)
    summary["out"] = str(out)
    return summary
