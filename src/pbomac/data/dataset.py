"""The multi-task offline dataset: our own on-disk format, written atomically, loaded with validation.

A dataset is one ``.npz`` file. For each task ``k`` it holds the arrays ``task<k>/<field>`` for
the fields of :class:`TaskData`, and one JSON string ``metadata`` (env id, task parameters,
behaviour policy, seed, format version).
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbomac.errors import DatasetError
from pbomac.io import atomic_path, one_line

FORMAT_VERSION = 1
FIELDS = ("obs", "action", "reward", "next_obs", "terminal", "timeout", "traj_id", "step")
# zipfile raises NotImplementedError for an unknown compression method or flag, RuntimeError for a
# member marked encrypted
_UNREADABLE = (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError, NotImplementedError, RuntimeError)
_DTYPES = {
    "obs": np.float32,
    "action": np.float32,
    "reward": np.float32,
    "next_obs": np.float32,
    "terminal": np.bool_,
    "timeout": np.bool_,
    "traj_id": np.int32,
    "step": np.int32,
}
_KINDS = {np.float32: "biuf", np.int32: "biu", np.bool_: "biu"}  # dtype kinds a field is read from


@dataclass(frozen=True)
class TaskData:
    """The transitions of one task, in trajectory order.

    ``terminal`` marks a true end of episode (no bootstrapping); ``timeout`` marks the last
    transition of a trajectory cut by the time limit. ``traj_id`` numbers the trajectories of the
    task and ``step`` is the index of the transition within its trajectory.
    """

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminal: np.ndarray
    timeout: np.ndarray
    traj_id: np.ndarray
    step: np.ndarray

    def __post_init__(self):
        for name in FIELDS:
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=_DTYPES[name]))

    def __len__(self) -> int:
        return len(self.reward)

    @classmethod
    def from_episodes(cls, episodes) -> "TaskData":
        """Build from episodes, each a list of ``(obs, action, reward, next_obs, terminal, timeout)``
        rows; ``traj_id`` is the episode's index and ``step`` the row's position in it."""
        cols = list(zip(*[row for ep in episodes for row in ep], strict=True))
        return cls(
            obs=np.stack(cols[0]),
            action=np.stack(cols[1]),
            reward=np.array(cols[2]),
            next_obs=np.stack(cols[3]),
            terminal=np.array(cols[4]),
            timeout=np.array(cols[5]),
            traj_id=np.concatenate([np.full(len(ep), i) for i, ep in enumerate(episodes)]),
            step=np.concatenate([np.arange(len(ep)) for ep in episodes]),
        )

    @property
    def n_trajectories(self) -> int:
        return len(np.unique(self.traj_id))

    def select_trajectories(self, traj_ids) -> "TaskData":
        """The rows of the trajectories ``traj_ids`` (in the task's row order)."""
        keep = np.isin(self.traj_id, np.asarray(traj_ids))
        return TaskData(**{name: getattr(self, name)[keep] for name in FIELDS})

    @classmethod
    def concatenated(cls, parts) -> "TaskData":
        """The rows of ``parts`` one after another, trajectory ids renumbered so no two parts share one."""
        offsets = np.cumsum([0] + [int(p.traj_id.max()) + 1 if len(p) else 0 for p in parts])
        fields = {name: np.concatenate([getattr(p, name) for p in parts]) for name in FIELDS if name != "traj_id"}
        return cls(**fields, traj_id=np.concatenate([p.traj_id + o for p, o in zip(parts, offsets[:-1], strict=True)]))

    def with_starts_repeated(self, steps: int, copies: int) -> "TaskData":
        """The task with every row of ``step < steps`` (each trajectory's start) ``copies`` more times,
        appended after the rows: a sampler uniform over rows then weights the start ``1 + copies``."""
        starts = self.step < steps
        return TaskData(
            **{name: np.concatenate([getattr(self, name)] + [getattr(self, name)[starts]] * copies) for name in FIELDS}
        )

    def trajectory_returns(self) -> np.ndarray:
        """Undiscounted return of every trajectory, in ``traj_id`` order."""
        ids, inverse = np.unique(self.traj_id, return_inverse=True)
        return np.bincount(inverse, weights=self.reward.astype(np.float64), minlength=len(ids))

    def done(self, terminal_at_timeout: bool = False) -> np.ndarray:
        """The flag used in TD targets: ``terminal``, optionally also at time-outs (the authors' loaders)."""
        return self.terminal | self.timeout if terminal_at_timeout else self.terminal


@dataclass(frozen=True)
class MultiTaskDataset:
    """Offline data of several tasks of one benchmark."""

    env: str
    tasks: dict[int, TaskData]
    task_params: dict[int, dict] = field(default_factory=dict)
    behaviour: str = "unknown"
    seed: int | None = None
    source: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def obs_dim(self) -> int:
        return next(iter(self.tasks.values())).obs.shape[1]

    @property
    def act_dim(self) -> int:
        return next(iter(self.tasks.values())).action.shape[1]

    def subset(self, task_ids) -> "MultiTaskDataset":
        """The dataset restricted to ``task_ids`` (each must be present)."""
        missing = [k for k in task_ids if k not in self.tasks]
        if missing:
            raise DatasetError(
                f"{self.source or 'dataset'}: tasks {missing} are missing (present: {sorted(self.tasks)})"
            )
        return MultiTaskDataset(
            self.env,
            {k: self.tasks[k] for k in task_ids},
            {k: self.task_params.get(k, {}) for k in task_ids},
            self.behaviour,
            self.seed,
            self.source,
            self.extra,
        )

    def mean_return(self, task_ids=None) -> float:
        """Mean trajectory return over the given tasks (all by default), each trajectory weighted equally per task."""
        task_ids = sorted(self.tasks) if task_ids is None else task_ids
        return float(np.mean([self.tasks[k].trajectory_returns().mean() for k in task_ids]))

    def metadata(self) -> dict:
        return {
            "format_version": FORMAT_VERSION,
            "env": self.env,
            "tasks": sorted(self.tasks),
            "task_params": {str(k): v for k, v in self.task_params.items()},
            "behaviour": self.behaviour,
            "seed": self.seed,
            "extra": self.extra,
        }


def validate_task(task: TaskData, where: str, obs_dim: int | None = None, act_dim: int | None = None) -> None:
    """Raise :class:`DatasetError` naming ``where`` if the task's arrays are inconsistent."""
    n = len(task.reward)
    if n == 0:
        raise DatasetError(f"{where}: no transitions")
    for name in FIELDS:
        arr = getattr(task, name)
        if arr.ndim == 0 or arr.shape[0] != n:
            raise DatasetError(f"{where}: field {name!r} has shape {arr.shape}, expected {n} rows")
    for name in ("reward", "terminal", "timeout", "traj_id", "step"):
        if getattr(task, name).ndim != 1:
            raise DatasetError(f"{where}: field {name!r} has shape {getattr(task, name).shape}, expected ({n},)")
    for name, dim in (("obs", obs_dim), ("next_obs", obs_dim), ("action", act_dim)):
        arr = getattr(task, name)
        if arr.ndim != 2 or (dim is not None and arr.shape[1] != dim):
            raise DatasetError(f"{where}: field {name!r} has shape {arr.shape}, expected (N, {dim})")
    if task.next_obs.shape != task.obs.shape:
        raise DatasetError(f"{where}: field 'next_obs' has shape {task.next_obs.shape}, 'obs' {task.obs.shape}")
    for name in ("obs", "action", "reward", "next_obs"):
        if not np.all(np.isfinite(getattr(task, name))):
            raise DatasetError(f"{where}: field {name!r} contains NaN or inf")


def save_dataset(dataset: MultiTaskDataset, path: str | Path) -> Path:
    """Write ``dataset`` to ``path`` (``.npz``) atomically and return the path."""
    path = Path(path)
    arrays = {f"task{k}/{name}": getattr(t, name) for k, t in dataset.tasks.items() for name in FIELDS}
    arrays["metadata"] = np.array(json.dumps(dataset.metadata()))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    return path


def _parse_metadata(path: Path, raw) -> dict:
    """The ``metadata`` entry as a dict with an env id and integer task ids, or a :class:`DatasetError`."""
    try:
        meta = json.loads(str(raw))
    except RecursionError:
        raise DatasetError(f"{path}: invalid metadata (JSON nested too deeply)") from None
    except ValueError as exc:  # not JSON, or an integer of more than 4300 digits
        raise DatasetError(f"{path}: invalid metadata (not JSON: {exc})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: invalid metadata (not a JSON object)")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format version {meta.get('format_version')} is not {FORMAT_VERSION}")
    tasks, params = meta.get("tasks"), meta.get("task_params", {})
    if (
        not isinstance(meta.get("env"), str)
        or not isinstance(tasks, list)
        or not all(isinstance(k, int) and not isinstance(k, bool) for k in tasks)
        or not isinstance(params, dict)
        or not all(k.lstrip("-").isdigit() for k in params)
        or not isinstance(meta.get("extra", {}), dict)
    ):
        raise DatasetError(
            f"{path}: invalid metadata (needs an env id, a list of integer task ids, "
            f"task_params by task id and an extra object)"
        )
    return meta


def _read_entries(path: Path, metadata_only: bool = False) -> dict:
    """The arrays of the ``.npz`` file ``path`` by name (only ``metadata`` with ``metadata_only``),
    each checked against its CRC."""
    if not path.is_file():
        raise DatasetError(f"{path}: no such dataset file")
    try:
        with open(path, "rb") as fh:
            if fh.read(4) != b"PK\x03\x04":
                raise DatasetError(f"{path}: not a pbomac dataset (not an .npz archive)")
        with np.load(path, allow_pickle=False) as npz:
            keys = [k for k in npz.files if k == "metadata" or not metadata_only]
            contents = {key: npz[key] for key in keys}
    except _UNREADABLE as exc:
        raise DatasetError(f"{path}: unreadable or truncated dataset ({one_line(exc)})") from None
    if "metadata" not in contents:
        raise DatasetError(f"{path}: not a pbomac dataset (no metadata)")
    return contents


def _check_dtype(where: str, name: str, arr: np.ndarray) -> None:
    """Refuse a field stored as a type it cannot be read from without losing values: complex,
    dates or text for numbers, fractions for integers and flags, integers beyond int32."""
    want = _DTYPES[name]
    if arr.dtype.kind not in _KINDS[want]:
        raise DatasetError(f"{where}: field {name!r} has the wrong type ({arr.dtype}, expected {np.dtype(want)})")
    if want is np.int32 and arr.size and arr.dtype.kind != "b":
        info = np.iinfo(np.int32)
        if arr.min() < info.min or arr.max() > info.max:
            raise DatasetError(f"{where}: field {name!r} holds values outside int32 ({arr.min()} to {arr.max()})")


def read_dataset_metadata(path: str | Path) -> dict:
    """The metadata of the dataset file ``path`` (env, tasks, task parameters, behaviour, seed,
    extra) without reading its arrays."""
    path = Path(path)
    return _parse_metadata(path, _read_entries(path, metadata_only=True)["metadata"])


def load_dataset(
    path: str | Path, obs_dim: int | None = None, act_dim: int | None = None, env: str | None = None
) -> MultiTaskDataset:
    """Load and validate a dataset written by :func:`save_dataset`; a truncated or corrupt file,
    missing fields, wrong shapes or types and NaN values raise :class:`DatasetError`."""
    path = Path(path)
    contents = _read_entries(path)
    meta = _parse_metadata(path, contents["metadata"])
    if env is not None and meta["env"] != env:
        raise DatasetError(f"{path}: dataset is for env {meta['env']!r}, not {env!r}")
    tasks = {}
    for k in meta["tasks"]:
        missing = [name for name in FIELDS if f"task{k}/{name}" not in contents]
        if missing:
            raise DatasetError(f"{path}: task {k} lacks field(s) {missing}")
        for name in FIELDS:
            _check_dtype(f"{path} (task {k})", name, contents[f"task{k}/{name}"])
        try:
            task = TaskData(**{name: contents[f"task{k}/{name}"] for name in FIELDS})
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{path} (task {k}): a field has the wrong type ({one_line(exc)})") from None
        validate_task(task, f"{path} (task {k})", obs_dim, act_dim)
        tasks[int(k)] = task
    if not tasks:
        raise DatasetError(f"{path}: no tasks")
    return MultiTaskDataset(
        env=meta["env"],
        tasks=tasks,
        task_params={int(k): v for k, v in meta.get("task_params", {}).items()},
        behaviour=meta.get("behaviour", "unknown"),
        seed=meta.get("seed"),
        source=str(path),
        extra=meta.get("extra", {}),
    )
