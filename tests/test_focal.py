import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.algos import focal, td3bc
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.errors import ConfigError

CFG = focal.FocalConfig(latent_dim=4, encoder_hidden=(16, 16), context_size=16, encoder_lr=3e-3, adapt_context=-1)
TD3 = TD3BCConfig(hidden=(16, 16), batch_size=32, lr=1e-3, gamma=0.5)
STEPS = 1000
# reward weights on [s1, s2, a, 1]: the toy tasks differ only in their reward function
W = np.array([[1.0, -1.0, 0.5, 1.0], [-1.0, 1.0, -0.5, 0.0], [0.0, 0.5, 1.0, -1.0]])


def toy_tasks(M: int = 400, seed: int = 0) -> td3bc.TaskArrays:
    """3 tasks, random (s, a), shared dynamics s' = s + 0.1 a, r = W_k [s, a, 1]; padded rows are garbage."""
    rng = np.random.default_rng(seed)
    n = len(W)
    obs = rng.normal(size=(n, M, 2))
    act = rng.uniform(-1, 1, size=(n, M, 1))
    rew = np.einsum("nmf,nf->nm", np.concatenate([obs, act, np.ones((n, M, 1))], -1), W)
    nxt = obs + 0.1 * act
    size = np.array([M, M - 50, M - 100])
    pad = np.arange(M)[None, :] >= size[:, None]
    for x in (obs, act, nxt):
        x[pad] = 1e3
    rew[pad] = 1e3
    arrays = [jnp.asarray(x, jnp.float32) for x in (obs, act, rew, nxt, np.zeros((n, M)))]
    return td3bc.TaskArrays(*arrays, size=jnp.asarray(size, jnp.int32))


def separation(state, data, z):
    """Mean distance between task latents, and mean distance of real rows' embeddings to their task's latent."""
    q = np.asarray(focal.encoder_forward(state.critic.encoder, data.obs, data.action, data.reward, data.next_obs))
    z = np.asarray(z)
    spread = np.mean([np.linalg.norm(q[i, : int(data.size[i])] - z[i], axis=-1).mean() for i in range(len(z))])
    inter = np.mean([np.linalg.norm(z[i] - z[j]) for i, j in itertools.combinations(range(len(z)), 2)])
    return inter, spread


@pytest.fixture(scope="module")
def trained():
    data = toy_tasks()
    state0 = focal.init_state(jax.random.PRNGKey(0), CFG, TD3, 2, 1)
    train = focal.make_train_fn(CFG, TD3, 3, 1.0, STEPS)
    state1, m1 = train(state0, data)
    state2, m2 = train(state1, data)
    return data, state0, state2, m1, m2


def _dml_reference(q, labels, beta, power, eps):
    terms = []
    for i in range(len(q)):
        for j in range(i + 1, len(q)):
            d = np.linalg.norm(q[i] - q[j])
            terms.append(d**2 if labels[i] == labels[j] else beta / (d**power + eps))
    return np.mean(terms)


@pytest.mark.parametrize("beta,power,eps", [(1.0, 2.0, 0.1), (0.5, 1.0, 0.01), (2.0, 3.0, 1.0), (0.0, 2.0, 0.1)])
def test_distance_metric_loss_matches_double_loop(beta, power, eps):
    rng = np.random.default_rng(1)
    q = rng.normal(size=(13, 3))
    labels = rng.integers(0, 3, size=13)
    assert len(set(labels)) == 3
    got = float(focal.distance_metric_loss(jnp.asarray(q, jnp.float32), jnp.asarray(labels), beta, power, eps))
    assert got == pytest.approx(_dml_reference(q, labels, beta, power, eps), rel=1e-4)
    # duplicated embeddings (distance 0) keep the gradient finite, also for power < 2
    qd = jnp.asarray(np.concatenate([q, q[:2]]), jnp.float32)
    ld = jnp.asarray(np.concatenate([labels, (labels[:2] + 1) % 3]))
    grad = jax.grad(focal.distance_metric_loss)(qd, ld, beta, power, eps)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_encoder_separates_tasks_by_reward(trained):
    data, state0, state, _, _ = trained
    encode = focal.make_encode_fn(CFG)
    inter0, spread0 = separation(state0, data, encode(state0, data, jax.random.PRNGKey(1)))
    assert not inter0 > 3 * spread0, (inter0, spread0)  # the untrained encoder does not separate the tasks
    z = encode(state, data, jax.random.PRNGKey(1))
    assert z.shape == (3, CFG.latent_dim)
    inter, spread = separation(state, data, z)
    assert inter > 3 * spread, (inter, spread)
    # the masked mean ignores the (garbage) padded rows: it is the mean over the real rows
    q = focal.encoder_forward(state.critic.encoder, data.obs, data.action, data.reward, data.next_obs)
    ref = np.stack([np.asarray(q[i, : int(data.size[i])]).mean(0) for i in range(3)])
    np.testing.assert_allclose(np.asarray(z), ref, atol=1e-5)
    # a sampled context of real rows gives nearly the same latents
    sampled = focal.make_encode_fn(focal.FocalConfig(**{**CFG.__dict__, "adapt_context": 500}))
    zs = np.asarray(sampled(state, data, jax.random.PRNGKey(2)))
    assert np.max(np.linalg.norm(zs - ref, axis=-1)) < 0.5 * inter


