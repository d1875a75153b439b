"""Default datasets: our cached expert data, or the authors' data when ``PBOMAC_OFFICIAL_DATA`` is set.

The cache lives in ``$PBOMAC_CACHE`` (default ``~/.cache/pbomac``); ``data/<env>/dataset.npz`` is
what ``pbomac demo`` and ``pbomac collect --out <cache>/data/<env>`` write. Point-Robot-Wind's
default data is collected on first use (a few minutes); the other benchmarks' experts take an
hour or more per benchmark, so they are never collected implicitly.

:func:`default_dataset_for` also takes the run's ``env_options``: a Point-Robot-Wind family whose
data-relevant options differ from the default 15-task family (e.g. 200 tasks) trains on the
scripted expert's data (:mod:`pbomac.data.scripted_point`, seconds to collect), cached in
``data/point-robot-wind-<n_tasks>[-<option><value>...]`` and checked against the family before use.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

from pbomac.errors import ConfigError, DatasetError
from pbomac.io import collection_lock

OFFICIAL_FOLDERS = {
    "point-robot-wind": "point_robot_wind_norm",
    "cheetah-vel": "cheetah_vel_new_norm",
    "cheetah-dir": "cheetah_dir_new_norm",
    "ant-dir": "ant_dir_norm",
}
AUTO_COLLECT = ("point-robot-wind",)


def cache_dir() -> Path:
    base = os.environ.get("PBOMAC_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "pbomac"
    )
    return Path(base)


def cached_data_dir(env: str) -> Path:
    return cache_dir() / "data" / env


def own_dataset(env: str, progress: bool = True, log=print) -> str:
    """The folder of our own collected expert data of ``env`` (``--data own``): the cache's
    ``data/<env>``, which ``pbomac collect --env ENV --out`` that folder writes. Point-Robot-Wind's
    is collected on first use (about 2 minutes); the MuJoCo experts take about an hour, so a
    missing one is a :class:`ConfigError` naming the command."""
    cached = cached_data_dir(env)
    if (cached / "dataset.npz").exists():
        return str(cached)
    if env not in AUTO_COLLECT:
        raise ConfigError(
            f"--data own: no {env} data of our own in {cached}: collect it first with "
            f"`pbomac collect --env {env} --out {cached}` (per-task SAC experts, the budget of "
            f"pbomac.data.collect.DEFAULT_BUDGETS), or name the data explicitly"
        )
    from pbomac.data.collect import collect
    from pbomac.envs import get_family

    with collection_lock(cached, log):  # runs sharing the cache collect it once: the others wait, then read it
        if not (cached / "dataset.npz").exists():
            log(f"collecting the default {env} expert data (per-task SAC) into {cached}")
            family = get_family(env)
            collect(family, cached, seed=0, n_trajectories=50, progress=progress, tasks=family.all_tasks)
    return str(cached)


def default_dataset(env: str, progress: bool = True, log=print) -> str:
    """The dataset ``env`` trains on when none is given: the cached expert data, else the authors'
    folder under ``$PBOMAC_OFFICIAL_DATA``, else (Point-Robot-Wind only) freshly collected data."""
    cached = cached_data_dir(env)
    if (cached / "dataset.npz").exists():
        return str(cached)
    official = os.environ.get("PBOMAC_OFFICIAL_DATA")
    if official and env in OFFICIAL_FOLDERS and (Path(official) / OFFICIAL_FOLDERS[env]).is_dir():
        return str(Path(official) / OFFICIAL_FOLDERS[env])
    if env not in AUTO_COLLECT:
        raise ConfigError(
            f"no default dataset for {env}: run `pbomac collect --env {env} --out {cached}`, "
            f"set PBOMAC_OFFICIAL_DATA to the authors' data folder, or name the data explicitly"
        )
    return own_dataset(env, progress, log)


# the scripted expert's settings for the cached Point-Robot-Wind data of non-default families:
# 200 trajectories per task, so that a meta-test task's adaptation split (70 %) holds 140
# independent units under the whole-trajectory dependency model (a per-task certificate's
# complexity term shrinks like 1 / units; docs/certificates.md)
SCRIPTED_POINT_SETTINGS: dict[str, Any] = {"n_trajectories": 200, "action_noise": 0.1, "seed": 0}


def point_robot_cache_name(family) -> str | None:
    """The cache folder name of a Point-Robot-Wind family's scripted-expert data, or ``None`` for
    the default family's data (same winds, action scale and horizon as the 15-task default; the
    train/test split does not change the data).

    The name is ``point-robot-wind-<n_tasks>`` followed by ``-<option><value>`` for each of
    ``n_wind_draws``, ``action_scale``, ``horizon`` (in that order) that differs from its usual
    value: the default's for ``action_scale`` and ``horizon``, and ``max(20, n_tasks)`` (the
    fewest draws such a family can use) for ``n_wind_draws``.
    """
    from pbomac.envs.point_robot_wind import PointRobotWindFamily

    default = PointRobotWindFamily()
    if (family.n_tasks, family.n_wind_draws, float(family.action_scale), family.horizon) == (
        default.n_tasks,
        default.n_wind_draws,
        float(default.action_scale),
        default.horizon,
    ):
        return None
    usual = {
        "n_wind_draws": max(default.n_wind_draws, family.n_tasks),
        "action_scale": float(default.action_scale),
        "horizon": default.horizon,
    }
    parts = [f"{family.id}-{family.n_tasks}"]
    for name, value in usual.items():
        mine = float(getattr(family, name)) if name == "action_scale" else int(getattr(family, name))
        if mine != value:
            parts.append(f"{name}{mine!r}")
    return "-".join(parts)


def _cached_metadata(path: Path) -> dict:
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as npz:  # reads the metadata entry only
            return json.loads(str(npz["metadata"]))
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError, json.JSONDecodeError) as exc:
        raise DatasetError(
            f"{path}: unreadable cached dataset ({type(exc).__name__}: {exc}); delete its folder "
            f"to re-collect it, or name the data explicitly"
        ) from None


def _mismatch(meta: dict, family) -> str | None:
    """Why the cached metadata ``meta`` is not the scripted data of ``family`` (``None`` if it is)."""
    from pbomac.data.scripted_point import family_signature

    if meta.get("env") != family.id:
        return f"it is for env {meta.get('env')!r}"
    extra = meta.get("extra") or {}
    for name in ("n_trajectories", "action_noise"):
        if extra.get(name) != SCRIPTED_POINT_SETTINGS[name]:
            return f"{name}={extra.get(name)!r}, not {SCRIPTED_POINT_SETTINGS[name]!r}"
    for name, want in family_signature(family).items():
        if extra.get(name) != want:
            shown = "the winds" if name == "winds" else f"{name}={extra.get(name)!r}, not {want!r}"
            return f"its family differs ({shown})"
    if meta.get("tasks") != list(family.all_tasks):
        return f"it holds tasks {meta.get('tasks')!r:.60}, not 0-{family.n_tasks - 1}"
    params = meta.get("task_params") or {}
    if any(params.get(str(k)) != family.task_params(k) for k in family.all_tasks):
        return "its task parameters differ"
    return None


def default_dataset_for(env: str, env_options: dict, progress: bool = True, log=print) -> str:
    """The dataset folder a run of ``env`` with ``env_options`` trains on when no data is given.

    Point-Robot-Wind families whose data-relevant options differ from the default (e.g. 200
    tasks) use the scripted expert's data in ``cache_dir()/data/<point_robot_cache_name>``,
    collected on first use; a cached dataset that is not this family's (task count, winds, action
    scale, horizon) is re-collected if our scripted expert wrote it, and rejected with a
    :class:`DatasetError` otherwise. Every other case is :func:`default_dataset`.
    """
    if env != "point-robot-wind":
        return default_dataset(env, progress=progress, log=log)
    from pbomac.envs import get_family

    family = get_family(env, **(env_options or {}))
    name = point_robot_cache_name(family)
    if name is None:
        return default_dataset(env, progress=progress, log=log)
    folder = cache_dir() / "data" / name
    if (folder / "dataset.npz").exists() and _mismatch(_cached_metadata(folder / "dataset.npz"), family) is None:
        return str(folder)  # collected and this family's: nothing to wait for (a read-only cache works)
    with collection_lock(folder, log):  # runs sharing the cache collect it once: the others wait, then read it
        return _scripted_point_data(env, family, folder, progress, log)


def _scripted_point_data(env: str, family, folder: Path, progress: bool, log) -> str:
    """:func:`default_dataset_for`'s Point-Robot-Wind data in ``folder``, checked, collected or
    re-collected (under the caller's :func:`~pbomac.io.collection_lock`)."""
    path = folder / "dataset.npz"
    if path.exists():
        meta = _cached_metadata(path)
        why = _mismatch(meta, family)
        if why is None:
            return str(folder)
        from pbomac.data.scripted_point import EXPERT_NAME

        if (meta.get("extra") or {}).get("behaviour_policy") != EXPERT_NAME:
            raise DatasetError(
                f"{path}: cached data do not match the {family.n_tasks}-task {env} family ({why}) "
                f"and were not written by the scripted expert; delete the folder or name the data "
                f"explicitly"
            )
        log(f"re-collecting the {env} scripted-expert data in {folder}: the cached data do not match ({why})")
    else:
        log(f"collecting the {family.n_tasks}-task {env} scripted-expert data into {folder}")
    from pbomac.data.scripted_point import collect_scripted_point

    collect_scripted_point(family, folder, progress=progress, **SCRIPTED_POINT_SETTINGS)
    return str(folder)
