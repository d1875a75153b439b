"""The cost of ``pbomac-latent`` against ``pbomac``: meta-steps/s side by side, and peak memory.

    python benchmarks/latent_cost.py --out FILE.json [--quick]

One *meta-step* is one critic update of every training task (the actor and target updates every
``policy_freq`` = 2 meta-steps), as in both learners' ``make_train_fn``. In the same process, with
reps interleaved (the order of the programs alternating from rep to rep), the script times

* ``pbomac``: :func:`pbomac.algos.pbomac.make_train_fn` from :func:`pbomac.algos.pbomac.init_state`
  (a Gaussian posterior over every weight of each task's actor and critics, a Gaussian prior);
* ``pbomac-latent``: :func:`pbomac.algos.latent.make_train_fn` from
  :func:`pbomac.algos.latent.init_state` (shared deterministic networks on ``[s, z]``, Gaussian
  posteriors and prior over the task latent ``z``), its objective's ``X*(S)`` set to the trajectory
  length as ``LatentLearner.objective_cfg`` does under the one-trajectory dependency model;

at the CPU presets' sizes (hidden (64, 64), batch 256) and two benchmarks' shapes, on random data
(:class:`pbomac.algos.td3bc.TaskArrays`):

* Point-Robot-Wind: obs 2, action 2, 10 training tasks of 1000 transitions, trajectories of 20;
* Half-Cheetah-Vel: obs 20, action 6, 10 training tasks of 10000 transitions, trajectories of 200.

Each program is compiled ahead of time (``jit(...).lower(state, data).compile()``; the compile time
is reported, not timed; a warm persistent compilation cache, the CLI's, makes it a load), then
called once untimed. A rep of a program runs as many calls of ``STEPS_PER_CALL`` meta-steps as fill
about 1.5 s (0.3 s with ``--quick``), counted from that warm call. Each
program runs on one CPU device and, where ``pbomac train`` does so (:func:`pbomac.sharding.worth_splitting`,
more than one device), with the tasks split over the devices; ``steps_per_s`` is the median over
reps, ``latent_vs_pbomac`` the median of the per-rep ratios latent / pbomac (above 1: the latent
learner is faster). The machine may be shared: read the ratios, not the rates.

Peak memory: ``pbomac train --algo ALGO --env point-robot-wind`` (500 meta-steps in calls of 250, one
evaluation at the end, the certificates included) in a child process, each algorithm twice, the
runs interleaved; ``peak_rss_mb`` is the second (warm compilation cache) run's whole-process peak,
``ru_maxrss`` of ``getrusage(RUSAGE_CHILDREN)`` read in a small wrapper process around each child
(a child of this large process would inherit its peak).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import resource
import statistics
import sys
import tempfile
import time
from dataclasses import replace

import jax
from measure import block, cpu_model, random_tasks, run_measured  # noqa: E402  (this folder is on sys.path)

from pbomac.algos import latent as lt
from pbomac.algos import pbomac as pb
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.io import write_json
from pbomac.sharding import configure_cpu_devices, device_count, shard_tasks, worth_splitting

HIDDEN, BATCH, MAX_ACTION = (64, 64), 256, 1.0
STEPS_PER_CALL = 20  # the same in --quick: its programs are then in the compilation cache for a full run
ALGOS = ("pbomac", "pbomac-latent")
# name, obs dim, action dim, training tasks, transitions per task, trajectory length (X*(S) of latent)
SHAPES = (
    ("point-robot-wind", 2, 2, 10, 1000, 20),
    ("cheetah-vel", 20, 6, 10, 10000, 200),
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def build(algo: str, td3: TD3BCConfig, n: int, m: int, obs_dim: int, act_dim: int, horizon: int, steps: int):
    """``(train function, initial state)`` of one learner, as its ``Learner`` builds them."""
    key = jax.random.PRNGKey(0)
    if algo == "pbomac":
        cfg = pb.PBOMACConfig()
        return pb.make_train_fn(td3, cfg, n, m, MAX_ACTION, steps), pb.init_state(key, td3, cfg, n, obs_dim, act_dim)
    cfg = replace(pb.PBOMACConfig(), x_star_s=float(horizon))  # LatentLearner.objective_cfg
    state = lt.init_state(key, td3, lt.LatentConfig(), n, obs_dim, act_dim)
    return lt.make_train_fn(td3, cfg, n, m, MAX_ACTION, steps), state


class Program:
    """One learner's compiled training call on one placement ("one device" or "split")."""

    def __init__(self, algo, placement, fn, state, data, steps, rep_seconds):
        self.algo, self.placement, self.steps = algo, placement, steps
        t = time.perf_counter()
        self.call = fn.lower(state, data).compile()
        self.compile_s = time.perf_counter() - t
        self.state, self.data = state, data
        t = time.perf_counter()
        self.run(1)  # warm: the first call's allocations
        self.calls = max(1, round(rep_seconds / (time.perf_counter() - t)))
        self.rates: list[float] = []

    def run(self, calls: int) -> float:
        t = time.perf_counter()
        for _ in range(calls):
            self.state, _ = self.call(self.state, self.data)
        block(self.state)
        return time.perf_counter() - t

    def rep(self) -> float:
        self.rates.append(self.calls * self.steps / self.run(self.calls))
        return self.rates[-1]


