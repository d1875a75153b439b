"""Experiments: a JSON spec expanded into trials (algorithms x benchmarks x vary-grid x seeds),
each trained into its own ordinary run directory, in parallel through Ray or in-process.

Spec format (``src/pbomac/presets/experiments/*.json``, linked as ``configs/experiments/``)::

    {
      "name": "overfitting-point-robot-wind",          # folder name under OUT_ROOT
      "description": "...",                            # optional, free text
      "base": {...} | "x" | "x.json",                  # optional: defaults under every benchmark
      "benchmarks": [{"id": "point-robot-wind",        # label in trial ids, tables and figures
                      "config": "point-robot-wind",  # preset name, path or config dict
                      "data": "",                      # dataset path; "" = default_data(env)
                      "overrides": {"steps": 20000},   # optional: this benchmark's own overrides
                      "algo_configs": {"pbomac-latent": "point-robot-wind-latent"}}],
                                                       # optional: an algorithm's own config here
      "algos": ["pbomac", "mt-td3bc"],                 # algorithm ids (pbomac.algos.registry)
      "seeds": [0, 1, 2],
      "vary": {"train_task_limit": [2, 5, 10]},        # optional: grid over extra config fields
      "overrides": {"steps": 4000},                    # optional: merged into every trial
      "select": {"vary": {"pbomac.lambda_ratio": [1, 8, 64]},   # optional: settings chosen on
                 "validation_tasks": 3,                # validation tasks (the last K training tasks),
                 "metric": "meta_test_return",         # never on the meta-test tasks
                 "seeds": [0], "algos": ["pbomac"],    # (default: the spec's first seed, every algo
                 "benchmarks": ["point-robot-wind"],   #  and benchmark); or a list of such blocks
                 "at": {"meta_test.adapt_trajectories": 1}}  # optional: the validation trials' fixed settings
    }

A trial's config is ``base < benchmark config < overrides < benchmark overrides < one vary
point < {algo, seed, data}`` (deep merges, later wins). A vary key is a TrainConfig field or a dotted
``SECTION.FIELD`` (``meta_test.adapt_trajectories``, ``pbomac.lambda_ratio``, ...); ``algo``, ``seed``,
``env`` and ``data`` come from their own spec entries and cannot be varied. Trial ids read
``<algo>/<benchmark>/<key>=<value>/.../seed<S>`` (the key of ``train_task_limit`` is written ``tasks``),
e.g. ``pbomac/point-robot-wind/tasks=5/seed0``.

With ``select``, each (algorithm in ``select.algos``, benchmark in ``select.benchmarks``; each pair
in one block at most) first runs one validation trial
per ``select.vary`` point and select seed, with ``validation_tasks = K``: meta-trained without
the last ``K`` training tasks and meta-tested on them. The point with the best mean ``metric``
(:data:`METRICS`) is chosen, and the experiment's own trials then meta-train on all training tasks
with it and meta-test once on the meta-test tasks. Each chosen key is recorded in the trial's
``certificate.choices`` with the validation tasks it looked at (disjoint from the meta-test
tasks, so the certificates do not pay for it). Validation trials live under ``trials/select/``;
``experiment.json`` holds them and the choice under ``selection``.

Trials whose configs differ in ``meta_test`` only (a grid over ``meta_test.adapt_steps``, say)
meta-train once: the first runs in full, the others then meta-test its final state under their
own ``meta_test`` (:func:`retest_trial`), and their summaries name it under ``meta_trained_by``.

A benchmark without tasks to validate on (Fwd-Back meta-tests on its two training tasks) can take
the choice of a block with one benchmark: ``"apply_to": ["cheetah-dir"]`` gives the block's
algorithms there the point chosen on the block's benchmark. The choice then looked at another
task family's data only (``certificate.choices`` names its ``env``), so it is free as well.

A ``base`` or benchmark ``config`` that is a name (no ``/``, no ``.json``) is the packaged train
preset of that name (:mod:`pbomac.presets`); a relative path resolves against the current working
directory, or else against the spec file's folder. A relative ``data`` path resolves against the
current working directory. Trial configs hold absolute paths, so Ray workers with another working
directory read the same files.

Layout of ``OUT_ROOT/NAME``: ``experiment.json`` (the spec, every trial's config, folder and
status, rewritten atomically as trials finish), ``trials/<trial id>/`` (one run directory per
trial, with ``trial.log``), and the aggregates written by :mod:`pbomac.running.aggregate`
(``results.md``, ``results.csv``, ``curves.png``, ``overfitting.png``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import json
import os
import re
import time
import traceback
import typing
from pathlib import Path
from typing import Callable

from pbomac.algos.checks import MAX_SEED
from pbomac.algos.registry import ALGORITHMS
from pbomac.errors import ConfigError, PbomacError
from pbomac.io import read_json_object, write_json
from pbomac.running.aggregate import EXPERIMENT_FILE, aggregate_experiment

TRIALS_DIR, LOG_FILE = "trials", "trial.log"
SUMMARY_FILE, CONFIG_FILE = "summary.json", "config.json"
SPEC_KEYS = ("name", "description", "base", "benchmarks", "algos", "seeds", "vary", "overrides", "select")
SELECT_KEYS = ("vary", "validation_tasks", "metric", "seeds", "algos", "benchmarks", "apply_to", "at")
SELECT_DIR = "select"  # validation trials: trials/select/<algo>/<benchmark>/...
BENCHMARK_KEYS = ("id", "config", "data", "overrides", "algo_configs")
FIXED_KEYS = ("algo", "seed", "env", "data")  # set by their own spec entries, never varied
VARY_LABELS = {  # short names of vary keys in trial ids
    "train_task_limit": "tasks",
    "meta_test.adapt_trajectories": "K",
    "meta_test.adapt_data": "context",
}
STATUSES = ("pending", "done", "skipped", "failed", "interrupted")
_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")

TrialFn = Callable[[dict, str], "dict | None"]


# --------------------------------------------------------------------------------------------
# data hook


def default_data(env: str, env_options: dict | None = None) -> str:
    """The dataset a benchmark with ``"data": ""`` trains on: :func:`pbomac.data.cache.default_dataset_for`
    its env and ``env_options`` (our cached expert data, the authors' under ``PBOMAC_OFFICIAL_DATA``,
    Point-Robot-Wind's collected on first use, a non-default Point-Robot-Wind family's own scripted
    data), as ``pbomac train`` without ``--data`` would; collections log a line, without a progress bar."""
    from pbomac.data.cache import default_dataset_for

    return default_dataset_for(env, env_options or {}, progress=False)


# --------------------------------------------------------------------------------------------
# spec loading and validation


def _keys(keys) -> str:
    """The keys of a spec object as a message shows them (one line, whatever they hold)."""
    from pbomac.running.config import shown_key

    return ", ".join(shown_key(k) for k in keys)


def _fail(where: str, message: str) -> typing.NoReturn:
    raise ConfigError(f"experiment spec field {where}: {message}")


def load_spec(spec: str | os.PathLike | dict) -> dict:
    """The spec as a dict (a path is read as JSON, a name is the packaged spec of that name:
    :func:`pbomac.presets.spec_path`); ``_path`` records where it came from."""
    if isinstance(spec, dict):
        return dict(spec)
    from pbomac.presets import spec_path

    path = spec_path(spec)
    data = read_json_object(path, "experiment spec", ConfigError)
    data["_path"] = str(path)
    return data


def _train_fields() -> dict[str, typing.Any]:
    from pbomac.running.config import TrainConfig

    return {f.name: f for f in dataclasses.fields(TrainConfig)}


def _config_part(value, where: str, spec: dict) -> dict:
    """A config dict, or the JSON preset it names: a packaged preset's name, or a path relative to
    the working directory or else to the spec file's folder."""
    from pbomac.running.config import load_config_file, upgrade

    try:
        if isinstance(value, dict):
            return upgrade(value)
        if isinstance(value, str) and value:
            from pbomac.presets import config_path

            folder = Path(spec["_path"]).parent if spec.get("_path") else None
            return upgrade(load_config_file(config_path(value, folder).resolve()))
    except ConfigError as exc:
        _fail(where, str(exc))
    _fail(where, f"expected a config object, a preset name or a path to a config file, got {value!r}")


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
    from pbomac.running.config import SECTIONS, moved_key

    fields = _train_fields()
    out = {}
    for given, values in vary.items():
        w = f"{where}.{_keys([given])}"
        key = moved_key(given)  # a field of the earlier layout varies the field it became
        head, _, tail = key.partition(".")
        if head in FIXED_KEYS:
            _fail(w, f"{head!r} cannot be varied (it comes from the spec's algos/seeds/benchmarks)")
        section_fields = {f.name for f in dataclasses.fields(SECTIONS[head])} if head in SECTIONS else set()
        if head not in fields or bool(tail) != (head in SECTIONS) or (tail and tail not in section_fields):
            allowed = ", ".join(sorted(set(fields) - set(FIXED_KEYS) - set(SECTIONS)))
            _fail(
                w,
                f"not a config field; use a TrainConfig field ({allowed}) or SECTION.FIELD with SECTION "
                f"one of {', '.join(SECTIONS)}",
            )
        if not isinstance(values, list) or not values:
            _fail(w, f"expected a non-empty list of values, got {values!r}")
        labels = [_label_value(v) for v in values]
        if len(set(labels)) != len(labels):
            _fail(w, f"values must be distinct, got {values!r}")
        out[key] = list(values)
    return out


