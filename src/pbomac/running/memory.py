"""Give the memory of XLA compilations back to the system once each compilation ends.

Compiling a training call on the CPU allocates a few hundred MB (LLVM code generation) that XLA frees
when the compilation ends, but glibc's allocator keeps the freed pages in its heap, so the process's
resident memory stays at its compile-time height for the rest of the run and every later compilation
starts from there (measured in benchmarks/README.md, "Memory"). ``malloc_trim(0)`` after each
compilation returns those pages. Elsewhere than glibc it does nothing.

Buffers freed between calls fragment the heap the same way: glibc serves allocations below its
(dynamically raised) mmap threshold from the heap and keeps them once freed. A fixed threshold of
1 MiB (``mallopt(M_MMAP_THRESHOLD)``) gives every larger array its own mapping, returned to the system
when freed: at the paper's size the run's peak falls from 1184 to 1128 MB (benchmarks/README.md).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

# JAX's monitoring events that end a compilation or a load from the persistent compilation cache
_COMPILE_EVENTS = ("/jax/core/compile/backend_compile_duration", "/jax/compilation_cache/cache_retrieval_time_sec")


M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES = -3, 1 << 20  # glibc's mallopt parameter, and our value


@functools.cache
def _libc_function(name: str):
    lib = ctypes.util.find_library("c")
    try:
        return getattr(ctypes.CDLL(lib), name, None) if lib else None
    except OSError:
        return None


def _malloc_trim():
    return _libc_function("malloc_trim")


def map_large_allocations(threshold: int = MMAP_THRESHOLD_BYTES) -> bool:
    """``mallopt(M_MMAP_THRESHOLD, threshold)``: allocations of ``threshold`` bytes or more get their
    own mapping, given back when freed (and the threshold no longer rises); False without glibc."""
    mallopt = _libc_function("mallopt")
    return bool(mallopt is not None and mallopt(M_MMAP_THRESHOLD, threshold) == 1)


def release_freed_memory() -> bool:
    """``malloc_trim(0)``: return the heap's free pages to the system; False where libc has none."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


@functools.cache
def trim_after_compiles() -> bool:
    """Call :func:`release_freed_memory` after every XLA compilation of this process, and
    :func:`map_large_allocations` (once per process; ``PBOMAC_NO_MALLOC_TRIM=1`` turns both off).
    True when installed."""
    if os.environ.get("PBOMAC_NO_MALLOC_TRIM") or _malloc_trim() is None:
        return False
    map_large_allocations()
    import jax.monitoring

    def listener(event: str, duration_secs: float, **kwargs) -> None:
        if event in _COMPILE_EVENTS:
            release_freed_memory()

    jax.monitoring.register_event_duration_secs_listener(listener)
    return True
