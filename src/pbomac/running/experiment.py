"""Experiments: a JSON spec expanded into trials (algorithms x benchmarks x vary-grid x seeds),
each trained into its own ordinary run directory, in parallel through Ray or in-process.

Spec format (``configs/experiments/*.json``)::

    {
      "name": "overfitting-point-robot-wind",          # folder name under OUT_ROOT
      "description": "...",                            # optional, free text
      "base": {...} | "configs/x.json",                # optional: defaults under every benchmark
      "benchmarks": [{"id": "point-robot-wind",        # label in trial ids, tables and figures
                      "config": "configs/point-robot-wind.json",   # preset path or config dict
                      "data": ""}],                    # dataset path; "" = default_data(env)
      "algos": ["pbomac", "mt-td3bc"],                 # algorithm ids (pbomac.algos.registry)
      "seeds": [0, 1, 2],
      "vary": {"train_task_limit": [2, 5, 10]},        # optional: grid over extra config fields
      "overrides": {"steps": 4000}                     # optional: merged into every trial
    }

A trial's config is ``base < benchmark config < overrides < one vary point < {algo, seed,
data}`` (deep merges, later wins). A vary key is a TrainConfig field or a dotted
``pbomac.<field>``; ``algo``, ``seed``, ``env`` and ``data`` come from their own spec entries and
cannot be varied. Trial ids read ``<algo>/<benchmark>/<key>=<value>/.../seed<S>`` (the key of
``train_task_limit`` is written ``tasks``), e.g. ``pbomac/point-robot-wind/tasks=5/seed0``.

Relative paths in a spec (``base``, benchmark ``config`` and ``data``) resolve against the
current working directory, not the spec file's folder: run experiments from the repository root,
where ``configs/...`` lives. Trial configs hold absolute paths, so Ray workers with another
working directory read the same files.

Layout of ``OUT_ROOT/NAME``: ``experiment.json`` (the spec, every trial's config, folder and
status, rewritten atomically as trials finish), ``trials/<trial id>/`` (one run directory per
trial, with ``trial.log``), and the aggregates written by :mod:`pbomac.running.aggregate`
(``results.md``, ``results.csv``, ``curves.png``, ``overfitting.png``).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import re
import time
import traceback
import typing
from pathlib import Path
from typing import Callable

from pbomac.errors import ConfigError, PbomacError
from pbomac.io import read_json_object, write_json

EXPERIMENT_FILE, TRIALS_DIR, LOG_FILE = "experiment.json", "trials", "trial.log"
SUMMARY_FILE, CONFIG_FILE = "summary.json", "config.json"
SPEC_KEYS = ("name", "description", "base", "benchmarks", "algos", "seeds", "vary", "overrides")
BENCHMARK_KEYS = ("id", "config", "data")
FIXED_KEYS = ("algo", "seed", "env", "data")      # set by their own spec entries, never varied
VARY_LABELS = {"train_task_limit": "tasks"}       # short names of vary keys in trial ids
STATUSES = ("pending", "done", "skipped", "failed", "interrupted")
_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")

TrialFn = Callable[[dict, str], "dict | None"]


# --------------------------------------------------------------------------------------------
# data hook


def default_data(env: str) -> str:
    """The dataset a benchmark with ``"data": ""`` trains on: :func:`pbomac.data.cache.default_dataset`
    (our cached expert data, the authors' under ``PBOMAC_OFFICIAL_DATA``, or Point-Robot-Wind's
    collected on first use)."""
    from pbomac.data.cache import default_dataset

    return default_dataset(env)


# --------------------------------------------------------------------------------------------
# spec loading and validation


def _fail(where: str, message: str):
    raise ConfigError(f"experiment spec field {where}: {message}")


def load_spec(spec: str | os.PathLike | dict) -> dict:
    """The spec as a dict (a path is read as JSON); ``_path`` records where it came from."""
    if isinstance(spec, dict):
        return dict(spec)
    path = Path(spec)
    data = read_json_object(path, "experiment spec", ConfigError)
    data["_path"] = str(path)
    return data


def _train_fields() -> dict[str, typing.Any]:
    from pbomac.running.config import TrainConfig

    return {f.name: f for f in dataclasses.fields(TrainConfig)}


def _known_algos() -> dict | None:
    """The registry's ids, or ``None`` when this version has no registry."""
    try:
        from pbomac.algos.registry import ALGORITHMS
    except ImportError:
        return None
    return ALGORITHMS


