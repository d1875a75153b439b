"""Property-based fuzzing of the input boundaries (issue 32): every config file, experiment spec,
dataset, trajectory folder, checkpoint and Minari export a user can hand the tool either loads or
is refused with a one-line :class:`~pbomac.errors.PbomacError`, never another exception; and no
file outside the folder of the call changes (a bystander copy of the valid input, and the
original, compared by path, size and mtime before and after).

Each input starts valid (a packaged preset or spec, a tiny scripted dataset saved in each format,
a small checkpoint) and is mutated at random: JSON keys deleted, unknown keys added, values at
random nested paths replaced by random JSON (huge integers, NaN, inf and 1e999, strings, lists,
objects, null, booleans); files' bytes flipped or truncated; archive members replaced (wrong
shape or dtype, NaN, empty, pickled objects), added or removed. Examples per test
(``max_examples``): config files 100, experiment specs 80 (figure3) and 20 (a trimmed few-shot),
``.npz`` datasets 80 byte-level and 60 structured, the authors' ``.npy`` layout 60, checkpoints
60 byte-level and 60 structured, Minari exports 25 (about 30 s in all on one busy core);
``PBOMAC_FUZZ_SCALE=20`` multiplies them for a longer hunt. Loaders run under an address-space cap
(:func:`_memory_cap`), so a damaged length cannot exhaust the machine's memory. Each bug found is
pinned as an ``@example``.
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import os
import pickle
import re
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from conftest import scripted_dataset
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import pbomac.presets
from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.data import load_any, load_every_task
from pbomac.data.dataset import load_dataset, read_dataset_metadata, save_dataset
from pbomac.data.official import load_official
from pbomac.envs import get_family
from pbomac.errors import DatasetError, PbomacError
from pbomac.running import experiment as ex
from pbomac.running.config import config_from_json, load_config_file, resolve, to_dict
from pbomac.running.setup import run_tasks

PRESETS = Path(pbomac.presets.__file__).parent
# a damaged float64 beyond float32 is cast to inf (then refused as not finite)
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
SCALE = int(os.environ.get("PBOMAC_FUZZ_SCALE", "1"))  # a longer hunt: PBOMAC_FUZZ_SCALE=20 (20x the examples)
FUZZ = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# --------------------------------------------------------------------------------------------
# the promise


@contextmanager
def _memory_cap(extra: int = 2 * 2**30):
    """Cap this process's address space at its size plus ``extra`` bytes (Linux): a damaged
    length or pickle memo index that a reader believes then raises ``MemoryError`` (which the
    loaders report) instead of exhausting the machine's memory."""
    try:
        import resource

        size = int(Path("/proc/self/statm").read_text().split()[0]) * os.sysconf("SC_PAGE_SIZE")
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, ValueError):
        soft = None
    if soft is None:
        yield
        return
    cap = size + extra if hard == resource.RLIM_INFINITY else min(size + extra, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _one_line_or_result(fn):
    """``fn()``'s result, or ``None`` if it raised a :class:`PbomacError` with a one-line message;
    any other exception fails the example."""
    try:
        with _memory_cap():
            return fn()
    except PbomacError as exc:
        message = str(exc)
        assert message and "\n" not in message, f"{type(exc).__name__} without a one-line message: {message!r}"
        return None


def _snapshot(*roots: Path) -> dict:
    out = {}
    for root in roots:
        for p in [root, *sorted(root.rglob("*"))] if root.is_dir() else [root]:
            info = p.stat()
            out[str(p)] = (info.st_size, info.st_mtime_ns)
    return out


@contextmanager
def _sandbox(original: Path, *watched: Path):
    """A fresh ``work`` folder for the call, beside a ``bystander`` folder holding a copy of the
    valid ``original``; on exit neither the copy, the original nor the ``watched`` have changed."""
    with tempfile.TemporaryDirectory(prefix="pbomac-fuzz-") as tmp:
        work, bystander = Path(tmp) / "work", Path(tmp) / "bystander"
        work.mkdir()
        bystander.mkdir()
        (shutil.copytree if original.is_dir() else shutil.copy2)(original, bystander / original.name)
        before = _snapshot(bystander, original, *watched)
        yield work
        assert _snapshot(bystander, original, *watched) == before, "a file outside the call's folder changed"


# --------------------------------------------------------------------------------------------
# random JSON and its mutations

RAW = "__raw__:"  # a string that _json_text writes unquoted: numbers json.dumps cannot write
HUGE, DEEP = "1" + "0" * 5000, "[" * 100_000 + "]" * 100_000  # past json's int digits and nesting limits
TOKENS = ("huge", "1e999", "-1e999", "1e-999", "-0", "NaN", "-Infinity", "1.7976931348623157e308", "deep")
_EXPAND = {"huge": HUGE, "deep": DEEP}  # short names keep the strategies' and examples' reprs short
WORDS = ("", "point-robot-wind", "cheetah-vel", "pbomac", "pbomac-latent", "dgod", "0-3", "3-1", "0,1,99", "-1")
WORDS += ("a/b", "x.json", "..", "minari:x", "\n", "\u00e9", "offline", "bound", "meta_test.adapt_steps")

_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.sampled_from([2**31, 2**63, -(2**63) - 1, 10**30, 10**400]),
    st.floats(),
    st.text(max_size=8),
    st.sampled_from(WORDS),
    st.sampled_from([RAW + t for t in TOKENS]),
)
json_values = st.recursive(
    _scalars,
    lambda kids: (
        st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=8) | st.sampled_from(WORDS), kids, max_size=3)
    ),
    max_leaves=6,
)
# (op, path, key, value): a path step is an index (modulo the node's size, over sorted keys) or a key
_paths = st.lists(st.integers(0, 63), max_size=4).map(tuple)
mutations = st.lists(
    st.tuples(
        st.sampled_from(("delete", "replace", "add")), _paths, st.text(max_size=8) | st.sampled_from(WORDS), json_values
    ),
    min_size=1,
    max_size=4,
)


