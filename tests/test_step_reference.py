"""The compiled PBOMAC meta-step equals the per-task reference loop (the authors' structure) to 1e-5.

The loop and the check live in ``benchmarks/reference_loop.py``, which ``benchmarks/throughput.py``
also runs before timing. ``tests/test_compiled_step.py`` (fast suite) checks the compiled step against
a second, independent loop written from the equations; these run in the slow suite.
"""

import dataclasses
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import reference_loop  # noqa: E402

from pbomac.algos import pbomac as pb  # noqa: E402


@pytest.mark.slow
def test_compiled_step_equals_the_per_task_loop():
    report = reference_loop.check_loop_matches_compiled(tol=1e-5)
    diffs = report["max_abs_diff"]
    assert set(diffs) >= {"critic_grads", "actor_post", "critic_prior", "actor_opt", "critic_target"}
    assert max(diffs.values()) <= 1e-5


@pytest.mark.slow  # two more runs of the check (both threefry modes are tried before failing)
def test_the_check_fails_when_the_compiled_step_changes(monkeypatch):
    """A compiled step with another soft-update rate must be caught."""
    original = pb.make_train_fn

    def other_tau(td3, *args, **kwargs):
        return original(dataclasses.replace(td3, tau=0.5), *args, **kwargs)

    monkeypatch.setattr(reference_loop.pb, "make_train_fn", other_tau)
    with pytest.raises(AssertionError, match="differ"):
        reference_loop.check_loop_matches_compiled(tol=1e-5)
