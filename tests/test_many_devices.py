"""Training, evaluation and certification on any number of CPU devices (issue 32): 3 devices
divide no task count here (10 training, 5 test tasks: everything on one device), 16 split the
10 training tasks over 10 devices and the 5 test tasks over 5 others. Each count runs in a child
process (JAX fixes its devices at start) and must give the numbers of this process's 2-device run
up to float rounding of the cross-task sums (pbomac.sharding)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from pbomac import cli

TINY_FLAGS = (
    "--env point-robot-wind --steps 50 --steps-per-call 50 --eval-every 50 --hidden 16,16 --batch-size 32 "
    "--num-evals 1 --final-episodes 2 --random-episodes 1 --cert-samples 200 --no-progress"
).split()


def _run_all(run: str, data: str, algo: str) -> list[list[str]]:
    """The three commands: train, evaluate (re-adapts and rolls out), certify."""
    return [["train", "--algo", algo, "--data", data, "--out", run, *TINY_FLAGS], ["evaluate", run], ["certify", run]]


def _numbers(run) -> dict:
    summary = json.loads((run / "summary.json").read_text())
    cert = json.loads((run / "certificate.json").read_text())
    return {
        "meta_test": summary["meta_test"]["return_mean"],
        "per_task": [r["value"] for r in summary["bound"]["per_task"]],
        "kl": [r["kl"] for r in summary["bound"]["per_task"]],
        "certify_per_task": [r["value"] for r in cert["per_task"]],
        "transfer": summary["bound"]["transfer"]["value"],
    }


@pytest.mark.parametrize("devices,algo", [(3, "pbomac-latent"), (16, "pbomac")])
def test_any_device_count_gives_the_two_device_numbers(tmp_path, scripted_data_path, devices, algo):
    data = str(scripted_data_path.parent)
    many = tmp_path / f"devices{devices}"
    script = (
        "import sys; from pbomac.cli import main; "
        f"sys.exit(next((rc for argv in {_run_all(str(many), data, algo)!r} if (rc := main(argv))), 0))"
    )
    env = {**os.environ, "PBOMAC_CPU_DEVICES": str(devices)}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two = tmp_path / "devices2"  # this process: the suite's two devices
    for argv in _run_all(str(two), data, algo):
        assert cli.main(argv) == 0
    got, want = _numbers(many), _numbers(two)
    assert got["meta_test"] == pytest.approx(want["meta_test"], rel=1e-3, abs=1e-3)
    for name in ("per_task", "kl", "certify_per_task"):
        assert got[name] == pytest.approx(want[name], rel=1e-3, abs=1e-4), name
    assert got["transfer"] == pytest.approx(want["transfer"], abs=1e-4)
