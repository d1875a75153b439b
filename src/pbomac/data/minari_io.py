"""Offline meta-RL datasets as local Minari datasets (Farama's offline-RL dataset standard).

``pbomac data export DIR --minari NAME`` writes, and ``--data minari:NAME`` reads back, a
:class:`~pbomac.data.dataset.MultiTaskDataset` as **one Minari dataset per task**, with ids
``NAME/task-<k>-v0`` in the Minari namespace ``NAME``, under Minari's datasets root
(``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``). Nothing is ever uploaded.

Why one dataset per task rather than one dataset with the task id in each episode's metadata:
Minari's unit is the dataset of one MDP. A dataset has one ``env_spec`` (the env that
``recover_environment`` rebuilds), one pair of spaces, and ``combine_datasets`` refuses to merge
datasets whose env specs differ; single-task offline-RL code iterates a dataset's episodes as
samples of one MDP. Each task of a meta-RL benchmark is a different MDP (its own wind, target
velocity, goal), so one mixed dataset would make every ordinary Minari consumer silently train
on a mixture of tasks, with the task only hidden in metadata. Minari's namespaces are the
convention for grouping related datasets (``D4RL/door/human-v0``, ``D4RL/door/expert-v0``):
here ``NAME`` groups the tasks, any one task can be loaded alone with plain Minari
(``minari.load_dataset("NAME/task-3-v0")``), and reading a few tasks reads only their files.

Mapping of transitions to Minari episodes (exact, bit for bit):

* A Minari episode stores ``T + 1`` observations and ``T`` actions, rewards, terminations and
  truncations. Our trajectory stores ``T`` transitions ``(obs, action, reward, next_obs,
  terminal, timeout)``. An episode is a run of rows of one trajectory in which
  ``next_obs[t] == obs[t + 1]`` bit for bit and ``step`` goes up by one; its observations are
  ``obs[0..T-1]`` followed by ``next_obs[T-1]``. Where a trajectory breaks either rule (data
  that was not recorded as one continuous rollout), it is written as several consecutive Minari
  episodes, each continuous; reading concatenates them again, so every row comes back.
* ``terminations`` is our ``terminal`` (a true end, no bootstrapping); ``truncations`` is our
  ``timeout`` (cut by the time limit). Both are stored as they are, row for row.
* Each episode's metadata holds ``pbomac_traj_id`` and ``pbomac_step0`` (the ``traj_id`` of its
  rows and the ``step`` of its first row), so ids and steps come back unchanged.
* What Minari has no field for goes into each task dataset's metadata under ``"pbomac"``:
  our env id and its Gymnasium id, the task id and its parameters, every task id of the export,
  the behaviour policy (also Minari's ``algorithm_name``), the seed, the ``extra`` metadata and
  the path the data was exported from (``source``). The same block, without the per-task
  fields, is the namespace's metadata. Loaded back, the dataset's ``source`` is
  ``minari:NAME`` (as :func:`pbomac.data.load_dataset` sets it to the file it read);
  ``metadata()`` and every array equal the exported ones.

The spaces are ``Box(-inf, inf)`` of float32 (the data does not record the env's bounds) and
``env_spec`` is left empty: a task's env depends on family options (e.g. ``n_tasks``) that the
data does not record; ``gym_id``, ``task`` and ``task_params`` in the ``"pbomac"`` block name it.

Minari is optional (``pip install "pbomac[minari]"``) and imported only here, lazily.
"""

from __future__ import annotations

import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from pbomac.data.dataset import FIELDS, MultiTaskDataset, TaskData, validate_task
from pbomac.errors import DatasetError
from pbomac.io import one_line

PREFIX = "minari:"
KIND = "pbomac offline meta-RL dataset"
FORMAT_VERSION = 1
INSTALL_HINT = 'pip install "pbomac[minari]"'
# without them Minari would rebuild the spaces from an env made out of the file's env_spec
_SPACES = ("observation_space", "action_space")
_INT32 = np.iinfo(np.int32)  # TaskData's traj_id and step
_NAME_RE = re.compile(r"[-_\w][-_\w/]*[-_\w]+")  # Minari's namespace syntax


