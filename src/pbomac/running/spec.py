"""The experiment spec: its schema, :func:`load_spec`, :func:`validate_spec` (with the ``vary``
grid and the ``select`` blocks), :func:`only_benchmarks` and the data hook :func:`default_data`.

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

A vary key is a TrainConfig field or a dotted ``SECTION.FIELD`` (``meta_test.adapt_trajectories``,
``pbomac.lambda_ratio``, ...); ``algo``, ``seed``, ``env`` and ``data`` come from their own spec
entries and cannot be varied. A select block's ``metric`` is one of
:data:`pbomac.running.scores.METRICS`; how the trials are built from a spec is
:mod:`pbomac.running.expansion`, how a select block chooses :mod:`pbomac.running.selection`.

A ``base`` or benchmark ``config`` that is a name (no ``/``, no ``.json``) is the packaged train
preset of that name (:mod:`pbomac.presets`); a relative path resolves against the current working
directory, or else against the spec file's folder. A relative ``data`` path resolves against the
current working directory. Trial configs hold absolute paths, so Ray workers with another working
directory read the same files.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import re
import typing
from pathlib import Path

from pbomac.algos.checks import MAX_SEED
from pbomac.algos.registry import ALGORITHMS
from pbomac.errors import ConfigError
from pbomac.io import read_json_object
from pbomac.running.records import JsonView, load_record
from pbomac.running.scores import METRICS
from pbomac.running.strict import shown_key

SPEC_KEYS = ("name", "description", "base", "benchmarks", "algos", "seeds", "vary", "overrides", "select")
SELECT_KEYS = ("vary", "validation_tasks", "metric", "seeds", "algos", "benchmarks", "apply_to", "at")
BENCHMARK_KEYS = ("id", "config", "data", "overrides", "algo_configs")
FIXED_KEYS = ("algo", "seed", "env", "data")  # set by their own spec entries, never varied
_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


# --------------------------------------------------------------------------------------------
# the validated spec


@dataclasses.dataclass(frozen=True)
class Benchmark(JsonView):
    """One entry of the spec's ``benchmarks``: its label, its config (a config object, a preset
    name or a path; ``None`` when the entry gives none: the default config), its dataset path
    (``""``: :func:`default_data`), its own overrides and per-algorithm configs."""

    id: str
    config: dict | str | None = None
    data: str = ""
    overrides: dict = dataclasses.field(default_factory=dict)
    algo_configs: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        out: dict[str, typing.Any] = {"id": self.id}
        if self.config is not None:
            out["config"] = self.config
        return {**out, "data": self.data, "overrides": self.overrides, "algo_configs": self.algo_configs}


@dataclasses.dataclass(frozen=True)
class SelectBlock(JsonView):
    """One ``select`` block with its defaults filled in (:mod:`pbomac.running.selection`): the grid
    it chooses from (``vary``), the validation trials' fixed settings (``at``), ``K``, the metric,
    the seeds, algorithms and benchmarks it chooses on, and the benchmarks that take its choice."""

    vary: dict
    validation_tasks: int
    metric: str
    seeds: tuple[int, ...]
    algos: tuple[str, ...]
    benchmarks: tuple[str, ...]
    apply_to: tuple[str, ...] = ()
    at: dict = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclasses.dataclass(frozen=True)
class ExperimentSpec(JsonView):
    """A validated experiment spec (:func:`validate_spec`; the format is this module's docstring):
    the vary grid with its keys in the current layout, the select blocks as a tuple (empty without
    one), and ``path``, the file it was read from (``""``: given as a dict)."""

    name: str
    algos: tuple[str, ...]
    seeds: tuple[int, ...]
    benchmarks: tuple[Benchmark, ...] = ()
    description: str = ""
    base: dict | str = dataclasses.field(default_factory=dict)
    vary: dict = dataclasses.field(default_factory=dict)
    overrides: dict = dataclasses.field(default_factory=dict)
    select: tuple[SelectBlock, ...] = ()
    path: str = ""

    def to_json(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["benchmarks"] = [b.to_json() for b in self.benchmarks]
        out["select"] = [b.to_json() for b in self.select]
        return out

    @property
    def benchmark_ids(self) -> list[str]:
        return [b.id for b in self.benchmarks]


def _typed_spec(spec: dict) -> ExperimentSpec:
    """The checked, normalised spec dict as an :class:`ExperimentSpec` (strictly, through
    :func:`pbomac.running.records.load_record`)."""
    data = {k: v for k, v in spec.items() if not k.startswith("_")}
    data["path"] = str(spec.get("_path", ""))
    return load_record(ExperimentSpec, data, "", what="experiment spec")


def experiment_spec(spec: str | os.PathLike | dict | ExperimentSpec) -> ExperimentSpec:
    """``spec`` loaded (:func:`load_spec`) and validated (:func:`validate_spec`); an
    :class:`ExperimentSpec` as it is."""
    return spec if isinstance(spec, ExperimentSpec) else validate_spec(load_spec(spec))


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
# loading and validation


def _keys(keys) -> str:
    """The keys of a spec object as a message shows them (one line, whatever they hold)."""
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


def _config_part(value, where: str, spec: ExperimentSpec) -> dict:
    """A config dict, or the JSON preset it names: a packaged preset's name, or a path relative to
    the working directory or else to the spec file's folder."""
    from pbomac.running.config import load_config_file, upgrade

    try:
        if isinstance(value, dict):
            return upgrade(value)
        if isinstance(value, str) and value:
            from pbomac.presets import config_path

            folder = Path(spec.path).parent if spec.path else None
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


def validate_spec(spec: dict | ExperimentSpec) -> ExperimentSpec:
    """Check the spec's shape (not yet the trial configs); returns it typed, with defaults filled in
    (an :class:`ExperimentSpec` as it is)."""
    if isinstance(spec, ExperimentSpec):
        return spec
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
    return _typed_spec(
        {**spec, "description": spec.get("description", ""), "base": base, "overrides": overrides, "vary": vary}
        | {"select": select}
    )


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
