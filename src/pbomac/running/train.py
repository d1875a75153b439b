"""Meta-training, meta-testing and the run directory.

A run directory holds ``config.json`` (the resolved config), ``metrics.csv`` (losses, every
complexity term and evaluation returns over steps), ``checkpoint.npz`` (what ``evaluate``
reloads and a killed run resumes from), ``curve.png`` and ``summary.json``; while a process
trains into it, also ``.lock`` (that process's PID and host).

Training calls end at multiples of ``steps_per_call`` and at ``steps`` (a second program is
compiled for a shorter call only where one is needed), so a run resumed from any checkpoint
retraces the uninterrupted run's calls; it evaluates and checkpoints at the first call boundary
at or after each multiple of ``eval_every``. A NaN or an infinity in a call's losses or in the
state stops training with :class:`NonFiniteError`, keeping the last good checkpoint.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.errors import ConfigError, PbomacError, RunDirError
from pbomac.io import read_json_object, write_json, write_text
from pbomac.running.certificate import return_section
from pbomac.running.config import TrainConfig, config_from_json, flat_fields, to_dict
from pbomac.running.learners import Learner, is_certified, make_learner, seed_from_key
from pbomac.running.memory import release_freed_memory, trim_after_compiles
from pbomac.running.rollout import random_policy, rollout
from pbomac.running.setup import Setup
from pbomac.running.streams import stream_key, stream_seed
from pbomac.sharding import device_count, split_for_network

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE = "config.json", "metrics.csv", "checkpoint.npz"
SUMMARY_FILE, CURVE_FILE, LOCK_FILE = "summary.json", "curve.png", ".lock"


class NonFiniteError(PbomacError):
    """Training or evaluation produced a NaN or an infinity."""


def say(log, message: str) -> None:
    """``log(message)`` without tearing an active progress bar."""
    with tqdm.external_write_mode():
        log(message)


def same_tasks(setup) -> bool:
    """Whether the run meta-tests on exactly its meta-training tasks (Fwd-Back's protocol)."""
    return list(setup.train_tasks) == list(setup.test_tasks)


def evaluate_state(
    learner: Learner, state, key, adapt: str | None = None, num_evals: int | None = None, log=None
) -> dict:
    """Meta-test rollouts on the test tasks and, if configured, on the training tasks, plus the
    algorithm's own per-task policies on the training tasks (where it has them); ``log`` gets a
    line before each part."""
    note = (lambda message: say(log, message)) if log else (lambda message: None)  # noqa: E731
    setup = learner.setup
    episodes = num_evals or setup.cfg.meta_test.num_evals
    how = f"adapting ({adapt or setup.cfg.meta_test.adapt_data} data), then {episodes} episodes per task"
    k_test, k_train, k_post = jax.random.split(key, 3)
    note(f"  meta-testing the {len(setup.test_tasks)} test tasks: {how}")
    out: dict[str, Any] = {"meta_test": learner.meta_test(state, setup.test_tasks, k_test, adapt, num_evals)}
    if setup.cfg.meta_test.eval_train_tasks:
        if same_tasks(setup):  # the same adaptation and rollouts again would only redraw them
            note("  the training tasks are the test tasks: their meta-test serves both")
            out["meta_train"] = out["meta_test"].rollouts
        else:
            note(f"  meta-testing the {len(setup.train_tasks)} training tasks: {how}")
            out["meta_train"] = learner.meta_test(state, setup.train_tasks, k_train, adapt, num_evals).rollouts
        trained = learner.train_task_rollouts(state, episodes, seed_from_key(k_post))
        if trained is not None:
            out["train_posterior"] = trained
    return out


# --------------------------------------------------------------------------------------------
# metrics log


TENSORBOARD_DIR = "tensorboard"  # the run directory's TensorBoard event files (--log tensorboard)


class TensorBoardSink:
    """Every value :class:`MetricsLog` writes, also as a TensorBoard scalar (tag = its
    ``metrics.csv`` column, step = the row's meta-step) in ``RUN/tensorboard/`` (tensorboardX, the
    ``tensorboard`` extra); each value once, also across a resume."""

    def __init__(self, folder: Path):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise PbomacError("--log tensorboard needs tensorboardX: pip install 'pbomac[tensorboard]'") from None
        self.writer = SummaryWriter(logdir=str(folder), flush_secs=10)

    def emit(self, step: int, values: dict) -> None:
        for tag, value in values.items():
            if value is not None and math.isfinite(float(value)):
                self.writer.add_scalar(tag, float(value), global_step=int(step))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class MetricsLog:
    """Rows of metrics kept in memory and rewritten atomically to ``metrics.csv`` (and, with a
    ``sink``, each new value also sent there: :class:`TensorBoardSink`)."""

    def __init__(self, path: Path, rows: list[dict] | None = None):
        self.path = path
        self.rows = rows or []
        self.sink: TensorBoardSink | None = None
        self._sent = [set(r) for r in self.rows]  # the values of rows read back were sent before

    @classmethod
    def load(cls, path: Path, max_step: int) -> "MetricsLog":
        if not path.exists():
            return cls(path)
        with open(path, newline="") as fh:
            rows: list[dict[str, Any]] = [
                {k: (float(v) if v not in ("", None) else None) for k, v in row.items()} for row in csv.DictReader(fh)
            ]
        rows = [{**r, "step": int(r["step"])} for r in rows if r.get("step") is not None]
        return cls(path, [r for r in rows if r["step"] <= max_step])

    def append(self, row: dict) -> None:
        self.rows.append(row)

    def update_last(self, values: dict) -> None:
        self.rows[-1].update(values)

    def write(self) -> None:
        if self.sink is not None:
            self._sent += [set() for _ in range(len(self.rows) - len(self._sent))]
            for row, sent in zip(self.rows, self._sent, strict=True):
                new = {k: v for k, v in row.items() if k != "step" and k not in sent}
                if new:
                    self.sink.emit(row["step"], new)
                    sent.update(new)
        columns = ["step"]
        for row in self.rows:
            columns += [k for k in row if k not in columns]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=columns)
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in columns})
        write_text(self.path, buf.getvalue())