def _minari():
    try:
        import minari
    except ImportError:
        raise DatasetError(f"Minari datasets need the optional Minari package: {INSTALL_HINT}") from None
    return minari


def task_dataset_id(name: str, task: int) -> str:
    """The Minari id of task ``task`` of export ``name``."""
    return f"{name}/task-{task}-v0"


def datasets_root() -> Path:
    """Minari's local datasets root (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``)."""
    _minari()
    from minari.storage import get_dataset_path

    return Path(get_dataset_path())


def _check_name(name: str) -> None:
    if not _NAME_RE.fullmatch(name) or "//" in name or name.endswith("/"):
        raise DatasetError(
            f"minari:{name}: not a valid Minari namespace (letters, digits, '-', '_', "
            f"'/' between parts, at least 2 characters)"
        )


def _segments(task: TaskData) -> list[tuple[int, int]]:
    """``[start, stop)`` row ranges, each one Minari episode (see the module docstring)."""
    n = len(task)
    obs_bits = task.obs.view(np.uint32)
    next_bits = task.next_obs.view(np.uint32)
    cut = np.ones(n, dtype=bool)
    cut[1:] = (
        (task.traj_id[1:] != task.traj_id[:-1])
        | (task.step[1:] != task.step[:-1] + 1)
        | np.any(obs_bits[1:] != next_bits[:-1], axis=1)
    )
    starts = np.flatnonzero(cut)
    return list(zip(starts.tolist(), np.append(starts[1:], n).tolist(), strict=True))


def _block(dataset: MultiTaskDataset, name: str) -> dict:
    return {
        "kind": KIND,
        "format_version": FORMAT_VERSION,
        "name": name,
        "env": dataset.env,
        "gym_id": f"pbomac/{dataset.env}-v0",
        "tasks": sorted(dataset.tasks),
        "behaviour": dataset.behaviour,
        "seed": dataset.seed,
        "source": dataset.source,
        "extra": dataset.extra,
    }


def export_minari(
    dataset: MultiTaskDataset, name: str, description: str | None = None, author: str | None = None
) -> list[str]:
    """Write ``dataset`` as the local Minari datasets ``NAME/task-<k>-v0`` and return their ids.

    Raises :class:`DatasetError` if Minari is missing, ``name`` is malformed or taken (delete it
    with ``minari delete`` first), or the data has nothing to write. A failed export leaves
    nothing behind.
    """
    minari = _minari()
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer
    from minari.namespace import create_namespace

    _check_name(name)
    if not dataset.tasks:
        raise DatasetError(f"{dataset.source or 'dataset'}: no tasks to export")
    root = datasets_root()
    target = root / name
    for parent in [target, *target.parents]:
        if parent == root:
            break
        if parent.exists() and (parent == target or (parent / "data").is_dir()):
            raise DatasetError(
                f"minari:{name}: {parent} exists already (remove it with `minari delete` or choose another name)"
            )
    created = [p for p in [target, *target.parents] if p.is_relative_to(root) and p != root and not p.exists()]
    block = _block(dataset, name)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (dataset.obs_dim,), np.float32)
    act_space = gym.spaces.Box(-np.inf, np.inf, (dataset.act_dim,), np.float32)
    ids = []
    try:
        create_namespace(
            name,
            description=f"pbomac offline meta-RL data: {dataset.env}, "
            f"{len(dataset.tasks)} tasks (one dataset per task)",
            pbomac=block,
        )
        for k in sorted(dataset.tasks):
            task = dataset.tasks[k]
            validate_task(task, f"{dataset.source or 'dataset'} (task {k})")
            segments = _segments(task)
            buffers = [
                EpisodeBuffer(
                    observations=np.concatenate([task.obs[a:b], task.next_obs[b - 1 : b]]),
                    actions=task.action[a:b],
                    rewards=task.reward[a:b],
                    terminations=task.terminal[a:b],
                    truncations=task.timeout[a:b],
                    infos={},
                )
                for a, b in segments
            ]
            dataset_id = task_dataset_id(name, k)
            params = dataset.task_params.get(k, {})
            text = description or (
                f"pbomac offline meta-RL data: {dataset.env} task {k} {params}, "
                f"one of tasks {block['tasks']} (namespace {name})"
            )
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # unset author, code link, env spec
                out = minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    observation_space=obs_space,
                    action_space=act_space,
                    algorithm_name=dataset.behaviour,
                    description=text,
                    author=author,
                    data_format="hdf5",
                    jpeg_encoding=False,
                )
            out.storage.update_episode_metadata(
                [{"pbomac_traj_id": int(task.traj_id[a]), "pbomac_step0": int(task.step[a])} for a, _ in segments],
                range(len(segments)),
            )
            out.storage.update_metadata({"pbomac": {**block, "task": k, "task_params": params}})
            ids.append(dataset_id)
    except BaseException as exc:
        for folder in created:  # deepest first: the export, then the parent namespaces it created
            shutil.rmtree(folder, ignore_errors=True)
        if isinstance(exc, (ValueError, OSError)):
            raise DatasetError(f"minari:{name}: export failed ({one_line(exc)})") from None
        raise
    return ids


