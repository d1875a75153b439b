"""What one run's ``summary.json`` scores: the normalised score and the selection metrics.

:func:`normalised_score` is the one definition of the normalised return: the aggregate tables
(:mod:`pbomac.running.aggregate`) and the ``normalised_return`` metric of a ``select`` block
(:data:`METRICS`, read by :mod:`pbomac.running.selection`) both compute it here.
"""

from __future__ import annotations

import math

from pbomac.running.records import Summary


def normalised_score(test, behaviour, random) -> float | None:
    """``(test - random) / (behaviour - random)``: 0 is the random policy, 1 the behaviour data.

    ``None`` when a value is missing, when the data-random gap ``behaviour - random`` is 0 (no
    division by it) or not finite, or when ``test - random`` is not finite: a run without a usable
    spread has no score, rather than an infinite or NaN one (the aggregate leaves it out of its
    mean; a selection counts its validation trial as missing, so nothing is chosen on it)."""
    if test is None or behaviour is None or random is None:
        return None
    span = behaviour - random
    if span == 0 or not math.isfinite(span) or not math.isfinite(test - random):
        return None
    return (test - random) / span


def summary_normalised_score(summary: Summary) -> float | None:
    """:func:`normalised_score` of one run's ``summary.json`` (its meta-test, behaviour and random
    ``return_mean``)."""
    return normalised_score(summary.meta_test.return_mean, summary.behaviour.return_mean, summary.random.return_mean)


def _max_per_task_bound(summary: Summary):
    values = [v for v in summary.per_task_bounds if v is not None]
    return max(values) if values else None


METRICS = {  # name: (sense, value of a validation run's summary.json, read as a Summary)
    "meta_test_return": ("max", lambda s: s.meta_test.return_mean),
    "normalised_return": ("max", summary_normalised_score),
    "per_task_bound": ("min", _max_per_task_bound),
}