def check_run_files(run: Path) -> None:
    """One-line errors for a run directory's ``config.json``, ``summary.json`` and ``metrics.csv``
    when present but unreadable (training reads them on resume, evaluation reads the last two)."""
    for name in (CONFIG_FILE, SUMMARY_FILE):
        if (run / name).exists():
            read_json_object(run / name, "run file", RunDirError)
    metrics = run / METRICS_FILE
    if metrics.exists():
        try:
            with open(metrics, newline="") as fh:
                for row in csv.DictReader(fh):
                    for value in row.values():
                        if value not in ("", None):
                            float(value)
                    if row.get("step") not in ("", None):
                        int(float(row["step"]))
        except (ValueError, TypeError, OverflowError, csv.Error, UnicodeDecodeError) as exc:
            raise RunDirError(
                f"{metrics}: unreadable metrics ({type(exc).__name__}: {exc}); delete or "
                f"repair it (it only holds the training curve)"
            ) from None


# --------------------------------------------------------------------------------------------
# training


def _resolved(cfg: TrainConfig) -> dict:
    from pbomac.data import resolve_data_ref

    d = to_dict(cfg)
    d["data"] = resolve_data_ref(cfg.data) if cfg.data else ""  # minari:NAME stays as it is
    return d


def config_differences(old: dict, new: dict) -> list[str]:
    """``"field: old -> new"`` for every (dotted) field but ``steps`` that differs."""
    a, b = flat_fields(old), flat_fields(new)
    missing = object()
    shown = lambda v: "(missing)" if v is missing else json.dumps(v)  # noqa: E731
    return [
        f"{k}: {shown(a.get(k, missing))} -> {shown(b.get(k, missing))}"
        for k in sorted(set(a) | set(b))
        if k != "steps" and a.get(k, missing) != b.get(k, missing)
    ]