def _walk(node, path):
    parent, key = None, None
    for step in path:
        if isinstance(node, dict) and node:
            k = step if isinstance(step, str) else sorted(node)[step % len(node)]
        elif isinstance(node, list) and node and (isinstance(step, int) or step.isdigit()):
            k = int(step) % len(node)
        else:
            break
        if isinstance(node, dict) and k not in node:
            break
        parent, key, node = node, k, node[k]
    return parent, key, node


def _mutate(doc, muts):
    """A copy of the JSON document ``doc`` with the mutations applied in order."""
    doc = copy.deepcopy(doc)
    for op, path, new_key, value in muts:
        parent, key, node = _walk(doc, path)
        value = copy.deepcopy(value)
        if op == "add" and isinstance(node, dict):
            node[new_key] = value
        elif op == "add" and isinstance(node, list):
            node.append(value)
        elif parent is None:
            doc = {} if op == "delete" else value
        elif op == "delete":
            del parent[key]
        else:
            parent[key] = value
    return doc


def _json_text(doc) -> str:
    return re.sub(r'"__raw__:([^"]*)"', lambda m: _EXPAND.get(m[1], m[1]), json.dumps(doc))


def _edit(*muts):
    """Pinned mutations written by dotted key: ``_edit(("replace", "td3bc.lr", 1.5), ("add", "x", 1))``
    (``add``: the last part is the new key)."""
    out = []
    for op, dotted, value in muts:
        path = tuple(dotted.split(".")) if dotted else ()
        out.append((op, path[:-1], path[-1], value) if op == "add" else (op, path, "", value))
    return out


# --------------------------------------------------------------------------------------------
# 1. config files (pbomac train --config FILE)

CONFIGS = ("point-robot-wind.json", "cheetah-vel-latent.json")