def _block_benchmarks(block: dict, known: list):
    """The benchmarks a select block chooses on: its own list, by default every benchmark it does not
    hand its choice to (``apply_to``)."""
    apply_to = block.get("apply_to", [])
    return block.get("benchmarks", [b for b in known if not isinstance(apply_to, list) or b not in apply_to])


def only_benchmarks(spec: dict, ids: list[str]) -> dict:
    """``spec`` restricted to the benchmarks ``ids`` (same trial ids and configs, so a later run of
    the whole spec skips what this one finished)."""
    known = [b.get("id") for b in spec.get("benchmarks", []) if isinstance(b, dict)]
    unknown = [i for i in ids if i not in known]
    if unknown:
        raise ConfigError(
            f"no benchmark(s) {', '.join(unknown)} in experiment {spec.get('name')!r}; "
            f"it has {', '.join(map(str, known))}"
        )
    out = {**spec, "benchmarks": [b for b in spec["benchmarks"] if b.get("id") in ids]}
    if "select" in spec:
        blocks = spec["select"] if isinstance(spec["select"], list) else [spec["select"]]
        kept = []
        for block in blocks:
            if isinstance(block, dict) and isinstance(block.get("apply_to"), list):
                targets = [b for b in block["apply_to"] if b in ids]
                source = _block_benchmarks(block, known)
                if targets and isinstance(source, list) and not set(source) <= set(ids):
                    raise ConfigError(
                        f"{', '.join(targets)} take(s) settings chosen on {', '.join(map(str, source))}: "
                        f"add {', '.join(map(str, source))} to --benchmarks"
                    )
                block = {**block, "apply_to": targets}
            if isinstance(block, dict) and isinstance(block.get("benchmarks"), list):
                block = {**block, "benchmarks": [b for b in block["benchmarks"] if b in ids]}
                if not block["benchmarks"]:
                    continue
            kept.append(block)
        out["select"] = kept
    return out


