"""Loader for the PBOMAC authors' layout (BENCHMARKS.md section 6).

``<dir>/goal_idx<k>/trj_evalsample<n>_step<S>.npy``: one trajectory per file, a NumPy object
array of shape ``(T, 4)`` whose rows are ``(obs, action, reward, next_obs)``. There is no done
column: the authors' loaders mark the last row of every file terminal, also when the trajectory
was only cut by the time limit. We record that row as ``timeout`` (or ``terminal`` when the
trajectory ended before ``horizon``); :meth:`TaskData.done` reproduces the authors' flag on request.
"""

from __future__ import annotations

import math
import pickle
import re
from pathlib import Path
from typing import Literal, cast

import numpy as np

from pbomac.data.dataset import MultiTaskDataset, TaskData, validate_task
from pbomac.errors import DatasetError
from pbomac.io import one_line

_TASK_DIR = re.compile(r"^goal_idx(\d+)$")
_TRJ_FILE = re.compile(r"^trj_evalsample(\d+)_step(\d+)\.npy$")
_MAX_TRAJ = np.iinfo(np.int32).max  # TaskData's traj_id


def is_official_layout(path: str | Path) -> bool:
    path = Path(path)
    return path.is_dir() and any(_TASK_DIR.match(p.name) for p in path.iterdir() if p.is_dir())


def official_task_ids(path: str | Path) -> list[int]:
    return sorted(int(m.group(1)) for p in Path(path).iterdir() if p.is_dir() and (m := _TASK_DIR.match(p.name)))


# --------------------------------------------------------------------------------------------
# reading a trajectory file without trusting its pickle: only the globals a pickled object array
# of arrays names, and every array's state checked before an array is made (numpy's own
# ``__setstate__`` trusts it: a damaged file can crash the process or exhaust its memory)


class _NDArray:
    """``numpy.ndarray`` as a trajectory file's pickle names it: holds the state until checked."""

    state = None

    def __setstate__(self, state):
        self.state = state


def _reconstruct(cls, shape=None, typecode=None):
    if cls is not _NDArray:
        raise pickle.UnpicklingError("_reconstruct of something other than an ndarray")
    return _NDArray()


class _DType:
    """``numpy.dtype`` as a pickle builds it (name, then the byte order in its state)."""

    def __init__(self, name, align=False, copy=False):
        self.name, self.order = name, cast(str | None, "|")

    def __setstate__(self, state):
        self.order = state[1] if isinstance(state, tuple) and len(state) > 1 else None

    def resolve(self) -> np.dtype:
        key = (self.name, self.order)
        if key not in _RESOLVED:
            if not isinstance(self.name, str) or not _DTYPE_NAME.fullmatch(self.name) or self.order not in _ORDERS:
                raise ValueError(f"dtype {self.name!r} is not one a trajectory holds")
            dtype = np.dtype(self.name)
            order = cast(Literal["<", ">"], self.order)
            _RESOLVED[key] = dtype.newbyteorder(order) if self.order in "<>" else dtype
        return _RESOLVED[key]


_DTYPE_NAME, _ORDERS = re.compile(r"[biuf]\d{1,2}|O8"), ("<", ">", "|", "=")
_RESOLVED: dict = {}  # (name, byte order) -> np.dtype, once checked


def _scalar(dtype, data=None):
    dtype = dtype.resolve() if isinstance(dtype, _DType) else None
    if dtype is None or dtype.hasobject or not isinstance(data, bytes) or len(data) != dtype.itemsize:
        raise ValueError("a damaged numpy scalar")
    return np.frombuffer(data, dtype)[0]


_GLOBALS = {
    **{(m, "_reconstruct"): _reconstruct for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "scalar"): _scalar for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    ("numpy", "ndarray"): _NDArray,
    ("numpy", "dtype"): _DType,
}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) not in _GLOBALS:
            raise pickle.UnpicklingError(f"{module}.{name} is not part of a trajectory file")
        return _GLOBALS[module, name]


def _array(obj):
    """The array a checked :class:`_NDArray` state describes (anything else as it is)."""
    if not isinstance(obj, _NDArray):
        return obj
    state = obj.state
    if not (isinstance(state, tuple) and len(state) == 5 and isinstance(state[2], _DType)):
        raise ValueError("a damaged pickled array")
    _, shape, dtype, fortran, data = state
    if type(shape) is not tuple or any(type(n) is not int or n < 0 for n in shape):
        raise ValueError(f"a pickled array of shape {shape!r}")
    dtype = dtype.resolve()
    order: Literal["C", "F"] = "F" if fortran else "C"
    if not dtype.hasobject:  # a read-only view of the pickle's bytes; reshape checks their number
        if type(data) is not bytes:
            raise ValueError(f"a pickled {dtype} array without its bytes")
        return np.frombuffer(data, dtype).reshape(shape, order=order)
    size = math.prod(shape)
    if type(data) is not list or len(data) != size:
        raise ValueError(f"a pickled object array of shape {shape} without {size} items")
    out = np.empty(size, dtype=object)
    for i, item in enumerate(data):
        out[i] = _array(item)
    return out.reshape(shape, order=order)


