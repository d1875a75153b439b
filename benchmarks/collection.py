"""Expert-data collection speed: SAC agents on one device against the agents split over one CPU
device per core (:mod:`pbomac.sharding`), side by side in one run.

    python benchmarks/collection.py --out FILE.json [--quick] [--envs cheetah-dir,cheetah-vel]

For each benchmark, :func:`pbomac.data.collect.collect` runs twice from the same seed with that
benchmark's default SAC settings (:data:`pbomac.data.collect.DEFAULT_BUDGETS`) at a short budget,
each in a child process (the device count is fixed when JAX starts): first with one CPU device
(the way collection ran before), then with one per core (what ``pbomac collect`` does now). It
reports each run's training wall time, its gradient steps per second per task (the collection's
pace: SAC does one gradient step per env step and task) and its env time, the ratios, and the
recorded behaviour returns of both. Both runs draw the same keys and batches, so their agents
differ only by float rounding; over many steps that grows as a change of seed would, and the
returns are compared with that in mind (the per-task returns are printed, not asserted).

Compile time is excluded from the rates (``compile_s``). The machine may be shared: compare the
ratios, not absolute rates across runs.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap

from pbomac.io import write_json
from pbomac.sharding import usable_cores

CHILD = """
import json, sys
import jax
jax.config.update("jax_num_cpu_devices", int(sys.argv[1]))
from pbomac.data.collect import collect
from pbomac.envs import get_family
family = get_family(sys.argv[2])
_, report = collect(family, sys.argv[3], seed=0, env_steps=int(sys.argv[4]), warmup_steps=int(sys.argv[5]),
                    n_trajectories=int(sys.argv[6]), progress=False)
t = report["throughput"]
print(json.dumps({
    "devices": report["devices"],
    "train_time_s": report["train_time_s"],
    "gradient_steps_per_s_per_task": t["gradient_steps_per_s_per_task"],
    "gradient_steps_per_update_s_per_task": t["gradient_steps_per_update_s_per_task"],
    "env_s": t["env_s"], "update_s": t["update_s"], "compile_s": t["compile_s"],
    "mean_return": report["mean_return"],
    "per_task_return": {k: v["mean_return"] for k, v in report["per_task"].items()},
    "sac_hidden": report["sac_config"]["hidden"],
    "tasks": report["tasks"],
}))
"""

BUDGETS = {  # env steps per task, random warm-up steps: (full, --quick)
    "cheetah-dir": ((20_000, 2_000), (3_000, 1_000)),
    "cheetah-vel": ((6_000, 2_000), (2_000, 1_000)),
}


def run_child(devices: int, env: str, steps: int, warmup: int, trajectories: int) -> dict:
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-c", textwrap.dedent(CHILD), str(devices), env, out]
        cmd += [str(steps), str(warmup), str(trajectories)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"collection of {env} on {devices} device(s) failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--quick", action="store_true", help="smoke test: short budgets")
    p.add_argument("--envs", default=",".join(BUDGETS), help="comma-separated benchmarks (default %(default)s)")
    p.add_argument("--devices", type=int, default=usable_cores(), help="the split run's device count")
    p.add_argument("--trajectories", type=int, default=10, help="recorded episodes per task")
    args = p.parse_args(argv)
    envs = [e for e in args.envs.split(",") if e]
    unknown = [e for e in envs if e not in BUDGETS]
    if unknown:
        raise SystemExit(f"--envs: no budget for {unknown}; known: {sorted(BUDGETS)}")
    if args.devices < 2:
        raise SystemExit(f"--devices must be >= 2 (the one-device run is the reference), got {args.devices}")

    rows = []
    for env in envs:
        steps, warmup = BUDGETS[env][1 if args.quick else 0]
        one = run_child(1, env, steps, warmup, args.trajectories)
        split = run_child(args.devices, env, steps, warmup, args.trajectories)
        rows.append(
            {
                "env": env,
                "env_steps_per_task": steps,
                "warmup_steps": warmup,
                "one_device": one,
                "split": split,
                "train_time_ratio": one["train_time_s"] / split["train_time_s"],
                "gradient_steps_ratio": split["gradient_steps_per_s_per_task"] / one["gradient_steps_per_s_per_task"],
                "update_ratio": split["gradient_steps_per_update_s_per_task"]
                / one["gradient_steps_per_update_s_per_task"],
            }
        )
        r = rows[-1]
        print(
            f"{env}: {len(one['tasks'])} tasks, SAC {tuple(one['sac_hidden'])}, {steps} env steps per task; "
            f"train {one['train_time_s']:.1f} s on 1 device, {split['train_time_s']:.1f} s on {split['devices']}: "
            f"{r['train_time_ratio']:.2f}x (updates alone {r['update_ratio']:.2f}x); "
            f"returns {one['mean_return']:.1f} and {split['mean_return']:.1f}",
            file=sys.stderr,
        )

    columns = ["benchmark", "tasks", "SAC hidden", "steps/task", "1 device: grad steps/s/task"]
    columns += ["split: devices, grad steps/s/task", "train time ratio", "updates ratio", "returns (1 / split)"]
    print("| " + " | ".join(columns) + " |")
    print("|" + " --- |" * len(columns))
    for r in rows:
        one, split = r["one_device"], r["split"]
        cells = [r["env"], len(one["tasks"]), tuple(one["sac_hidden"]), r["env_steps_per_task"]]
        cells += [f"{one['gradient_steps_per_s_per_task']:.1f}"]
        cells += [f"{split['devices']}, {split['gradient_steps_per_s_per_task']:.1f}"]
        cells += [f"{r['train_time_ratio']:.2f}x", f"{r['update_ratio']:.2f}x"]
        cells += [f"{one['mean_return']:.1f} / {split['mean_return']:.1f}"]
        print("| " + " | ".join(map(str, cells)) + " |")
    result = {"devices": args.devices, "quick": args.quick, "rows": rows}
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
