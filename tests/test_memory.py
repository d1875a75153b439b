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
