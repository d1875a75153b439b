"""The random streams of a run, named in one place.

Every stream derives from the run's ``seed`` by hashing, never by adding: stream ``s`` of seed
``k`` is ``fold_in(PRNGKey(k), ID[s])`` and, where it is drawn once per training step, that key
folded with the step, ``fold_in(fold_in(PRNGKey(k), ID[s]), step)``. Threefry's ``fold_in`` is a
hash of ``(key, data)``, so two (seed, stream, step) triples share a key only by a hash collision
(``tests/test_streams.py`` checks seeds 0-99 x every stream x several steps pairwise): the seeds
of a multi-seed table are independent draws, and changing how one stream is used leaves every
other stream's numbers unchanged.

Before this scheme (commit 10faf21 and earlier) stream ``s`` was ``PRNGKey(seed + OFFSET[s])``,
so seed 0's ``certificate`` key was seed 1's ``evaluation`` key and seed 2's ``init`` key; results
produced before it name the commit that produced them (results/README.md).

=================  ==  ======================================================================
stream             ID  used for
=================  ==  ======================================================================
``init``           0   the learner's initial state (weights, and its minibatch/noise keys)
``evaluation``     1   meta-test and meta-train evaluations at a step (adaptation, rollouts)
``certificate``    2   the final certificate's Monte Carlo draws (split: the second half)
``random_policy``  3   the uniform random baseline: its environment seed
``certify``        4   ``pbomac certify``: its adaptation and its certificate draws
``random_actions`` 5   the uniform random baseline: its actions
=================  ==  ======================================================================
"""

from __future__ import annotations

import jax
import numpy as np

ID = {"init": 0, "evaluation": 1, "certificate": 2, "random_policy": 3, "certify": 4, "random_actions": 5}


def stream_key(seed: int, stream: str, step: int | None = None):
    """The JAX key of ``stream`` for a run seeded ``seed``: ``fold_in(PRNGKey(seed), ID[stream])``,
    folded with ``step`` when given."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), ID[stream])
    return key if step is None else jax.random.fold_in(key, int(step))


def stream_seed(seed: int, stream: str) -> int:
    """The integer (NumPy / environment) seed of ``stream``: 31 bits of its key's hash."""
    bits = np.asarray(jax.random.bits(stream_key(seed, stream), dtype=np.uint32))
    return int(bits) >> 1
