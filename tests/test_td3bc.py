"""The TD3+BC core: the losses against NumPy, the optimisers' schedules, the target update, and the
compiled multi-task cycle against the equations written out task by task (docs/theory.md §2, §5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.algos import multitask, td3bc
from pbomac.algos.td3bc import TD3BCConfig


def test_losses_against_numpy_reference():
    rng = np.random.default_rng(0)
    B, A = 64, 3
    reward, done = rng.normal(size=B), (rng.random(B) < 0.2).astype(float)
    nq1, nq2 = rng.normal(size=B), rng.normal(size=B)
    q1, q2 = rng.normal(size=B), rng.normal(size=B)
    y_ref = reward + 0.99 * (1 - done) * np.minimum(nq1, nq2)
    y = np.asarray(td3bc.td_target(reward, done, nq1, nq2, 0.99))
    assert y == pytest.approx(y_ref, rel=1e-5, abs=1e-6)
    assert float(td3bc.critic_loss(q1, q2, y)) == pytest.approx(
        np.mean((q1 - y_ref) ** 2) + np.mean((q2 - y_ref) ** 2), rel=1e-5
    )

    next_pi = rng.uniform(-1, 1, (B, A))
    noise = rng.normal(0, 0.3, (B, A))
    a2 = np.asarray(td3bc.target_action(next_pi, noise, 1.0, 0.5))
    assert a2 == pytest.approx(np.clip(next_pi + np.clip(noise, -0.5, 0.5), -1, 1), abs=1e-6)

    pi, action, q_pi = rng.uniform(-1, 1, (B, A)), rng.uniform(-1, 1, (B, A)), rng.normal(size=B)
    lam = 0.1 / np.mean(np.abs(q_pi))
    ref = -lam * np.mean(q_pi) + np.mean((pi - action) ** 2)
    assert float(td3bc.actor_loss(pi, action, q_pi, 0.1)) == pytest.approx(ref, rel=1e-5)


def test_q1_is_the_first_twin_and_its_gradients():
    """The actor's objective reads ``q1`` (the first critic alone); it equals ``twin_q(...)[0]`` and so
    do its gradients with respect to the action and to the critic's weights."""
    _, critic = td3bc.init_networks(*jax.random.split(jax.random.PRNGKey(0)), 3, 2, (16, 16))
    critic = critic.mean
    obs, action = jax.random.normal(jax.random.PRNGKey(1), (8, 3)), jax.random.normal(jax.random.PRNGKey(2), (8, 2))
    assert np.asarray(td3bc.q1(critic, obs, action)) == pytest.approx(
        np.asarray(td3bc.twin_q(critic, obs, action)[0]), abs=1e-6
    )
    both = jax.grad(lambda c, a: jnp.sum(td3bc.twin_q(c, obs, a)[0]), argnums=(0, 1))(critic, action)
    one = jax.grad(lambda c, a: jnp.sum(td3bc.q1(c, obs, a)), argnums=(0, 1))(critic, action)
    for x, y in zip(jax.tree.leaves(both), jax.tree.leaves(one), strict=True):
        assert np.asarray(y) == pytest.approx(np.asarray(x), abs=1e-6)


def test_actor_loss_normaliser_has_no_gradient():
    q = jnp.array([1.0, -3.0, 2.0])
    g = jax.grad(lambda q: td3bc.actor_loss(jnp.zeros((3, 1)), jnp.zeros((3, 1)), q, 0.1))(q)
    lam = 0.1 / 2.0
    assert np.allclose(g, -lam / 3)


# --------------------------------------------------------------------------------------------
# the core's optimisers, target update and TD3 cycle (docs/theory.md §5)


def test_soft_update_is_the_polyak_average_bit_for_bit():
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    t, o = jax.random.normal(k1, (64, 8)), jax.random.normal(k2, (64, 8))
    got = jax.jit(lambda t, o: td3bc.soft_update({"w": t}, {"w": o}, 0.005))(t, o)["w"]
    want = jax.jit(lambda t, o: (1 - 0.005) * t + 0.005 * o)(t, o)
    assert np.array_equal(np.asarray(got), np.asarray(want))


