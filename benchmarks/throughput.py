"""Meta-training throughput: the compiled PBOMAC update vs a per-task Python loop (same losses, JAX).

    python benchmarks/throughput.py --out FILE.json [--quick]

One *meta-step* is one critic update of every task's posterior and of the prior; the actor, its
prior and the soft target updates run every ``policy_freq`` (= 2) meta-steps, as in
:func:`pbomac.algos.pbomac.make_train_fn`. Two implementations are timed, interleaved rep by rep:

1. *compiled*: ``make_train_fn(td3, cfg, n, m, max_action=1.0, steps_per_call=K)``, one jitted
   ``lax.scan`` call running K meta-steps for all tasks at once (posteriors stacked on a task axis,
   losses vmapped), with the per-task arrays split over one CPU device per core
   (:mod:`pbomac.sharding`; ``split_steps_per_s``) and on one device
   (``compiled_one_device_steps_per_s``), timed in the same reps (``split_vs_one_device``);
   ``compiled_steps_per_s`` is the one ``pbomac train`` runs at that size (split up to
   ``SPLIT_MAX_WIDTH`` units, one device above);
2. *loop*: the way the authors' PyTorch code works. Every meta-step runs a Python loop over the
   tasks, each calling a jitted per-task gradient function (``critic_objective`` /
   ``actor_objective`` of :mod:`pbomac.algos.pbomac` on a one-task slice, with the task-complexity
   coefficient rescaled so that its gradient is exactly the full objective's), accumulates the
   prior's gradient over tasks plus the gradient of the meta-complexity term, then applies Adam
   (optax, the same schedule) to each task's posterior and to the prior, and soft-updates the
   targets task by task.

Before timing, the script asserts on a small size that one TD3 cycle of the loop (2 critic steps,
1 actor step, target update) from a trained state gives the compiled step's parameters, optimiser
moments and gradients to ~1e-5: the loop replays the compiled step's key splits and batches, and a
"pass-through" PRNG implementation (threefry underneath) makes ``critic_objective``'s internal
``split(key, 1)`` of a one-task slice return the very per-task key that the vmapped version uses,
so both draw identical local-reparameterisation and target-policy noise.

Rates exclude compilation (two warm-up calls of the compiled update, one warm-up cycle for the
loop). The machine may be shared: compare ``ratio`` (median of per-rep compiled/loop ratios), not
absolute numbers across runs.

``--authors`` also times the authors' PyTorch code at each size in the same run, through the shared
harness (``../shared/tools/authors-bench``: ``setup.sh`` builds its venv on first use,
``time_authors.py`` times ``MetaLearner.train`` on their Point-Robot-Wind config with 1 and 2 torch
threads), and reports ``authors_steps_per_s`` (the faster thread count) and ``vs_authors`` (compiled
over authors) per size. ``--memory`` runs ``pbomac train`` on Point-Robot-Wind at each size in a child
process, twice, and reports the second (warm compilation cache) run's peak resident memory
(``train_peak_rss_mb``; the first run's is ``train_peak_rss_mb_first_run``), the same measure as the harness's
``peak_rss_mb``: the whole process, data loading included).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from pbomac.algos import pbomac as pb
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.io import write_json
from pbomac.sharding import configure_cpu_devices, device_count, shard_tasks, worth_splitting

sys.path.insert(0, str(Path(__file__).resolve().parent))
from measure import block, cpu_model, run_measured  # noqa: E402
from reference_loop import (  # noqa: E402
    ACT_DIM,
    MAX_ACTION,
    OBS_DIM,
    LoopTrainer,
    check_loop_matches_compiled,
    synthetic_data,  # noqa: E402
)

M_PER_TASK, N_TASKS, BATCH = 1000, 10, 256  # transitions per task, tasks, batch (dimensions: reference_loop)
PAPER_HIDDEN = (300, 300, 300)


# --------------------------------------------------------------------------------------------
# analytic FLOP count


def _mlp_flop(sizes) -> int:
    """Matmul FLOPs of one forward pass of a mean (deterministic) MLP, per example."""
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def flop_per_step(
    hidden,
    n_tasks: int = N_TASKS,
    batch: int = BATCH,
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    policy_freq: int = 2,
) -> dict:
    """Analytic matmul FLOPs of one meta-step (all tasks); only matmuls are counted.

    A matmul of ``in -> out`` costs ``2 in out`` FLOPs per example forward. Its backward costs
    ``2 in out`` for the weight gradient (when the weights are differentiated) plus ``2 in out`` for
    the input gradient (when the layer's input needs one), so "backward = 2x forward" for layers
    that need both, 1x for the first layer of a network whose input is data. A stochastic layer
    (local reparameterisation) does two matmuls, ``x W_mu`` and ``x^2 exp(W_logvar)``.

    Per task and per example:

    * critic step (every meta-step): target actor mean net on ``s'`` (forward only) + twin target
      critic mean nets on ``(s', a')`` (forward only) + twin online stochastic critics on ``(s, a)``
      (forward, 2 matmuls per layer; backward: weight grads of all layers, input grads of all but
      the first);
    * actor step (every ``policy_freq``-th meta-step, so weighted 1/policy_freq): stochastic actor
      on ``s`` (forward; backward weight grads all layers, input grads all but the first) + the
      critic posterior's mean net Q1 on ``(s, pi(s))`` (forward + input grads of every layer, its
      weights are under ``stop_gradient`` so no weight grads).

    Times ``batch`` examples and ``n_tasks`` tasks. Not counted: biases, activations, the random
    numbers, KL terms, Adam and target updates (all elementwise).
    """
    c_sizes = [obs_dim + act_dim, *hidden, 1]
    a_sizes = [obs_dim, *hidden, act_dim]
    fc, fa = _mlp_flop(c_sizes), _mlp_flop(a_sizes)
    fc1, fa1 = 2 * c_sizes[0] * c_sizes[1], 2 * a_sizes[0] * a_sizes[1]
    critic_targets = fa + 2 * fc
    critic_online = 2 * (2 * fc) + 2 * (2 * fc + 2 * (fc - fc1))  # 2 twins x (fwd + bwd), 2 matmuls/layer
    actor_pi = 2 * fa + (2 * fa + 2 * (fa - fa1))
    actor_q1 = fc + fc
    per_ex = critic_targets + critic_online + (actor_pi + actor_q1) / policy_freq
    scale = batch * n_tasks
    return {
        "gflop_per_step": per_ex * scale / 1e9,
        "gflop_critic_step": (critic_targets + critic_online) * scale / 1e9,
        "gflop_actor_step": (actor_pi + actor_q1) * scale / 1e9,
    }


def matmul_gflops(size: int = 1024, reps: int = 20) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (size, size), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    f(a, b).block_until_ready()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        times.append(time.perf_counter() - t)
    return 2 * size**3 / statistics.median(times) / 1e9


def _even(x: float, lo: int = 2, hi: int = 256) -> int:
    return int(min(hi, max(lo, 2 * round(x / 2))))


def bench_size(name: str, hidden, target_s: float, reps: int, log, loop_threefry=None) -> dict:
    """Interleaved reps of one compiled call (K meta-steps) and ``loop_steps`` loop meta-steps, each
    sized to take about ``target_s`` seconds (K from the FLOP count at ~30 GFLOP/s, fixed before
    compiling; ``loop_steps`` from a timed warm loop cycle)."""
    td3, cfg = TD3BCConfig(hidden=tuple(hidden), batch_size=BATCH), pb.PBOMACConfig()
    n, m = N_TASKS, M_PER_TASK
    flops = flop_per_step(td3.hidden, n, BATCH, OBS_DIM, ACT_DIM, td3.policy_freq)
    K = _even(target_s * 30.0 / flops["gflop_per_step"], lo=4)
    data = synthetic_data(jax.random.PRNGKey(1, impl="threefry2x32"), n, m)
    state0 = pb.init_state(jax.random.PRNGKey(0, impl="threefry2x32"), td3, cfg, n, OBS_DIM, ACT_DIM)

    train = pb.make_train_fn(td3, cfg, n, m, MAX_ACTION, steps_per_call=K)
    t = time.perf_counter()
    state, _ = train(state0, data)  # compiles (called as training calls it) + one execution
    block(state)
    compile_s = time.perf_counter() - t
    state, _ = train(state, data)
    block(state)
    # the same program with the tasks split over the devices, as `pbomac train` runs it
    split_state, split_data = shard_tasks((state, data), n)
    devices = device_count(split_state)
    if devices > 1:
        split_state, _ = train(split_state, split_data)
        block(split_state)

    loop = LoopTrainer(td3, cfg, n, m, MAX_ACTION, threefry_partitionable=loop_threefry)
    t = time.perf_counter()
    L = loop.run(loop.from_state(state0), data, td3.policy_freq)  # compiles the per-task functions
    block(L)
    loop_warmup_s = time.perf_counter() - t
    t = time.perf_counter()
    L = loop.run(L, data, td3.policy_freq)
    block(L)
    loop_steps = _even(target_s * td3.policy_freq / (time.perf_counter() - t))

    one_rates, split_rates, loop_rates = [], [], []
    for r in range(reps):
        t = time.perf_counter()
        state, _ = train(state, data)
        block(state)
        one_rates.append(K / (time.perf_counter() - t))
        if devices > 1:
            t = time.perf_counter()
            split_state, _ = train(split_state, split_data)
            block(split_state)
            split_rates.append(K / (time.perf_counter() - t))
        t = time.perf_counter()
        L = loop.run(L, data, loop_steps)
        block(L)
        loop_rates.append(loop_steps / (time.perf_counter() - t))
        split = f", split over {devices} devices {split_rates[-1]:.2f}" if devices > 1 else ""
        log(
            f"  {name} rep {r + 1}/{reps}: compiled {one_rates[-1]:.2f} steps/s{split}, "
            f"loop {loop_rates[-1]:.2f} steps/s"
        )

    split_run = devices > 1 and worth_splitting(td3.hidden)  # what `pbomac train` runs at this size
    comp_rates = split_rates if split_run else one_rates
    compiled = statistics.median(comp_rates)
    return {
        "name": name,
        "hidden": list(td3.hidden),
        "n_tasks": n,
        "batch_size": BATCH,
        "m": m,
        "obs_dim": OBS_DIM,
        "act_dim": ACT_DIM,
        "compiled_steps_per_s": compiled,  # as `pbomac train` runs it: split over `devices` or on one
        "devices": devices if split_run else 1,
        "split_steps_per_s": statistics.median(split_rates) if split_rates else None,
        "compiled_one_device_steps_per_s": statistics.median(one_rates),
        "split_vs_one_device": statistics.median(a / b for a, b in zip(split_rates, one_rates, strict=True))
        if split_rates
        else None,
        "loop_steps_per_s": statistics.median(loop_rates),
        "ratio": statistics.median(c / loop for c, loop in zip(comp_rates, loop_rates, strict=True)),
        "gflop_per_step": flops["gflop_per_step"],
        "achieved_gflops": flops["gflop_per_step"] * compiled,
        # best rep of each (least disturbed by other jobs on a shared machine)
        "compiled_steps_per_s_best": max(comp_rates),
        "loop_steps_per_s_best": max(loop_rates),
        "ratio_best": max(comp_rates) / max(loop_rates),
        "gflop_critic_step": flops["gflop_critic_step"],
        "gflop_actor_step": flops["gflop_actor_step"],
        "steps_per_call": K,
        "loop_steps_per_rep": loop_steps,
        "reps": reps,
        "compiled_reps_steps_per_s": comp_rates,
        "compiled_one_device_reps_steps_per_s": one_rates,
        "loop_reps_steps_per_s": loop_rates,
        "compile_and_first_call_s": compile_s,
        "loop_warmup_s": loop_warmup_s,
    }


# --------------------------------------------------------------------------------------------
# side by side: the authors' code, and the peak memory of a real run


def default_authors_bench() -> Path:
    """The shared harness: ``$PBOMAC_AUTHORS_BENCH``, else ``../shared/tools/authors-bench`` beside
    the repository."""
    env = os.environ.get("PBOMAC_AUTHORS_BENCH")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "tools" / "authors-bench"


# A child forked from this (large) process would report this process's peak as its own
# (``ru_maxrss`` survives fork and exec on Linux), so children run under a small wrapper process
# that reports its own child's peak: a fresh interpreter's few MB, not ours.
def authors_python(bench: Path, log) -> str:
    """The harness venv's python, built by its ``setup.sh`` when missing (CPU torch from the registry)."""
    venv = Path(os.environ.get("AUTHORS_BENCH_VENV", Path.home() / ".cache" / "authors-bench-venv"))
    if not (bench / "time_authors.py").is_file():
        raise SystemExit(f"--authors: no harness at {bench} (set PBOMAC_AUTHORS_BENCH to its folder)")
    if not (venv / "bin" / "python").exists() or not (venv / "authors-bench-freeze.txt").exists():
        log(f"building the authors' bench venv with {bench / 'setup.sh'} (first use)")
        subprocess.run(["bash", str(bench / "setup.sh")], check=True, stdout=sys.stderr)
    return str(venv / "bin" / "python")


