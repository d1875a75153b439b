"""TD3+BC losses (Fujimoto & Gu 2021; docs/theory.md §2), as pure functions of network outputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def target_action(next_pi, noise, max_action: float, noise_clip: float):
    """``a' = clip(pi_targ(s') + clip(noise, -c, c), -a_max, a_max)`` with ``noise ~ N(0, sigma^2)``."""
    return jnp.clip(next_pi + jnp.clip(noise, -noise_clip, noise_clip), -max_action, max_action)


def td_target(reward, done, next_q1, next_q2, gamma: float):
    """``y = r + gamma (1 - done) min(Q1_targ(s', a'), Q2_targ(s', a'))``, no gradient."""
    y = reward + gamma * (1.0 - done) * jnp.minimum(next_q1, next_q2)
    return jax.lax.stop_gradient(y)


def critic_loss(q1, q2, y):
    """``mean((Q1(s,a) - y)^2) + mean((Q2(s,a) - y)^2)``."""
    return jnp.mean(jnp.square(q1 - y)) + jnp.mean(jnp.square(q2 - y))


def actor_loss(pi, action, q_pi, alpha: float):
    """``-lambda mean(Q1(s, pi(s))) + mean((pi(s) - a)^2)`` with ``lambda = alpha / mean|Q1(s, pi(s))|``
    (the normaliser carries no gradient)."""
    lam = alpha / jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi)))
    return -lam * jnp.mean(q_pi) + jnp.mean(jnp.square(pi - action))
