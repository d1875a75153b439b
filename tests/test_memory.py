"""Memory freed by XLA compilations goes back to the system (pbomac.running.memory)."""

import platform

import jax
import jax.numpy as jnp
import pytest

from pbomac.running import memory


@pytest.mark.skipif(platform.system() != "Linux", reason="malloc_trim is glibc's")
def test_every_compilation_ends_with_a_trim(monkeypatch):
    assert memory.release_freed_memory()
    calls = []
    monkeypatch.setattr(memory, "release_freed_memory", lambda: calls.append(1) or True)
    assert memory.trim_after_compiles()
    jax.jit(lambda x: jnp.sin(x) * 3.0 + 0.123456)(jnp.ones(7)).block_until_ready()  # a program not compiled before
    assert calls


def test_it_can_be_switched_off(monkeypatch):
    monkeypatch.setenv("PBOMAC_NO_MALLOC_TRIM", "1")
    memory.trim_after_compiles.cache_clear()
    try:
        assert not memory.trim_after_compiles()
    finally:
        memory.trim_after_compiles.cache_clear()


CHILD = """
import sys
import numpy as np
from pbomac.running import memory

def rss_mb():
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS")) / 1024

if sys.argv[1] == "mapped":
    assert memory.map_large_allocations()
first = np.ones(5 * 2**20, np.float32)  # 20 MB: freed, it raises glibc's dynamic mmap threshold
del first
before = rss_mb()
block = np.ones(2 * 2**20, np.float32)  # 8 MB, below the raised threshold
del block
print(rss_mb() - before)
"""


@pytest.mark.skipif(platform.system() != "Linux", reason="mallopt is glibc's")
def test_large_arrays_are_mapped_on_their_own_and_given_back():
    """Without ``map_large_allocations`` a freed 8 MB array stays resident (glibc's threshold rose to
    20 MB); with it, the array had its own mapping and is given back."""
    import subprocess
    import sys

    kept = {
        how: float(subprocess.check_output([sys.executable, "-c", CHILD, how], text=True)) for how in ("heap", "mapped")
    }
    assert kept["heap"] > 6 and kept["mapped"] < 2, kept


def test_the_initialisation_program_is_not_kept_after_its_call():
    """``_jit_init``'s executable goes with its one call (about 45 MB at hidden (64, 64)), where a
    ``jax.jit`` of the module-level function would stay in JAX's caches for the rest of the run."""
    import gc

    from jax.extend.backend import get_backend

    from pbomac.running.learners import _jit_init

    def init(key, n):
        return jax.random.normal(key, (n,)) * 2.0 + 0.25

    key = jax.random.PRNGKey(3)
    backend = get_backend()
    gc.collect()
    before = len(backend.live_executables())
    out = _jit_init(init, key, 5)
    assert out.shape == (5,)
    del out
    gc.collect()
    assert len(backend.live_executables()) == before
    kept = jax.jit(init, static_argnums=1)(key, 5)  # what it replaced: the executable stays
    del kept
    gc.collect()
    assert len(backend.live_executables()) == before + 1
