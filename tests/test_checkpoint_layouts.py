"""Checkpoints of the layouts before version 3 (PBOMAC's ``AgentState``, FOCAL's ``FocalState``)
load into today's :class:`~pbomac.algos.td3bc.TD3State` by name: the checkpoints in
``tests/data/checkpoints_v2`` were written by the code before issue 31 (``make.py`` there), with the
actions of their policies, and those of 2 more meta-steps from them, beside them."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.algos import focal, td3bc
from pbomac.algos import pbomac as pb
from pbomac.checkpoint import CHECKPOINT_VERSION, load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.errors import RunDirError

HERE = Path(__file__).resolve().parent / "data" / "checkpoints_v2"
TD3 = td3bc.TD3BCConfig(hidden=(4,), batch_size=8)
PB = pb.PBOMACConfig(meta_schedule=(2,))
FOCAL = focal.FocalConfig(latent_dim=2, encoder_hidden=(4,), context_size=4, adapt_context=8)
N, M, OBS, ACT = 2, 16, 2, 2


def _data(expected) -> td3bc.TaskArrays:
    return td3bc.TaskArrays(
        *(jnp.asarray(expected[k]) for k in ("obs", "action", "reward", "next_obs")),
        done=jnp.zeros((N, M)),
        size=jnp.full((N,), M),
    )


def _saved(path: Path) -> dict:
    """The checkpoint's arrays by their (old) leaf paths."""
    with np.load(path) as npz:
        meta = json.loads(str(npz["metadata"]))
        return {p: npz[f"leaf{i:05d}"] for i, p in enumerate(meta["leaf_paths"])}


def _as_version_1(path: Path, out: Path) -> Path:
    """``path`` as version 1 wrote it: the same arrays in the same order, without their paths."""
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays["metadata"]))
    del meta["leaf_paths"]
    arrays["metadata"] = np.array(json.dumps({**meta, "checkpoint_version": 1}))
    np.savez(out, **arrays)
    return out


def _assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_a_version_2_pbomac_checkpoint_loads_into_the_named_fields(tmp_path):
    expected = np.load(HERE / "pbomac_expected.npz")
    data = _data(expected)
    assert read_checkpoint_metadata(HERE / "pbomac.npz")["checkpoint_version"] == 2 < CHECKPOINT_VERSION
    template = pb.init_state(jax.random.PRNGKey(5), TD3, PB, N, OBS, ACT)
    state, meta = load_checkpoint(HERE / "pbomac.npz", template)
    assert meta["step"] == 4 and int(state.step) == 4
    saved = _saved(HERE / "pbomac.npz")
    for old, new in (
        (".actor_prior.mean[0]['w']", state.actor.prior.mean[0]["w"]),
        (".actor_post.log_var[1]['b']", state.actor.post.log_var[1]["b"]),
        (".critic_prior.log_var[0]['w']", state.critic.prior.log_var[0]["w"]),
        (".critic_post.mean[1]['w']", state.critic.post.mean[1]["w"]),
        (".actor_opt[0].mu[1].mean[0]['w']", state.actor_opt[0].mu.prior.mean[0]["w"]),
        (".critic_opt[0].nu[0].log_var[1]['b']", state.critic_opt[0].nu.post.log_var[1]["b"]),
    ):
        assert np.array_equal(saved[old], np.asarray(new)), old
    obs = data.obs[:, :5]
    post = jax.vmap(lambda p, o: td3bc.actor(p, o, 1.0))(state.actor.post.mean, obs)
    np.testing.assert_array_equal(np.asarray(post), expected["post"])
    np.testing.assert_array_equal(np.asarray(td3bc.actor(state.actor.prior.mean, obs, 1.0)), expected["prior"])
    later, _ = pb.make_train_fn(TD3, PB, N, M, 1.0, steps_per_call=2)(state, data)  # the Adam states too
    post = jax.vmap(lambda p, o: td3bc.actor(p, o, 1.0))(later.actor.post.mean, obs)
    np.testing.assert_array_equal(np.asarray(post), expected["later"])
    # version 1 (by position) loads the same; a version-3 checkpoint of it, too
    _assert_same(load_checkpoint(_as_version_1(HERE / "pbomac.npz", tmp_path / "v1.npz"), template)[0], state)
    save_checkpoint(tmp_path / "v3.npz", state, {"step": 4})
    assert read_checkpoint_metadata(tmp_path / "v3.npz")["leaf_paths"][0] == ".actor.post.mean[0]['b']"
    _assert_same(load_checkpoint(tmp_path / "v3.npz", template)[0], state)


def test_a_version_2_focal_checkpoint_loads_into_the_named_fields(tmp_path):
    expected = np.load(HERE / "focal_expected.npz")
    data = _data(expected)
    template = focal.init_state(jax.random.PRNGKey(5), FOCAL, TD3, OBS, ACT)
    state, _ = load_checkpoint(HERE / "focal.npz", template)
    saved = _saved(HERE / "focal.npz")
    for old, new in (
        (".encoder[0]['w']", state.critic.encoder[0]["w"]),
        (".critic[1]['b']", state.critic.critic[1]["b"]),
        (".critic_target[0]['w']", state.critic_target[0]["w"]),
        (".encoder_opt[0].mu[1]['w']", state.critic_opt.encoder[0].mu[1]["w"]),
        (".critic_opt[0].nu[0]['w']", state.critic_opt.critic[0].nu[0]["w"]),
        (".actor_opt[0].mu[0]['b']", state.actor_opt[0].mu[0]["b"]),
    ):
        assert np.array_equal(saved[old], np.asarray(new)), old
    obs, encode = data.obs[:, :5], focal.make_encode_fn(FOCAL)

    def actions(s):
        z = encode(s, data, jax.random.PRNGKey(1))
        return z, jax.vmap(lambda o, zz: focal.actor_forward(s.actor, o, zz, 1.0))(obs, z)

    z, a = actions(state)
    np.testing.assert_array_equal(np.asarray(z), expected["z"])
    np.testing.assert_array_equal(np.asarray(a), expected["actions"])
    later, _ = focal.make_train_fn(FOCAL, TD3, N, 1.0, steps_per_call=2)(state, data)
    np.testing.assert_array_equal(np.asarray(actions(later)[1]), expected["later"])
    _assert_same(load_checkpoint(_as_version_1(HERE / "focal.npz", tmp_path / "v1.npz"), template)[0], state)


def test_an_older_checkpoint_of_another_learner_is_refused_in_one_line():
    template = focal.init_state(jax.random.PRNGKey(5), FOCAL, TD3, OBS, ACT)
    with pytest.raises(RunDirError, match=r"does not match the config's: missing \.actor\[0\]") as err:
        load_checkpoint(HERE / "pbomac.npz", template)
    assert "\n" not in str(err.value)