def time_authors(python: str, bench: Path, hidden, iters: int, warmup: int, log) -> dict:
    """Meta-steps/s of the authors' code at ``hidden``, with 1 and with 2 torch threads (their config:
    10 tasks, batch 256); ``steps_per_s`` is the faster."""
    runs = {}
    for threads in (1, 2):
        stdout, peak, _ = run_measured(
            [python, str(bench / "time_authors.py"), "--hidden", ",".join(map(str, hidden))]
            + ["--threads", str(threads), "--iters", str(iters), "--warmup", str(warmup)]
        )
        runs[threads] = {**json.loads(stdout.strip().splitlines()[-1]), "peak_rss_mb": peak}
        log(f"  authors {tuple(hidden)} {threads} thread(s): {runs[threads]['steps_per_s']:.2f} steps/s")
    best = max(runs.values(), key=lambda r: r["steps_per_s"])
    return {
        "steps_per_s": best["steps_per_s"],
        "threads": best["threads"],
        "peak_rss_mb": max(r["peak_rss_mb"] for r in runs.values()),
        "runs": list(runs.values()),
    }


def train_peak_rss_mb(hidden, steps: int, log) -> tuple[float, float]:
    """Peak resident memory (MB) of ``pbomac train`` on Point-Robot-Wind at ``hidden`` for ``steps``
    meta-steps, in a child process under :func:`run_measured`, run twice: ``(first, second)``. The
    second finds every program in the persistent compilation cache (the first may compile them, e.g.
    after a code change), so it is the warm peak a user's later runs see."""
    peaks = []
    for _ in range(2):
        with tempfile.TemporaryDirectory() as out:
            cmd = [sys.executable, "-m", "pbomac.cli", "train", "--env", "point-robot-wind", "--out", out]
            cmd += ["--hidden", ",".join(map(str, hidden)), "--steps", str(steps), "--eval-every", str(steps)]
            peaks.append(run_measured(cmd + ["--no-progress"])[1])
    log(f"  pbomac train {tuple(hidden)} {steps} steps: peak RSS {peaks[0]:.0f} MB, then {peaks[1]:.0f} MB (warm)")
    return peaks[0], peaks[1]