def _check_bare_label(bid: str, where: str) -> None:
    """A benchmark without ``config`` runs the default config (point-robot-wind); an id that names
    another benchmark or preset, or nearly does (a typo), would then run the wrong one silently."""
    import difflib

    from pbomac.envs import DESCRIPTIONS
    from pbomac.presets import train_presets

    names = sorted(set(DESCRIPTIONS) | set(train_presets()))
    close = difflib.get_close_matches(bid, names, n=1, cutoff=0.8)
    if close and close[0] != "point-robot-wind":
        _fail(
            f"{where}",
            f"id {bid!r} has no config, so it would run the default point-robot-wind config, not "
            f'{close[0]!r}; give "config": {json.dumps(close[0])} (pbomac presets lists the presets)',
        )


def validate_spec(spec: dict) -> dict:
    """Check the spec's shape (not yet the trial configs); returns it with defaults filled in."""
    if not isinstance(spec, dict):
        raise ConfigError(f"an experiment spec is a JSON object, got {type(spec).__name__}")
    unknown = sorted(k for k in spec if k not in SPEC_KEYS and not k.startswith("_"))
    if unknown:
        raise ConfigError(f"experiment spec: unknown field(s) {_keys(unknown)}; known: {', '.join(SPEC_KEYS)}")
    name = spec.get("name")
    if not isinstance(name, str) or not _SAFE.match(name):
        _fail("name", f"expected a folder-safe name (letters, digits, . _ + -), got {name!r}")
    if not isinstance(spec.get("description", ""), str):
        _fail("description", "expected a string")

    algos = spec.get("algos")
    if not isinstance(algos, list) or not algos or not all(isinstance(a, str) and a for a in algos):
        _fail("algos", f"expected a non-empty list of algorithm ids, got {algos!r}")
    if len(set(algos)) != len(algos):
        _fail("algos", f"duplicate algorithm ids in {algos!r}")
    bad = [a for a in algos if a not in ALGORITHMS]
    if bad:
        _fail("algos", f"unknown algorithm id(s) {', '.join(map(repr, bad))}; known: {', '.join(ALGORITHMS)}")
    for a in algos:
        if not _SAFE.match(a):
            _fail("algos", f"algorithm id {a!r} is not folder-safe")

    benchmarks = spec.get("benchmarks")
    if not isinstance(benchmarks, list) or not benchmarks:
        _fail("benchmarks", f'expected a non-empty list of {{"id", "config", "data"}}, got {benchmarks!r}')
    seen = set()
    for i, b in enumerate(benchmarks):
        w = f"benchmarks[{i}]"
        if not isinstance(b, dict):
            _fail(w, f"expected an object with id, config and data, got {b!r}")
        extra = sorted(set(b) - set(BENCHMARK_KEYS))
        if extra:
            _fail(w, f"unknown key(s) {_keys(extra)}; known: {', '.join(BENCHMARK_KEYS)}")
        bid = b.get("id")
        if not isinstance(bid, str) or not _SAFE.match(bid):
            _fail(f"{w}.id", f"expected a folder-safe label (letters, digits, . _ + -), got {bid!r}")
        if bid in seen:
            _fail(f"{w}.id", f"duplicate benchmark id {bid!r}")
        seen.add(bid)
        if "config" in b and not isinstance(b["config"], (dict, str)):
            _fail(f"{w}.config", f"expected a config object or a path, got {b['config']!r}")
        if "config" not in b:
            _check_bare_label(bid, w)
        if not isinstance(b.get("data", ""), str):
            _fail(f"{w}.data", f'expected a dataset path or "", got {b["data"]!r}')
        if not isinstance(b.get("overrides", {}), dict) or {"algo", "seed"} & set(b.get("overrides", {})):
            _fail(f"{w}.overrides", f"expected a config object without algo or seed, got {b['overrides']!r}")
        per_algo = b.get("algo_configs", {})
        if not isinstance(per_algo, dict) or not all(isinstance(c, (dict, str)) for c in per_algo.values()):
            _fail(f"{w}.algo_configs", f"expected {{algorithm id: config object or path}}, got {per_algo!r}")
        stray = sorted(set(per_algo) - set(algos))
        if stray:
            _fail(f"{w}.algo_configs", f"algorithm(s) {_keys(stray)} not in the spec's algos")

    seeds = spec.get("seeds")
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_SEED for s in seeds)
    ):
        _fail("seeds", f"expected a non-empty list of integers in [0, {MAX_SEED}], got {seeds!r}")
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
    select = _validate_select(spec.get("select"), vary, algos, seeds, [b["id"] for b in benchmarks])
    return {
        **spec,
        "description": spec.get("description", ""),
        "base": base,
        "overrides": overrides,
        "vary": vary,
        "select": select,
    }


