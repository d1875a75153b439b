"""Meta-training, meta-testing and the run directory.

A run directory holds ``config.json`` (the resolved config), ``metrics.csv`` (losses, every
complexity term and evaluation returns over steps), ``checkpoint.npz`` (what ``evaluate``
reloads and a killed run resumes from), ``curve.png`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from pbomac.algos import pbomac as pb
from pbomac.data import load_any
from pbomac.data.dataset import MultiTaskDataset
from pbomac.envs import get_family
from pbomac.envs.family import TaskFamily
from pbomac.errors import RunDirError
from pbomac.io import write_json, write_text
from pbomac.running.certificate import certificate, sample_x_star
from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.running.config import TrainConfig, config_from_json, to_dict
from pbomac.running.rollout import random_policy, rollout

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE = "config.json", "metrics.csv", "checkpoint.npz"
SUMMARY_FILE, CURVE_FILE = "summary.json", "curve.png"
EVAL_COLUMNS = ("meta_test_return", "meta_train_return", "train_posterior_return")


@dataclass
class Setup:
    """A benchmark, its data and the device arrays training and meta-testing need."""

    cfg: TrainConfig
    family: TaskFamily
    dataset: MultiTaskDataset

    @classmethod
    def build(cls, cfg: TrainConfig, dataset: MultiTaskDataset | None = None) -> "Setup":
        family = get_family(cfg.env, **cfg.env_options)
        if dataset is None:
            if not cfg.data:
                raise RunDirError("no dataset given: pass --data DIR (pbomac collect writes one)")
            obs_dim, act_dim, _ = family.spaces()
            dataset = load_any(cfg.data, family, obs_dim, act_dim)
        return cls(cfg, family, dataset)

    @cached_property
    def spaces(self) -> tuple[int, int, float]:
        return self.family.spaces()

    @property
    def obs_dim(self) -> int:
        return self.spaces[0]

    @property
    def act_dim(self) -> int:
        return self.spaces[1]

    @property
    def max_action(self) -> float:
        return self.spaces[2]

    def stats(self, tasks) -> pb.ObsStats:
        return pb.obs_stats(self.dataset, tasks)

    def arrays(self, tasks, stats: pb.ObsStats, dataset: MultiTaskDataset | None = None) -> pb.TaskArrays:
        """Device arrays of ``tasks`` (of ``dataset``, default the setup's), with the DGOD
        sub-datasets when the sampler is ``"dgod"``."""
        cfg = self.cfg.pbomac
        dgod_k = pb.dgod_window(cfg) if cfg.sampler == "dgod" else False
        return pb.task_arrays(dataset or self.dataset, tasks, stats, cfg.terminal_at_timeout, dgod_k)

    @cached_property
    def algo(self) -> pb.PBOMACConfig:
        """The algorithm's config as trained: with the DGOD sampler, ``X*(S)`` of the objective is
        the training data's fractional chromatic number under the window model."""
        cfg = self.cfg.pbomac
        if cfg.sampler != "dgod":
            return cfg
        x_star = sample_x_star(self.dataset, self.family.train_tasks, pb.dgod_window(cfg))["x_star"]
        return replace(cfg, x_star_s=x_star)

    def m(self, tasks) -> int:
        """Samples per task in the bound: ``m = min_i m_i``."""
        return min(len(self.dataset.tasks[k]) for k in tasks)

    @cached_property
    def train(self):
        tasks = self.family.train_tasks
        stats = self.stats(tasks)
        return tasks, stats, self.arrays(tasks, stats)

    @cached_property
    def prior_stats(self) -> pb.ObsStats:
        """Normalisation for tasks without offline data (online adaptation): the training tasks' average."""
        stats = self.train[1]
        return pb.ObsStats(stats.mean.mean(0, keepdims=True), stats.std.mean(0, keepdims=True))


def _adapt_fn(setup: Setup, n_new: int, m_new: int):
    cache = setup.__dict__.setdefault("_adapt_cache", {})
    if (n_new, m_new) not in cache:
        cache[(n_new, m_new)] = pb.make_adapt_fn(setup.algo, n_new, m_new, setup.max_action)
    return cache[(n_new, m_new)]


def meta_test(setup: Setup, state: pb.AgentState, tasks, key, adapt: str | None = None,
              num_evals: int | None = None) -> tuple[np.ndarray, pb.AgentState, pb.ObsStats, pb.TaskArrays]:
    """Algorithm 2 on ``tasks``: posteriors start at the prior, adapt on the task's offline data
    (or on ``snap_init_steps`` online steps of the prior's mean policy), then the posterior mean
    policy is rolled out for ``num_evals`` episodes. Returns returns ``(len(tasks), num_evals)``,
    the adapted state, and the normalisation and data used."""
    cfg = setup.cfg.pbomac
    adapt = adapt or setup.cfg.adapt
    num_evals = num_evals or cfg.num_evals
    tasks = tuple(tasks)
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    if adapt == "online":
        stats = pb.ObsStats(jnp.repeat(setup.prior_stats.mean, len(tasks), 0),
                            jnp.repeat(setup.prior_stats.std, len(tasks), 0))
        prior_policy = pb.make_mean_policy(pb.stack_tasks(state.actor_prior.mean, len(tasks)), stats, setup.max_action)
        episodes = max(1, math.ceil(cfg.snap_init_steps / setup.family.horizon))
        _, online = rollout(setup.family, tasks, episodes, prior_policy, seed=seed, record=True)
        data_ds = MultiTaskDataset(setup.family.id, dict(zip(tasks, online)))
        data = setup.arrays(tasks, stats, data_ds)
        m = min(len(t) for t in online)
    else:
        stats = setup.stats(tasks)
        data = setup.arrays(tasks, stats)
        m = setup.m(tasks)
    adapted = _adapt_fn(setup, len(tasks), m)(state, data, key)
    policy = pb.make_mean_policy(adapted.actor_post.mean, stats, setup.max_action)
    returns = rollout(setup.family, tasks, num_evals, policy, seed=seed + 1)
    return returns, adapted, stats, data


def posterior_returns(setup: Setup, state: pb.AgentState, num_evals: int, seed: int) -> np.ndarray:
    """Returns of the meta-trained posteriors themselves on their training tasks."""
    tasks, stats, _ = setup.train
    policy = pb.make_mean_policy(state.actor_post.mean, stats, setup.max_action)
    return rollout(setup.family, tasks, num_evals, policy, seed=seed)


def evaluate_state(setup: Setup, state: pb.AgentState, key, adapt: str | None = None,
                   num_evals: int | None = None) -> dict:
    """Meta-test returns on the test tasks and, if configured, on the training tasks."""
    k_test, k_train, k_post = jax.random.split(key, 3)
    out = {}
    returns, adapted, stats, data = meta_test(setup, state, setup.family.test_tasks, k_test, adapt, num_evals)
    out["meta_test"] = (returns, adapted, data)
    if setup.cfg.eval_train_tasks:
        out["meta_train"] = meta_test(setup, state, setup.family.train_tasks, k_train, adapt, num_evals)[0]
        out["train_posterior"] = posterior_returns(setup, state, num_evals or setup.cfg.pbomac.num_evals,
                                                   int(jax.random.randint(k_post, (), 0, 2**31 - 1)))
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
    values = {"meta_test_return": _mean(ev["meta_test"][0])}
    if "meta_train" in ev:
        values.update(meta_train_return=_mean(ev["meta_train"]), train_posterior_return=_mean(ev["train_posterior"]))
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
    tasks, train_stats, train_data = setup.train
    n, m = len(tasks), setup.m(tasks)
    template = pb.init_state(jax.random.PRNGKey(cfg.seed), cfg.pbomac, n, setup.obs_dim, setup.act_dim)
    state, metrics, start = template, MetricsLog(out / METRICS_FILE), 0
    if ckpt_path.exists():
        state, meta = load_checkpoint(ckpt_path, template)
        start = int(meta["step"])
        metrics = MetricsLog.load(out / METRICS_FILE, start)
        log(f"resuming {out} from step {start}")
    write_json(out / CONFIG_FILE, resolved)
    train_fn = pb.make_train_fn(setup.algo, n, m, setup.max_action, cfg.steps_per_call)
    timed_steps, timed_seconds, first_call = 0, 0.0, True
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress, unit="step", dynamic_ncols=True,
               desc=f"PBOMAC {cfg.env}")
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


