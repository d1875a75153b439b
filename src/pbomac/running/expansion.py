"""An experiment spec expanded into trials: :func:`expand_spec` (the experiment's own trials),
:func:`expand_selection` (the validation trials of its ``select`` blocks), trial ids and folders.

A trial's config is ``base < benchmark config < overrides < benchmark overrides < one vary
point < {algo, seed, data}`` (deep merges, later wins), validated like ``pbomac train`` would.
Trial ids read ``<algo>/<benchmark>/<key>=<value>/.../seed<S>`` (the key of ``train_task_limit`` is
written ``tasks``), e.g. ``pbomac/point-robot-wind/tasks=5/seed0``; validation trials' ids start
with ``select/``. A trial of a selected (algorithm, benchmark) takes the point chosen by
:func:`pbomac.running.selection.choose`, recorded in its ``certificate.choices``.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import typing
from pathlib import Path
from typing import Callable

from pbomac.errors import ConfigError
from pbomac.running.records import Trial
from pbomac.running.spec import (
    Benchmark,
    ExperimentSpec,
    SelectBlock,
    _config_part,
    _fail,
    _label_value,
    default_data,
    experiment_spec,
)

TRIALS_DIR = "trials"
SELECT_DIR = "select"  # validation trials: trials/select/<algo>/<benchmark>/...
VARY_LABELS = {  # short names of vary keys in trial ids
    "train_task_limit": "tasks",
    "meta_test.adapt_trajectories": "K",
    "meta_test.adapt_data": "context",
}


def _resolve_data(bench: Benchmark, cfg: dict, where: str, data_fn, check_paths: bool) -> str:
    data, env = bench.data or cfg.get("data", ""), cfg.get("env", "point-robot-wind")
    if not data:
        options = cfg.get("env_options") or {}
        try:  # the default hook reads the family's options; a caller's data_fn(env) replaces it whole
            data = default_data(env, options) if data_fn is default_data else data_fn(env)
        except ConfigError as exc:
            _fail(f"{where}.data", str(exc))
    from pbomac.data import is_minari_ref, is_own_ref

    if is_minari_ref(data):  # a local Minari dataset: resolved on each worker (MINARI_DATASETS_PATH)
        return data
    if is_own_ref(data):  # our own collected data: the cache's, on each worker
        if check_paths:
            from pbomac.data.cache import own_dataset

            try:
                own_dataset(env, progress=False)
            except ConfigError as exc:
                _fail(f"{where}.data", str(exc))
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


def _benchmarks(spec: ExperimentSpec, data_fn, check_paths: bool):
    """``(benchmark entry, {algorithm or None: its config without trial keys}, its dataset path)``
    for each benchmark: ``None`` maps to the benchmark's ``config``, an algorithm of
    ``algo_configs`` to its own config there (same env, same data; ``overrides`` apply to both)."""
    from pbomac.running.config import merge

    base = _config_part(spec.base, "base", spec) if spec.base else {}
    overrides = _config_part(spec.overrides, "overrides", spec)
    for i, bench in enumerate(spec.benchmarks):
        where = f"benchmarks[{i}]"
        bench_overrides = _config_part(bench.overrides, f"{where}.overrides", spec)
        sources = {None: (bench.config, f"{where}.config")}
        sources.update({a: (c, f"{where}.algo_configs.{a}") for a, c in bench.algo_configs.items()})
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


def _nested(key: str, value) -> dict:
    out = value
    for part in reversed(key.split(".")):
        out = {part: out}
    return out


def _apply(cfg: dict, point: dict) -> dict:
    from pbomac.running.config import merge

    for key, value in point.items():
        cfg = merge(cfg, _nested(key, value))
    return cfg


def _labels(point: dict) -> list[str]:
    return [f"{VARY_LABELS.get(k, k.split('.')[-1])}={_label_value(v)}" for k, v in point.items()]


def _trials(
    spec: ExperimentSpec,
    data_fn,
    check_paths: bool,
    prefix: tuple,
    grid: list[dict],
    seeds: typing.Sequence[int],
    algos: typing.Sequence[str],
    extra: Callable[[str, str, dict], "dict | None"],
) -> list[Trial]:
    """Trials ``prefix/<algo>/<benchmark>/<point>/seed<S>``; ``extra(algo, benchmark, cfg)`` gives the
    config a trial starts from (``None``: the pair has no trials yet)."""
    from pbomac.running.config import merge

    trials: list[Trial] = []
    ids = set()
    benches = list(_benchmarks(spec, data_fn, check_paths))
    for algo in algos:
        for bench, configs, data in benches:
            start = extra(algo, bench.id, configs.get(algo, configs[None]))
            if start is None:
                continue
            for point in grid:
                cfg = _apply(start, point)
                for seed in seeds:
                    tid = "/".join([*prefix, algo, bench.id, *_labels(point), f"seed{seed}"])
                    trial_cfg = merge(cfg, {"seed": seed, "data": data, "algo": algo})
                    if tid in ids:
                        raise ConfigError(f"experiment spec: two trials share the id {tid!r}")
                    ids.add(tid)
                    trials.append(Trial(tid, algo, bench.id, seed, dict(point), _check_trial(tid, trial_cfg)))
    return trials


def expand_selection(
    spec: str | os.PathLike | dict | ExperimentSpec,
    data_fn: Callable[..., str] | None = None,
    check_paths: bool = True,
) -> list[Trial]:
    """The validation trials of the spec's ``select`` blocks (none without one): every grid point
    and select seed of each selected (algorithm, benchmark), with ``validation_tasks = K``."""
    spec = experiment_spec(spec)
    trials = []
    for block in spec.select:

        def start(algo, bench, cfg, block: SelectBlock = block):
            from pbomac.running.config import merge

            if bench not in block.benchmarks:
                return None
            cfg = _apply(cfg, block.at)
            return merge(cfg, {"validation_tasks": block.validation_tasks, "test_tasks": "", "test_data": ""})

        trials += _trials(
            spec,
            data_fn or default_data,
            check_paths,
            (SELECT_DIR,),
            _grid(block.vary),
            block.seeds,
            block.algos,
            start,
        )
    return trials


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
    spec: str | os.PathLike | dict | ExperimentSpec,
    data_fn: Callable[..., str] | None = None,
    check_paths: bool = True,
    selection: dict | None = None,
) -> list[Trial]:
    """The spec's trials (:class:`pbomac.running.records.Trial`: id, algorithm, benchmark, seed,
    vary point, config, and ``selected`` where a setting was chosen), with every config validated
    (``config`` is the resolved TrainConfig as a JSON dict).

    With a ``select`` block, the trials of a selected (algorithm, benchmark) exist only once
    ``selection`` (:func:`choose`) has chosen its point. ``data_fn`` replaces :func:`default_data`
    for benchmarks with ``"data": ""``; ``check_paths=False`` skips the check that every dataset
    exists."""
    spec = experiment_spec(spec)
    selected = {pair for b in spec.select for pair in itertools.product(b.algos, b.benchmarks + b.apply_to)}
    chosen = {(g["algo"], g["benchmark"]): g for g in (selection or {}).get("groups", []) if g["chosen"]}

    def start(algo, bench, cfg):
        if (algo, bench) not in selected:
            return cfg
        group = chosen.get((algo, bench))
        return _with_choice(cfg, group, group["metric"]) if group else None

    trials = _trials(spec, data_fn or default_data, check_paths, (), _grid(spec.vary), spec.seeds, spec.algos, start)
    return [
        dataclasses.replace(t, selected=dict(chosen[t.algo, t.benchmark]["chosen"]))
        if (t.algo, t.benchmark) in chosen
        else t
        for t in trials
    ]


def trial_dir(exp_dir: str | os.PathLike, trial_id: str) -> Path:
    return Path(exp_dir) / TRIALS_DIR / Path(*trial_id.split("/"))
