"""Where the compiled meta-step spends its time: a JAX profiler trace of one training call, its XLA ops
grouped by what they compute.

    python benchmarks/profile_step.py --out profile.json [--sizes cpu_default,paper] [--steps K]

Per size (10 tasks, batch 256, Point-Robot-Wind's dimensions, as ``throughput.py``) it compiles
``pbomac.make_train_fn`` for K meta-steps, runs it once to warm up, then traces one call with
``jax.profiler.trace`` and reads the trace back (``jax.profiler.ProfileData``). Every executed XLA op
(thunk) is put in one group by the compiled HLO: the op's own opcode, the ops fused into it, and the
JAX source path XLA keeps in its metadata:

* ``matmul``: ``dot`` ops and fusions holding one (the GEMMs of the forward and backward passes);
* ``noise``: the local-reparameterisation and target-policy noise (``jax.random.normal``: threefry
  bits, the uniform-to-normal ``erf_inv``), and the key splits;
* ``batch gather``: drawing the minibatches (gathers, dynamic slices);
* ``layout``: copies and transposes;
* ``elementwise``: everything else (activations, the Gaussian layers' variances, the KL terms, Adam,
  soft updates, reductions).

Control ops (``while``, ``conditional``, ``call``) contain other ops and are not counted. The table's
``ms/step`` is the group's op time over the call's meta-steps; op times are summed over XLA's threads,
so their total may exceed the wall time when ops run in parallel. ``matmul GFLOP/s`` is the analytic
matmul FLOP count (``throughput.flop_per_step``) over the matmul group's time, beside the machine's
1024^3 matmul rate measured in the same run. On a shared machine the shares, not the absolute times,
are what carries over.
"""

from __future__ import annotations

import argparse
import collections
import datetime as _dt
import glob
import re
import sys
import tempfile
import time
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_loop import ACT_DIM, OBS_DIM, synthetic_data  # noqa: E402
from throughput import BATCH, M_PER_TASK, N_TASKS, PAPER_HIDDEN, flop_per_step, matmul_gflops  # noqa: E402

from pbomac.algos import pbomac as pb  # noqa: E402
from pbomac.algos.td3bc import TD3BCConfig  # noqa: E402
from pbomac.io import write_json  # noqa: E402

GROUPS = ("matmul", "noise", "batch gather", "layout", "elementwise")
CONTROL = {"while", "conditional", "call"}
LAYOUT_OPS = {"copy", "transpose", "bitcast"}
EXECUTOR_EVENTS = ("ThunkExecutor::Execute", "ThunkExecutor::Execute (wait for completion)")
NOISE_MARKS = ("_normal", "_uniform", "threefry", "random_bits", "erf_inv", "random_split", "random_fold_in")
_COMPUTATION = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.*)$")


def _opcode(rest: str) -> str:
    """The opcode of an HLO instruction from the text after ``name = `` (its type comes first)."""
    if rest.startswith("("):  # a tuple type: skip to its closing parenthesis
        depth = 0
        for i, ch in enumerate(rest):
            depth += ch == "("
            depth -= ch == ")"
            if depth == 0:
                rest = rest[i + 1 :].lstrip()
                break
    else:
        rest = rest.split(" ", 1)[1] if " " in rest else rest
    return rest.split("(", 1)[0].strip()


def hlo_groups(hlo_text: str) -> dict[str, str]:
    """Instruction name -> group (or ``"control"``) for every instruction of a compiled module's text."""
    comp_opcodes: dict[str, set] = collections.defaultdict(set)
    instructions = []  # (name, opcode, called computation, op_name)
    current = None
    for line in hlo_text.splitlines():
        m = _COMPUTATION.match(line)
        if m and " = " not in line.split("{")[0]:
            current = m.group(1)
            continue
        m = _INSTRUCTION.match(line)
        if not m:
            continue
        name, rest = m.groups()
        op = _opcode(rest)
        comp_opcodes[current].add(op)
        calls = re.search(r"calls=%?([\w.\-]+)", rest)
        op_name = re.search(r'op_name="([^"]*)"', rest)
        instructions.append((name, op, calls.group(1) if calls else None, op_name.group(1) if op_name else ""))
    groups = {}
    for name, op, calls, op_name in instructions:
        inner = comp_opcodes.get(calls, set()) if calls else set()
        if op in CONTROL:
            groups[name] = "control"
        elif op == "dot" or "dot" in inner:
            groups[name] = "matmul"
        elif any(mark in op_name for mark in NOISE_MARKS):
            groups[name] = "noise"
        elif op in ("gather", "dynamic-slice") or inner & {"gather", "dynamic-slice"} or "take_along_axis" in op_name:
            groups[name] = "batch gather"
        elif op in LAYOUT_OPS or (inner and inner <= LAYOUT_OPS | {"parameter"}):
            groups[name] = "layout"
        else:
            groups[name] = "elementwise"
    return groups