def _check_resumable(out: Path, meta: dict, resolved: dict) -> int:
    """The checkpoint's step, if ``resolved`` may resume the run of checkpoint metadata ``meta``."""
    try:
        previous = to_dict(config_from_json(meta["config"]))  # a run of the earlier layout compares field by field
    except PbomacError:
        previous = meta["config"]
    diffs = config_differences(previous, resolved)
    if diffs:
        listed = "; ".join(diffs[:6]) + (f"; and {len(diffs) - 6} more" if len(diffs) > 6 else "")
        raise RunDirError(f"{out}: holds a run with a different config ({listed}); choose another --out or remove it")
    start = int(meta["step"])
    if resolved["steps"] < start:
        raise RunDirError(
            f"{out}: its checkpoint is at step {start}, beyond --steps {resolved['steps']}; "
            f"resume with --steps >= {start}, or choose another --out"
        )
    return start


def _live_owner(path: Path) -> str | None:
    """Who holds lock file ``path`` (``"PID 123"``), or ``None`` if its process is gone."""
    try:
        words = path.read_text().split()
        age = time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return None
    if not words or not words[0].isdigit():
        return "an unknown process" if age < 10 else None  # being written, or garbage left behind
    pid, host = int(words[0]), words[1] if len(words) > 1 else socket.gethostname()
    if host != socket.gethostname():
        return f"PID {pid} on host {host}"  # cannot check another host: assume it runs
    if pid == os.getpid():
        return None  # left by an earlier process with this PID
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # alive, another user's
    return f"PID {pid}"


@contextmanager
def run_lock(out: Path):
    """Hold ``out/.lock`` (created with ``O_EXCL``, holding this PID and host) while training into
    ``out``; a lock whose process is gone is taken over, a live one raises :class:`RunDirError`."""
    path = out / LOCK_FILE
    me = f"{os.getpid()} {socket.gethostname()}"
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _live_owner(path)
            if owner:
                raise RunDirError(
                    f"{out}: {owner} is training into it (lock {path}); wait for it, or remove "
                    f"the lock if that process is gone"
                ) from None
            path.unlink(missing_ok=True)  # stale
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(me + "\n")
        break
    else:
        raise RunDirError(f"{out}: could not take the lock {path}")
    try:
        yield
    finally:
        try:
            if path.read_text().strip() == me:
                path.unlink()
        except OSError:  # gone, or a folder made read-only: the error that ended the run is the one to show
            pass  # a lock left behind names this (then dead) process, and the next run takes it over


def remove_stale_temp_files(out: Path) -> list[str]:
    """Delete the temporary files (``.NAME.XXXX.tmp``, :func:`pbomac.io.atomic_path`) an interrupted
    write left in ``out``; returns their names."""
    stale = [p for p in out.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp") and p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return [p.name for p in stale]


def finiteness_check(template):
    """``check(state) -> path | None``: the path of the first floating leaf of ``state`` holding a
    NaN or an infinity (``template``'s structure), from one compiled reduction per call."""
    flat, _ = jax.tree_util.tree_flatten_with_path(template)
    keep = [i for i, (_, leaf) in enumerate(flat) if jnp.issubdtype(jnp.result_type(leaf), jnp.inexact)]
    names = [jax.tree_util.keystr(flat[i][0]).lstrip(".") for i in keep]
    flags = jax.jit(lambda leaves: jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))

    def check(state):
        leaves = jax.tree.leaves(state)
        bad = np.flatnonzero(~np.asarray(flags([leaves[i] for i in keep])))
        return names[bad[0]] if bad.size else None

    return check


def call_plan(start: int, steps: int, steps_per_call: int, eval_every: int) -> Iterator[tuple[int, bool]]:
    """``(end step, evaluate after it)`` of each training call from ``start`` to ``steps``, one at a
    time (a long run is never planned in memory): calls end at the multiples of ``steps_per_call``
    and at ``steps``; the first call ending at or after a multiple of ``eval_every``, and the last
    call, evaluate (and checkpoint)."""
    step = start
    while step < steps:
        end = min(step - step % steps_per_call + steps_per_call, steps)
        yield end, end // eval_every > step // eval_every or end == steps
        step = end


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


