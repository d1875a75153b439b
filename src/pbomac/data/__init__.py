"""Offline datasets: our format, the authors' layout, and expert data collection."""

from pathlib import Path

from pbomac.data.dataset import FIELDS, FORMAT_VERSION, MultiTaskDataset, TaskData, load_dataset, save_dataset
from pbomac.data.official import is_official_layout, load_official, official_task_ids
from pbomac.errors import ConfigError, DatasetError

DATASET_FILE = "dataset.npz"


MINARI_PREFIX = "minari:"


def is_minari_ref(path) -> bool:
    """Whether ``path`` names a local Minari dataset (``minari:NAME``) rather than a file or folder."""
    return isinstance(path, str) and path.startswith(MINARI_PREFIX)


OWN_DATA = "own"
"""The data reference of our own collected expert data of a run's benchmark (``--data own``, the
``-own`` presets): ``pbomac collect --env ENV``'s output in the cache, :func:`pbomac.data.cache.own_dataset`."""


def is_own_ref(path) -> bool:
    """Whether ``path`` is :data:`OWN_DATA`, our own collected data of the run's benchmark."""
    return path == OWN_DATA


def resolve_data_ref(path) -> str:
    """``path`` made absolute for a config or an experiment spec; ``minari:NAME`` and ``own`` as they are."""
    if is_minari_ref(path) or is_own_ref(path):
        return path
    try:
        return str(Path(path).resolve())
    except (RuntimeError, OSError) as exc:  # a symlink loop (RuntimeError before Python 3.13)
        raise DatasetError(f"{path}: cannot resolve the data path ({exc})") from None


def load_any(path, family, obs_dim=None, act_dim=None, partial: bool = False) -> MultiTaskDataset:
    """Load ``path`` as our format (a ``.npz`` file or a folder holding ``dataset.npz``), the
    authors' layout (a folder of ``goal_idx<k>`` folders) or a local Minari export
    (``minari:NAME``, see :mod:`pbomac.data.minari_io`), with the tasks ``family`` needs; with
    ``partial`` those of them the data holds (at least one)."""
    if is_minari_ref(path):
        from pbomac.data.minari_io import load_minari

        dataset = load_minari(path[len(MINARI_PREFIX) :], obs_dim, act_dim, env=family.id)
        wanted = family.all_tasks
        if partial:
            wanted = _present(path, [k for k in sorted(dataset.tasks) if k in set(wanted)], family)
        return dataset.subset(wanted)
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such data folder or file")
    wanted = family.all_tasks
    if is_official_layout(path):
        if partial:
            wanted = _present(path, [k for k in official_task_ids(path) if k in set(wanted)], family)
        params = {k: family.task_params(k) for k in wanted}
        return load_official(path, family.id, wanted, family.horizon, obs_dim, act_dim, task_params=params)
    file = path / DATASET_FILE if path.is_dir() else path
    if path.is_dir() and not file.exists():
        raise DatasetError(
            f"{path}: neither a pbomac dataset folder ({DATASET_FILE}) nor the authors' layout (goal_idx<k>/ folders)"
        )
    dataset = load_dataset(file, obs_dim, act_dim, env=family.id)
    if partial:
        wanted = _present(file, [k for k in sorted(dataset.tasks) if k in set(wanted)], family)
    return dataset.subset(wanted)


def load_every_task(path, env: str | None = None, n_tasks: int | None = None) -> MultiTaskDataset:
    """Every task that the data at ``path`` holds, in any form :func:`load_any` reads. Our format
    and Minari exports name their env (``env``, if given, must match); the authors' layout needs
    ``env`` (and ``n_tasks`` when the family has more tasks than its default)."""
    if is_minari_ref(path):
        from pbomac.data.minari_io import load_minari

        return load_minari(path[len(MINARI_PREFIX) :], env=env)
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such data folder or file")
    if not is_official_layout(p):
        file = p / DATASET_FILE if p.is_dir() else p
        if p.is_dir() and not file.exists():
            raise DatasetError(
                f"{p}: neither a pbomac dataset folder ({DATASET_FILE}) nor the authors' layout (goal_idx<k>/ folders)"
            )
        return load_dataset(file, env=env)
    if env is None:
        raise ConfigError(f"{p}: the authors' layout does not name its benchmark: give --env")
    from pbomac.envs import get_family

    return load_any(p, get_family(env).with_n_tasks(n_tasks), partial=True)


def _present(path, tasks, family):
    if not tasks:
        raise DatasetError(f"{path}: none of {family.id}'s tasks 0-{family.n_tasks - 1} is in the data")
    return tuple(tasks)


__all__ = [
    "FIELDS",
    "FORMAT_VERSION",
    "MultiTaskDataset",
    "TaskData",
    "load_dataset",
    "save_dataset",
    "load_official",
    "is_official_layout",
    "load_any",
    "load_every_task",
    "is_minari_ref",
    "resolve_data_ref",
    "is_own_ref",
    "OWN_DATA",
    "MINARI_PREFIX",
    "DATASET_FILE",
    "DatasetError",
]