def trace_op_times(fn, args, groups: dict[str, str]) -> tuple[dict[str, float], float, int]:
    """Run ``fn(*args)`` under the profiler; per group the summed op time (s), the wall time (s) and the
    number of trace events that named no instruction of the module."""
    from jax.profiler import ProfileData

    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            wall = time.perf_counter() - t0
        (path,) = glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)
        profile = ProfileData.from_file(path)
    totals, unknown = collections.Counter(), 0
    for plane in profile.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLA"):
                continue
            for event in line.events:
                group = groups.get(event.name)
                if group is None:
                    unknown += event.name not in EXECUTOR_EVENTS
                elif group != "control":
                    totals[group] += event.duration_ns / 1e9
    return {g: totals.get(g, 0.0) for g in GROUPS}, wall, unknown


def profile_size(name: str, hidden, steps: int, log) -> dict:
    td3, cfg = TD3BCConfig(hidden=tuple(hidden), batch_size=BATCH), pb.PBOMACConfig()
    data = synthetic_data(jax.random.PRNGKey(1), N_TASKS, M_PER_TASK)
    state = pb.init_state(jax.random.PRNGKey(0), td3, cfg, N_TASKS, OBS_DIM, ACT_DIM)
    train = pb.make_train_fn(td3, cfg, N_TASKS, M_PER_TASK, 1.0, steps_per_call=steps)
    compiled = train.lower(state, data).compile()
    groups = hlo_groups(compiled.as_text())
    jax.block_until_ready(compiled(state, data))
    totals, wall, unknown = trace_op_times(compiled, (state, data), groups)
    op_total = sum(totals.values())
    matmul_gflop = flop_per_step(hidden, N_TASKS, BATCH, OBS_DIM, ACT_DIM, td3.policy_freq)["gflop_per_step"]
    row = {
        "hidden": list(hidden),
        "steps": steps,
        "wall_ms_per_step": 1e3 * wall / steps,
        "op_ms_per_step": {g: 1e3 * t / steps for g, t in totals.items()},
        "share": {g: (t / op_total if op_total else 0.0) for g, t in totals.items()},
        "op_total_ms_per_step": 1e3 * op_total / steps,
        "gflop_per_step": matmul_gflop,
        "matmul_group_gflops": matmul_gflop / (totals["matmul"] / steps) if totals["matmul"] else None,
        "achieved_gflops": matmul_gflop / (wall / steps),
        "unmapped_events": unknown,
    }
    log(
        f"{name} {tuple(hidden)}: {row['wall_ms_per_step']:.2f} ms/step wall, "
        + ", ".join(f"{g} {100 * row['share'][g]:.0f}%" for g in GROUPS)
    )
    return row


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--sizes", default="cpu_default,paper", help="comma-separated: cpu_default, paper")
    parser.add_argument("--steps", type=int, default=0, help="meta-steps in the traced call (default: by size)")
    args = parser.parse_args(argv)
    sizes = {"cpu_default": (TD3BCConfig().hidden, 100), "paper": (PAPER_HIDDEN, 20)}
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    result = {
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "device": str(jax.devices()[0]),
        "jax": jax.__version__,
        "matmul_gflops": matmul_gflops(),
        "sizes": {},
    }
    for name in args.sizes.split(","):
        hidden, steps = sizes[name]
        result["sizes"][name] = profile_size(name, hidden, args.steps or steps, log)
    header = "| size | wall ms/step | " + " | ".join(GROUPS) + " | matmul GFLOP/s (in dots) | machine matmul GFLOP/s |"
    print(header)
    print("|" + " --- |" * (len(GROUPS) + 4))
    for name, row in result["sizes"].items():
        cells = [f"{row['op_ms_per_step'][g]:.2f} ms ({100 * row['share'][g]:.0f}%)" for g in GROUPS]
        rate = row["matmul_group_gflops"]
        print(
            f"| {name} {tuple(row['hidden'])} | {row['wall_ms_per_step']:.2f} | "
            + " | ".join(cells)
            + f" | {rate:.0f} | {result['matmul_gflops']:.0f} |"
        )
    write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