def _normalised(summary: dict):
    """``(meta-test - random) / (behaviour - random)`` of one run (random 0, data 1)."""
    test, data, rand = (summary.get(k, {}).get("return_mean") for k in ("meta_test", "behaviour", "random"))
    if None in (test, data, rand) or not data - rand:
        return None
    return (test - rand) / (data - rand)


def _max_per_task_bound(summary: dict):
    values = [r["value"] for r in (summary.get("bound") or {}).get("per_task", []) if "value" in r]
    return max(values) if values else None


METRICS = {  # name: (sense, value of a validation run's summary.json)
    "meta_test_return": ("max", lambda s: s.get("meta_test", {}).get("return_mean")),
    "normalised_return": ("max", _normalised),
    "per_task_bound": ("min", _max_per_task_bound),
}


def _validate_select(select, vary: dict, algos: list, seeds: list, benchmarks: list) -> list[dict]:
    """The ``select`` block(s) with their defaults: a list (empty when the spec has none). Each
    (algorithm, benchmark) pair is chosen by at most one block."""
    if select is None:
        return []
    blocks = select if isinstance(select, list) else [select]
    out: list[dict] = []
    owner: dict[tuple, str] = {}
    for i, block in enumerate(blocks):
        w = f"select[{i}]" if isinstance(select, list) else "select"
        out.append(_validate_block(block, w, vary, algos, seeds, benchmarks))
        for pair in itertools.product(out[-1]["algos"], out[-1]["benchmarks"] + out[-1]["apply_to"]):
            if pair in owner:
                _fail(w, f"{pair[0]} on {pair[1]} is already chosen by {owner[pair]}")
            owner[pair] = w
    return out


def _names(value) -> bool:
    """Whether ``value`` is a list of strings (ids; a list inside one cannot be compared as a set)."""
    return isinstance(value, list) and all(isinstance(v, str) for v in value)


def _validate_block(block, w: str, vary: dict, algos: list, seeds: list, benchmarks: list) -> dict:
    if not isinstance(block, dict):
        _fail(w, f"expected an object with {', '.join(SELECT_KEYS)}, got {block!r}")
    unknown = sorted(set(block) - set(SELECT_KEYS))
    if unknown:
        _fail(w, f"unknown key(s) {_keys(unknown)}; known: {', '.join(SELECT_KEYS)}")
    grid = _validate_vary(block.get("vary"), f"{w}.vary")
    if not grid:
        _fail(f"{w}.vary", "expected a non-empty grid {field: [values]} to choose from")
    both = sorted(set(grid) & set(vary))
    if both:
        _fail(f"{w}.vary", f"{', '.join(both)} cannot be both varied and selected")
    k = block.get("validation_tasks")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        _fail(f"{w}.validation_tasks", f"expected an integer >= 1 (the last K training tasks), got {k!r}")
    metric = block.get("metric", "meta_test_return")
    if not isinstance(metric, str) or metric not in METRICS:
        _fail(f"{w}.metric", f"unknown metric {metric!r}; known: {', '.join(METRICS)}")
    sel_seeds = block.get("seeds", seeds[:1])
    if (
        not isinstance(sel_seeds, list)
        or not sel_seeds
        or not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in sel_seeds)
        or len(set(sel_seeds)) != len(sel_seeds)
    ):
        _fail(f"{w}.seeds", f"expected a non-empty list of distinct integers >= 0, got {sel_seeds!r}")
    sel_algos = block.get("algos", list(algos))
    if not _names(sel_algos) or not sel_algos or not set(sel_algos) <= set(algos):
        _fail(f"{w}.algos", f"expected a non-empty list of the spec's algos {algos}, got {sel_algos!r}")
    apply_to = block.get("apply_to", [])
    sel_benchmarks = _block_benchmarks(block, benchmarks)
    if not _names(sel_benchmarks) or not sel_benchmarks or not set(sel_benchmarks) <= set(benchmarks):
        _fail(
            f"{w}.benchmarks",
            f"expected a non-empty list of the spec's benchmark ids {benchmarks}, got {sel_benchmarks!r}",
        )
    if not _names(apply_to) or not set(apply_to) <= set(benchmarks) or set(apply_to) & set(sel_benchmarks):
        _fail(
            f"{w}.apply_to",
            f"expected a list of the spec's other benchmark ids (not in {w}.benchmarks), got {apply_to!r}",
        )
    if apply_to and len(sel_benchmarks) != 1:
        _fail(f"{w}.apply_to", f"a choice applied to other benchmarks is made on one benchmark, not {sel_benchmarks}")
    at = block.get("at", {})
    if not isinstance(at, dict):
        _fail(f"{w}.at", f"expected an object {{field: value}} (the validation trials' fixed settings), got {at!r}")
    at = {k: v[0] for k, v in _validate_vary({k: [v] for k, v in at.items()}, f"{w}.at").items()}
    if set(at) & set(grid):
        _fail(f"{w}.at", f"{', '.join(sorted(set(at) & set(grid)))} cannot be both fixed and selected")
    return {
        "at": at,
        "vary": grid,
        "validation_tasks": k,
        "metric": metric,
        "seeds": sel_seeds,
        "algos": sel_algos,
        "benchmarks": sel_benchmarks,
        "apply_to": list(apply_to),
    }