def train(
    cfg: TrainConfig,
    out: str | Path,
    progress: bool = True,
    setup: Setup | None = None,
    log=print,
    learner: Learner | None = None,
    tensorboard: bool = False,
) -> dict:
    """Meta-train into run directory ``out`` (resuming from its checkpoint), meta-test, and
    write ``summary.json``; returns the summary. ``log`` gets a line per phase (evaluations,
    compilation, the certificate), with or without the progress bar. ``setup`` (built from
    ``cfg`` when absent) is the run's data; ``learner`` (of ``setup``, or of ``learner.setup``
    when ``setup`` is absent; built when absent) trains on it: pass one to reuse its compiled
    functions across runs of one config. ``tensorboard``: also every metrics value as a
    TensorBoard scalar in ``out/tensorboard/`` (:class:`TensorBoardSink`)."""
    trim_after_compiles()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sink = TensorBoardSink(out / TENSORBOARD_DIR) if tensorboard else None
    try:
        with run_lock(out):
            removed = remove_stale_temp_files(out)
            if removed:
                log(f"removed stale temporary files from {out}: {', '.join(removed)}")
            return _train(cfg, out, progress, setup, learner, log, sink)
    finally:
        if sink is not None:
            sink.close()


def compile_ahead(fn, *args):
    """``fn`` compiled for ``args``'s shapes now (``jit(...).lower(...).compile()``), so that its
    first call is timed like any other; a function that is not a ``jax.jit`` is returned as is."""
    lower = getattr(fn, "lower", None)
    return lower(*args).compile() if lower is not None else fn


