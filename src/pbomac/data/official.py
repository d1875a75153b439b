"""Loader for the PBOMAC authors' layout (BENCHMARKS.md section 6).

``<dir>/goal_idx<k>/trj_evalsample<n>_step<S>.npy``: one trajectory per file, a NumPy object
array of shape ``(T, 4)`` whose rows are ``(obs, action, reward, next_obs)``. There is no done
column: the authors' loaders mark the last row of every file terminal, also when the trajectory
was only cut by the time limit. We record that row as ``timeout`` (or ``terminal`` when the
trajectory ended before ``horizon``); :meth:`TaskData.done` reproduces the authors' flag on request.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pbomac.data.dataset import MultiTaskDataset, TaskData, validate_task
from pbomac.errors import DatasetError

_TASK_DIR = re.compile(r"^goal_idx(\d+)$")
_TRJ_FILE = re.compile(r"^trj_evalsample(\d+)_step(\d+)\.npy$")


def is_official_layout(path: str | Path) -> bool:
    path = Path(path)
    return path.is_dir() and any(_TASK_DIR.match(p.name) for p in path.iterdir() if p.is_dir())


def official_task_ids(path: str | Path) -> list[int]:
    return sorted(int(m.group(1)) for p in Path(path).iterdir() if p.is_dir() and (m := _TASK_DIR.match(p.name)))


def _load_trajectory(file: Path, obs_dim: int | None, act_dim: int | None):
    try:
        arr = np.load(file, allow_pickle=True)
    except Exception as exc:  # noqa: BLE001  (a damaged pickle can raise almost any error)
        raise DatasetError(f"{file}: unreadable or truncated trajectory file ({type(exc).__name__}: {exc})") from None
    if not isinstance(arr, np.ndarray):
        raise DatasetError(f"{file}: not a .npy array file (got {type(arr).__name__})")
    if arr.ndim != 2 or arr.shape[1] != 4 or arr.shape[0] == 0:
        raise DatasetError(f"{file}: expected an object array of shape (T, 4), got {arr.shape}")
    try:
        obs = np.stack([np.asarray(x, dtype=np.float64) for x in arr[:, 0]])
        act = np.stack([np.asarray(x, dtype=np.float64) for x in arr[:, 1]])
        rew = np.asarray(arr[:, 2], dtype=np.float64)
        nxt = np.stack([np.asarray(x, dtype=np.float64) for x in arr[:, 3]])
    except (ValueError, TypeError) as exc:
        raise DatasetError(f"{file}: rows do not stack into arrays ({exc})") from None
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
                files.append((int(m.group(1)), p))
        if not files:
            raise DatasetError(f"{task_dir}: no trj_evalsample<n>_step<S>.npy files")
        parts = {name: [] for name in ("obs", "action", "reward", "next_obs", "terminal", "timeout", "traj_id", "step")}
        for traj, (n, file) in enumerate(sorted(files)):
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