# --------------------------------------------------------------------------------------------
# expansion into trials


def _resolve_data(bench: dict, cfg: dict, where: str, data_fn, check_paths: bool) -> str:
    data = bench.get("data", "") or cfg.get("data", "")
    if not data:
        env, options = cfg.get("env", "point-robot-wind"), cfg.get("env_options") or {}
        try:  # the default hook reads the family's options; a caller's data_fn(env) replaces it whole
            data = default_data(env, options) if data_fn is default_data else data_fn(env)
        except ConfigError as exc:
            _fail(f"{where}.data", str(exc))
    from pbomac.data import is_minari_ref

    if is_minari_ref(data):  # a local Minari dataset: resolved on each worker (MINARI_DATASETS_PATH)
        return data
    try:
        path = Path(data).resolve()
    except (RuntimeError, OSError) as exc:  # a symlink loop (RuntimeError before Python 3.13)
        _fail(f"{where}.data", f"cannot resolve {data!r} ({exc})")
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
        from pbomac.running.setup import run_tasks

        run_tasks(tc, family)
    except ConfigError as exc:
        raise ConfigError(f"experiment trial {tid}: {exc}") from None
    return to_dict(tc)


def _benchmarks(spec: dict, data_fn, check_paths: bool):
    """``(benchmark entry, {algorithm or None: its config without trial keys}, its dataset path)``
    for each benchmark: ``None`` maps to the benchmark's ``config``, an algorithm of
    ``algo_configs`` to its own config there (same env, same data; ``overrides`` apply to both)."""
    from pbomac.running.config import merge

    base = _config_part(spec["base"], "base", spec) if spec["base"] else {}
    overrides = _config_part(spec["overrides"], "overrides", spec)
    for i, bench in enumerate(spec["benchmarks"]):
        where = f"benchmarks[{i}]"
        bench_overrides = _config_part(bench.get("overrides", {}), f"{where}.overrides", spec)
        sources = {None: (bench.get("config"), f"{where}.config")}
        sources.update({a: (c, f"{where}.algo_configs.{a}") for a, c in bench.get("algo_configs", {}).items()})
        configs: dict[str | None, dict] = {}
        for algo, (source, at) in sources.items():
            bench_cfg = _config_part(source, at, spec) if source is not None else {}
            configs[algo] = merge(merge(merge(base, bench_cfg), overrides), bench_overrides)
        common = configs[None]
        for algo, cfg in configs.items():
            if cfg.get("env", "point-robot-wind") != common.get("env", "point-robot-wind"):
                _fail(
                    f"{where}.algo_configs.{algo}",
                    f"env {cfg.get('env')!r} is not the benchmark's {common.get('env')!r}",
                )
        yield bench, configs, _resolve_data(bench, common, where, data_fn, check_paths)


def _grid(vary: dict) -> list[dict]:
    return [dict(zip(vary, point, strict=True)) for point in itertools.product(*vary.values())]


def _apply(cfg: dict, point: dict) -> dict:
    from pbomac.running.config import merge

    for key, value in point.items():
        cfg = merge(cfg, _nested(key, value))
    return cfg


def _labels(point: dict) -> list[str]:
    return [f"{VARY_LABELS.get(k, k.split('.')[-1])}={_label_value(v)}" for k, v in point.items()]


def _trials(
    spec: dict,
    data_fn,
    check_paths: bool,
    prefix: tuple,
    grid: list[dict],
    seeds: list,
    algos: list,
    extra: Callable[[str, str, dict], "dict | None"],
) -> list[dict]:
    """Trials ``prefix/<algo>/<benchmark>/<point>/seed<S>``; ``extra(algo, benchmark, cfg)`` gives the
    config a trial starts from (``None``: the pair has no trials yet)."""
    from pbomac.running.config import merge

    trials, ids = [], set()
    benches = list(_benchmarks(spec, data_fn, check_paths))
    for algo in algos:
        for bench, configs, data in benches:
            start = extra(algo, bench["id"], configs.get(algo, configs[None]))
            if start is None:
                continue
            for point in grid:
                cfg = _apply(start, point)
                for seed in seeds:
                    tid = "/".join([*prefix, algo, bench["id"], *_labels(point), f"seed{seed}"])
                    trial_cfg = merge(cfg, {"seed": seed, "data": data, "algo": algo})
                    if tid in ids:
                        raise ConfigError(f"experiment spec: two trials share the id {tid!r}")
                    ids.add(tid)
                    trials.append(
                        {
                            "id": tid,
                            "algo": algo,
                            "benchmark": bench["id"],
                            "seed": seed,
                            "vary": dict(point),
                            "config": _check_trial(tid, trial_cfg),
                        }
                    )
    return trials