def _train_config(path: Path):
    """What ``pbomac train --config FILE`` checks before it reads data: the resolved config, the
    family of its env and options, its task split and the config.json it writes."""
    cfg = resolve(argparse.Namespace(config=str(path)))
    run_tasks(cfg, get_family(cfg.env, **cfg.env_options))
    json.dumps(to_dict(cfg))
    return cfg


@settings(max_examples=100 * SCALE, **FUZZ)
@given(preset=st.sampled_from(CONFIGS), muts=mutations)
@example(preset=CONFIGS[0], muts=_edit(("replace", "steps", RAW + "huge")))  # 5001 digits: json's ValueError
@example(preset=CONFIGS[1], muts=_edit(("add", "certificate", {"choices": [{"name": []}]})))  # TypeError in upgrade
@example(preset=CONFIGS[0], muts=_edit(("add", "a\nb", None)))  # unknown field named with a line break
def test_config_files(preset, muts):
    """100 examples: a mutated packaged preset loads as ``pbomac train --config FILE`` loads it
    (and as run directories and experiments do, :func:`config_from_json`), or is a one-line error."""
    doc = json.loads((PRESETS / preset).read_text())
    with _sandbox(PRESETS / preset, PRESETS) as work:
        path = work / "config.json"
        path.write_text(_json_text(_mutate(doc, muts)))
        _one_line_or_result(lambda: _train_config(path))
        _one_line_or_result(lambda: config_from_json(load_config_file(path)))


# --------------------------------------------------------------------------------------------
# 2. experiment specs


def _spec(name: str) -> dict:
    spec = json.loads((PRESETS / "experiments" / f"{name}.json").read_text())
    if name == "few-shot":  # 300 trials take a second to check: one seed and two grid points, 50
        spec.update(seeds=[0], vary={"meta_test.adapt_trajectories": [1, 0]})
    return spec


def _expand(path: Path):
    data_fn = lambda env: f"/data/{env}"
    trials = ex.expand_spec(str(path), data_fn=data_fn, check_paths=False)
    trials += ex.expand_selection(str(path), data_fn=data_fn, check_paths=False)
    json.dumps([t.to_json() for t in trials])  # experiment.json holds them
    return trials


def _check_spec(name: str, muts) -> None:
    with _sandbox(PRESETS / "experiments" / f"{name}.json", PRESETS) as work:
        path = work / "spec.json"
        path.write_text(_json_text(_mutate(_spec(name), muts)))
        _one_line_or_result(lambda: _expand(path))


@settings(max_examples=80 * SCALE, **FUZZ)
@given(muts=mutations)
@example(muts=_edit(("replace", "algos", True)))  # TypeError: set(True) in the benchmarks' algo_configs check
@example(muts=_edit(("add", "x\ny", 1)))  # unknown spec field with a line break
@example(muts=_edit(("add", "vary", {"a\nb": [1]})))  # vary key with a line break
@example(muts=_edit(("add", "benchmarks.0.a\nb", 1)))  # benchmark key with a line break
def test_experiment_spec_figure3(muts):
    """80 examples: a mutated figure3-point-robot-wind spec expands (trials and validation
    trials) or is a one-line error."""
    _check_spec("figure3-point-robot-wind", muts)


@settings(max_examples=20 * SCALE, **FUZZ)
@given(muts=mutations)
@example(muts=_edit(("replace", "select.0.metric", [])))  # TypeError: unhashable list (metric not in METRICS)
@example(muts=_edit(("replace", "select.0.algos", [[]])))  # TypeError in set(sel_algos)
@example(muts=_edit(("replace", "select.0.benchmarks", [[]])))  # TypeError in set(sel_benchmarks)
@example(muts=_edit(("replace", "select.1.apply_to", [[]])))  # TypeError in set(apply_to)
@example(muts=_edit(("add", "select.0.seeds", [[]])))  # TypeError in set(sel_seeds)
def test_experiment_spec_few_shot(muts):
    """20 examples: a mutated few-shot spec (select blocks, apply_to, algo_configs; trimmed to one
    seed and two grid points) expands or is a one-line error."""
    _check_spec("few-shot", muts)