def bench_shape(shape, steps: int, reps: int, rep_seconds: float) -> dict:
    name, obs_dim, act_dim, n, m, horizon = shape
    td3 = TD3BCConfig(hidden=HIDDEN, batch_size=BATCH)
    data = random_tasks(jax.random.PRNGKey(1), n, m, obs_dim, act_dim, MAX_ACTION)
    split = jax.device_count() > 1 and worth_splitting(HIDDEN)
    placements = ("one device", "split") if split else ("one device",)
    programs = []
    for algo in ALGOS:
        fn, state = build(algo, td3, n, m, obs_dim, act_dim, horizon, steps)
        for placement in placements:
            args = shard_tasks((state, data), n) if placement == "split" else (state, data)
            p = Program(algo, placement, fn, *args, steps, rep_seconds)
            p.devices = device_count(args)
            programs.append(p)
            log(f"  {name} {algo} ({placement}): compiled in {p.compile_s:.1f} s, {p.calls} call(s) per rep")
    for r in range(reps):
        order = programs if r % 2 == 0 else programs[::-1]
        rates = {(p.algo, p.placement): p.rep() for p in order}
        log(f"  {name} rep {r + 1}/{reps}: " + ", ".join(f"{a} ({pl}) {v:.1f}" for (a, pl), v in rates.items()))

    as_train = "split" if split else "one device"  # the placement `pbomac train` runs at this size
    result = {
        "name": name,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "n_tasks": n,
        "m": m,
        "trajectory_length": horizon,
        "latent_x_star_s": float(horizon),
        "hidden": list(HIDDEN),
        "batch_size": BATCH,
        "steps_per_call": steps,
        "reps": reps,
        "as_pbomac_train": as_train,
        "placements": {},
    }
    for placement in placements:
        pbo, lat = (next(p for p in programs if (p.algo, p.placement) == (a, placement)) for a in ALGOS)
        result["placements"][placement] = {
            "devices": pbo.devices,
            "latent_vs_pbomac": statistics.median(b / a for a, b in zip(pbo.rates, lat.rates, strict=True)),
            "latent_vs_pbomac_best": max(lat.rates) / max(pbo.rates),
            **{
                p.algo: {
                    "steps_per_s": statistics.median(p.rates),
                    "steps_per_s_best": max(p.rates),
                    "reps_steps_per_s": p.rates,
                    "calls_per_rep": p.calls,
                    "compile_s": p.compile_s,
                }
                for p in (pbo, lat)
            },
        }
    result["latent_vs_pbomac"] = result["placements"][as_train]["latent_vs_pbomac"]
    return result