def _lr_trace(tx, updates: int):
    """``|update|`` of ``tx`` at each of ``updates`` steps on a constant gradient (Adam: the lr)."""
    params = jnp.zeros(())
    state, out = tx.init(params), []
    for _ in range(updates):
        step, state = tx.update(jnp.ones(()), state, params)
        out.append(float(-step))
    return np.array(out)


def test_actor_and_critic_lr_decay_at_the_same_meta_step():
    cfg = TD3BCConfig(lr=1e-2, decay_step=6, policy_freq=3)
    actor_tx, critic_tx = td3bc.optimizers(cfg)
    critic, actor = _lr_trace(critic_tx, 12), _lr_trace(actor_tx, 4)  # 12 meta-steps
    np.testing.assert_allclose(critic, 1e-2 * 0.1 ** (np.arange(12) // 6), rtol=1e-4)
    np.testing.assert_allclose(actor, 1e-2 * 0.1 ** (np.arange(4) // 2), rtol=1e-4)  # actor step j at meta-step 3j


OBS, ACT, N, M, B = 3, 2, 3, 30, 8
CFG = TD3BCConfig(hidden=(8,), batch_size=B, lr=1e-3, decay_step=4, policy_freq=2, alpha=2.5)


def _toy_arrays():
    ks = jax.random.split(jax.random.PRNGKey(7), 5)
    return td3bc.TaskArrays(
        obs=jax.random.normal(ks[0], (N, M, OBS)),
        action=jnp.tanh(jax.random.normal(ks[1], (N, M, ACT))),
        reward=jax.random.normal(ks[2], (N, M)),
        next_obs=jax.random.normal(ks[3], (N, M, OBS)),
        done=(jax.random.uniform(ks[4], (N, M)) < 0.2).astype(jnp.float32),
        size=jnp.asarray([30, 22, 17], jnp.int32),
    )


def _mlp(layers, x, out=None):
    for j, layer in enumerate(layers):
        x = x @ layer["w"] + layer["b"]
        x = jax.nn.relu(x) if j < len(layers) - 1 else x
    return x if out is None else out(x)


def _reference_cycles(state, data, cycles: int):
    """Multi-task TD3+BC written out from the equations (docs/theory.md §2, §5), task by task:
    ``policy_freq`` critic steps (one minibatch per task, ``min(floor(u m_i), m_i - 1)``), one actor
    step on the last minibatch, the Polyak targets; plain Adam with ``lr 0.1^floor(t / decay)``."""
    p = {"actor": state.actor, "critic": state.critic}
    targ = {"actor": state.actor_target, "critic": state.critic_target}
    adam = {name: [jax.tree.map(jnp.zeros_like, p[name])] * 2 + [0] for name in p}
    decay = {"critic": CFG.decay_step, "actor": CFG.decay_step // CFG.policy_freq}
    key, sizes = state.key, np.asarray(data.size)

    def adam_step(name, grads):
        mu, nu, t = adam[name]
        mu = jax.tree.map(lambda m, g: 0.9 * m + 0.1 * g, mu, grads)
        nu = jax.tree.map(lambda v, g: 0.999 * v + 0.001 * g * g, nu, grads)
        lr, c1, c2 = CFG.lr * 0.1 ** (t // decay[name]), 1 - 0.9 ** (t + 1), 1 - 0.999 ** (t + 1)
        p[name] = jax.tree.map(lambda x, m, v: x - lr * (m / c1) / (jnp.sqrt(v / c2) + 1e-8), p[name], mu, nu)
        adam[name] = [mu, nu, t + 1]

    def q(critic, s, a):
        return [_mlp(jax.tree.map(lambda x: x[j], critic), jnp.concatenate([s, a], -1))[:, 0] for j in (0, 1)]

    def critic_loss(critic, rows, noise):
        total = 0.0
        for i, (s, a, r, s2, d) in enumerate(rows):
            eps = jnp.clip(CFG.policy_noise * noise[i], -CFG.noise_clip, CFG.noise_clip)
            a2 = jnp.clip(jnp.tanh(_mlp(targ["actor"], s2)) + eps, -1.0, 1.0)
            y = r + CFG.gamma * (1 - d) * jnp.minimum(*q(targ["critic"], s2, a2))
            q1, q2 = q(critic, s, a)
            total += jnp.mean((q1 - y) ** 2) + jnp.mean((q2 - y) ** 2)
        return total / N

    def actor_loss(actor, critic, rows):
        total = 0.0
        for s, a, *_ in rows:
            pi = jnp.tanh(_mlp(actor, s))
            q1 = q(critic, s, pi)[0]
            lam = CFG.alpha / jax.lax.stop_gradient(jnp.mean(jnp.abs(q1)))
            total += -lam * jnp.mean(q1) + jnp.mean((pi - a) ** 2)
        return total / N

    critic_grad, actor_grad = jax.jit(jax.grad(critic_loss)), jax.jit(jax.grad(actor_loss))
    for _ in range(cycles):
        key, k_critic = jax.random.split(key)
        for k in jax.random.split(k_critic, CFG.policy_freq):
            k_batch, k_noise = jax.random.split(k)
            u = np.asarray(jax.random.uniform(k_batch, (N, B)))
            idx = [np.minimum((u[i] * sizes[i]).astype(np.int32), sizes[i] - 1) for i in range(N)]
            fields = (data.obs, data.action, data.reward, data.next_obs, data.done)
            rows = [tuple(x[i][idx[i]] for x in fields) for i in range(N)]
            noise = jax.random.normal(k_noise, (N, B, ACT))
            adam_step("critic", critic_grad(p["critic"], rows, noise))
        adam_step("actor", actor_grad(p["actor"], p["critic"], rows))
        for name in p:
            targ[name] = jax.tree.map(lambda t, o: (1 - CFG.tau) * t + CFG.tau * o, targ[name], p[name])
    return p, targ, key


def test_multitask_cycles_equal_the_equations_written_out():
    data = _toy_arrays()
    state = multitask.init_state(jax.random.PRNGKey(0), CFG, OBS, ACT)
    new, metrics = multitask.make_train_fn(CFG, 1.0, steps_per_call=6)(state, data)
    p, targ, key = _reference_cycles(state, data, cycles=3)
    assert int(new.step) == 6 and np.array_equal(np.asarray(new.key), np.asarray(key))
    pairs = {"actor": (new.actor, p["actor"]), "critic": (new.critic, p["critic"])}
    pairs |= {"actor_target": (new.actor_target, targ["actor"]), "critic_target": (new.critic_target, targ["critic"])}
    for name, (got, want) in pairs.items():  # float32 rounding, as in test_compiled_step
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            assert np.max(np.abs(a - b)) <= 1e-5 * max(1.0, np.max(np.abs(b))), name
    assert set(metrics) == {"critic_loss", "q_mean", "actor_loss", "bc_mse"}


def test_policies_compile_once_and_act_with_their_own_weights():
    """A policy takes its weights as arguments: a second set of weights of the same shapes reuses
    the compiled program, and each policy acts with its own task's actor and normaliser."""
    obs_dim, act_dim, n = 3, 2, 2
    stats = td3bc.ObsStats(jnp.zeros((n, obs_dim)), jnp.ones((n, obs_dim)))
    obs, index = np.ones((4, obs_dim), np.float32), np.array([0, 1, 0, 1])
    acts, cache_sizes = [], []
    for seed in (0, 1):
        gaussian, _ = td3bc.init_networks(jax.random.PRNGKey(seed), jax.random.PRNGKey(9), obs_dim, act_dim, (8, 8))
        actor = gaussian.mean
        actors = td3bc.stack_tasks(actor, n)
        acts.append(td3bc.make_policy(actors, stats, 1.0)(obs, index))
        cache_sizes.append(td3bc.act_per_task._cache_size())  # other tests may have compiled other shapes
        expected = np.asarray(td3bc.actor(actor, jnp.asarray(obs), 1.0))
        np.testing.assert_allclose(acts[-1], expected, rtol=1e-6, atol=1e-6)
    assert not np.allclose(acts[0], acts[1])
    assert cache_sizes[1] == cache_sizes[0]  # the second policy reused the first one's program