def summarize(setup: Setup, state: pb.AgentState, throughput: dict, adapt: str | None = None,
              num_evals: int | None = None) -> dict:
    """Final meta-test of ``state`` with every baseline and the bound."""
    cfg = setup.cfg
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 2), int(state.step))
    k_eval, k_bound = jax.random.split(key)
    ev = evaluate_state(setup, state, k_eval, adapt, num_evals)
    test_returns, adapted, test_data = ev["meta_test"]
    fam = setup.family
    rand = rollout(fam, fam.test_tasks, cfg.random_episodes, random_policy(setup.act_dim, cfg.seed,
                   -setup.max_action, setup.max_action), seed=cfg.seed + 3)
    behaviour = np.array([setup.dataset.tasks[k].trajectory_returns().mean() for k in fam.test_tasks])

    def block(returns, tasks):
        return {"return_mean": _mean(returns), "return_std": float(np.std(returns)),
                "per_task": {str(k): float(r) for k, r in zip(tasks, returns.mean(axis=1))},
                "tasks": list(tasks), "episodes_per_task": int(returns.shape[1])}

    summary = {
        "env": cfg.env, "seed": cfg.seed, "steps": int(state.step), "algo": "pbomac",
        "data": cfg.data,
        "protocol": ("meta-test tasks = meta-train tasks (the paper's protocol for this benchmark)"
                     if fam.test_on_train else "meta-test tasks disjoint from meta-train tasks"),
        "meta_test": {**block(test_returns, fam.test_tasks), "adapt": adapt or cfg.adapt,
                      "adapt_steps": cfg.pbomac.snap_iter_nums},
    }
    if "meta_train" in ev:
        summary["meta_train"] = {**block(ev["meta_train"], fam.train_tasks),
                                 "posterior_return_mean": _mean(ev["train_posterior"])}
        summary["generalisation_gap"] = summary["meta_train"]["return_mean"] - summary["meta_test"]["return_mean"]
    summary["behaviour"] = {"return_mean": float(behaviour.mean()), "return_std": float(behaviour.std()),
                            "tasks": list(fam.test_tasks), "source": setup.dataset.behaviour}
    summary["random"] = block(rand, fam.test_tasks)
    summary["bound"] = certificate(setup, state, adapted, test_data, k_bound)
    summary["objective"] = {"sampler": setup.algo.sampler, "x_star_s": setup.algo.x_star_s,
                            "x_star_d": setup.algo.x_star_d}
    summary["throughput"] = throughput
    return summary