def _train(
    cfg: TrainConfig,
    out: Path,
    progress: bool,
    setup: Setup | None,
    learner: Learner | None,
    log,
    sink: TensorBoardSink | None = None,
) -> dict:
    started, started_at = time.perf_counter(), time.time()
    resolved = _resolved(cfg)
    ckpt_path = out / CHECKPOINT_FILE
    start = _check_resumable(out, read_checkpoint_metadata(ckpt_path), resolved) if ckpt_path.exists() else 0
    if setup is None and learner is not None:
        setup = learner.setup
    if setup is None:
        log(f"loading {cfg.env} data {cfg.data or '(default)'}")
        setup = Setup.build(cfg)
    if learner is None:
        learner = make_learner(setup)
    elif learner.setup is not setup:
        raise ValueError("train: the learner was built on another setup")
    train_data = setup.training_data.arrays
    template = learner.init_state(stream_key(cfg.seed, "init"))
    state, metrics = template, MetricsLog(out / METRICS_FILE)
    if ckpt_path.exists():
        state, _ = load_checkpoint(ckpt_path, template)
        metrics = MetricsLog.load(out / METRICS_FILE, start)
        log(f"resuming {out} from step {start}")
    metrics.sink = sink
    # the per-task arrays split over the devices (one CPU device per core), for networks where that pays
    state, train_data = split_for_network((state, train_data), len(setup.train_tasks), cfg.td3bc.hidden)
    write_json(out / CONFIG_FILE, resolved)
    check_finite = finiteness_check(template)
    del template  # the initial state: freed as soon as the first training call replaces it
    train_fns, saved = {}, start if ckpt_path.exists() else None
    timed_steps, timed_seconds, compile_seconds, first_step_s = 0, 0.0, 0.0, None
    last_eval = None  # (step, evaluate_state's result): the final one is the summary's too
    bar = tqdm(
        total=cfg.steps,
        initial=start,
        disable=not progress,
        unit="step",
        dynamic_ncols=True,
        desc=f"{cfg.algo} {cfg.env}",
    )
    step = start
    try:
        if start == 0 and cfg.steps > 0 and not metrics.rows:  # the curve starts at the untrained prior
            say(log, "step 0: evaluating the untrained prior")
            metrics.append({"step": 0, **_eval_values(evaluate_state(learner, state, _eval_key(cfg, 0), log=log))})
        for end, evaluate in call_plan(start, cfg.steps, cfg.steps_per_call, cfg.eval_every):
            n = end - step
            if n not in train_fns:
                say(log, f"step {step}: compiling the {n}-step training call")
                t0 = time.perf_counter()
                train_fns[n] = compile_ahead(learner.make_train_fn(n), state, train_data)
                compile_seconds += time.perf_counter() - t0
            if first_step_s is None:
                first_step_s = time.perf_counter() - started
            t0 = time.perf_counter()
            new_state, call_metrics = train_fns[n](state, train_data)
            jax.block_until_ready(new_state)
            dt = time.perf_counter() - t0
            values = {k: float(v) for k, v in call_metrics.items()}
            bad = next((k for k, v in values.items() if not math.isfinite(v)), None) or check_finite(new_state)
            if bad:
                kept = f"the checkpoint at step {saved} is kept" if saved is not None else "no checkpoint was saved"
                raise NonFiniteError(
                    f"training diverged in steps {step}-{step + n}: {bad} is not finite; this "
                    f"state was not saved ({kept}); try a smaller --lr or check the data's rewards"
                )
            state, step = new_state, end
            timed_steps, timed_seconds = timed_steps + n, timed_seconds + dt
            metrics.append({"step": step, **values, "steps_per_s": n / dt})
            metrics.write()  # losses visible while training
            bar.update(n)
            if evaluate:
                if step == cfg.steps:  # the last call (it always evaluates): free the executables before adapting
                    train_fns.clear()
                    release_freed_memory()
                say(log, f"step {step}: evaluating")
                last_eval = (step, evaluate_state(learner, state, _eval_key(cfg, step), log=log))
                evaluated = _eval_values(last_eval[1])
                metrics.update_last(evaluated)
                bar.set_postfix({k.replace("_return", ""): f"{v:.2f}" for k, v in evaluated.items()})
                metrics.write()
                save_checkpoint(ckpt_path, state, {"step": step, "config": resolved})
                saved = step
                say(log, f"step {step}: meta-test return {evaluated['meta_test_return']:.3f}; checkpoint saved")
    finally:
        bar.close()
    if saved is None:  # zero-step run: still leave a checkpoint
        save_checkpoint(ckpt_path, state, {"step": step, "config": resolved})
    metrics.write()
    throughput = {
        "steps_per_s": timed_steps / timed_seconds if timed_seconds else None,
        "timed_steps": timed_steps,
        "compile_s": compile_seconds,
        "first_step_s": first_step_s,
        "started_at_unix": started_at,
        "device": jax.devices()[0].device_kind,
        "devices": device_count(state),
        "note": "meta-steps per second of every training call (each call length compiled ahead of time, "
        "compile_s); first_step_s: from the start of train() (at started_at_unix) to the first training call",
    }
    final = last_eval[1] if last_eval and last_eval[0] == step else None
    summary = summarize(learner, state, throughput, log=log, evaluation=final)
    if sink is not None:
        sink.emit(step, final_scalars(summary))
    finish_run(out, summary, metrics)
    return summary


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
    adapt: str | None = None,
    num_evals: int | None = None,
    log=print,
    evaluation: dict | None = None,
) -> dict:
    """Final meta-test of ``state`` with every baseline, the return certificates and, for a
    certified learner, the PAC-Bayes bounds (``log`` gets a line per phase); a NaN or an infinity in
    it raises :class:`NonFiniteError`. ``evaluation`` is training's last :func:`evaluate_state` of
    this very state (the curve's last point), reused so that the run is adapted once at its end;
    without it the state is evaluated here. The test tasks' final episodes (``num_evals``, default
    ``meta_test.final_episodes``) are the evaluation's own where its episode count agrees, else
    rolled out again from the same adaptation; a learner with a Gibbs policy rolls that out too."""
    setup = learner.setup
    cfg = setup.cfg
    step = int(state.step)
    _, k_bound = jax.random.split(stream_key(cfg.seed, "certificate", step))
    key = _eval_key(cfg, step)  # the key of training's evaluation at this step: the same adaptation
    if evaluation is None:
        say(log, f"final evaluation at step {step}")
        ev = evaluate_state(learner, state, key, adapt, num_evals, log=log)
    else:
        say(log, f"final evaluation at step {step}: the last training evaluation's adaptation")
        ev = evaluation
    test = ev["meta_test"]
    tasks = tuple(setup.test_tasks)
    final = num_evals or cfg.meta_test.final_episodes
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
            "adapt": adapt or cfg.meta_test.adapt_data,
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
    if is_certified(learner):
        say(
            log,
            f"  certificates: {len(setup.test_tasks)} per-task bounds and the transfer bound "
            f"({cfg.certificate.cert_samples} posterior draws per row), and the return certificates",
        )
        summary["bound"] = learner.certificate(state, test.adaptation, k_bound)
        summary["bound"]["return"] = returns
        summary["objective"] = {**learner.objective_summary(), "vs_bound": summary["bound"]["objective_vs_bound"]}
    else:
        summary["return_certificate"] = returns  # no PAC-Bayes bound: the return certificates alone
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


