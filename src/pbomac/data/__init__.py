"""Offline datasets: our format, the authors' layout, and expert data collection."""

from pathlib import Path

from pbomac.data.dataset import (FIELDS, FORMAT_VERSION, MultiTaskDataset, TaskData, load_dataset,
                                 save_dataset)
from pbomac.data.official import is_official_layout, load_official, official_task_ids
from pbomac.errors import DatasetError

DATASET_FILE = "dataset.npz"


def load_any(path, family, obs_dim=None, act_dim=None, partial: bool = False) -> MultiTaskDataset:
    """Load ``path`` as our format (a ``.npz`` file or a folder holding ``dataset.npz``) or the
    authors' layout (a folder of ``goal_idx<k>`` folders), with the tasks ``family`` needs; with
    ``partial`` those of them the data holds (at least one)."""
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
        raise DatasetError(f"{path}: neither a pbomac dataset folder ({DATASET_FILE}) nor the authors' "
                           f"layout (goal_idx<k>/ folders)")
    dataset = load_dataset(file, obs_dim, act_dim, env=family.id)
    if partial:
        wanted = _present(file, [k for k in sorted(dataset.tasks) if k in set(wanted)], family)
    return dataset.subset(wanted)


def _present(path, tasks, family):
    if not tasks:
        raise DatasetError(f"{path}: none of {family.id}'s tasks 0-{family.n_tasks - 1} is in the data")
    return tuple(tasks)


__all__ = ["FIELDS", "FORMAT_VERSION", "MultiTaskDataset", "TaskData", "load_dataset", "save_dataset",
           "load_official", "is_official_layout", "load_any", "DATASET_FILE", "DatasetError"]
