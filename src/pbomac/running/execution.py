"""Running an experiment's trials: :func:`run_experiment` (Ray tasks or in-process), the default
trial :func:`run_trial`, shared meta-training (:func:`shared_meta_training`, :func:`retest_trial`)
and ``experiment.json``'s bookkeeping.

Trials whose configs differ in ``meta_test`` only (a grid over ``meta_test.adapt_steps``, say)
meta-train once: the first runs in full, the others then meta-test its final state under their
own ``meta_test`` (:func:`retest_trial`), and their summaries name it under ``meta_trained_by``.

Layout of ``OUT_ROOT/NAME``: ``experiment.json`` (the spec, every trial's config, folder and
status, rewritten atomically as trials finish), ``trials/<trial id>/`` (one run directory per
trial, with ``trial.log``), and the aggregates written by :mod:`pbomac.running.aggregate`
(``results.md``, ``results.csv``, ``curves.png``, ``overfitting.png``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import time
import traceback
import typing
from pathlib import Path
from typing import Callable

from pbomac.errors import ConfigError, PbomacError
from pbomac.io import write_json
from pbomac.running.aggregate import EXPERIMENT_FILE, SUMMARY_FILE, aggregate_experiment
from pbomac.running.expansion import expand_selection, expand_spec, trial_dir
from pbomac.running.records import STATUSES, Record, Trial, TrialRecord, TrialStatus, UnchosenPair
from pbomac.running.selection import choose
from pbomac.running.spec import ExperimentSpec, load_spec, validate_spec

LOG_FILE, CONFIG_FILE = "trial.log", "config.json"
PENDING, DONE, SKIPPED, FAILED = TrialStatus.PENDING, TrialStatus.DONE, TrialStatus.SKIPPED, TrialStatus.FAILED

TrialFn = Callable[[dict, str], "dict | None"]


# --------------------------------------------------------------------------------------------
# trials


def is_finished(run_dir: str | os.PathLike) -> bool:
    """A run directory is finished iff it holds ``summary.json``."""
    return (Path(run_dir) / SUMMARY_FILE).is_file()


@contextlib.contextmanager
def _trial_log(out: Path):
    """``log(message)`` appending time-stamped lines to ``out/trial.log``."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / LOG_FILE, "a") as fh:

        def log(message):
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")
            fh.flush()

        yield log


def run_trial(config: dict, out: str) -> dict:
    """The default trial: ``pbomac.running.train.train`` into ``out``, logging to ``out/trial.log``."""
    from pbomac.running.config import config_from_json
    from pbomac.running.train import train

    with _trial_log(Path(out)) as log:
        log(f"training {out}")
        summary = train(config_from_json(config), out, progress=False, log=log)
        log(f"finished: meta-test return {summary['meta_test']['return_mean']:.3f}")
    return summary


def retest_trial(trained: str, config: dict, out: str) -> dict:
    """A trial whose config differs from finished trial ``trained``'s in ``meta_test`` only:
    ``pbomac.running.reload.retest`` of ``trained``'s final state into ``out``."""
    from pbomac.running.config import config_from_json
    from pbomac.running.reload import retest

    with _trial_log(Path(out)) as log:
        log(f"meta-testing {out} on the meta-training of {trained}")
        summary = retest(config_from_json(config), trained, out, log=log)
        log(f"finished: meta-test return {summary['meta_test']['return_mean']:.3f}")
    return summary


def _training_key(config: dict) -> str:
    """What a trial's meta-training depends on: its config but the ``meta_test`` section."""
    return json.dumps({k: v for k, v in config.items() if k != "meta_test"}, sort_keys=True)


def shared_meta_training(records: typing.Sequence[TrialRecord]) -> dict[str, TrialRecord]:
    """``{id: record}``: for each pending record whose config equals another record's but in
    ``meta_test`` (a grid over meta-test settings), the record whose meta-training it reuses: one
    finished before if there is one, else the group's first pending record."""
    groups: dict[str, list[TrialRecord]] = {}
    for r in records:
        if r.status in (PENDING, SKIPPED):
            groups.setdefault(_training_key(r.config), []).append(r)
    shared = {}
    for group in groups.values():
        base = next((r for r in group if r.status is SKIPPED), group[0])
        shared.update({r.id: base for r in group if r is not base and r.status is PENDING})
    return shared


