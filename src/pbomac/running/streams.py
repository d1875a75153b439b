"""The random streams of a run, named in one place.

Every stream derives from the run's ``seed``: stream ``s`` starts from ``PRNGKey(seed + OFFSET[s])``
and, where it is drawn once per training step, is folded with that step. Streams never share a
key, so changing how one is used leaves every other stream's numbers unchanged.

=================  ======  ======================================================================
stream             offset  used for
=================  ======  ======================================================================
``init``           0       the learner's initial state (weights, and its minibatch/noise keys)
``evaluation``     1       meta-test and meta-train evaluations at a step (adaptation, rollouts)
``certificate``    2       the final certificate's Monte Carlo draws (split: the second half)
``random_policy``  3       the uniform random baseline's episodes (its actions: the run seed)
``certify``        4       ``pbomac certify``: its adaptation and its certificate draws
=================  ======  ======================================================================
"""

from __future__ import annotations

import jax

OFFSET = {"init": 0, "evaluation": 1, "certificate": 2, "random_policy": 3, "certify": 4}


def stream_key(seed: int, stream: str, step: int | None = None):
    """The JAX key of ``stream`` for a run seeded ``seed`` (folded with ``step`` when given)."""
    key = jax.random.PRNGKey(seed + OFFSET[stream])
    return key if step is None else jax.random.fold_in(key, int(step))


def stream_seed(seed: int, stream: str) -> int:
    """The integer (NumPy / environment) seed of ``stream``."""
    return seed + OFFSET[stream]