def _read_npy(file: Path):
    """What ``np.load(file, allow_pickle=True)`` reads (a ``.npy`` array, or a bare pickle), read
    as described above (the pickle's memo is still CPython's: a damaged memo index can ask for
    much memory, a ``MemoryError``)."""
    from numpy.lib import format as npy

    with open(file, "rb") as fh:
        if fh.read(len(npy.MAGIC_PREFIX)) != npy.MAGIC_PREFIX:
            fh.seek(0)
            return _array(_Unpickler(fh).load())
        fh.seek(0)
        version = npy.read_magic(fh)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f".npy format version {version} is not 1.0 or 2.0")
        read_header = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
        shape, _, dtype = read_header(fh)
        if not dtype.hasobject:
            fh.seek(0)
            return np.load(fh, allow_pickle=False)
        arr = _array(_Unpickler(fh).load())
    if not isinstance(arr, np.ndarray) or arr.shape != shape:
        raise ValueError(f"the pickled array is not the header's {dtype} array of shape {shape}")
    return arr


def _load_trajectory(file: Path, obs_dim: int | None, act_dim: int | None):
    try:
        arr = _read_npy(file)
    except Exception as exc:  # noqa: BLE001  (a damaged pickle can raise almost any error)
        raise DatasetError(
            f"{file}: unreadable or truncated trajectory file ({type(exc).__name__}: {one_line(exc)})"
        ) from None
    if not isinstance(arr, np.ndarray):
        raise DatasetError(f"{file}: not a .npy array file (got {type(arr).__name__})")
    if arr.ndim != 2 or arr.shape[1] != 4 or arr.shape[0] == 0:
        raise DatasetError(f"{file}: expected an object array of shape (T, 4), got {arr.shape}")
    try:
        obs = np.stack([np.asarray(x, dtype=np.float64) for x in arr[:, 0]])
        act = np.stack([np.asarray(x, dtype=np.float64) for x in arr[:, 1]])
        rew = np.asarray(arr[:, 2], dtype=np.float64)
        nxt = np.stack([np.asarray(x, dtype=np.float64) for x in arr[:, 3]])
    except (ValueError, TypeError, OverflowError) as exc:  # OverflowError: an integer beyond float64
        raise DatasetError(f"{file}: rows do not stack into arrays ({one_line(exc)})") from None
    for name, a, dim in (("obs", obs, obs_dim), ("action", act, act_dim), ("next_obs", nxt, obs_dim)):
        if a.ndim != 2 or (dim is not None and a.shape[1] != dim):
            raise DatasetError(f"{file}: column {name!r} has shape {a.shape}, expected (T, {dim})")
    for name, a in (("obs", obs), ("action", act), ("reward", rew), ("next_obs", nxt)):
        if not np.all(np.isfinite(a)):
            raise DatasetError(f"{file}: column {name!r} contains NaN or inf")
    return obs, act, rew, nxt


def load_official(
    path: str | Path,
    env: str,
    tasks,
    horizon: int,
    obs_dim: int | None = None,
    act_dim: int | None = None,
    step: int | None = None,
    task_params: dict[int, dict] | None = None,
) -> MultiTaskDataset:
    """Load tasks ``tasks`` from the authors' folder ``path``.

    ``step`` selects the checkpoint suffix ``_step<S>`` (any if ``None``; the shipped data has
    only 800000). Raises :class:`DatasetError` naming the offending file or folder.
    """
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such data folder")
    present = official_task_ids(root)
    missing = [k for k in tasks if k not in present]
    if missing:
        raise DatasetError(
            f"{root}: needs tasks {list(tasks)} but goal_idx folders for {missing} are missing "
            f"(found {len(present)} task folders)"
        )
    out = {}
    for k in tasks:
        task_dir = root / f"goal_idx{k}"
        files = []
        for p in task_dir.iterdir():
            m = _TRJ_FILE.match(p.name)
            if m and (step is None or int(m.group(2)) == step):
                if int(m.group(1)) > _MAX_TRAJ:
                    raise DatasetError(f"{p}: trajectory number {m.group(1)} exceeds {_MAX_TRAJ} (ids are int32)")
                files.append((int(m.group(1)), p))
        if not files:
            raise DatasetError(f"{task_dir}: no trj_evalsample<n>_step<S>.npy files")
        parts: dict[str, list[np.ndarray]] = {
            name: [] for name in ("obs", "action", "reward", "next_obs", "terminal", "timeout", "traj_id", "step")
        }
        for n, file in sorted(files):
            obs, act, rew, nxt = _load_trajectory(file, obs_dim, act_dim)
            T = len(rew)
            if T > horizon:
                raise DatasetError(f"{file}: {T} steps exceed the horizon {horizon}")
            last = np.zeros(T, dtype=bool)
            last[-1] = True
            parts["obs"].append(obs)
            parts["action"].append(act)
            parts["reward"].append(rew)
            parts["next_obs"].append(nxt)
            parts["terminal"].append(last if T < horizon else np.zeros(T, dtype=bool))
            parts["timeout"].append(last if T == horizon else np.zeros(T, dtype=bool))
            parts["traj_id"].append(np.full(T, n))
            parts["step"].append(np.arange(T))
        task = TaskData(**{name: np.concatenate(v) for name, v in parts.items()})
        validate_task(task, str(task_dir), obs_dim, act_dim)
        out[k] = task
    params = {k: (task_params or {}).get(k, {}) for k in tasks}
    return MultiTaskDataset(
        env=env,
        tasks=out,
        task_params=params,
        behaviour="authors' per-task SAC experts (step800000, stochastic policy)",
        source=str(root),
    )