def expand_selection(
    spec: str | os.PathLike | dict, data_fn: Callable[..., str] | None = None, check_paths: bool = True
) -> list[dict]:
    """The validation trials of the spec's ``select`` blocks (none without one): every grid point
    and select seed of each selected (algorithm, benchmark), with ``validation_tasks = K``."""
    spec = validate_spec(load_spec(spec))
    trials = []
    for block in spec["select"]:

        def start(algo, bench, cfg, block=block):
            from pbomac.running.config import merge

            if bench not in block["benchmarks"]:
                return None
            cfg = _apply(cfg, block["at"])
            return merge(cfg, {"validation_tasks": block["validation_tasks"], "test_tasks": "", "test_data": ""})

        trials += _trials(
            spec,
            data_fn or default_data,
            check_paths,
            (SELECT_DIR,),
            _grid(block["vary"]),
            block["seeds"],
            block["algos"],
            start,
        )
    return trials


def choose(spec: dict, records: list[dict], exp_dir: str | os.PathLike) -> dict | None:
    """The selection from the finished validation trials ``records``: per selected (algorithm,
    benchmark), each grid point's mean ``metric`` over its seeds and the best point (``chosen``,
    ``None`` until every point has all its seeds). Ties go to the first point in grid order."""
    spec = validate_spec(load_spec(spec))
    if not spec["select"]:
        return None
    groups = []
    for block in spec["select"]:
        sense, value_of = METRICS[block["metric"]]
        for algo in block["algos"]:
            for bench in (b["id"] for b in spec["benchmarks"] if b["id"] in block["benchmarks"]):
                scores: list[dict[str, typing.Any]]
                scores, tasks, env = [], None, None
                for point in _grid(block["vary"]):
                    recs = [r for r in records if r["algo"] == algo and r["benchmark"] == bench and r["vary"] == point]
                    values, missing = [], []
                    for r in recs:
                        summary = _summary(Path(exp_dir) / r["dir"])
                        value = value_of(summary) if summary else None
                        if value is None:
                            missing.append(r["id"])
                        else:
                            assert summary is not None  # the value came from it
                            values.append(float(value))
                            tasks = summary.get("meta_test", {}).get("tasks", tasks)
                            env = summary.get("env", env)
                    scores.append(
                        {
                            "point": point,
                            "mean": sum(values) / len(values) if values else None,
                            "seeds": len(values),
                            "missing": missing,
                        }
                    )
                complete = all(not sc["missing"] and sc["seeds"] for sc in scores)
                pick = min if sense == "min" else max
                best = pick(scores, key=lambda sc: sc["mean"]) if complete else None
                group = {
                    "algo": algo,
                    "benchmark": bench,
                    "env": env,
                    "grid": block["vary"],
                    "at": block["at"],
                    "metric": block["metric"],
                    "sense": sense,
                    "validation_tasks": block["validation_tasks"],
                    "seeds": block["seeds"],
                    "chosen": dict(best["point"]) if best else None,
                    "validation_task_ids": list(tasks or []),
                    "scores": scores,
                }
                groups.append(group)
                # a benchmark without tasks to validate on takes the choice made here
                groups += [{**group, "benchmark": target, "applied_from": bench} for target in block["apply_to"]]
    first = spec["select"][0]
    return {
        "metric": first["metric"],
        "sense": METRICS[first["metric"]][0],
        "validation_tasks": first["validation_tasks"],
        "groups": groups,
    }


