"""Shared fixtures: the authors' data (when present) and a small scripted-expert dataset."""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

import numpy as np
import pytest

import pbomac  # noqa: F401  (registers the environments)
from pbomac.data.dataset import MultiTaskDataset, TaskData
from pbomac.envs import get_family

REPO = Path(__file__).resolve().parents[1]
OFFICIAL = Path(os.environ.get("PBOMAC_OFFICIAL_DATA", REPO.parent / "shared" / "data" / "pbomac-official"))
POINT_ROBOT_DATA = OFFICIAL / "point_robot_wind_norm"


def _enable_compile_cache():
    import jax

    cache = os.environ.get("PBOMAC_JAX_CACHE", str(REPO / ".pytest_cache" / "jax"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


_enable_compile_cache()

# the suite runs as the CLI does on a two-core machine: tasks split over two CPU devices
# (pbomac.sharding); fixed here, so that no test's order decides it (the CLI's main() asks too)
from pbomac.sharding import configure_cpu_devices  # noqa: E402

os.environ.setdefault("PBOMAC_CPU_DEVICES", "2")  # for the CLI's child processes too
assert configure_cpu_devices(int(os.environ["PBOMAC_CPU_DEVICES"])), "JAX started before conftest"


def needs_official(path: Path = POINT_ROBOT_DATA):
    return pytest.mark.skipif(not path.is_dir(), reason=f"authors' data not found at {path} (set PBOMAC_OFFICIAL_DATA)")


# the smallest config a real trial of an experiment spec trains with (Point-Robot-Wind, seconds)
TINY_TRIAL = {
    "env": "point-robot-wind",
    "steps": 50,
    "steps_per_call": 50,
    "eval_every": 50,
    "td3bc": {"hidden": [16, 16], "batch_size": 32},
    "meta_test": {
        "random_episodes": 1,
        "eval_train_tasks": False,
        "num_evals": 1,
        "final_episodes": 1,
        "adapt_steps": 4,
    },
}


def scripted_dataset(n_trajectories: int = 10, noise: float = 0.3, seed: int = 0, tasks=None) -> MultiTaskDataset:
    """Point-Robot-Wind data from a noisy scripted expert ``a = clip(g - s - w + noise)``."""
    family = get_family("point-robot-wind")
    rng = np.random.default_rng(seed)
    out = {}
    for k in tasks if tasks is not None else family.all_tasks:
        env = family.make(k)
        wind = np.array(family.task_params(k)["wind"])
        rows = []
        for traj in range(n_trajectories):
            obs, _ = env.reset(seed=seed + traj)
            for t in range(family.horizon):
                a = np.clip(np.array([1.0, 0.0]) - obs - wind + noise * rng.standard_normal(2), -1, 1)
                nxt, r, term, trunc, _ = env.step(a.astype(np.float32))
                rows.append((obs, a, r, nxt, term, trunc and not term, traj, t))
                obs = nxt
        cols = list(zip(*rows, strict=True))
        out[k] = TaskData(
            np.stack(cols[0]),
            np.stack(cols[1]),
            np.array(cols[2]),
            np.stack(cols[3]),
            np.array(cols[4]),
            np.array(cols[5]),
            np.array(cols[6]),
            np.array(cols[7]),
        )
    return MultiTaskDataset(
        "point-robot-wind", out, {k: family.task_params(k) for k in out}, behaviour="scripted noisy expert", seed=seed
    )


@pytest.fixture(scope="session")
def scripted_data():
    return scripted_dataset()


@pytest.fixture(scope="session")
def scripted_data_path(tmp_path_factory, scripted_data):
    from pbomac.data import save_dataset

    path = tmp_path_factory.mktemp("data") / "dataset.npz"
    save_dataset(scripted_data, path)
    return path


@pytest.fixture
def one_ray_at_a_time(tmp_path_factory):
    """Held for a test that starts Ray: an exclusive lock on a file that every pytest-xdist worker
    of this session shares (their base temp folders' parent), so that two Ray clusters never start
    side by side on this machine (a second head node waits on the first one's ports forever)."""
    root = tmp_path_factory.getbasetemp()
    shared = root.parent if root.name.startswith("popen-gw") else root
    with open(shared / "ray.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