def finish_run(out: Path, summary: dict, metrics: MetricsLog) -> None:
    write_json(out / SUMMARY_FILE, summary)
    from pbomac.running.plot import plot_curve

    plot_curve(metrics.rows, summary, out / CURVE_FILE)


# settings that change a certificate when changed after training (pbomac certify / evaluate), each
# charged as a choice among 2 (the run's value and the new one): (section, field, other names a
# --choice may give it)
POST_HOC_SETTINGS = (
    ("meta_test", "adapt_objective", ()),
    ("meta_test", "adapt_steps", ()),
    ("meta_test", "adapt_lambda_ratio", ()),
    ("meta_test", "adapt_init", ()),
    ("meta_test", "adapt_data", ("adapt",)),
    ("meta_test", "adapt_trajectories", ()),
    ("meta_test", "final_episodes", ("num_evals", "episodes")),
    ("certificate", "cert_delta", ("delta",)),
    ("certificate", "cert_epsilon", ("epsilon", "eps")),
    ("certificate", "cert_samples", ()),
    ("certificate", "certify_on", ()),
    ("dataset", "dgod_window", ("window",)),
    ("latent", "z_adapt_lr", ()),
    ("latent", "z_adapt_init", ()),
    ("latent", "z_fit_steps", ()),
    ("latent", "z_adapt_bc", ()),
)
LATENT_ADAPTATION = ("z_adapt_lr", "z_adapt_init", "z_fit_steps", "z_adapt_bc")  # what meta-training never reads


def post_hoc_choices(trained: TrainConfig, cfg: TrainConfig, given=(), how: str = "after training") -> tuple[dict, ...]:
    """A choice among 2 candidates (``ln 2`` in every bound) for each of :data:`POST_HOC_SETTINGS`
    whose value in ``cfg`` differs from the run's config ``trained``, unless a choice of ``given``
    (names) already names it: a setting changed after the certified data were seen could be the
    better of the two, so both are paid for (a union bound)."""
    given = set(given)
    out = []
    for section, name, aliases in POST_HOC_SETTINGS:
        old, new = getattr(getattr(trained, section), name), getattr(getattr(cfg, section), name)
        if old == new or given & {name, *aliases}:
            continue
        out.append(
            {
                "name": name,
                "candidates": 2,
                "chosen_on": f"changed {how}: {json.dumps(old)} in the run's config.json, {json.dumps(new)} "
                f"here; charged automatically (the better of the two could be the one reported)",
            }
        )
    return tuple(out)


def _check_config_file(run: Path, trained: TrainConfig) -> None:
    """Refuse a run whose ``config.json`` no longer says what its checkpoint was trained with (a
    hand edit would otherwise be ignored silently: evaluate and certify read the checkpoint's)."""
    path = run / CONFIG_FILE
    if not path.exists():
        return
    try:
        edited = config_from_json(read_json_object(path, "run file", RunDirError))
    except ConfigError as exc:
        raise RunDirError(f"{path}: {exc} (the checkpoint holds the run's config; restore the file)") from None
    a, b = flat_fields(to_dict(trained)), flat_fields(to_dict(edited))
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if differ:
        raise RunDirError(
            f"{path} differs from the config the checkpoint was trained with in {', '.join(differ)}; "
            f"evaluate and certify use the checkpoint's: restore the file, or pass the change as a flag "
            f"(e.g. --test-tasks, --adapt-steps, --cert-epsilon) where there is one"
        )