def finish_run(out: Path, summary: dict, metrics: MetricsLog) -> None:
    write_json(out / SUMMARY_FILE, summary)
    from pbomac.running.plot import plot_curve

    plot_curve(metrics.rows, summary, out / CURVE_FILE)


def load_run(run: str | Path, data: str | None = None,
             adapt_steps: int | None = None) -> tuple[Setup, pb.AgentState, dict]:
    """Rebuild a run's setup and its checkpointed state from the run directory alone
    (``data``: the dataset's new path; ``adapt_steps``: another meta-test adaptation budget)."""
    run = Path(run)
    if not (run / CHECKPOINT_FILE).exists():
        raise RunDirError(f"{run}: not a run directory (no {CHECKPOINT_FILE})")
    meta = read_checkpoint_metadata(run / CHECKPOINT_FILE)
    cfg = config_from_json(meta["config"])
    if data:
        cfg = replace(cfg, data=data)
    if adapt_steps is not None:
        cfg = replace(cfg, pbomac=replace(cfg.pbomac, snap_iter_nums=adapt_steps))
    setup = Setup.build(cfg)
    tasks = setup.family.train_tasks
    template = pb.init_state(jax.random.PRNGKey(cfg.seed), cfg.pbomac, len(tasks), setup.obs_dim, setup.act_dim)
    state, meta = load_checkpoint(run / CHECKPOINT_FILE, template)
    return setup, state, meta


def evaluate_run(run: str | Path, adapt: str | None = None, num_evals: int | None = None,
                 data: str | None = None, adapt_steps: int | None = None) -> dict:
    """Reload a run's checkpoint, meta-test it again and rewrite ``summary.json``."""
    run = Path(run)
    setup, state, _ = load_run(run, data, adapt_steps)
    previous = {}
    if (run / SUMMARY_FILE).exists():
        previous = json.loads((run / SUMMARY_FILE).read_text())
    summary = summarize(setup, state, previous.get("throughput", {}), adapt, num_evals)
    metrics = MetricsLog.load(run / METRICS_FILE, int(state.step))
    finish_run(run, summary, metrics)
    return summary