def test_train_fn_metrics_steps_and_critic_learning(trained):
    _, state0, state, m1, m2 = trained
    assert int(state0.step) == 0 and int(state.step) == 2 * STEPS
    for m in (m1, m2):
        assert {"critic_loss", "actor_loss", "bc_mse", "metric_loss", "q_mean", "z_intra", "z_inter"} <= set(m)
        assert all(np.ndim(v) == 0 and np.isfinite(float(v)) for v in m.values())
    assert float(m2["critic_loss"]) < 0.5 * float(m1["critic_loss"])
    assert float(m2["metric_loss"]) < float(m1["metric_loss"])
    assert float(m2["z_inter"]) > float(m2["z_intra"])
    for name in ("encoder", "critic"):  # the critic slot holds both
        a, b = jax.tree.leaves(getattr(state0.critic, name)), jax.tree.leaves(getattr(state.critic, name))
        assert not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)), name
    for name in ("actor", "actor_target", "critic_target"):
        a, b = jax.tree.leaves(getattr(state0, name)), jax.tree.leaves(getattr(state, name))
        assert not all(np.array_equal(x, y) for x, y in zip(a, b, strict=True)), name
    with pytest.raises(ValueError, match="multiple of policy_freq"):
        focal.make_train_fn(CFG, TD3, 3, 1.0, 3)


def test_encoder_is_trained_by_the_metric_loss_only(trained):
    """z enters control through stop_gradient: a different actor-critic leaves the encoder unchanged."""
    data, state0, _, _, _ = trained
    other = TD3BCConfig(hidden=(16, 16), batch_size=16, lr=1e-2, gamma=0.9, alpha=5.0)
    s_a, _ = focal.make_train_fn(CFG, TD3, 3, 1.0, 20)(state0, data)
    s_b, _ = focal.make_train_fn(CFG, other, 3, 1.0, 20)(state0, data)
    for x, y in zip(jax.tree.leaves(s_a.critic.encoder), jax.tree.leaves(s_b.critic.encoder), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(s_a.actor[0]["w"]), np.asarray(s_b.actor[0]["w"]))


@pytest.mark.parametrize(
    "field,value",
    [
        ("latent_dim", 0),
        ("encoder_hidden", ()),
        ("encoder_hidden", (16, 0)),
        ("context_size", 0),
        ("metric_beta", -1.0),
        ("metric_power", 0.0),
        ("metric_eps", 0.0),
        ("encoder_lr", 0.0),
        ("adapt_context", 0),
        ("adapt_context", -2),
    ],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ConfigError, match=field):
        focal.FocalConfig(**{field: value})


def test_policy_shapes_bounds_and_per_env_task(trained):
    _, _, state, _, _ = trained
    rng = np.random.default_rng(0)
    z = jnp.asarray(rng.normal(size=(3, CFG.latent_dim)), jnp.float32)
    stats = td3bc.ObsStats(
        jnp.asarray(rng.normal(size=(3, 2)), jnp.float32), jnp.asarray(rng.uniform(0.5, 2, size=(3, 2)), jnp.float32)
    )
    policy = focal.make_policy(state, z, stats, max_action=2.0)
    obs = 10 * rng.normal(size=(5, 2))
    index = np.array([0, 2, 1, 1, 0])
    act = policy(obs, index)
    assert isinstance(act, np.ndarray) and act.shape == (5, 1)
    assert np.all(np.abs(act) <= 2.0)
    for e in range(5):
        i = index[e]
        norm = (obs[e] - np.asarray(stats.mean[i])) / np.asarray(stats.std[i])
        ref = focal.actor_forward(state.actor, jnp.asarray(norm[None], jnp.float32), z[i], 2.0)
        np.testing.assert_allclose(act[e], np.asarray(ref)[0], rtol=1e-5, atol=1e-6)