def load_run(
    run: str | Path,
    data: str | None = None,
    adapt_steps: int | None = None,
    test_tasks: str | None = None,
    adapt_objective: str | None = None,
    certificate: dict | None = None,
    meta_test: dict | None = None,
    window: int | None | bool = False,
    adapt: str | None = None,
    episodes: int | None = None,
    how: str = "after training",
    latent: dict | None = None,
) -> tuple[Learner, Any, dict]:
    """Rebuild a run's learner (``learner.setup``: its setup), its checkpointed state and the
    checkpoint's metadata from the run directory alone (``data``: the dataset's new path, or with
    ``test_tasks`` the data holding those meta-test tasks; ``adapt_steps``: another meta-test
    adaptation budget; ``meta_test``: other ``meta_test`` fields; ``latent``: other fields of the
    latent's adaptation, :data:`LATENT_ADAPTATION`). Every setting of
    :data:`POST_HOC_SETTINGS` that differs from the run's is charged as a choice among 2
    (:func:`post_hoc_choices`; ``how`` says where it changed), with those the caller passes on
    itself: the certificate's dependency ``window`` (``False``: the run's), the adaptation data
    ``adapt`` and the final ``episodes`` per task (``None``: the run's)."""
    run = Path(run)
    if not (run / CHECKPOINT_FILE).exists():
        raise RunDirError(f"{run}: not a run directory (no {CHECKPOINT_FILE})")
    meta = read_checkpoint_metadata(run / CHECKPOINT_FILE)
    trained = cfg = config_from_json(meta["config"])
    _check_config_file(run, trained)
    if test_tasks:
        cfg = replace(cfg, test_tasks=test_tasks, test_data=data or "")
    elif data:
        cfg = replace(cfg, data=data)
    if adapt_steps is not None:
        cfg = replace(cfg, meta_test=replace(cfg.meta_test, adapt_steps=adapt_steps))
    if adapt_objective is not None:
        cfg = replace(cfg, meta_test=replace(cfg.meta_test, adapt_objective=adapt_objective))
    if meta_test:
        cfg = replace(cfg, meta_test=replace(cfg.meta_test, **meta_test))
    if latent:
        if set(latent) - set(LATENT_ADAPTATION):
            raise ConfigError(
                f"latent fields {sorted(set(latent) - set(LATENT_ADAPTATION))} are read by meta-training; "
                f"after training only {', '.join(LATENT_ADAPTATION)} can change"
            )
        cfg = replace(cfg, latent=replace(cfg.latent, **latent))
    if certificate:  # post-hoc certificate settings: epsilon, posterior draws, choices added after training
        extra = tuple(certificate.get("choices", ()))
        rest = {k: v for k, v in certificate.items() if k != "choices" and v is not None}
        cfg = replace(cfg, certificate=replace(cfg.certificate, **rest, choices=cfg.certificate.choices + extra))
    given = [c["name"] for c in (certificate or {}).get("choices", ())]
    compared = cfg
    if window is not False:
        compared = replace(compared, dataset=replace(cfg.dataset, dgod_window=-1 if window is None else window))
    if adapt or episodes:
        compared = replace(
            compared,
            meta_test=replace(
                cfg.meta_test,
                adapt_data=adapt or cfg.meta_test.adapt_data,
                final_episodes=episodes or cfg.meta_test.final_episodes,
            ),
        )
    auto = post_hoc_choices(trained, compared, given, how)
    if auto:
        cfg = replace(cfg, certificate=replace(cfg.certificate, choices=cfg.certificate.choices + auto))
    learner = make_learner(Setup.build(cfg))
    state, meta = load_checkpoint(run / CHECKPOINT_FILE, learner.init_state(stream_key(cfg.seed, "init")))
    return learner, state, meta


