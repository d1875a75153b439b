"""Offline datasets: our format, the authors' layout, and expert data collection."""

from pathlib import Path

from pbomac.data.dataset import (FIELDS, FORMAT_VERSION, MultiTaskDataset, TaskData, load_dataset,
                                 save_dataset)
from pbomac.data.official import is_official_layout, load_official
from pbomac.errors import DatasetError

DATASET_FILE = "dataset.npz"


def load_any(path, family, obs_dim=None, act_dim=None) -> MultiTaskDataset:
    """Load ``path`` as our format (a ``.npz`` file or a folder holding ``dataset.npz``) or the
    authors' layout (a folder of ``goal_idx<k>`` folders), with the tasks ``family`` needs."""
    path = Path(path)
    if is_official_layout(path):
        params = {k: family.task_params(k) for k in family.all_tasks}
        return load_official(path, family.id, family.all_tasks, family.horizon, obs_dim, act_dim,
                             task_params=params)
    file = path / DATASET_FILE if path.is_dir() else path
    if path.is_dir() and not file.exists():
        raise DatasetError(f"{path}: neither a pbomac dataset folder ({DATASET_FILE}) nor the authors' "
                           f"layout (goal_idx<k>/ folders)")
    return load_dataset(file, obs_dim, act_dim, env=family.id).subset(family.all_tasks)


__all__ = ["FIELDS", "FORMAT_VERSION", "MultiTaskDataset", "TaskData", "load_dataset", "save_dataset",
           "load_official", "is_official_layout", "load_any", "DATASET_FILE", "DatasetError"]