def _release_lock_of_a_lost_node(run: Path) -> None:
    """On a Ray worker: remove the run's ``.lock`` when the host it names is no longer a live node
    of the cluster (this trial is Ray's retry after that node was lost; a lock of another host
    cannot be checked otherwise). A lock of this host is checked by its PID, as always."""
    import socket

    try:
        import ray
    except ImportError:
        return
    lock = run / ".lock"  # pbomac.running.rundir.LOCK_FILE (rundir imports JAX; this runs first)
    try:
        words = lock.read_text().split()
    except OSError:
        return
    if not ray.is_initialized() or len(words) < 2 or words[1] == socket.gethostname():
        return
    alive = {n.get("NodeManagerHostname") for n in ray.nodes() if n.get("Alive")}
    if words[1] not in alive:
        lock.unlink(missing_ok=True)


def _wait_for_its_other_run(run: Path, poll: float = 2.0) -> bool:
    """Wait while another live process trains into ``run`` (another experiment into the same
    folder runs this trial); returns whether it waited."""
    from pbomac.running.rundir import lock_holder

    waited = False
    while lock_holder(run) is not None:
        waited = True
        time.sleep(poll)
    return waited


def _run_or_take(trial_fn: TrialFn, config: dict, out: Path) -> dict | None:
    """``trial_fn(config, out)``, or, where another process was training into ``out`` (it held the
    lock before this one checked, or took it first), its summary once it has finished there with
    this config (else the trial runs: it resumes from that process's checkpoint)."""
    from pbomac.errors import RunLocked

    while True:
        if _wait_for_its_other_run(out) and is_finished(out) and _finished_conflict(out, config) is None:
            return json.loads((out / SUMMARY_FILE).read_text())
        try:
            return trial_fn(config, str(out))
        except RunLocked:
            continue  # another process took the lock between the wait and the run: wait for it


def _execute(trial_fn: TrialFn, config: dict, out: str) -> dict:
    """Run one trial, never raising: ``{"ok", "seconds", "meta_test_return", "error"}``. A trial
    that another process is running into the same folder is waited for, and once it has finished
    there with this config, taken as it is (not run again)."""
    t0 = time.time()
    _release_lock_of_a_lost_node(Path(out))
    try:
        summary = _run_or_take(trial_fn, config, Path(out))
    except BaseException as exc:  # noqa: BLE001  (a trial's failure is data, the others go on)
        if isinstance(exc, KeyboardInterrupt):
            raise
        tb = traceback.format_exc()
        try:
            Path(out).mkdir(parents=True, exist_ok=True)
            with open(Path(out) / LOG_FILE, "a") as fh:
                fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} FAILED\n{tb}")
        except OSError:
            pass
        return {"ok": False, "seconds": time.time() - t0, "error": f"{type(exc).__name__}: {exc}", "traceback": tb}
    value = None
    if isinstance(summary, dict):
        value = summary.get("meta_test", {}).get("return_mean")
    return {"ok": True, "seconds": time.time() - t0, "meta_test_return": value}


# --------------------------------------------------------------------------------------------
# bookkeeping


def _finished_conflict(run: Path, config: dict) -> str | None:
    """Why a finished run directory does not hold this trial's config (``None`` if it does)."""
    from pbomac.running.config import config_from_json, flat_fields, to_dict

    try:
        previous = to_dict(config_from_json(json.loads((run / CONFIG_FILE).read_text())))
    except (OSError, ValueError, PbomacError):
        return None  # not a config we can compare: trust summary.json
    if previous != config:
        a, b = flat_fields(previous), flat_fields(config)
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        return (
            f"{run} is finished with a different config (fields {', '.join(diff)}); remove it "
            f"or choose another experiment name"
        )
    return None