def evaluate_run(
    run: str | Path,
    adapt: str | None = None,
    num_evals: int | None = None,
    data: str | None = None,
    adapt_steps: int | None = None,
    test_tasks: str | None = None,
    adapt_objective: str | None = None,
    certificate: dict | None = None,
    log=print,
    meta_test: dict | None = None,
    latent: dict | None = None,
) -> dict:
    """Reload a run's checkpoint, meta-test (and certify) it again and rewrite ``summary.json``;
    with ``test_tasks`` (held in ``data``, or in the run's own data) the meta-test runs on those
    tasks instead, and with an ``adapt_objective`` other than the run's it adapts that way: both
    write ``RUN/<test-TASKS>[-]<adapt-OBJECTIVE>/summary.json`` and ``certificate.json`` instead, as
    do other ``meta_test`` fields (``{"adapt_lambda_ratio": 2048}``: ``RUN/adapt_lambda_ratio-2048/``).
    ``log`` gets a line per phase."""
    run = Path(run)
    learner, state, _ = load_run(
        run,
        data,
        adapt_steps,
        test_tasks,
        adapt_objective,
        certificate,
        meta_test,
        adapt=adapt,
        episodes=num_evals,
        how="after training (pbomac evaluate)",
        latent=latent,
    )
    setup = learner.setup
    trained = config_from_json(read_checkpoint_metadata(run / CHECKPOINT_FILE)["config"])
    other = [f"test-{test_tasks.replace(',', '_')}"] if test_tasks else []
    if adapt_objective and adapt_objective != trained.meta_test.adapt_objective:
        other.append(f"adapt-{adapt_objective}")
    for section, changed in (("meta_test", meta_test), ("latent", latent)):
        for key, value in (changed or {}).items():
            if value != getattr(getattr(trained, section), key):
                other.append(f"{key}-{value:g}" if isinstance(value, float) else f"{key}-{value}")
    epsilon = (certificate or {}).get("cert_epsilon")
    if epsilon is not None and epsilon != trained.certificate.cert_epsilon:
        other.append(f"eps{epsilon:g}")
    previous = {}
    if (run / SUMMARY_FILE).exists():
        previous = json.loads((run / SUMMARY_FILE).read_text())
    summary = summarize(learner, state, previous.get("throughput", {}), adapt, num_evals, log=log)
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


def retest(cfg: TrainConfig, trained: str | Path, out: str | Path, log=print) -> dict:
    """Meta-test run ``trained``'s final state under ``cfg`` into run directory ``out``, without
    meta-training again: ``cfg`` may differ from ``trained``'s config in its ``meta_test`` section
    only (nothing in meta-training reads it, and evaluations draw their own streams), so ``out``
    ends as a run of ``cfg`` trained from scratch would (same checkpoint, same final evaluation and
    summary), except that its curve keeps training's columns and only the final evaluation.
    ``summary.json``'s ``meta_trained_by`` names ``trained``."""
    trim_after_compiles()
    trained, out = Path(trained), Path(out)
    if not (trained / SUMMARY_FILE).is_file():
        raise RunDirError(f"{trained}: not a finished run (no {SUMMARY_FILE}); it cannot be retested")
    meta = read_checkpoint_metadata(trained / CHECKPOINT_FILE)
    resolved = _resolved(cfg)
    other = {k: v for k, v in resolved.items() if k != "meta_test"}
    diffs = config_differences(
        {k: v for k, v in to_dict(config_from_json(meta["config"])).items() if k != "meta_test"}, other
    )
    if diffs or int(meta["step"]) != cfg.steps:
        why = "; ".join(diffs[:6]) or f"its checkpoint is at step {meta['step']}, not {cfg.steps}"
        raise RunDirError(f"{trained}: meta-trained with another config than {out}'s beyond meta_test ({why})")
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out):
        log(f"loading {cfg.env} data {cfg.data or '(default)'}")
        learner = make_learner(Setup.build(cfg))
        state, _ = load_checkpoint(trained / CHECKPOINT_FILE, learner.init_state(stream_key(cfg.seed, "init")))
        rows = MetricsLog.load(trained / METRICS_FILE, cfg.steps).rows
        metrics = MetricsLog(out / METRICS_FILE, [{k: v for k, v in r.items() if k not in EVAL_COLUMNS} for r in rows])
        write_json(out / CONFIG_FILE, resolved)
        save_checkpoint(out / CHECKPOINT_FILE, state, {"step": cfg.steps, "config": resolved})
        say(log, f"step {cfg.steps}: meta-testing the state meta-trained by {trained}")
        evaluation = evaluate_state(learner, state, _eval_key(cfg, cfg.steps), log=log)
        if not metrics.rows or metrics.rows[-1]["step"] != cfg.steps:
            metrics.append({"step": cfg.steps})
        metrics.update_last(_eval_values(evaluation))
        metrics.write()
        previous = json.loads((trained / SUMMARY_FILE).read_text())
        summary = summarize(learner, state, previous.get("throughput", {}), log=log, evaluation=evaluation)
        summary["meta_trained_by"] = str(trained)
        finish_run(out, summary, metrics)
    return summary