def _config_part(value, where: str) -> dict:
    """A config dict, or the JSON preset at a path (relative to the working directory)."""
    if isinstance(value, dict):
        return dict(value)
    if isinstance(value, str) and value:
        from pbomac.running.config import load_config_file

        try:
            return load_config_file(Path(value).resolve())
        except ConfigError as exc:
            _fail(where, str(exc))
    _fail(where, f"expected a config object or a path to a config file, got {value!r}")


def _label_value(value) -> str:
    if isinstance(value, (list, tuple)):
        text = "x".join(_label_value(v) for v in value)
    elif isinstance(value, bool):
        text = str(value).lower()
    else:
        text = str(value)
    return re.sub(r"[^A-Za-z0-9._+-]", "_", text)


def _nested(key: str, value) -> dict:
    out = value
    for part in reversed(key.split(".")):
        out = {part: out}
    return out


def _validate_vary(vary, where: str = "vary") -> dict[str, list]:
    if vary is None:
        return {}
    if not isinstance(vary, dict):
        _fail(where, f"expected an object {{field: [values]}}, got {vary!r}")
    fields = _train_fields()
    from pbomac.algos.pbomac import PBOMACConfig

    algo_fields = {f.name for f in dataclasses.fields(PBOMACConfig)}
    out = {}
    for key, values in vary.items():
        w = f"{where}.{key}"
        head, _, tail = key.partition(".")
        if head in FIXED_KEYS:
            _fail(w, f"{head!r} cannot be varied (it comes from the spec's algos/seeds/benchmarks)")
        if head not in fields or (tail and head != "pbomac") or (head == "pbomac" and tail not in algo_fields):
            allowed = ", ".join(sorted(set(fields) - set(FIXED_KEYS)))
            _fail(w, f"not a config field; use a TrainConfig field ({allowed}) or pbomac.<field>")
        if not isinstance(values, list) or not values:
            _fail(w, f"expected a non-empty list of values, got {values!r}")
        labels = [_label_value(v) for v in values]
        if len(set(labels)) != len(labels):
            _fail(w, f"values must be distinct, got {values!r}")
        out[key] = list(values)
    return out