# --------------------------------------------------------------------------------------------
# shared: byte-level damage and rewritten .npz archives

ZIP_FLAGS, ZIP_METHOD = -72, -70  # the last central-directory entry's flag bits and method (metadata.npy)
flips = st.lists(st.tuples(st.integers(-(2**12), 2**12), st.integers(1, 255)), max_size=6)
cuts = st.none() | st.integers(0, 2**16)


def _garble(data: bytes, flip_list, cut) -> bytes:
    buf = bytearray(data)
    for pos, xor in flip_list:
        if buf:
            buf[pos % len(buf)] ^= xor
    return bytes(buf if cut is None else buf[: cut % (len(buf) + 1)])


DTYPES = ("<f4", "<f8", "<f2", ">f4", "<i8", "<i4", "<u8", "|i1", "|b1", "<c8", "<U3", "|S3", "<M8[s]")
arrays = hnp.arrays(
    st.sampled_from(DTYPES).map(np.dtype), hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)
)
OBJECTS = (np.array([None, 1], dtype=object), np.array([{"a": 1}], dtype=object))
TRANSFORMS = ("nan", "inf", "drop_row", "extra_col", "flatten", "empty", "scalar", "f8", "i8", "U", "huge", "row")
# (op, member index, payload): replace by an array, transform the member, delete it, add a member,
# or edit the JSON metadata
member_ops = st.lists(
    st.one_of(
        st.tuples(st.just("replace"), st.integers(0, 99), arrays | st.sampled_from(OBJECTS)),
        st.tuples(st.just("transform"), st.integers(0, 99), st.sampled_from(TRANSFORMS)),
        st.tuples(st.just("delete"), st.integers(0, 99), st.none()),
        st.tuples(st.just("add"), st.sampled_from(("task0/extra", "task7/obs", "metadata2", "leaf99999", "x")), arrays),
        st.tuples(st.just("metadata"), st.just(0), mutations),
        st.tuples(st.just("metadata_text"), st.just(0), st.text(max_size=12) | st.sampled_from(WORDS)),
    ),
    min_size=1,
    max_size=3,
)


def _transform(a: np.ndarray, how: str) -> np.ndarray:
    a = np.array(a)
    if how in ("nan", "inf") and a.size and a.dtype.kind == "f":
        a.flat[0] = np.nan if how == "nan" else np.inf
    elif how == "drop_row" and a.ndim:
        a = a[1:]
    elif how == "extra_col":
        a = np.stack([a, a], axis=-1)
    elif how == "flatten":
        a = a.reshape(-1)
    elif how == "empty":
        a = a[:0] if a.ndim else a.reshape(1)[:0]
    elif how == "scalar":
        a = a.reshape(-1)[0] if a.size else np.float32(0)
    elif how in ("f8", "i8", "U"):
        try:
            a = a.astype(how)
        except (TypeError, ValueError):  # text that is not a number
            pass
    elif how == "huge":
        a = np.full(a.shape, np.iinfo(np.int64).max)
    elif how == "row":
        a = a[None]
    return np.asarray(a)


def _rewrite_npz(members: dict, ops) -> dict:
    """The archive members after ``ops`` (see :data:`member_ops`)."""
    members = dict(members)
    for op, index, payload in ops:
        if op == "add":
            members[index] = payload
            continue
        names = sorted(members)
        name = names[index % len(names)] if names else "metadata"
        if op == "replace":
            members[name] = payload
        elif op == "transform" and name in members:
            members[name] = _transform(members[name], payload)
        elif op == "delete":
            members.pop(name, None)
        elif op == "metadata" and "metadata" in members:
            try:
                meta = json.loads(str(members["metadata"]))
            except (ValueError, RecursionError):
                continue
            members["metadata"] = np.array(_json_text(_mutate(meta, payload)))
        elif op == "metadata_text":
            members["metadata"] = np.array(payload)
    return members


