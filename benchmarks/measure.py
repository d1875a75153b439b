"""What every benchmark here measures with: the CPU's name, a blocking wait on a pytree, random
task arrays of a given shape, and a child process's stdout, peak resident memory and wall time.

The benchmarks run as scripts (``python benchmarks/NAME.py``), so this folder is on ``sys.path``
and ``from measure import ...`` finds this file.
"""

from __future__ import annotations

import platform
import subprocess
import sys
import time

import jax
import jax.numpy as jnp

from pbomac.algos.td3bc import TaskArrays

# A child forked from a large benchmark process would report that process's peak as its own
# (``ru_maxrss`` survives fork and exec on Linux): each child runs under a fresh small interpreter
# that prints its own child's peak (KiB) on its last stderr line.
_MEASURED = (
    "import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); sys.exit(r.returncode)"
)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()``."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def block(tree) -> None:
    """Wait until every leaf of ``tree`` is computed (JAX dispatches asynchronously)."""
    jax.block_until_ready(jax.tree.leaves(tree))


def random_tasks(key, n: int, m: int, obs_dim: int, act_dim: int, max_action: float = 1.0) -> TaskArrays:
    """``n`` tasks of ``m`` random transitions: normal observations and rewards, actions clipped
    to ``[-max_action, max_action]``, 1% terminal."""
    k_obs, k_act, k_rew, k_next, k_done = jax.random.split(key, 5)
    return TaskArrays(
        obs=jax.random.normal(k_obs, (n, m, obs_dim)),
        action=jnp.clip(jax.random.normal(k_act, (n, m, act_dim)), -max_action, max_action),
        reward=jax.random.normal(k_rew, (n, m)),
        next_obs=jax.random.normal(k_next, (n, m, obs_dim)),
        done=(jax.random.uniform(k_done, (n, m)) < 0.01).astype(jnp.float32),
        size=jnp.full((n,), m, jnp.int32),
    )


def run_measured(cmd: list[str]) -> tuple[str, float, float]:
    """Run ``cmd`` in a child process: ``(its stdout, its peak resident memory in MB, wall seconds)``;
    a failure ends the benchmark with the child's stderr."""
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", _MEASURED, *cmd], capture_output=True, text=True)
    wall = time.perf_counter() - start
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    return out.stdout, int(out.stderr.strip().splitlines()[-1]) / 1024, wall