def validate_spec(spec: dict) -> dict:
    """Check the spec's shape (not yet the trial configs); returns it with defaults filled in."""
    if not isinstance(spec, dict):
        raise ConfigError(f"an experiment spec is a JSON object, got {type(spec).__name__}")
    unknown = sorted(k for k in spec if k not in SPEC_KEYS and not k.startswith("_"))
    if unknown:
        raise ConfigError(f"experiment spec: unknown field(s) {', '.join(unknown)}; known: {', '.join(SPEC_KEYS)}")
    name = spec.get("name")
    if not isinstance(name, str) or not _SAFE.match(name):
        _fail("name", f"expected a folder-safe name (letters, digits, . _ + -), got {name!r}")
    if not isinstance(spec.get("description", ""), str):
        _fail("description", "expected a string")

    benchmarks = spec.get("benchmarks")
    if not isinstance(benchmarks, list) or not benchmarks:
        _fail("benchmarks", f"expected a non-empty list of {{\"id\", \"config\", \"data\"}}, got {benchmarks!r}")
    seen = set()
    for i, b in enumerate(benchmarks):
        w = f"benchmarks[{i}]"
        if not isinstance(b, dict):
            _fail(w, f"expected an object with id, config and data, got {b!r}")
        extra = sorted(set(b) - set(BENCHMARK_KEYS))
        if extra:
            _fail(w, f"unknown key(s) {', '.join(extra)}; known: {', '.join(BENCHMARK_KEYS)}")
        bid = b.get("id")
        if not isinstance(bid, str) or not _SAFE.match(bid):
            _fail(f"{w}.id", f"expected a folder-safe label (letters, digits, . _ + -), got {bid!r}")
        if bid in seen:
            _fail(f"{w}.id", f"duplicate benchmark id {bid!r}")
        seen.add(bid)
        if "config" in b and not isinstance(b["config"], (dict, str)):
            _fail(f"{w}.config", f"expected a config object or a path, got {b['config']!r}")
        if not isinstance(b.get("data", ""), str):
            _fail(f"{w}.data", f"expected a dataset path or \"\", got {b['data']!r}")

    algos = spec.get("algos")
    if not isinstance(algos, list) or not algos or not all(isinstance(a, str) and a for a in algos):
        _fail("algos", f"expected a non-empty list of algorithm ids, got {algos!r}")
    if len(set(algos)) != len(algos):
        _fail("algos", f"duplicate algorithm ids in {algos!r}")
    known = _known_algos()
    if known is not None:
        bad = [a for a in algos if a not in known]
        if bad:
            _fail("algos", f"unknown algorithm id(s) {', '.join(map(repr, bad))}; known: {', '.join(known)}")
    elif "algo" not in _train_fields() and algos != ["pbomac"]:
        _fail("algos", "this version trains only 'pbomac' (no algorithm registry)")
    for a in algos:
        if not _SAFE.match(a):
            _fail("algos", f"algorithm id {a!r} is not folder-safe")

    seeds = spec.get("seeds")
    if (not isinstance(seeds, list) or not seeds
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        _fail("seeds", f"expected a non-empty list of integers >= 0, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        _fail("seeds", f"duplicate seeds in {seeds!r}")

    overrides = spec.get("overrides", {})
    if not isinstance(overrides, dict):
        _fail("overrides", f"expected a config object, got {overrides!r}")
    for key in ("algo", "seed"):
        if key in overrides:
            _fail(f"overrides.{key}", f"set {key}s through the spec's {key}s list")
    base = spec.get("base", {})
    if not isinstance(base, (dict, str)):
        _fail("base", f"expected a config object or a path to a config file, got {base!r}")
    vary = _validate_vary(spec.get("vary"))
    return {**spec, "description": spec.get("description", ""), "base": base, "overrides": overrides, "vary": vary}


# --------------------------------------------------------------------------------------------
# expansion into trials


def _resolve_data(bench: dict, cfg: dict, where: str, data_fn, check_paths: bool) -> str:
    data = bench.get("data", "") or cfg.get("data", "")
    if not data:
        try:
            data = data_fn(cfg.get("env", "point-robot-wind"))
        except ConfigError as exc:
            _fail(f"{where}.data", str(exc))
    path = Path(data).resolve()
    if check_paths and not path.exists():
        _fail(f"{where}.data", f"dataset {data!r} does not exist ({path})")
    return str(path)


def _check_trial(tid: str, cfg: dict) -> dict:
    """Validate one trial's config like ``pbomac train`` would, plus what depends on the env."""
    from pbomac.envs import get_family
    from pbomac.running.config import config_from_json, to_dict

    try:
        tc = config_from_json(cfg)
        family = get_family(tc.env, **tc.env_options)
        limit = getattr(tc, "train_task_limit", 0)
        if limit > len(family.train_tasks):
            raise ConfigError(f"train_task_limit={limit} exceeds the {len(family.train_tasks)} "
                              f"meta-training tasks of {tc.env}")
    except ConfigError as exc:
        raise ConfigError(f"experiment trial {tid}: {exc}") from None
    return to_dict(tc)


def expand_spec(spec: str | os.PathLike | dict, data_fn: Callable[[str], str] | None = None,
                check_paths: bool = True) -> list[dict]:
    """The spec's trials, each ``{"id", "algo", "benchmark", "seed", "vary", "config"}``, with
    every config validated (``config`` is the resolved TrainConfig as a JSON dict).

    ``data_fn`` replaces :func:`default_data` for benchmarks with ``"data": ""``;
    ``check_paths=False`` skips the check that every dataset exists."""
    from pbomac.running.config import merge

    spec = validate_spec(load_spec(spec))
    data_fn = data_fn or default_data
    has_algo = "algo" in _train_fields()
    base = _config_part(spec["base"], "base") if spec["base"] else {}
    vary = spec["vary"]
    grid = [dict(zip(vary, point)) for point in itertools.product(*vary.values())]
    trials, ids = [], set()
    for algo in spec["algos"]:
        for i, bench in enumerate(spec["benchmarks"]):
            where = f"benchmarks[{i}]"
            bench_cfg = _config_part(bench["config"], f"{where}.config") if "config" in bench else {}
            common = merge(merge(base, bench_cfg), spec["overrides"])
            data = _resolve_data(bench, common, where, data_fn, check_paths)
            for point in grid:
                cfg = common
                for key, value in point.items():
                    cfg = merge(cfg, _nested(key, value))
                parts = [f"{VARY_LABELS.get(k, k.split('.')[-1])}={_label_value(v)}" for k, v in point.items()]
                for seed in spec["seeds"]:
                    tid = "/".join([algo, bench["id"], *parts, f"seed{seed}"])
                    trial_cfg = merge(cfg, {"seed": seed, "data": data, **({"algo": algo} if has_algo else {})})
                    if tid in ids:
                        raise ConfigError(f"experiment spec: two trials share the id {tid!r}")
                    ids.add(tid)
                    trials.append({"id": tid, "algo": algo, "benchmark": bench["id"], "seed": seed,
                                   "vary": dict(point), "config": _check_trial(tid, trial_cfg)})
    return trials


# --------------------------------------------------------------------------------------------
# running


def trial_dir(exp_dir: str | os.PathLike, trial_id: str) -> Path:
    return Path(exp_dir) / TRIALS_DIR / Path(*trial_id.split("/"))


def is_finished(run_dir: str | os.PathLike) -> bool:
    """A run directory is finished iff it holds ``summary.json``."""
    return (Path(run_dir) / SUMMARY_FILE).is_file()


def run_trial(config: dict, out: str) -> dict:
    """The default trial: ``pbomac.running.train.train`` into ``out``, logging to ``out/trial.log``."""
    from pbomac.running.config import config_from_json
    from pbomac.running.train import train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / LOG_FILE, "a") as fh:
        def log(message):
            fh.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}\n")
            fh.flush()

        log(f"training {out}")
        summary = train(config_from_json(config), out, progress=False, log=log)
        log(f"finished: meta-test return {summary['meta_test']['return_mean']:.3f}")
    return summary