def load_minari(
    name: str, obs_dim: int | None = None, act_dim: int | None = None, env: str | None = None
) -> MultiTaskDataset:
    """Read back an export of :func:`export_minari`: ``name`` is its namespace (every task) or
    one task's id ``NAME/task-<k>-v0``. Raises :class:`DatasetError` for a missing name, a Minari
    dataset that is not an offline meta-RL dataset written by pbomac, an incomplete export, or
    data for another env than ``env``."""
    minari = _minari()
    from minari.dataset.minari_storage import MinariStorage

    where = f"{PREFIX}{name}"
    if not name or name.startswith("/") or ".." in name.split("/"):
        raise DatasetError(f"{where}: not a Minari dataset name")
    root = datasets_root()
    path = root / name
    if not path.is_dir():
        raise DatasetError(
            f"{where}: no local Minari dataset or namespace {name!r} under {root} (MINARI_DATASETS_PATH)"
        )
    if (path / "data").is_dir():
        ids = [name]
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ids = sorted(minari.list_local_datasets(prefix=name))
        if not ids:
            raise DatasetError(f"{where}: the Minari namespace holds no datasets")
    blocks = {}
    for dataset_id in ids:
        try:
            meta = MinariStorage.read_raw_metadata(root / dataset_id / "data")
        except (ValueError, OSError, RecursionError) as exc:
            raise DatasetError(f"{where}: unreadable Minari dataset {dataset_id} ({one_line(exc)})") from None
        if not isinstance(meta, dict):
            raise DatasetError(f"{where}: {dataset_id} has invalid Minari metadata (not a JSON object)")
        block = meta.get("pbomac")
        if not isinstance(block, dict) or block.get("kind") != KIND:
            raise DatasetError(
                f"{where}: {dataset_id} is a Minari dataset but not an offline meta-RL dataset "
                f"(no pbomac task metadata; write one with `pbomac data export DIR --minari NAME`)"
            )
        if block.get("format_version") != FORMAT_VERSION:
            raise DatasetError(
                f"{where}: {dataset_id} has pbomac format version {block.get('format_version')}, not {FORMAT_VERSION}"
            )
        if not _valid_block(block):
            raise DatasetError(
                f"{where}: {dataset_id} has invalid pbomac metadata (needs name, env, task, tasks, "
                f"task_params and extra)"
            )
        if not all(isinstance(meta.get(k), str) for k in _SPACES):
            raise DatasetError(f"{where}: {dataset_id} has invalid Minari metadata (needs {' and '.join(_SPACES)})")
        blocks[dataset_id] = block
    first = next(iter(blocks.values()))
    for dataset_id, block in blocks.items():
        if block["env"] != first["env"] or block["name"] != first["name"]:
            raise DatasetError(
                f"{where}: {dataset_id} belongs to export {block['name']!r} ({block['env']}), "
                f"not {first['name']!r} ({first['env']})"
            )
    if env is not None and first["env"] != env:
        raise DatasetError(f"{where}: dataset is for env {first['env']!r}, not {env!r}")
    by_task: dict[Any, str] = {}
    for dataset_id, block in blocks.items():
        if block["task"] in by_task:
            raise DatasetError(f"{where}: task {block['task']} is in both {by_task[block['task']]} and {dataset_id}")
        by_task[block["task"]] = dataset_id
    if len(ids) > 1 and sorted(by_task) != sorted(first["tasks"]):
        missing = sorted(set(first["tasks"]) - set(by_task))
        raise DatasetError(f"{where}: incomplete export, tasks {missing} are missing")
    tasks = {}
    for k in sorted(by_task):
        dataset_id = by_task[k]
        try:
            task = _read_task(minari.load_dataset(dataset_id), f"{where} ({dataset_id})")
        except DatasetError:
            raise
        except Exception as exc:  # noqa: BLE001  (Minari and h5py on a damaged file raise almost any error)
            raise DatasetError(
                f"{where}: unreadable Minari dataset {dataset_id} ({type(exc).__name__}: {one_line(exc)})"
            ) from None
        validate_task(task, f"{where} (task {k})", obs_dim, act_dim)
        tasks[int(k)] = task
    return MultiTaskDataset(
        env=first["env"],
        tasks=tasks,
        task_params={int(k): blocks[by_task[k]].get("task_params", {}) for k in tasks},
        behaviour=first.get("behaviour", "unknown"),
        seed=first.get("seed"),
        source=where,
        extra=first.get("extra", {}),
    )