class _Book:
    """The trial records and ``experiment.json``, rewritten atomically after every change: the
    experiment's trials, and under ``selection`` the validation trials and the choice. Records are
    frozen: a change replaces a record (by id) in its list; :meth:`current` reads it back."""

    def __init__(self, exp_dir: Path, spec: dict):
        self.exp_dir, self.spec = exp_dir, spec  # spec: as given (its echo in experiment.json)
        self.records: list[TrialRecord] = []
        self.select_records: list[TrialRecord] = []
        self.selection: dict | None = None

    def write(self) -> None:
        counts = {s: sum(r.status == s for r in self.records) for s in STATUSES}
        record = {
            "name": self.spec["name"],
            "spec": self.spec,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "counts": {k: v for k, v in counts.items() if v},
            "trials": [r.to_json() for r in self.records],
        }
        if self.select_records:
            record["selection"] = {**(self.selection or {}), "trials": [r.to_json() for r in self.select_records]}
        write_json(self.exp_dir / EXPERIMENT_FILE, record)

    def current(self, trial_id: str) -> TrialRecord:
        return next(r for r in self.records + self.select_records if r.id == trial_id)

    def replace(self, new: TrialRecord) -> TrialRecord:
        for records in (self.records, self.select_records):
            for i, r in enumerate(records):
                if r.id == new.id:
                    records[i] = new
        return new

    def finish(self, record: TrialRecord, result: dict) -> TrialRecord:
        """``record`` finished with :func:`_execute`'s ``result``: the new record, written."""
        new = dataclasses.replace(record, seconds=result.get("seconds"), status=FAILED, error=result.get("error"))
        if result["ok"]:
            new = dataclasses.replace(new, status=DONE, error=None, meta_test_return=result.get("meta_test_return"))
        self.replace(new)
        self.write()
        return new


def _say(progress: bool, message: str) -> None:
    if progress:
        print(message, flush=True)


def _report(progress: bool, record: TrialRecord, k: int, total: int) -> None:
    if record.status is DONE:
        value = record.meta_test_return
        extra = f"meta-test {value:.2f}, " if isinstance(value, (int, float)) else ""
        _say(progress, f"[{k}/{total}] done    {record.id} ({extra}{record.seconds or 0:.0f} s)")
    else:
        _say(progress, f"[{k}/{total}] FAILED  {record.id}: {record.error} (log: {record.dir}/{LOG_FILE})")


def _records(trials: list[Trial], exp_dir: Path) -> list[TrialRecord]:
    """Records of ``trials``: ``pending``, or ``skipped`` (finished before with the same config)."""
    records = []
    for t in trials:
        run = trial_dir(exp_dir, t.id)
        rec = TrialRecord.of(t, str(run.relative_to(exp_dir)))
        if is_finished(run):
            conflict = _finished_conflict(run, t.config)
            rec = dataclasses.replace(rec, status=FAILED if conflict else SKIPPED, error=conflict)
        records.append(rec)
    return records


# --------------------------------------------------------------------------------------------
# running


