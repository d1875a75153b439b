import numpy as np
import pytest

from pbomac.algos import td3bc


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


def test_actor_loss_normaliser_has_no_gradient():
    import jax
    import jax.numpy as jnp

    q = jnp.array([1.0, -3.0, 2.0])
    g = jax.grad(lambda q: td3bc.actor_loss(jnp.zeros((3, 1)), jnp.zeros((3, 1)), q, 0.1))(q)
    lam = 0.1 / 2.0
    assert np.allclose(g, -lam / 3)