def _npz_bytes(members: dict, compressed: bool) -> bytes:
    fh = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(fh, **members)
    return fh.getvalue()


def _members(path: Path) -> dict:
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}


# --------------------------------------------------------------------------------------------
# 3. .npz datasets (our format)


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("fuzz-dataset") / "dataset.npz"
    save_dataset(scripted_dataset(n_trajectories=2, tasks=[0, 1]), path)
    return path


def _load_dataset_every_way(path: Path) -> None:
    family = get_family("point-robot-wind")
    _one_line_or_result(lambda: load_dataset(path, 2, 2, env="point-robot-wind"))
    _one_line_or_result(lambda: read_dataset_metadata(path))
    _one_line_or_result(lambda: load_any(path, family, 2, 2))  # all 15 tasks: refused, after reading
    _one_line_or_result(lambda: load_any(path.parent, family, 2, 2, partial=True))  # the folder holding it


@settings(max_examples=80 * SCALE, **FUZZ)
@given(flip_list=flips, cut=cuts)
@example(flip_list=[(ZIP_FLAGS, 1)], cut=None)  # member marked encrypted: zipfile's RuntimeError
@example(flip_list=[(ZIP_FLAGS, 32)], cut=None)  # "compressed patched data": NotImplementedError
@example(flip_list=[(ZIP_METHOD, 1)], cut=None)  # unknown compression method: NotImplementedError
def test_dataset_bytes(dataset_file, flip_list, cut):
    """80 examples: a dataset file with flipped bytes or cut short loads or is a one-line error."""
    with _sandbox(dataset_file) as work:
        path = work / "dataset.npz"
        path.write_bytes(_garble(dataset_file.read_bytes(), flip_list, cut))
        _load_dataset_every_way(path)


@settings(max_examples=60 * SCALE, **FUZZ)
@given(ops=member_ops)
@example(ops=[("metadata_text", 0, '{"format_version": 1, "x": ' + HUGE + "}")])  # json's ValueError
@example(ops=[("metadata_text", 0, DEEP)])  # json's RecursionError
@example(ops=[("transform", 8, "huge")])  # task0/traj_id beyond int32: wrapped silently
@example(ops=[("replace", 4, np.zeros(40, np.complex64))])  # task0/reward complex: cast silently
def test_dataset_members(dataset_file, ops):
    """60 examples: a dataset rewritten with an array replaced (shape, dtype, NaN, empty, pickled),
    a member added or removed, or its metadata JSON mutated, loads or is a one-line error."""
    with _sandbox(dataset_file) as work:
        path = work / "dataset.npz"
        path.write_bytes(_npz_bytes(_rewrite_npz(_members(dataset_file), ops), compressed=True))
        _load_dataset_every_way(path)


@pytest.mark.parametrize(
    "name, value, needle",
    [
        ("task0/traj_id", np.full(40, 2**40), "outside int32"),
        ("task0/reward", np.zeros(40, np.complex64), "wrong type"),
        ("task0/step", np.zeros(40, "M8[s]"), "wrong type"),
        ("task0/terminal", np.full(40, 0.5), "wrong type"),
    ],
)
def test_dataset_fields_a_cast_would_change_are_refused(dataset_file, tmp_path, name, value, needle):
    """What the fuzzing above accepts as a success: values the cast to the field's dtype would wrap,
    truncate or drop silently (trajectory ids merged, imaginary parts lost) are a DatasetError."""
    path = tmp_path / "dataset.npz"
    path.write_bytes(_npz_bytes({**_members(dataset_file), name: value}, compressed=True))
    with pytest.raises(DatasetError, match=needle):
        load_dataset(path)


# --------------------------------------------------------------------------------------------
# 4. the authors' .npy layout