def _valid_block(block: dict) -> bool:
    def is_int(x):
        return isinstance(x, int) and not isinstance(x, bool)

    return (
        isinstance(block.get("name"), str)
        and isinstance(block.get("env"), str)
        and is_int(block.get("task"))
        and isinstance(block.get("tasks"), list)
        and all(is_int(k) for k in block["tasks"])
        and isinstance(block.get("task_params", {}), dict)
        and isinstance(block.get("extra", {}), dict)
    )


def _read_task(data, where: str) -> TaskData:
    storage = data.storage
    indices = range(storage.total_episodes)
    cols: dict[str, list[np.ndarray]] = {name: [] for name in FIELDS}
    for ep, meta in zip(storage.get_episodes(indices), storage.get_episode_metadata(indices), strict=True):
        obs = np.asarray(ep["observations"])
        n = len(ep["rewards"])
        if obs.ndim != 2 or len(obs) != n + 1 or "pbomac_traj_id" not in meta:
            raise DatasetError(
                f"{where}: episode {ep['id']} is not a pbomac episode (observations {obs.shape}, {n} steps)"
            )
        cols["obs"].append(obs[:-1])
        cols["next_obs"].append(obs[1:])
        cols["action"].append(np.asarray(ep["actions"]))
        cols["reward"].append(np.asarray(ep["rewards"]))
        cols["terminal"].append(np.asarray(ep["terminations"]))
        cols["timeout"].append(np.asarray(ep["truncations"]))
        traj, step0 = int(meta["pbomac_traj_id"]), int(meta["pbomac_step0"])
        if not (_INT32.min <= traj <= _INT32.max and _INT32.min <= step0 <= _INT32.max - n):
            raise DatasetError(
                f"{where}: episode {ep['id']} has a trajectory id or step outside int32 ({traj}, {step0})"
            )
        cols["traj_id"].append(np.full(n, traj))
        cols["step"].append(step0 + np.arange(n))
    if not cols["reward"]:
        raise DatasetError(f"{where}: no episodes")
    return TaskData(**{name: np.concatenate(v) for name, v in cols.items()})


__all__ = ["PREFIX", "export_minari", "load_minari", "task_dataset_id", "datasets_root", "INSTALL_HINT"]
