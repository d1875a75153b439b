"""Default datasets: our cached expert data, or the authors' data when ``PBOMAC_OFFICIAL_DATA`` is set.

The cache lives in ``$PBOMAC_CACHE`` (default ``~/.cache/pbomac``); ``data/<env>/dataset.npz`` is
what ``pbomac demo`` and ``pbomac collect --out <cache>/data/<env>`` write. Point-Robot-Wind's
default data is collected on first use (a few minutes); the other benchmarks' experts take an
hour or more per benchmark, so they are never collected implicitly.
"""

from __future__ import annotations

import os
from pathlib import Path

from pbomac.errors import ConfigError

OFFICIAL_FOLDERS = {"point-robot-wind": "point_robot_wind_norm", "cheetah-vel": "cheetah_vel_new_norm",
                    "cheetah-dir": "cheetah_dir_new_norm", "ant-dir": "ant_dir_norm"}
AUTO_COLLECT = ("point-robot-wind",)


def cache_dir() -> Path:
    base = os.environ.get("PBOMAC_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "pbomac")
    return Path(base)


def cached_data_dir(env: str) -> Path:
    return cache_dir() / "data" / env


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
        raise ConfigError(f"no default dataset for {env}: run `pbomac collect --env {env} --out {cached}`, "
                          f"set PBOMAC_OFFICIAL_DATA to the authors' data folder, or name the data explicitly")
    from pbomac.data.collect import collect
    from pbomac.envs import get_family

    log(f"collecting the default {env} expert data (per-task SAC) into {cached}")
    family = get_family(env)
    collect(family, cached, seed=0, env_steps=None, n_trajectories=50, progress=progress, tasks=family.all_tasks)
    return str(cached)
