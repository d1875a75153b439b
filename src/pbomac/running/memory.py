"""Give the memory of XLA compilations back to the system once each compilation ends.

Compiling a training call on the CPU allocates a few hundred MB (LLVM code generation) that XLA frees
when the compilation ends, but glibc's allocator keeps the freed pages in its heap, so the process's
resident memory stays at its compile-time height for the rest of the run and every later compilation
starts from there (measured in benchmarks/README.md, "Memory"). ``malloc_trim(0)`` after each
compilation returns those pages. Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

# JAX's monitoring events that end a compilation or a load from the persistent compilation cache
_COMPILE_EVENTS = ("/jax/core/compile/backend_compile_duration", "/jax/compilation_cache/cache_retrieval_time_sec")


@functools.cache
def _malloc_trim():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        return getattr(libc, "malloc_trim", None)
    except OSError:
        return None


def release_freed_memory() -> bool:
    """``malloc_trim(0)``: return the heap's free pages to the system; False where libc has none."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


@functools.cache
def trim_after_compiles() -> bool:
    """Call :func:`release_freed_memory` after every XLA compilation of this process (once per
    process; ``PBOMAC_NO_MALLOC_TRIM=1`` turns it off). True when installed."""
    if os.environ.get("PBOMAC_NO_MALLOC_TRIM") or _malloc_trim() is None:
        return False
    import jax.monitoring

    def listener(event: str, duration: float, **kwargs) -> None:
        if event in _COMPILE_EVENTS:
            release_freed_memory()

    jax.monitoring.register_event_duration_secs_listener(listener)
    return True
