"""An experiment on a Ray cluster of two nodes (``run_experiment(..., address=...)``).

``ray.cluster_utils.Cluster`` starts a head and a worker node on this machine, each with one
CPU; every trial asks for one CPU, so trials can only run side by side by using both nodes.
Each trial records the node it ran on. Both nodes see the same file system here; on a real
cluster the data and the experiment folder must be on storage that every node mounts.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from pbomac.running import experiment as ex
from tests.conftest import TINY_TRIAL as TINY

SECONDS_PER_TRIAL = 2.0


def node_trial(config: dict, out: str) -> dict:
    """A finished run directory (no training) that records the Ray node the trial ran on; it
    holds its CPU a little while so that the other trials have to go to the other node."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    time.sleep(SECONDS_PER_TRIAL)
    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(config))
    (run / "metrics.csv").write_text(f"step,meta_test_return\n0,0\n50,{config['seed']}\n")
    summary = {
        "env": config["env"],
        "seed": config["seed"],
        "steps": 50,
        "node": node,
        "meta_test": {"return_mean": float(config["seed"])},
        "behaviour": {"return_mean": 1.0},
        "random": {"return_mean": -1.0},
    }
    (run / "summary.json").write_text(json.dumps(summary))
    return summary


@pytest.fixture
def cluster(monkeypatch, one_ray_at_a_time):
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    assert not ray.is_initialized()
    # no token auth: it would create ~/.ray/auth_token; no dashboard
    c = Cluster(
        initialize_head=True, enable_token_auth=False, head_node_args={"num_cpus": 1, "include_dashboard": False}
    )
    try:
        c.add_node(num_cpus=1, include_dashboard=False)
        c.wait_for_nodes()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


def test_trials_run_on_both_nodes(cluster, scripted_data_path, tmp_path):
    import ray

    # the trial function lives in this test module, which Ray workers cannot import: ship it by value
    ray.cloudpickle.register_pickle_by_value(__import__(node_trial.__module__))
    spec = {
        "name": "cluster",
        "benchmarks": [{"id": "prw", "config": dict(TINY), "data": str(scripted_data_path)}],
        "algos": ["pbomac"],
        "seeds": [0, 1, 2, 3],
    }
    t0 = time.time()
    records = ex.run_experiment(
        spec, tmp_path, address=cluster.address, cpus_per_trial=1, trial_fn=node_trial, progress=False
    )
    seconds = time.time() - t0
    assert not ray.is_initialized()  # run_experiment connected to the cluster and disconnected again
    assert ex.failed(records) == [] and len(records) == 4
    nodes = [json.loads((tmp_path / "cluster" / r["dir"] / "summary.json").read_text())["node"] for r in records]
    expected = {cluster.head_node.node_id, *(n.node_id for n in cluster.worker_nodes)}
    assert set(nodes) == expected and len(expected) == 2, nodes
    # one CPU per node and a CPU per trial: never more than two trials at once
    assert seconds >= 2 * SECONDS_PER_TRIAL