def _execute(trial_fn: TrialFn, config: dict, out: str) -> dict:
    """Run one trial, never raising: ``{"ok", "seconds", "meta_test_return", "error"}``."""
    t0 = time.time()
    try:
        summary = trial_fn(config, out)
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
        return {"ok": False, "seconds": time.time() - t0, "error": f"{type(exc).__name__}: {exc}",
                "traceback": tb}
    value = None
    if isinstance(summary, dict):
        value = summary.get("meta_test", {}).get("return_mean")
    return {"ok": True, "seconds": time.time() - t0, "meta_test_return": value}


def _finished_conflict(run: Path, config: dict) -> str | None:
    """Why a finished run directory does not hold this trial's config (``None`` if it does)."""
    from pbomac.running.config import config_from_json, to_dict

    try:
        previous = to_dict(config_from_json(json.loads((run / CONFIG_FILE).read_text())))
    except (OSError, ValueError, PbomacError):
        return None  # not a config we can compare: trust summary.json
    if previous != config:
        diff = sorted(k for k in set(previous) | set(config) if previous.get(k) != config.get(k))
        return (f"{run} is finished with a different config (fields {', '.join(diff)}); remove it "
                f"or choose another experiment name")
    return None


class _Book:
    """The trial records and ``experiment.json``, rewritten atomically after every change."""

    def __init__(self, exp_dir: Path, spec: dict, records: list[dict]):
        self.exp_dir, self.spec, self.records = exp_dir, spec, records

    def write(self) -> None:
        counts = {s: sum(r["status"] == s for r in self.records) for s in STATUSES}
        write_json(self.exp_dir / EXPERIMENT_FILE, {
            "name": self.spec["name"], "spec": self.spec, "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "counts": {k: v for k, v in counts.items() if v}, "trials": self.records})

    def finish(self, record: dict, result: dict) -> None:
        record["seconds"] = result.get("seconds")
        if result["ok"]:
            record.update(status="done", error=None, meta_test_return=result.get("meta_test_return"))
        else:
            record.update(status="failed", error=result["error"])
        self.write()


def _say(progress: bool, message: str) -> None:
    if progress:
        print(message, flush=True)


def _report(progress: bool, record: dict, k: int, total: int) -> None:
    if record["status"] == "done":
        value = record.get("meta_test_return")
        extra = f"meta-test {value:.2f}, " if isinstance(value, (int, float)) else ""
        _say(progress, f"[{k}/{total}] done    {record['id']} ({extra}{record['seconds']:.0f} s)")
    else:
        _say(progress, f"[{k}/{total}] FAILED  {record['id']}: {record['error']} (log: {record['dir']}/{LOG_FILE})")


def _init_ray(address: str | None, num_cpus: int | None, cpus_per_trial: float, progress: bool):
    """Import and start Ray (local unless ``address``); returns (ray, whether we started it)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError:
        raise ConfigError("Ray is not installed (pip install 'ray[tune]'); or run the experiment in-process "
                          "(ray_mode=False)") from None
    if ray.is_initialized():
        return ray, False
    kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=True,
                  logging_level="WARNING")
    if address is None:
        num_cpus = int(num_cpus or os.cpu_count() or 1)
        if cpus_per_trial > num_cpus:
            raise ConfigError(f"cpus_per_trial={cpus_per_trial} exceeds num_cpus={num_cpus}: no trial could start")
        ray.init(num_cpus=num_cpus, **kwargs)
    else:
        ray.init(address=address, **kwargs)
    _say(progress, f"ray: {ray.cluster_resources().get('CPU', 0):g} CPUs"
                   f"{' at ' + address if address else ' (local)'}")
    return ray, True


def run_experiment(spec: str | os.PathLike | dict, out_root: str | os.PathLike, address: str | None = None,
                   num_cpus: int | None = None, cpus_per_trial: float = 1, trial_fn: TrialFn | None = None,
                   progress: bool = True, ray_mode: bool = True, data_fn: Callable[[str], str] | None = None,
                   aggregate: bool = True) -> list[dict]:
    """Run every unfinished trial of ``spec`` into ``out_root/NAME/trials/<id>/``; returns the
    trial records (``status``: ``"done"``, ``"skipped"`` (finished before: not submitted) or
    ``"failed"`` (with ``error``)).

    Trials run as Ray tasks (``num_cpus=cpus_per_trial`` each) on a local Ray instance with
    ``num_cpus`` CPUs (default: all), on the cluster at ``address``, or on an already
    initialised Ray; ``ray_mode=False`` runs them one after the other in this process.
    ``trial_fn(config_dict, run_dir) -> summary`` defaults to :func:`run_trial`; it must be
    picklable for Ray. A failed trial does not stop the others; check :func:`failed`.
    Finally the experiment is aggregated (:func:`pbomac.running.aggregate.aggregate_experiment`).
    """
    raw = load_spec(spec)
    trials = expand_spec(raw, data_fn=data_fn)
    if not cpus_per_trial or cpus_per_trial <= 0:
        raise ConfigError(f"cpus_per_trial must be > 0, got {cpus_per_trial}")
    trial_fn = trial_fn or run_trial
    exp_dir = Path(out_root).resolve() / raw["name"]
    exp_dir.mkdir(parents=True, exist_ok=True)
    records = []
    for t in trials:
        run = trial_dir(exp_dir, t["id"])
        rec = {**t, "dir": str(run.relative_to(exp_dir)), "status": "pending", "error": None, "seconds": None}
        if is_finished(run):
            conflict = _finished_conflict(run, t["config"])
            rec.update(status="failed" if conflict else "skipped", error=conflict)
        records.append(rec)
    book = _Book(exp_dir, {k: v for k, v in raw.items()}, records)
    book.write()
    todo = [r for r in records if r["status"] == "pending"]
    skipped = sum(r["status"] == "skipped" for r in records)
    _say(progress, f"experiment {raw['name']}: {len(records)} trials, {skipped} finished before, "
                   f"{len(todo)} to run -> {exp_dir}")
    for r in records:
        if r["status"] == "failed":
            _say(progress, f"FAILED  {r['id']}: {r['error']}")
    try:
        if todo and ray_mode:
            _run_ray(book, todo, exp_dir, trial_fn, address, num_cpus, cpus_per_trial, progress)
        else:
            for k, rec in enumerate(todo, 1):
                _say(progress, f"[{k}/{len(todo)}] running {rec['id']}")
                book.finish(rec, _execute(trial_fn, rec["config"], str(exp_dir / rec["dir"])))
                _report(progress, rec, k, len(todo))
    finally:
        for rec in todo:
            if rec["status"] == "pending":
                rec["status"] = "interrupted"
        book.write()
    if aggregate:
        from pbomac.running.aggregate import aggregate_experiment

        try:
            result = aggregate_experiment(exp_dir)
            _say(progress, f"aggregated {result['finished']} finished trials: {', '.join(result['files'])}")
        except PbomacError as exc:
            _say(progress, f"aggregation skipped: {exc}")
    return records


def _run_ray(book: _Book, todo: list[dict], exp_dir: Path, trial_fn: TrialFn, address, num_cpus,
             cpus_per_trial, progress: bool) -> None:
    ray, started = _init_ray(address, num_cpus, cpus_per_trial, progress)
    try:
        remote = ray.remote(num_cpus=cpus_per_trial, max_retries=0)(_execute)
        fn_ref = ray.put(trial_fn)
        pending = {remote.remote(fn_ref, rec["config"], str(exp_dir / rec["dir"])): rec for rec in todo}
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
                book.finish(rec, result)
                _report(progress, rec, k, len(todo))
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
    finally:
        if started:
            ray.shutdown()


def failed(records: list[dict]) -> list[dict]:
    """The failed trials (a command running an experiment exits non-zero when there are any)."""
    return [r for r in records if r["status"] != "done" and r["status"] != "skipped"]


def load_experiment(exp_dir: str | os.PathLike) -> dict:
    """``experiment.json`` of an experiment folder."""
    from pbomac.errors import RunDirError

    return read_json_object(Path(exp_dir) / EXPERIMENT_FILE, "experiment record (not an experiment folder?)",
                            RunDirError)