def _init_ray(address: str | None, num_cpus: int | None, cpus_per_trial: float, progress: bool):
    """Import and start Ray (local unless ``address``); returns (ray, whether we started it)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ConfigError(
            "Ray is not installed (pip install 'ray[tune]'); or run the experiment in-process (ray_mode=False)"
        ) from None
    if ray.is_initialized():
        return ray, False
    kwargs: dict[str, typing.Any] = dict(
        include_dashboard=False, log_to_driver=False, configure_logging=True, logging_level="WARNING"
    )
    if address is None:
        num_cpus = int(num_cpus or os.cpu_count() or 1)
        if cpus_per_trial > num_cpus:
            raise ConfigError(f"cpus_per_trial={cpus_per_trial} exceeds num_cpus={num_cpus}: no trial could start")
        ray.init(num_cpus=num_cpus, **kwargs)
    else:
        ray.init(address=address, **kwargs)
    _say(progress, f"ray: {ray.cluster_resources().get('CPU', 0):g} CPUs{' at ' + address if address else ' (local)'}")
    return ray, True


def _run_records(
    book: _Book, records: list[TrialRecord], what: str, exp_dir: Path, trial_fn: TrialFn, run_opts: dict, progress: bool
) -> None:
    """Run the pending ``records`` (one of ``book``'s lists; Ray or in-process), rewriting
    ``experiment.json`` as they end."""
    todo = [r for r in records if r.status is PENDING]
    skipped = sum(r.status is SKIPPED for r in records)
    _say(True, f"{what}: {len(records)} trials, {skipped} finished before, {len(todo)} to run -> {exp_dir}")
    for r in records:
        if r.status is FAILED:
            _say(progress, f"FAILED  {r.id}: {r.error}")
    # a grid over meta-test settings meta-trains once: the default trial retests the others
    shared = shared_meta_training(records) if trial_fn is run_trial else {}
    if shared:
        _say(progress, f"{len(shared)} of them meta-test the meta-training of another (they differ in meta_test only)")
    waves = [[r for r in todo if r.id not in shared], [r for r in todo if r.id in shared]]
    try:
        for wave in waves:
            jobs: list[tuple[TrialRecord, TrialFn]] = []
            for rec in wave:
                base = shared.get(rec.id)
                if base is None:
                    jobs.append((rec, trial_fn))
                elif book.current(base.id).status in (DONE, SKIPPED):
                    jobs.append((rec, functools.partial(retest_trial, str(exp_dir / base.dir))))
                else:
                    book.finish(
                        rec, {"ok": False, "seconds": 0.0, "error": f"its meta-training {base.id} did not finish"}
                    )
            if jobs and run_opts["ray_mode"]:
                _run_ray(book, jobs, exp_dir, run_opts, progress)
            else:
                for k, (rec, fn) in enumerate(jobs, 1):
                    _say(progress, f"[{k}/{len(jobs)}] running {rec.id}")
                    done = book.finish(rec, _execute(fn, rec.config, str(exp_dir / rec.dir)))
                    _report(progress, done, k, len(jobs))
    finally:
        for rec in todo:
            if book.current(rec.id).status is PENDING:
                book.replace(dataclasses.replace(book.current(rec.id), status=TrialStatus.INTERRUPTED))
        book.write()


def run_experiment(
    spec: str | os.PathLike | dict,
    out_root: str | os.PathLike,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_trial: float = 1,
    trial_fn: TrialFn | None = None,
    progress: bool = True,
    ray_mode: bool = True,
    data_fn: Callable[..., str] | None = None,
    aggregate: bool = True,
    run_trials: bool = True,
    trial_retries: int = 2,
) -> list[Record]:
    """Run every unfinished trial of ``spec`` into ``out_root/NAME/trials/<id>/``; returns the
    trial records (``status``: ``"done"``, ``"skipped"`` (finished before: not submitted) or
    ``"failed"`` (with ``error``)); with a ``select`` block the validation trials come first
    (and their records too), then the trials of the chosen settings.

    Trials run as Ray tasks (``num_cpus=cpus_per_trial`` each) on a local Ray instance with
    ``num_cpus`` CPUs (default: all), on the cluster at ``address``, or on an already
    initialised Ray; ``ray_mode=False`` runs them one after the other in this process.
    ``trial_fn(config_dict, run_dir) -> summary`` defaults to :func:`run_trial`; it must be
    picklable for Ray. A failed trial does not stop the others; check :func:`failed`.
    Finally the experiment is aggregated (:func:`pbomac.running.aggregate.aggregate_experiment`).
    ``run_trials=False`` runs nothing: ``experiment.json`` is rebuilt from the spec and the trial
    folders (finished trials ``skipped``, the others ``pending``), whoever wrote it last.
    A trial whose Ray worker or node dies (killed, out of memory, a node lost) runs again, up to
    ``trial_retries`` times, on any node, from its run directory's checkpoint (a trial that raises
    is recorded as failed, not retried).
    """
    raw = load_spec(spec)
    run_opts = _run_options(ray_mode, address, num_cpus, cpus_per_trial, trial_retries)
    trial_fn = trial_fn or run_trial
    typed = validate_spec(raw)
    exp_dir = Path(out_root).resolve() / typed.name
    validation = expand_selection(typed, data_fn=data_fn)
    expand_spec(typed, data_fn=data_fn)  # every unselected trial's config is checked before anything runs
    exp_dir.mkdir(parents=True, exist_ok=True)
    book = _Book(exp_dir, dict(raw))
    if validation:
        _select(book, typed, validation, trial_fn, run_opts, progress, run_trials)
    book.records = _records(expand_spec(typed, data_fn=data_fn, selection=book.selection), exp_dir)
    book.write()
    if run_trials:
        _run_records(book, book.records, f"experiment {typed.name}", exp_dir, trial_fn, run_opts, progress)
    if aggregate:
        _aggregate(exp_dir)
    return book.select_records + book.records + _unchosen(book.selection)


def _run_options(
    ray_mode: bool, address: str | None, num_cpus: int | None, cpus_per_trial: float, trial_retries: int
) -> dict:
    """:func:`run_experiment`'s options of how trials run, checked."""
    if not cpus_per_trial or cpus_per_trial <= 0:
        raise ConfigError(f"cpus_per_trial must be > 0, got {cpus_per_trial}")
    if isinstance(trial_retries, bool) or not isinstance(trial_retries, int) or trial_retries < 0:
        raise ConfigError(f"trial_retries must be an integer >= 0, got {trial_retries!r}")
    return {
        "ray_mode": ray_mode,
        "address": address,
        "num_cpus": num_cpus,
        "cpus_per_trial": cpus_per_trial,
        "trial_retries": trial_retries,
    }