def train_memory(data: str, steps: int, steps_per_call: int) -> dict:
    """Each algorithm's ``pbomac train`` on Point-Robot-Wind twice, interleaved; per algorithm the
    second run's peak (``peak_rss_mb``) and both runs' peaks and wall times."""
    runs = {algo: [] for algo in ALGOS}
    for i in range(2):
        for algo in ALGOS:
            with tempfile.TemporaryDirectory() as tmp:
                cmd = [sys.executable, "-m", "pbomac.cli", "train", "--algo", algo, "--env", "point-robot-wind"]
                cmd += ["--steps", str(steps), "--steps-per-call", str(steps_per_call), "--eval-every", str(steps)]
                cmd += ["--num-evals", "1", "--random-episodes", "1", "--no-progress", "--out", tmp]
                cmd += ["--data", data] if data else []
                _, peak, wall = run_measured(cmd)
            runs[algo].append({"peak_rss_mb": peak, "wall_s": wall})
            log(f"  pbomac train --algo {algo}, run {i + 1}/2: peak RSS {peak:.0f} MB ({wall:.0f} s)")
    return {
        "command": "pbomac train --algo ALGO --env point-robot-wind "
        f"--steps {steps} --steps-per-call {steps_per_call} --eval-every {steps} --num-evals 1 "
        "--random-episodes 1 --no-progress --out TMPDIR" + (f" --data {data}" if data else ""),
        "data": data or "default (embedded / PBOMAC_CACHE)",
        **{
            algo: {"peak_rss_mb": r[1]["peak_rss_mb"], "peak_rss_mb_first_run": r[0]["peak_rss_mb"], "runs": r}
            for algo, r in runs.items()
        },
        "latent_vs_pbomac": runs["pbomac-latent"][1]["peak_rss_mb"] / runs["pbomac"][1]["peak_rss_mb"],
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--quick", action="store_true", help="smoke test: short calls, 2 reps, a 20-step memory run")
    p.add_argument("--data", default="", help="--data of the `pbomac train` memory runs (default: its own)")
    p.add_argument("--no-memory", action="store_true", help="skip the `pbomac train` memory runs")
    p.add_argument("--devices", type=int, default=None, help="CPU devices (default as the CLI: one per core)")
    args = p.parse_args(argv)
    if not configure_cpu_devices(args.devices):
        raise SystemExit("latent_cost.py: JAX started before the CPU devices could be set")
    if not os.environ.get("PBOMAC_NO_COMPILE_CACHE"):  # the CLI's cache: warm reruns compile faster
        from pbomac.data.cache import cache_dir

        jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    steps = STEPS_PER_CALL
    reps, rep_seconds = (2, 0.3) if args.quick else (5, 1.5)
    t0 = time.perf_counter()
    shapes = []
    for shape in SHAPES:
        shapes.append(bench_shape(shape, steps, reps, rep_seconds))
    memory = None
    if not args.no_memory:
        memory = train_memory(args.data, *((20, 10) if args.quick else (500, 250)))

    dev = jax.devices()[0]
    result = {
        "benchmark": "pbomac-latent against pbomac: meta-steps/s (ratio latent/pbomac) and peak RSS of pbomac train",
        "quick": args.quick,
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "devices": jax.device_count(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average_at_end": os.getloadavg(),
        "latent_config": vars(lt.LatentConfig()),
        "shapes": shapes,
        "memory": memory,
        "benchmark_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "wall_s": time.perf_counter() - t0,
    }
    write_json(args.out, result)

    print(f"\n{dev.device_kind} ({result['cpu_model']}, {os.cpu_count()} cores), jax {jax.__version__}")
    hdr = f"{'shape':<17} {'placement':<14} {'pbomac steps/s':>14} {'latent steps/s':>14} {'latent/pbomac':>13}"
    print(hdr)
    print("-" * len(hdr))
    for s in shapes:
        for placement, v in s["placements"].items():
            mark = " *" if placement == s["as_pbomac_train"] else ""
            print(
                f"{s['name']:<17} {placement + mark:<14} {v['pbomac']['steps_per_s']:>14.1f} "
                f"{v['pbomac-latent']['steps_per_s']:>14.1f} {v['latent_vs_pbomac']:>12.2f}x"
            )
    print("(* as `pbomac train` runs it; medians over reps, ratio the median of per-rep ratios)")
    if memory:
        print(
            "peak RSS, pbomac train (point-robot-wind, warm second run): "
            f"pbomac {memory['pbomac']['peak_rss_mb']:.0f} MB, "
            f"pbomac-latent {memory['pbomac-latent']['peak_rss_mb']:.0f} MB ({memory['latent_vs_pbomac']:.2f}x)"
        )
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