def _default_cache_dir() -> str:
    return os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "pbomac", "jax")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--quick", action="store_true", help="smoke test: fewer steps and repetitions")
    p.add_argument(
        "--cache-dir",
        default=os.environ.get("PBOMAC_JAX_CACHE", _default_cache_dir()),
        help="JAX persistent compilation cache (compile time is excluded from the rates anyway; "
        "the cache only makes repeated runs start faster); default $PBOMAC_JAX_CACHE or the "
        "CLI's %(default)s",
    )
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (also: PBOMAC_NO_COMPILE_CACHE=1)",
    )
    p.add_argument(
        "--authors",
        nargs="?",
        const=str(default_authors_bench()),
        default=None,
        metavar="HARNESS",
        help="also time the authors' PyTorch code at each size (the shared harness folder; default %(const)s)",
    )
    p.add_argument(
        "--memory", action="store_true", help="peak resident memory of `pbomac train` at each size (child process)"
    )
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="CPU devices to split the tasks over (default as the CLI: $PBOMAC_CPU_DEVICES or one per core)",
    )
    args = p.parse_args(argv)
    if not configure_cpu_devices(args.devices):
        raise SystemExit("throughput.py: JAX started before the CPU devices could be set")
    args.no_cache = args.no_cache or bool(os.environ.get("PBOMAC_NO_COMPILE_CACHE"))
    if not args.no_cache:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    check = check_loop_matches_compiled()
    log(f"check: loop == compiled step (max |diff| {max(check['max_abs_diff'].values()):.2g})")
    # (name, hidden, seconds per timed call, reps)
    plan = [("cpu_default", TD3BCConfig().hidden, 1.5, 6), ("paper", PAPER_HIDDEN, 2.0, 5)]
    if args.quick:
        plan = [(nm, h, 0.3, 1) for nm, h, *_ in plan]
    gflops_mm = [matmul_gflops(reps=5 if args.quick else 20)]
    sizes = []
    for name, hidden, target_s, reps in plan:
        sizes.append(
            bench_size(
                name,
                hidden,
                target_s,
                reps,
                log,
                loop_threefry=None if check["loop_threefry_mode"] == "global" else check["loop_threefry_mode"],
            )
        )
        gflops_mm.append(matmul_gflops(reps=5 if args.quick else 20))
    if args.authors:
        bench = Path(args.authors)
        python = authors_python(bench, log)
        for size in sizes:
            iters, warmup = (20, 4) if args.quick else ((200, 20) if len(size["hidden"]) > 2 else (600, 40))
            a = time_authors(python, bench, size["hidden"], iters, warmup, log)
            size.update(
                authors_steps_per_s=a["steps_per_s"],
                vs_authors=size["compiled_steps_per_s"] / a["steps_per_s"],
                authors_peak_rss_mb=a["peak_rss_mb"],
                authors=a,
            )
    if args.memory:
        for size in sizes:
            first, warm = train_peak_rss_mb(size["hidden"], 20 if args.quick else 250, log)
            size["train_peak_rss_mb"], size["train_peak_rss_mb_first_run"] = warm, first

    dev = jax.devices()[0]
    result = {
        "benchmark": "pbomac meta-training throughput (meta-steps/s)",
        "quick": args.quick,
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "prng_impl": str(jax.config.jax_default_prng_impl),
        "threefry_partitionable": bool(jax.config.jax_threefry_partitionable),
        "compilation_cache": None if args.no_cache else args.cache_dir,
        "matmul_gflops": statistics.median(gflops_mm),
        "matmul_gflops_samples": gflops_mm,
        "matmul_shape": [1024, 1024, 1024],
        "methods": {
            "compiled": "make_train_fn(td3, cfg, n, m, max_action=1.0, steps_per_call=K): one jitted "
            "lax.scan call of K meta-steps, all tasks vmapped",
            "loop": "per meta-step a Python loop over tasks of jitted per-task gradient functions "
            "(critic_objective/actor_objective on one-task slices), prior gradient "
            "accumulated over tasks + meta-complexity gradient, optax Adam per posterior "
            "and for the prior, per-task soft target updates",
        },
        "correctness_check": check,
        "benchmark_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "sizes": sizes,
        "wall_s": time.perf_counter() - t0,
    }
    write_json(args.out, result)

    print(
        f"\ndevice {dev.device_kind} ({result['cpu_model']}, {os.cpu_count()} cores), jax {jax.__version__}, "
        f"f32 matmul 1024^3: {result['matmul_gflops']:.1f} GFLOP/s"
    )
    hdr = (
        f"{'size':<12} {'hidden':<16} {'dev':>3} {'compiled/s':>10} {'1 dev/s':>8} {'loop/s':>8} {'ratio':>6} "
        f"{'GFLOP/step':>10} "
        f"{'GFLOP/s':>8} {'%matmul':>7} {'authors/s':>9} {'vs auth':>7} {'RSS MB':>6} {'auth MB':>7}"
    )
    print(hdr)
    print("-" * len(hdr))

    def cell(s, key, fmt):
        return format(s[key], fmt) if key in s else "-"

    for s in sizes:
        print(
            f"{s['name']:<12} {str(tuple(s['hidden'])):<16} {s['devices']:>3} {s['compiled_steps_per_s']:>10.2f} "
            f"{s['compiled_one_device_steps_per_s']:>8.2f} "
            f"{s['loop_steps_per_s']:>8.2f} {s['ratio']:>6.2f} {s['gflop_per_step']:>10.2f} "
            f"{s['achieved_gflops']:>8.1f} {100 * s['achieved_gflops'] / result['matmul_gflops']:>6.0f}% "
            f"{cell(s, 'authors_steps_per_s', '.2f'):>9} {cell(s, 'vs_authors', '.1f'):>7} "
            f"{cell(s, 'train_peak_rss_mb', '.0f'):>6} {cell(s, 'authors_peak_rss_mb', '.0f'):>7}"
        )
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