def _select(
    book: _Book,
    spec: ExperimentSpec,
    validation: list[Trial],
    trial_fn: TrialFn,
    run_opts: dict,
    progress: bool,
    run_trials: bool,
) -> None:
    """The validation step: record the ``validation`` trials, run them (with ``run_trials``) and
    set ``book.selection`` to the choice made on those finished (:func:`choose`)."""
    exp_dir = book.exp_dir
    book.select_records = _records(validation, exp_dir)
    book.write()
    if run_trials:
        _run_records(
            book,
            book.select_records,
            f"experiment {spec.name}, validation (select)",
            exp_dir,
            trial_fn,
            run_opts,
            progress,
        )
    book.selection = choose(spec, book.select_records, exp_dir)
    assert book.selection is not None  # there are validation trials: the spec selects
    for g in book.selection["groups"]:
        _say(
            run_trials,
            f"selected for {g['algo']} on {g['benchmark']}: "
            f"{g['chosen'] if g['chosen'] else 'nothing yet (validation trials unfinished)'}",
        )


def _aggregate(exp_dir: Path) -> None:
    """:func:`pbomac.running.aggregate.aggregate_experiment`, reporting what it wrote or why not."""
    try:
        result = aggregate_experiment(exp_dir)
        _say(True, f"aggregated {result['finished']} finished trials: {', '.join(result['files'])}")
    except PbomacError as exc:
        _say(True, f"aggregation skipped: {exc}")


def _unchosen(selection: dict | None) -> list[UnchosenPair]:
    """A failed record for each selected (algorithm, benchmark) that has no setting chosen yet."""
    return [UnchosenPair(g["algo"], g["benchmark"]) for g in (selection or {}).get("groups", []) if not g["chosen"]]


def _run_ray(
    book: _Book, jobs: list[tuple[TrialRecord, TrialFn]], exp_dir: Path, run_opts: dict, progress: bool
) -> None:
    """Run ``(record, trial function)`` jobs as Ray tasks, finishing each record as its task ends;
    a task whose worker or node died is retried by Ray (``max_retries``: system failures only,
    :func:`_execute` returns a trial's own exceptions as a result)."""
    cpus_per_trial = run_opts["cpus_per_trial"]
    ray, started = _init_ray(run_opts["address"], run_opts["num_cpus"], cpus_per_trial, progress)
    todo = [rec for rec, _ in jobs]
    try:
        remote = ray.remote(num_cpus=cpus_per_trial, max_retries=run_opts["trial_retries"])(_execute)
        refs: dict[int, typing.Any] = {}
        for _, fn in jobs:
            refs.setdefault(id(fn), ray.put(fn))
        pending = {remote.remote(refs[id(fn)], rec.config, str(exp_dir / rec.dir)): rec for rec, fn in jobs}
        _say(progress, f"submitted {len(pending)} trials")
        k = 0
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                rec = pending.pop(ready[0])
                try:
                    result = ray.get(ready[0])
                except ray.exceptions.RayError as exc:  # the worker died (out of memory, killed, ...)
                    result = {"ok": False, "seconds": None, "error": f"{type(exc).__name__}: {exc}".strip()[:2000]}
                k += 1
                _report(progress, book.finish(rec, result), k, len(todo))
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    finally:
        if started:
            ray.shutdown()


def failed(records: typing.Sequence[Record]) -> list[Record]:
    """The failed trials (a command running an experiment exits non-zero when there are any)."""
    return [r for r in records if r.status not in (DONE, SKIPPED)]