def _summary(run: Path) -> dict | None:
    try:
        return json.loads((run / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return None


def _with_choice(cfg: dict, group: dict, metric: str) -> dict:
    """``cfg`` with the chosen point, and each chosen key in ``certificate.choices`` with the
    validation tasks it was chosen on, replacing a preset's entry of the same name that records the
    tasks it was made on (an earlier selection, superseded); an entry of that name without
    ``tasks`` (made on unrecorded data: possibly the certified tasks, as the Half-Cheetah-Vel
    settings first picked on its meta-test tasks) stays, and keeps paying its ``ln(candidates)``."""
    from pbomac.running.config import merge

    names = {k.split(".")[-1] for k in group["chosen"]}
    old = [c for c in cfg.get("certificate", {}).get("choices", []) if c.get("name") not in names or not c.get("tasks")]
    ids = group["validation_task_ids"]
    source = group.get("applied_from")
    where = f"validation tasks {ids} of {source}" if source else f"validation tasks {ids}"
    at = "".join(f", at {k} = {json.dumps(v)}" for k, v in group.get("at", {}).items())
    new = [
        {
            "name": k.split(".")[-1],
            "candidates": len(values),
            "tasks": list(ids),
            **({"env": group["env"]} if source and group.get("env") else {}),
            "chosen_on": f"{where} by {metric}{at} (experiment select)",
        }
        for k, values in group["grid"].items()
    ]
    return merge(_apply(cfg, group["chosen"]), {"certificate": {"choices": old + new}})


def expand_spec(
    spec: str | os.PathLike | dict,
    data_fn: Callable[..., str] | None = None,
    check_paths: bool = True,
    selection: dict | None = None,
) -> list[dict]:
    """The spec's trials, each ``{"id", "algo", "benchmark", "seed", "vary", "config"}`` (plus
    ``"selected"`` where a setting was chosen), with every config validated (``config`` is the
    resolved TrainConfig as a JSON dict).

    With a ``select`` block, the trials of a selected (algorithm, benchmark) exist only once
    ``selection`` (:func:`choose`) has chosen its point. ``data_fn`` replaces :func:`default_data`
    for benchmarks with ``"data": ""``; ``check_paths=False`` skips the check that every dataset
    exists."""
    spec = validate_spec(load_spec(spec))
    selected = {pair for b in spec["select"] for pair in itertools.product(b["algos"], b["benchmarks"] + b["apply_to"])}
    chosen = {(g["algo"], g["benchmark"]): g for g in (selection or {}).get("groups", []) if g["chosen"]}

    def start(algo, bench, cfg):
        if (algo, bench) not in selected:
            return cfg
        group = chosen.get((algo, bench))
        return _with_choice(cfg, group, group["metric"]) if group else None

    trials = _trials(
        spec, data_fn or default_data, check_paths, (), _grid(spec["vary"]), spec["seeds"], spec["algos"], start
    )
    for t in trials:
        group = chosen.get((t["algo"], t["benchmark"]))
        if group:
            t["selected"] = dict(group["chosen"])
    return trials


# --------------------------------------------------------------------------------------------
# running


def trial_dir(exp_dir: str | os.PathLike, trial_id: str) -> Path:
    return Path(exp_dir) / TRIALS_DIR / Path(*trial_id.split("/"))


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
    ``pbomac.running.train.retest`` of ``trained``'s final state into ``out``."""
    from pbomac.running.config import config_from_json
    from pbomac.running.train import retest

    with _trial_log(Path(out)) as log:
        log(f"meta-testing {out} on the meta-training of {trained}")
        summary = retest(config_from_json(config), trained, out, log=log)
        log(f"finished: meta-test return {summary['meta_test']['return_mean']:.3f}")
    return summary


def _training_key(config: dict) -> str:
    """What a trial's meta-training depends on: its config but the ``meta_test`` section."""
    return json.dumps({k: v for k, v in config.items() if k != "meta_test"}, sort_keys=True)


def shared_meta_training(records: list[dict]) -> dict[str, dict]:
    """``{id: record}``: for each pending record whose config equals another record's but in
    ``meta_test`` (a grid over meta-test settings), the record whose meta-training it reuses: one
    finished before if there is one, else the group's first pending record."""
    groups: dict[str, list[dict]] = {}
    for r in records:
        if r["status"] in ("pending", "skipped"):
            groups.setdefault(_training_key(r["config"]), []).append(r)
    shared = {}
    for group in groups.values():
        base = next((r for r in group if r["status"] == "skipped"), group[0])
        shared.update({r["id"]: base for r in group if r is not base and r["status"] == "pending"})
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
    lock = run / ".lock"  # pbomac.running.train.LOCK_FILE (train imports JAX; this runs first)
    try:
        words = lock.read_text().split()
    except OSError:
        return
    if not ray.is_initialized() or len(words) < 2 or words[1] == socket.gethostname():
        return
    alive = {n.get("NodeManagerHostname") for n in ray.nodes() if n.get("Alive")}
    if words[1] not in alive:
        lock.unlink(missing_ok=True)


def _execute(trial_fn: TrialFn, config: dict, out: str) -> dict:
    """Run one trial, never raising: ``{"ok", "seconds", "meta_test_return", "error"}``."""
    t0 = time.time()
    _release_lock_of_a_lost_node(Path(out))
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
        return {"ok": False, "seconds": time.time() - t0, "error": f"{type(exc).__name__}: {exc}", "traceback": tb}
    value = None
    if isinstance(summary, dict):
        value = summary.get("meta_test", {}).get("return_mean")
    return {"ok": True, "seconds": time.time() - t0, "meta_test_return": value}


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
    experiment's trials, and under ``selection`` the validation trials and the choice."""

    def __init__(self, exp_dir: Path, spec: dict, records: list[dict]):
        self.exp_dir, self.spec, self.records = exp_dir, spec, records
        self.select_records: list[dict] = []
        self.selection: dict | None = None

    def write(self) -> None:
        counts = {s: sum(r["status"] == s for r in self.records) for s in STATUSES}
        record = {
            "name": self.spec["name"],
            "spec": self.spec,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "counts": {k: v for k, v in counts.items() if v},
            "trials": self.records,
        }
        if self.select_records:
            record["selection"] = {**(self.selection or {}), "trials": self.select_records}
        write_json(self.exp_dir / EXPERIMENT_FILE, record)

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


def _records(trials: list[dict], exp_dir: Path) -> list[dict]:
    """Records of ``trials``: ``pending``, or ``skipped`` (finished before with the same config)."""
    records = []
    for t in trials:
        run = trial_dir(exp_dir, t["id"])
        rec = {**t, "dir": str(run.relative_to(exp_dir)), "status": "pending", "error": None, "seconds": None}
        if is_finished(run):
            conflict = _finished_conflict(run, t["config"])
            rec.update(status="failed" if conflict else "skipped", error=conflict)
        records.append(rec)
    return records


def _run_records(
    book: _Book, records: list[dict], what: str, exp_dir: Path, trial_fn: TrialFn, run_opts: dict, progress: bool
) -> None:
    """Run the pending ``records`` (Ray or in-process), rewriting ``experiment.json`` as they end."""
    todo = [r for r in records if r["status"] == "pending"]
    skipped = sum(r["status"] == "skipped" for r in records)
    _say(True, f"{what}: {len(records)} trials, {skipped} finished before, {len(todo)} to run -> {exp_dir}")
    for r in records:
        if r["status"] == "failed":
            _say(progress, f"FAILED  {r['id']}: {r['error']}")
    # a grid over meta-test settings meta-trains once: the default trial retests the others
    shared = shared_meta_training(records) if trial_fn is run_trial else {}
    if shared:
        _say(progress, f"{len(shared)} of them meta-test the meta-training of another (they differ in meta_test only)")
    waves = [[r for r in todo if r["id"] not in shared], [r for r in todo if r["id"] in shared]]
    try:
        for wave in waves:
            jobs = []
            for rec in wave:
                base = shared.get(rec["id"])
                if base is None:
                    jobs.append((rec, trial_fn))
                elif base["status"] in ("done", "skipped"):
                    jobs.append((rec, functools.partial(retest_trial, str(exp_dir / base["dir"]))))
                else:
                    book.finish(
                        rec, {"ok": False, "seconds": 0.0, "error": f"its meta-training {base['id']} did not finish"}
                    )
            if jobs and run_opts["ray_mode"]:
                _run_ray(book, jobs, exp_dir, run_opts, progress)
            else:
                for k, (rec, fn) in enumerate(jobs, 1):
                    _say(progress, f"[{k}/{len(jobs)}] running {rec['id']}")
                    book.finish(rec, _execute(fn, rec["config"], str(exp_dir / rec["dir"])))
                    _report(progress, rec, k, len(jobs))
    finally:
        for rec in todo:
            if rec["status"] == "pending":
                rec["status"] = "interrupted"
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
) -> list[dict]:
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
    if not cpus_per_trial or cpus_per_trial <= 0:
        raise ConfigError(f"cpus_per_trial must be > 0, got {cpus_per_trial}")
    trial_fn = trial_fn or run_trial
    if isinstance(trial_retries, bool) or not isinstance(trial_retries, int) or trial_retries < 0:
        raise ConfigError(f"trial_retries must be an integer >= 0, got {trial_retries!r}")
    run_opts = {
        "ray_mode": ray_mode,
        "address": address,
        "num_cpus": num_cpus,
        "cpus_per_trial": cpus_per_trial,
        "trial_retries": trial_retries,
    }
    exp_dir = Path(out_root).resolve() / raw["name"]
    validation = expand_selection(raw, data_fn=data_fn)
    expand_spec(raw, data_fn=data_fn)  # every unselected trial's config is checked before anything runs
    exp_dir.mkdir(parents=True, exist_ok=True)
    book = _Book(exp_dir, dict(raw), [])
    if validation:
        book.select_records = _records(validation, exp_dir)
        book.write()
        if run_trials:
            _run_records(
                book,
                book.select_records,
                f"experiment {raw['name']}, validation (select)",
                exp_dir,
                trial_fn,
                run_opts,
                progress,
            )
        book.selection = choose(raw, book.select_records, exp_dir)
        assert book.selection is not None  # there are validation trials: the spec selects
        for g in book.selection["groups"]:
            _say(
                run_trials,
                f"selected for {g['algo']} on {g['benchmark']}: "
                f"{g['chosen'] if g['chosen'] else 'nothing yet (validation trials unfinished)'}",
            )
    book.records = _records(expand_spec(raw, data_fn=data_fn, selection=book.selection), exp_dir)
    book.write()
    if run_trials:
        _run_records(book, book.records, f"experiment {raw['name']}", exp_dir, trial_fn, run_opts, progress)
    if aggregate:
        try:
            result = aggregate_experiment(exp_dir)
            _say(True, f"aggregated {result['finished']} finished trials: {', '.join(result['files'])}")
        except PbomacError as exc:
            _say(True, f"aggregation skipped: {exc}")
    unchosen = [g for g in (book.selection or {}).get("groups", []) if not g["chosen"]]
    return (
        book.select_records
        + book.records
        + [
            {
                "id": f"{g['algo']}/{g['benchmark']}",
                "status": "failed",
                "algo": g["algo"],
                "benchmark": g["benchmark"],
                "error": "no setting chosen: its validation trials did not all finish",
            }
            for g in unchosen
        ]
    )


def _run_ray(book: _Book, jobs: list[tuple[dict, TrialFn]], exp_dir: Path, run_opts: dict, progress: bool) -> None:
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
        pending = {remote.remote(refs[id(fn)], rec["config"], str(exp_dir / rec["dir"])): rec for rec, fn in jobs}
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
