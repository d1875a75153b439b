"""The run's random streams are independent across seeds, streams and steps (running/streams.py)."""

import itertools

import jax
import numpy as np

from pbomac.running.streams import ID, stream_key, stream_seed

STEPS = (None, 0, 1, 2, 500, 4000, 20_000)


def test_keys_pairwise_distinct_over_seeds_streams_steps():
    """Seeds 0-99 x every stream x several steps: no two triples share a key (the earlier
    ``PRNGKey(seed + offset)`` scheme gave seed 0's certificate key to seed 1's evaluation)."""
    seen = {}
    for seed, stream, step in itertools.product(range(100), ID, STEPS):
        key = tuple(np.asarray(jax.random.key_data(stream_key(seed, stream, step))).ravel().tolist())
        assert key not in seen, f"{(seed, stream, step)} shares a key with {seen[key]}"
        seen[key] = (seed, stream, step)
    assert len(seen) == 100 * len(ID) * len(STEPS)


def test_integer_seeds_distinct_and_in_range():
    seeds = {stream_seed(seed, stream) for seed in range(100) for stream in ID}
    assert len(seeds) == 100 * len(ID)
    assert all(0 <= s < 2**31 for s in seeds)


def test_old_collision_gone():
    """The collision the additive scheme had: seed 0 certificate == seed 1 evaluation == seed 2 init."""
    a = np.asarray(jax.random.key_data(stream_key(0, "certificate")))
    b = np.asarray(jax.random.key_data(stream_key(1, "evaluation")))
    c = np.asarray(jax.random.key_data(stream_key(2, "init")))
    assert not np.array_equal(a, b) and not np.array_equal(b, c)


def test_deterministic():
    k1 = jax.random.key_data(stream_key(7, "evaluation", 123))
    k2 = jax.random.key_data(stream_key(7, "evaluation", 123))
    assert np.array_equal(np.asarray(k1), np.asarray(k2))
    assert stream_seed(7, "random_policy") == stream_seed(7, "random_policy")
