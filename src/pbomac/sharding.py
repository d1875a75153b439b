"""Tasks spread over devices: one CPU device per core, the task axis split between them.

XLA runs one small program (a (64, 64) network on a batch of 256) on one core, however many the
machine has. Both pbomac's hot loops, meta-training and SAC collection, carry every per-task
array on a leading task axis, so the tasks can be split between devices: :func:`shard_tasks`
places each such leaf with its task axis split over a 1-D mesh (``"task"``) and every other leaf
replicated, and ``jax.jit`` then partitions the same program (GSPMD), adding the cross-task sums
(the prior's gradient, the meta-complexity term) itself. The numbers equal the one-device
program's up to float reassociation of those sums.

On a CPU the devices have to be asked for before JAX starts its backends:
:func:`configure_cpu_devices` (called by the CLI first thing) asks for one per core
(``PBOMAC_CPU_DEVICES`` overrides; ``1`` turns sharding off). On a GPU machine the default
backend has its own devices and the CPU setting does nothing.
"""

from __future__ import annotations

import os
from typing import cast

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from pbomac.errors import ConfigError

ENV_VAR = "PBOMAC_CPU_DEVICES"

SPLIT_MAX_WIDTH = 128
"""Networks up to this width are split over the devices (:func:`worth_splitting`). Measured on 2
cores (benchmarks/README.md): SAC at (128, 128) 1.6x and (64, 64) 1.4-1.9x, PBOMAC's meta-step at
(64, 64) 1.3-1.6x; at the paper's (300, 300, 300) 0.92-1.04x, because XLA already spreads each of
its GEMMs over the cores, so wider networks stay on one device."""


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def requested_cpu_devices() -> int:
    """``$PBOMAC_CPU_DEVICES`` (a whole number from 1 to 4096), else one device per core; any other
    value raises :class:`ConfigError` (it is not silently replaced by the core count)."""
    env = os.environ.get(ENV_VAR, "").strip()
    if not env:
        return usable_cores()
    if not env.isdigit() or not 1 <= int(env) <= 4096:
        raise ConfigError(f"{ENV_VAR} must be a whole number of CPU devices from 1 to 4096, got {env!r}")
    return int(env)


def configure_cpu_devices(count: int | None = None) -> bool:
    """Ask JAX for ``count`` CPU devices (default ``$PBOMAC_CPU_DEVICES``, else one per core).

    Returns whether the setting took effect: it cannot once JAX has run any computation in this
    process (then the devices stay as they are)."""
    if count is None:
        count = requested_cpu_devices()
    try:
        jax.config.update("jax_num_cpu_devices", max(1, int(count)))
    except RuntimeError:  # the backends already started
        return False
    return True


def worth_splitting(hidden) -> bool:
    """Whether networks of these hidden widths run faster split over the devices (at most
    :data:`SPLIT_MAX_WIDTH` units per layer)."""
    return max(hidden) <= SPLIT_MAX_WIDTH


def task_mesh(n_tasks: int) -> Mesh | None:
    """A mesh over the most devices of the default backend that split ``n_tasks`` evenly
    (the largest divisor of ``n_tasks`` not above the device count); ``None`` when that is one."""
    devices = jax.local_devices()
    count = max(d for d in range(1, min(len(devices), n_tasks) + 1) if n_tasks % d == 0)
    return Mesh(np.array(devices[:count]), ("task",)) if count > 1 else None


def shard_tasks(tree, n_tasks: int, mesh: Mesh | None = None):
    """``tree`` with every array leaf whose leading axis has ``n_tasks`` entries split over
    ``mesh`` (default :func:`task_mesh`) along it, and the other leaves replicated on the mesh.

    A leaf taken for a task axis by mistake (a prior's weight matrix with ``n_tasks`` rows) only
    costs communication: the partitioned program computes the same numbers."""
    mesh = task_mesh(n_tasks) if mesh is None else mesh
    if mesh is None:
        return tree
    split, replicated = NamedSharding(mesh, PartitionSpec("task")), NamedSharding(mesh, PartitionSpec())

    def place(x):
        if not hasattr(x, "shape"):
            return x
        if _copied_through_host(x):
            x = np.asarray(x)
        return jax.device_put(x, split if (np.ndim(x) >= 1 and x.shape[0] == n_tasks) else replicated)

    return jax.tree.map(place, tree)


def _copied_through_host(x) -> bool:
    """Whether :func:`shard_tasks` copies ``x`` from the host: a ``jax.Array`` of numbers on one device
    (``np.asarray`` is a view on the CPU), which is a plain transfer. Handing ``jax.device_put`` the
    device array itself compiles a small XLA program for each leaf instead (about 50 ms each, 0.67 s
    for a (64, 64) PBOMAC state and its data, against 0.03 s). PRNG key arrays stay as they are."""
    return (
        isinstance(x, jax.Array)
        and len(x.sharding.device_set) == 1
        and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
    )


def on_devices_of(tree, like, n_tasks: int):
    """``tree`` placed as :func:`shard_tasks` places it over the mesh that ``like``'s arrays are
    split over, when its arrays live on other devices; else unchanged. A state trained on the
    mesh of its ``n`` training tasks and adaptation data split over the (other) mesh of the test
    tasks cannot enter one program (``incompatible devices``, e.g. 10 and 5 tasks on 16 cores)."""
    named = [
        x.sharding
        for x in jax.tree.leaves(like)
        if isinstance(x, jax.Array) and isinstance(x.sharding, NamedSharding) and len(x.sharding.device_set) > 1
    ]
    if not named:
        return tree
    target = named[0].device_set
    arrays = [x for x in jax.tree.leaves(tree) if isinstance(x, jax.Array)]
    if all(x.sharding.device_set == target for x in arrays):
        return tree
    return shard_tasks(tree, n_tasks, cast(Mesh, named[0].mesh))  # a sharding over devices: a concrete Mesh


def split_for_network(tree, n_tasks: int, hidden):
    """:func:`shard_tasks` for networks of these hidden widths where :func:`worth_splitting`, else
    ``tree`` unchanged (on one device)."""
    return shard_tasks(tree, n_tasks) if worth_splitting(hidden) else tree


def device_count(tree) -> int:
    """The number of devices the arrays of ``tree`` live on (1 for a tree without arrays)."""
    leaves = [x for x in jax.tree.leaves(tree) if isinstance(x, jax.Array)]
    return max((len(x.sharding.device_set) for x in leaves), default=1)


def on_one_device(tree):
    """``tree`` gathered onto one device when its arrays are spread over several (a policy acting
    at every env step runs faster on one core than split)."""
    if device_count(tree) <= 1:
        return tree
    return jax.device_put(tree, jax.local_devices()[0])
