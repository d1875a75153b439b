"""Meta-training: ``train`` into a run directory (:mod:`pbomac.running.rundir`), resuming from its
checkpoint, then the final evaluation and summary (:mod:`pbomac.running.evaluation`).

Training calls end at multiples of ``steps_per_call`` and at ``steps`` (a second program is
compiled for a shorter call only where one is needed), so a run resumed from any checkpoint
retraces the uninterrupted run's calls; it evaluates and checkpoints at the first call boundary
at or after each multiple of ``eval_every``. A NaN or an infinity in a call's losses or in the
state stops training with :class:`NonFiniteError`, keeping the last good checkpoint.

This module also re-exports the names of the run directory, evaluation and reload modules it
was split into (``from pbomac.running.train import load_run`` keeps working).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.io import write_json
from pbomac.running.config import TrainConfig, config_from_json
from pbomac.running.evaluation import (
    EVAL_COLUMNS,
    FINAL_EPISODES_FOLD,
    GIBBS_FOLD,
    GIBBS_POLICY,
    MEAN_POLICY,
    NonFiniteError,
    _block,
    _eval_key,
    _eval_values,
    _mean,
    behaviour_returns,
    certify_returns,
    check_summary,
    evaluate_state,
    final_scalars,
    first_non_finite,
    gibbs_rollouts,
    mean_policy_rollouts,
    policy_returns,
    protocol,
    random_baseline,
    same_tasks,
    say,
    summarize,
)
from pbomac.running.learners import Learner, make_learner
from pbomac.running.memory import release_freed_memory, trim_after_compiles
from pbomac.running.reload import (
    LATENT_ADAPTATION,
    POST_HOC_SETTINGS,
    _check_config_file,
    evaluate_run,
    load_run,
    post_hoc_choices,
    retest,
)
from pbomac.running.rundir import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    CURVE_FILE,
    LOCK_FILE,
    METRICS_FILE,
    SUMMARY_FILE,
    TENSORBOARD_DIR,
    MetricsLog,
    TensorBoardSink,
    _check_resumable,
    _live_owner,
    _resolved,
    check_run_files,
    config_differences,
    finish_run,
    remove_stale_temp_files,
    run_lock,
)
from pbomac.running.setup import Setup
from pbomac.running.streams import stream_key
from pbomac.sharding import device_count, split_for_network

__all__ = [  # this module's names, and those of the modules it was split into that callers import from here
    "CHECKPOINT_FILE",
    "CONFIG_FILE",
    "CURVE_FILE",
    "EVAL_COLUMNS",
    "FINAL_EPISODES_FOLD",
    "GIBBS_FOLD",
    "GIBBS_POLICY",
    "LATENT_ADAPTATION",
    "LOCK_FILE",
    "MEAN_POLICY",
    "METRICS_FILE",
    "POST_HOC_SETTINGS",
    "SUMMARY_FILE",
    "TENSORBOARD_DIR",
    "MetricsLog",
    "NonFiniteError",
    "TensorBoardSink",
    "_block",
    "_check_config_file",
    "_check_resumable",
    "_eval_key",
    "_eval_values",
    "_live_owner",
    "_mean",
    "_resolved",
    "behaviour_returns",
    "call_plan",
    "certify_returns",
    "check_run_files",
    "check_summary",
    "compile_ahead",
    "config_differences",
    "config_from_json",
    "evaluate_run",
    "evaluate_state",
    "final_scalars",
    "finiteness_check",
    "finish_run",
    "first_non_finite",
    "gibbs_rollouts",
    "load_run",
    "mean_policy_rollouts",
    "policy_returns",
    "post_hoc_choices",
    "protocol",
    "random_baseline",
    "remove_stale_temp_files",
    "retest",
    "run_lock",
    "same_tasks",
    "say",
    "summarize",
    "train",
]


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


@dataclasses.dataclass
class _Clock:
    """The timing of a run's training calls (``summary.json``'s ``throughput``): ``started`` (a
    ``perf_counter``) and ``started_at`` (Unix time) at the start of ``train()``."""

    started: float
    started_at: float
    timed_steps: int = 0
    timed_seconds: float = 0.0
    compile_seconds: float = 0.0
    first_step_s: float | None = None

    def throughput(self, state) -> dict:
        return {
            "steps_per_s": self.timed_steps / self.timed_seconds if self.timed_seconds else None,
            "timed_steps": self.timed_steps,
            "compile_s": self.compile_seconds,
            "first_step_s": self.first_step_s,
            "started_at_unix": self.started_at,
            "device": jax.devices()[0].device_kind,
            "devices": device_count(state),
            "note": "meta-steps per second of every training call (each call length compiled ahead of time, "
            "compile_s); first_step_s: from the start of train() (at started_at_unix) to the first training call",
        }


def _setup_and_learner(cfg: TrainConfig, setup: Setup | None, learner: Learner | None, log) -> tuple[Setup, Learner]:
    """The run's setup (``learner``'s, or built from ``cfg``) and learner (built on it when absent)."""
    if setup is None and learner is not None:
        setup = learner.setup
    if setup is None:
        log(f"loading {cfg.env} data {cfg.data or '(default)'}")
        setup = Setup.build(cfg)
    if learner is None:
        learner = make_learner(setup)
    elif learner.setup is not setup:
        raise ValueError("train: the learner was built on another setup")
    return setup, learner


def _start_state(out: Path, template, start: int, log) -> tuple[Any, MetricsLog]:
    """The state and metrics a run starts from: ``template`` and no rows, or the checkpoint loaded
    onto ``template`` and the metrics rows up to its step ``start``."""
    ckpt_path = out / CHECKPOINT_FILE
    if not ckpt_path.exists():
        return template, MetricsLog(out / METRICS_FILE)
    state, _ = load_checkpoint(ckpt_path, template)
    metrics = MetricsLog.load(out / METRICS_FILE, start)
    log(f"resuming {out} from step {start}")
    return state, metrics


def _training_call(train_fns: dict, learner: Learner, state, train_data, step: int, end: int, check, saved, clock, log):
    """One training call from ``step`` to ``end`` (its program compiled ahead the first time its
    length is met, kept in ``train_fns``): ``(new state, mean metrics, seconds)``; a NaN or an
    infinity in its metrics or state (``check``) raises :class:`NonFiniteError` (``saved``: the
    step of the last checkpoint, or ``None``)."""
    n = end - step
    if n not in train_fns:
        say(log, f"step {step}: compiling the {n}-step training call")
        t0 = time.perf_counter()
        train_fns[n] = compile_ahead(learner.make_train_fn(n), state, train_data)
        clock.compile_seconds += time.perf_counter() - t0
    if clock.first_step_s is None:
        clock.first_step_s = time.perf_counter() - clock.started
    t0 = time.perf_counter()
    new_state, call_metrics = train_fns[n](state, train_data)
    jax.block_until_ready(new_state)
    dt = time.perf_counter() - t0
    values = {k: float(v) for k, v in call_metrics.items()}
    bad = next((k for k, v in values.items() if not math.isfinite(v)), None) or check(new_state)
    if bad:
        kept = f"the checkpoint at step {saved} is kept" if saved is not None else "no checkpoint was saved"
        raise NonFiniteError(
            f"training diverged in steps {step}-{step + n}: {bad} is not finite; this "
            f"state was not saved ({kept}); try a smaller --lr or check the data's rewards"
        )
    clock.timed_steps, clock.timed_seconds = clock.timed_steps + n, clock.timed_seconds + dt
    return new_state, values, dt


def _evaluate_and_save(cfg: TrainConfig, out: Path, learner: Learner, state, step: int, metrics, bar, resolved, log):
    """The evaluation at ``step`` (:func:`evaluate_state`) added to the last metrics row, then the
    checkpoint; returns the evaluation."""
    say(log, f"step {step}: evaluating")
    evaluation = evaluate_state(learner, state, _eval_key(cfg, step), log=log)
    evaluated = _eval_values(evaluation)
    metrics.update_last(evaluated)
    bar.set_postfix({k.replace("_return", ""): f"{v:.2f}" for k, v in evaluated.items()})
    metrics.write()
    save_checkpoint(out / CHECKPOINT_FILE, state, {"step": step, "config": resolved})
    say(log, f"step {step}: meta-test return {evaluated['meta_test_return']:.3f}; checkpoint saved")
    return evaluation


def _train(
    cfg: TrainConfig,
    out: Path,
    progress: bool,
    setup: Setup | None,
    learner: Learner | None,
    log,
    sink: TensorBoardSink | None = None,
) -> dict:
    clock = _Clock(time.perf_counter(), time.time())
    resolved = _resolved(cfg)
    ckpt_path = out / CHECKPOINT_FILE
    start = _check_resumable(out, read_checkpoint_metadata(ckpt_path), resolved) if ckpt_path.exists() else 0
    setup, learner = _setup_and_learner(cfg, setup, learner, log)
    train_data = setup.training_data.arrays
    template = learner.init_state(stream_key(cfg.seed, "init"))
    state, metrics = _start_state(out, template, start, log)
    metrics.sink = sink
    # the per-task arrays split over the devices (one CPU device per core), for networks where that pays
    state, train_data = split_for_network((state, train_data), len(setup.train_tasks), cfg.td3bc.hidden)
    write_json(out / CONFIG_FILE, resolved)
    check_finite = finiteness_check(template)
    del template  # the initial state: freed as soon as the first training call replaces it
    train_fns: dict = {}
    saved = start if ckpt_path.exists() else None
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
            new_state, values, dt = _training_call(
                train_fns, learner, state, train_data, step, end, check_finite, saved, clock, log
            )
            state, n, step = new_state, end - step, end
            metrics.append({"step": step, **values, "steps_per_s": n / dt})
            metrics.write()  # losses visible while training
            bar.update(n)
            if evaluate:
                if step == cfg.steps:  # the last call (it always evaluates): free the executables before adapting
                    train_fns.clear()
                    release_freed_memory()
                last_eval = (step, _evaluate_and_save(cfg, out, learner, state, step, metrics, bar, resolved, log))
                saved = step
    finally:
        bar.close()
    if saved is None:  # zero-step run: still leave a checkpoint
        save_checkpoint(ckpt_path, state, {"step": step, "config": resolved})
    metrics.write()
    final = last_eval[1] if last_eval and last_eval[0] == step else None
    summary = summarize(learner, state, clock.throughput(state), log=log, evaluation=final)
    if sink is not None:
        sink.emit(step, final_scalars(summary))
    finish_run(out, summary, metrics)
    return summary