OFFICIAL_T = 5  # rows per trajectory file (the horizon is 20: each ends terminal)


@pytest.fixture(scope="module")
def official_dir(tmp_path_factory) -> Path:
    data = scripted_dataset(n_trajectories=2, tasks=[0, 1])
    root = tmp_path_factory.mktemp("fuzz-official") / "point_robot_wind"
    for k, task in data.tasks.items():
        (root / f"goal_idx{k}").mkdir(parents=True)
        for n in range(2):
            rows = np.flatnonzero(task.traj_id == n)[:OFFICIAL_T]
            arr = np.empty((len(rows), 4), dtype=object)
            for i, r in enumerate(rows):
                arr[i] = [task.obs[r], task.action[r], float(task.reward[r]), task.next_obs[r]]
            np.save(root / f"goal_idx{k}" / f"trj_evalsample{n}_step800000.npy", arr, allow_pickle=True)
    return root


cell_values = st.one_of(
    st.none(),
    st.floats(),
    st.integers() | st.just(10**400),
    st.text(max_size=4),
    st.just(1j),
    st.just({"a": 1}),
    st.just([1.0, [2.0, 3.0]]),
    arrays,
)
NAMES = (
    "trj_evalsample99999999999999999999_step800000.npy",
    "trj_evalsample2147483648_step800000.npy",
    "trj_evalsample0_step800000.npy",
    "trj_evalsample7_step1.npy",
    "trj_evalsample1_step800000.npy.bak",
)
RAW_FILES = (b"", b"\x93NUMPY", pickle.dumps({"obs": 1}), pickle.dumps([1, 2]), b"\x80\x04K\x01.", b"not numpy")
_file = st.tuples(st.integers(0, 1), st.integers(0, 1))  # (task, trajectory)
official_ops = st.lists(
    st.one_of(
        st.tuples(st.just("cell"), _file, st.tuples(st.integers(0, 9), st.integers(0, 3), cell_values)),
        st.tuples(st.just("array"), _file, arrays),
        st.tuples(st.just("rows"), _file, st.integers(0, 30)),
        st.tuples(st.just("bytes"), _file, st.tuples(flips, cuts)),
        st.tuples(st.just("raw"), _file, st.sampled_from(RAW_FILES) | st.binary(max_size=64)),
        st.tuples(st.just("rename"), _file, st.sampled_from(NAMES)),
        st.tuples(st.just("delete"), _file, st.none()),
        st.tuples(st.just("folder"), _file, st.sampled_from(NAMES + ("goal_idx99999999999999999999", "goal_idx3"))),
    ),
    min_size=1,
    max_size=3,
)


def _official_file(root: Path, where) -> Path | None:
    task, traj = where
    files = sorted((root / f"goal_idx{task}").glob("*")) if (root / f"goal_idx{task}").is_dir() else []
    files = [f for f in files if f.is_file()]
    return files[traj % len(files)] if files else None


