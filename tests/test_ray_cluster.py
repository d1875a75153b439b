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


def resumable_trial(config: dict, out: str) -> dict:
    """A trial that keeps its progress in its run directory, as training keeps its checkpoint: four
    steps, each recorded before the next. The first attempt of seed 1 kills its own Ray worker
    (SIGKILL) after its second step; a retry resumes from the recorded step. Every attempt appends
    its node to ``attempts.txt``; steps last ``config["_step_s"]`` seconds (a test knob)."""
    import os
    import signal

    import ray

    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    node = ray.get_runtime_context().get_node_id()
    with open(run / "attempts.txt", "a") as fh:
        fh.write(node + "\n")
    progress = run / "progress.json"
    state = json.loads(progress.read_text()) if progress.exists() else {"step": 0, "value": float(config["seed"])}
    while state["step"] < 4:
        time.sleep(config.get("_step_s", 0.0))
        state = {"step": state["step"] + 1, "value": state["value"] * 2 + 1}
        progress.write_text(json.dumps(state))
        if config.get("_kill_seed") == config["seed"] and state["step"] == 2 and not (run / "killed").exists():
            (run / "killed").write_text(node)
            os.kill(os.getpid(), signal.SIGKILL)
    summary = {
        "env": config["env"],
        "seed": config["seed"],
        "steps": 4,
        "node": node,
        "meta_test": {"return_mean": state["value"]},
        "behaviour": {"return_mean": 1.0},
        "random": {"return_mean": -1.0},
    }
    (run / "config.json").write_text(json.dumps({k: v for k, v in config.items() if not k.startswith("_")}))
    (run / "summary.json").write_text(json.dumps(summary))
    return summary


def _fault_spec(name: str, seeds) -> dict:
    return {
        "name": name,
        "benchmarks": [{"id": "prw", "config": dict(TINY)}],
        "algos": ["pbomac"],
        "seeds": list(seeds),
    }


def _undisturbed(seed: int) -> float:
    value = float(seed)
    for _ in range(4):
        value = value * 2 + 1
    return value


def _run_with_knobs(spec, out, knobs, **kw):
    """run_experiment with test knobs merged into every trial's config after validation."""
    real = resumable_trial

    def trial(config, run_dir):
        return real({**config, **knobs}, run_dir)

    return ex.run_experiment(spec, out, trial_fn=trial, progress=False, **kw)


def test_a_killed_worker_is_retried_from_its_checkpoint(tmp_path, scripted_data_path, one_ray_at_a_time, monkeypatch):
    """A Ray worker killed in the middle of a trial: Ray runs the trial again, it resumes from its
    run directory, and the experiment ends with the numbers of an undisturbed run."""
    import ray

    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    ray.cloudpickle.register_pickle_by_value(__import__(resumable_trial.__module__))
    spec = _fault_spec("killed", [0, 1])
    spec["benchmarks"][0]["data"] = str(scripted_data_path)
    records = _run_with_knobs(spec, tmp_path, {"_kill_seed": 1}, num_cpus=2)
    assert ex.failed(records) == []
    for seed in (0, 1):
        run = tmp_path / "killed" / "trials" / "pbomac" / "prw" / f"seed{seed}"
        summary = json.loads((run / "summary.json").read_text())
        assert summary["meta_test"]["return_mean"] == _undisturbed(seed)
        attempts = (run / "attempts.txt").read_text().split()
        assert len(attempts) == (2 if seed == 1 else 1) and (run / "killed").exists() == (seed == 1)


def test_a_lost_node_s_trials_run_elsewhere(cluster, scripted_data_path, tmp_path):
    """A node removed while its trials run: they run again on the remaining node and finish with
    the numbers of an undisturbed run."""
    import threading

    import ray

    ray.cloudpickle.register_pickle_by_value(__import__(resumable_trial.__module__))
    spec = _fault_spec("lost", [0, 1])
    spec["benchmarks"][0]["data"] = str(scripted_data_path)
    worker = next(iter(cluster.worker_nodes))
    exp = tmp_path / "lost" / "trials" / "pbomac" / "prw"

    def remove_the_worker_node():
        deadline = time.time() + 60
        while time.time() < deadline:  # both trials started (one per node: one CPU each)
            if all((exp / f"seed{s}" / "attempts.txt").exists() for s in (0, 1)):
                break
            time.sleep(0.2)
        time.sleep(1.0)
        cluster.remove_node(worker, allow_graceful=False)

    remover = threading.Thread(target=remove_the_worker_node)
    remover.start()
    records = _run_with_knobs(spec, tmp_path, {"_step_s": 1.5}, address=cluster.address, cpus_per_trial=1)
    remover.join()
    assert ex.failed(records) == [], records
    lost = []
    for seed in (0, 1):
        run = exp / f"seed{seed}"
        assert json.loads((run / "summary.json").read_text())["meta_test"]["return_mean"] == _undisturbed(seed)
        attempts = (run / "attempts.txt").read_text().split()
        if worker.node_id in attempts:
            lost.append(seed)
            assert len(attempts) == 2 and attempts[-1] == cluster.head_node.node_id
    assert len(lost) == 1  # the trial that ran on the removed node, finished on the head node
