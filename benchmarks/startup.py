"""Time from the command to the first training step, cold and warm (issue 14, time to first result).

    python benchmarks/startup.py --out startup.json [--steps 250] [--repeats 2]

Runs ``pbomac train`` on Point-Robot-Wind (data from the scripted expert, written into a temporary
folder, so nothing needs downloading) in child processes that share one fresh ``PBOMAC_CACHE``: the
first run finds an empty JAX compilation cache (*cold*), the later ones find the programs the first
compiled (*warm*). Per run it reports, from the run's ``summary.json``:

* ``to_first_step_s``: from spawning the command to the first training call (``started_at_unix +
  first_step_s - spawn time``): imports, data, setup, the untrained prior's step-0 evaluation and
  compiling the training call;
* ``before_train_s``: from spawning to ``train()``'s start (imports, config, data);
* ``compile_s``: compiling the training calls; ``wall_s``: the whole command.

The table compares warm against cold in the same run (ratios, not absolute seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_once(data: Path, out: Path, cache: Path, steps: int) -> dict:
    env = {**os.environ, "PBOMAC_CACHE": str(cache)}
    cmd = [sys.executable, "-m", "pbomac.cli", "train", "--env", "point-robot-wind", "--data", str(data)]
    cmd += ["--out", str(out), "--steps", str(steps), "--eval-every", str(steps), "--no-progress"]
    spawned = time.time()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.time() - spawned
    if proc.returncode:
        sys.exit(f"pbomac train failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    t = json.loads((out / "summary.json").read_text())["throughput"]
    return {
        "to_first_step_s": t["started_at_unix"] + t["first_step_s"] - spawned,
        "before_train_s": t["started_at_unix"] - spawned,
        "compile_s": t["compile_s"],
        "wall_s": wall,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="startup.json")
    p.add_argument("--steps", type=int, default=250, help="meta-steps per run (one training call)")
    p.add_argument("--repeats", type=int, default=2, help="warm runs after the cold one")
    args = p.parse_args(argv)
    from pbomac.data.scripted_point import collect_scripted_point
    from pbomac.envs import get_family
    from pbomac.io import write_json

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        family = get_family("point-robot-wind")
        collect_scripted_point(family, tmp / "data", n_trajectories=50, seed=0)
        runs = [
            run_once(tmp / "data" / "dataset.npz", tmp / f"run{i}", tmp / "cache", args.steps)
            for i in range(1 + args.repeats)
        ]
    cold, warm = runs[0], {k: statistics.median(r[k] for r in runs[1:]) for k in runs[0]}
    rows = [(k, cold[k], warm[k], warm[k] / cold[k] if cold[k] else float("nan")) for k in cold]
    print(f"{'phase':<18} {'cold s':>8} {'warm s':>8} {'warm/cold':>10}")
    for k, c, w, r in rows:
        print(f"{k:<18} {c:8.1f} {w:8.1f} {r:10.2f}")
    import jax

    write_json(
        args.out,
        {
            "cold": cold,
            "warm_median": warm,
            "runs": runs,
            "steps": args.steps,
            "device": jax.devices()[0].device_kind,
            "jax": jax.__version__,
            "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