def _apply_official(root: Path, op: str, where, payload) -> None:
    file = _official_file(root, where)
    if op == "folder":  # a folder where a trajectory file or a task folder is expected
        folder = root / payload if payload.startswith("goal_idx") else root / f"goal_idx{where[0]}" / payload
        if not folder.exists():
            folder.mkdir(parents=True)
        return
    if file is None:
        return
    if op == "delete":
        file.unlink()
    elif op == "rename" and not file.with_name(payload).is_dir():
        file.rename(file.with_name(payload))
    elif op == "raw":
        file.write_bytes(payload)
    elif op == "bytes":
        file.write_bytes(_garble(file.read_bytes(), *payload))
    elif op == "array":
        np.save(file, payload, allow_pickle=True)
    else:
        try:
            arr = np.load(file, allow_pickle=True)
        except Exception:  # noqa: BLE001  (a file an earlier op damaged)
            return
        if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.dtype != object or not arr.size:
            return
        if op == "rows":
            arr = arr[:payload] if payload <= len(arr) else np.concatenate([arr] * (payload // len(arr) + 1))[:payload]
        elif op == "cell":
            row, col, value = payload
            arr[row % len(arr), col] = value
        np.save(file, arr, allow_pickle=True)


def test_official_trajectory_numbers_beyond_int32_are_refused(official_dir, tmp_path):
    """Trajectory ids are int32: a file number beyond it was wrapped silently (or overflowed)."""
    root = tmp_path / "official"
    shutil.copytree(official_dir, root)
    (root / "goal_idx0" / "trj_evalsample0_step800000.npy").rename(root / "goal_idx0" / NAMES[1])
    with pytest.raises(DatasetError, match="exceeds 2147483647"):
        load_official(root, "point-robot-wind", [0, 1], 20, 2, 2)


def _load_official_every_way(root: Path) -> None:
    family = get_family("point-robot-wind")
    _one_line_or_result(lambda: load_official(root, "point-robot-wind", [0, 1], family.horizon, 2, 2, step=800000))
    _one_line_or_result(lambda: load_any(root, family, 2, 2, partial=True))
    _one_line_or_result(lambda: load_every_task(root, env="point-robot-wind"))  # no dimensions given


@settings(max_examples=60 * SCALE, **FUZZ)
@given(ops=official_ops)
@example(ops=[("cell", (0, 0), (0, 2, 10**400))])  # OverflowError: int too large to convert to float
@example(ops=[("rename", (0, 0), NAMES[0])])  # trajectory number beyond int64: OverflowError in np.full
@example(ops=[("rename", (0, 0), NAMES[1])])  # beyond int32: wrapped silently
@example(ops=[("bytes", (0, 0), ([(217, 248)], None))])  # object array's shape 5 -> 253: numpy segfaults
@example(ops=[("bytes", (0, 0), ([(429, 230)], None))])  # a LONG_BINPUT memo index: gigabytes asked for
@example(ops=[("raw", (0, 0), b"P")])  # UnpicklingError with a two-line message
def test_official_layout(official_dir, ops):
    """60 examples: the authors' goal_idx<k>/trj_evalsample<n>_step<S>.npy folder with entries
    replaced (shapes, strings, None, NaN, ragged rows, non-object arrays), files corrupt, empty,
    renamed or removed, and folders in the way, loads or is a one-line error."""
    with _sandbox(official_dir) as work:
        root = work / official_dir.name
        shutil.copytree(official_dir, root)
        for op, where, payload in ops:
            _apply_official(root, op, where, payload)
        _load_official_every_way(root)


# --------------------------------------------------------------------------------------------
# 5. checkpoints


def _state():
    import jax.numpy as jnp

    return {
        "actor": {"w": jnp.arange(6, dtype=jnp.float32).reshape(3, 2), "b": jnp.zeros(2, jnp.float32)},
        "critic": [np.ones((2, 2), np.float32), np.float32(0.5)],
        "step": np.int32(7),
    }


@pytest.fixture(scope="module")
def checkpoint_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("fuzz-checkpoint") / "checkpoint.npz"
    save_checkpoint(path, _state(), {"step": 50, "config": {"env": "point-robot-wind", "steps": 50}})
    return path


def _load_checkpoint_every_way(path: Path) -> None:
    template = _state()
    _one_line_or_result(lambda: read_checkpoint_metadata(path))
    _one_line_or_result(lambda: load_checkpoint(path, template))


@settings(max_examples=60 * SCALE, **FUZZ)
@given(flip_list=flips, cut=cuts)
@example(flip_list=[(ZIP_FLAGS, 1)], cut=None)  # member marked encrypted: zipfile's RuntimeError
@example(flip_list=[(ZIP_METHOD, 1)], cut=None)  # unknown compression method: NotImplementedError
def test_checkpoint_bytes(checkpoint_file, flip_list, cut):
    """60 examples: a checkpoint with flipped bytes or cut short loads or is a one-line error."""
    with _sandbox(checkpoint_file) as work:
        path = work / "checkpoint.npz"
        path.write_bytes(_garble(checkpoint_file.read_bytes(), flip_list, cut))
        _load_checkpoint_every_way(path)


@settings(max_examples=60 * SCALE, **FUZZ)
@given(ops=member_ops)
@example(ops=[("metadata_text", 0, DEEP)])  # json's RecursionError
def test_checkpoint_members(checkpoint_file, ops):
    """60 examples: a checkpoint rewritten with a leaf replaced (shape, dtype, pickled), a member
    added or removed, or its metadata mutated, loads on the original template or is a one-line error."""
    with _sandbox(checkpoint_file) as work:
        path = work / "checkpoint.npz"
        path.write_bytes(_npz_bytes(_rewrite_npz(_members(checkpoint_file), ops), compressed=False))
        _load_checkpoint_every_way(path)


# --------------------------------------------------------------------------------------------
# 6. Minari exports

MINARI_NAME = "fuzz/prw"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory) -> Path:
    pytest.importorskip("minari")
    from pbomac.data.minari_io import export_minari

    root = tmp_path_factory.mktemp("fuzz-minari") / "datasets"
    with mock.patch.dict(os.environ, {"MINARI_DATASETS_PATH": str(root)}):
        export_minari(scripted_dataset(n_trajectories=2, tasks=[0, 1]), MINARI_NAME)
    return root


minari_ops = st.lists(
    st.tuples(
        st.sampled_from(("json", "bytes", "delete")),
        st.integers(0, 99),
        st.tuples(mutations, flips, cuts),
    ),
    min_size=1,
    max_size=3,
)


def _apply_minari(root: Path, op: str, index: int, payload) -> None:
    files = sorted(p for p in root.rglob("*") if p.is_file())
    if op == "json":
        files = [p for p in files if p.suffix == ".json"]
    if not files:
        return
    file = files[index % len(files)]
    muts, flip_list, cut = payload
    if op == "delete":
        file.unlink()
    elif op == "bytes":
        file.write_bytes(_garble(file.read_bytes(), flip_list, cut))
    else:
        try:
            doc = json.loads(file.read_text())
        except (ValueError, RecursionError):
            return
        file.write_text(_json_text(_mutate(doc, muts)))


@settings(max_examples=25 * SCALE, **FUZZ)
@given(ops=minari_ops)
@example(ops=[("json", 2, (_edit(("delete", "observation_space", None)), [], None))])  # Minari's AssertionError
@example(ops=[("json", 2, (_edit(("replace", "minari_version", 1)), [], None))])  # Minari's AssertionError
@example(ops=[("json", 3, (_edit(("replace", "", None)), [], None))])  # metadata null: AttributeError
@example(ops=[("json", 3, (_edit(("replace", "", RAW + "deep")), [], None))])  # json's RecursionError
def test_minari_export(minari_root, ops):
    """25 examples: a Minari export with a metadata JSON file mutated, an HDF5 or JSON file's bytes
    flipped or cut, or a file removed, loads (namespace, one task, ``--data minari:NAME``) or is
    a one-line error."""
    from pbomac.data.minari_io import load_minari

    with _sandbox(minari_root) as work:
        root = work / "datasets"
        shutil.copytree(minari_root, root)
        for op, index, payload in ops:
            _apply_minari(root, op, index, payload)
        family = get_family("point-robot-wind")
        with mock.patch.dict(os.environ, {"MINARI_DATASETS_PATH": str(root)}):
            _one_line_or_result(lambda: load_minari(MINARI_NAME, 2, 2, env="point-robot-wind"))
            _one_line_or_result(lambda: load_minari(f"{MINARI_NAME}/task-1-v0"))
            _one_line_or_result(lambda: load_any(f"minari:{MINARI_NAME}", family, 2, 2, partial=True))
