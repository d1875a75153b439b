"""Soft actor-critic with automatic temperature (Haarnoja et al. 2018), one agent per task.

The agents of all tasks form ONE stacked pytree: every leaf has a leading task axis. :func:`update`
is ``jax.vmap``-ped over that axis, ``jax.jit``-ted, and runs ``lax.scan`` over several gradient
steps per call. For each task, with a replay batch ``(s, a, r, s', d)`` (``d`` = terminated):

* critics (twin, with target copies ``Q̄_i``), ``a' ~ π(·|s')``::

      y   = r + γ (1 - d) (min_i Q̄_i(s', a') - α log π(a'|s'))
      J_Q = Σ_i mean (Q_i(s, a) - y)² / 2

* actor, tanh-squashed Gaussian, reparameterised ``ã = tanh(μ(s) + σ(s) ε)``, ``ε ~ N(0, I)``::

      J_π = mean (α log π(ã|s) - min_i Q_i(s, ã))
      log π(ã|s) = Σ_j [log N(u_j; μ_j, σ_j) - log(1 - tanh² u_j)],  u = μ + σ ε

* temperature, target entropy ``H̄ = -act_dim``::

      J_α = mean (-log α · (log π(ã|s) + H̄))

* targets: ``θ̄_i ← τ θ_i + (1 - τ) θ̄_i``.

Each step updates the critics, then the actor against the new critics, then ``α``, then the
targets. Actions live in ``[-1, 1]^act_dim``; callers rescale them to the env's action box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import optax

from pbomac.nets.gaussian import mean_forward

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # the actor's log σ is clipped to this range


@dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (the paper's defaults)."""

    hidden: tuple[int, ...] = (256, 256)  # hidden-layer widths of the actor and of each critic
    lr: float = 3e-4  # Adam learning rate of actor, critics and temperature
    gamma: float = 0.99  # discount γ
    tau: float = 0.005  # soft target-update rate τ
    batch_size: int = 256  # transitions per gradient step, per task
    init_temperature: float = 1.0  # α at initialisation
    target_entropy: float | None = None  # H̄; None means -act_dim
    updates_per_step: float = 1.0  # gradient steps per environment step (per task)
    updates_per_call: int = 20  # gradient steps per compiled update call (lax.scan length)
    buffer_size: int = 1_000_000  # replay capacity per task (oldest transitions overwritten)

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["params", "target_critic", "opt_state", "step"],
    meta_fields=["config"],
)
@dataclass(frozen=True)
class SACState:
    """All tasks' agents; every array leaf has a leading task axis."""

    params: dict  # {"actor": MLP, "critic": twin MLPs (axis 1 of size 2), "log_alpha": scalar}
    target_critic: Any  # target copy of params["critic"]
    opt_state: dict  # Adam states, keyed like params
    step: jax.Array  # gradient steps done, shape (n_tasks,)
    config: SACConfig = field(default_factory=SACConfig)  # static (part of the tree structure)


# --- networks ----------------------------------------------------------------------------------


def _mlp_init(key, sizes):
    """Dense layers with PyTorch's default init: ``W, b ~ U(±1/sqrt(fan_in))``.

    All weights come from one uniform draw (one RNG call compiles much faster than one per layer)."""
    dims = list(zip(sizes[:-1], sizes[1:], strict=True))
    u = jax.random.uniform(key, (sum((n_in + 1) * n_out for n_in, n_out in dims),), minval=-1.0, maxval=1.0)
    layers, start = [], 0
    for n_in, n_out in dims:
        block = u[start : start + (n_in + 1) * n_out].reshape(n_in + 1, n_out) / math.sqrt(n_in)
        layers.append({"w": block[:n_in], "b": block[n_in]})
        start += (n_in + 1) * n_out
    return layers


def _q(critic, obs, action):
    """Both critics' values, shape ``(2, ...)``."""
    sa = jnp.concatenate([obs, action], axis=-1)
    return jax.vmap(mean_forward, in_axes=(0, None))(critic, sa)[..., 0]


def _actor_dist(actor, obs):
    mu, log_std = jnp.split(mean_forward(actor, obs), 2, axis=-1)
    return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def _sample(actor, obs, key):
    """``ã = tanh(u)``, ``u = μ + σ ε``, and ``log π(ã|s)`` with the tanh change of variables."""
    mu, log_std = _actor_dist(actor, obs)
    eps = jax.random.normal(key, mu.shape)
    u = mu + jnp.exp(log_std) * eps
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    logp = jnp.sum(-0.5 * eps**2 - log_std - 0.5 * math.log(2.0 * math.pi) - log_det, axis=-1)
    return jnp.tanh(u), logp


# --- init, update, act -------------------------------------------------------------------------


def _init_task(key, obs_dim, act_dim, config):
    k_actor, k_critic = jax.random.split(key)
    actor = _mlp_init(k_actor, (obs_dim, *config.hidden, 2 * act_dim))
    critic = jax.vmap(lambda k: _mlp_init(k, (obs_dim + act_dim, *config.hidden, 1)))(jax.random.split(k_critic, 2))
    params = {
        "actor": actor,
        "critic": critic,
        "log_alpha": jnp.asarray(math.log(config.init_temperature), jnp.float32),
    }
    opt = optax.adam(config.lr)
    opt_state = {name: opt.init(p) for name, p in params.items()}
    return SACState(params, critic, opt_state, jnp.zeros((), jnp.int32), config)


@partial(jax.jit, static_argnums=(1, 2, 3, 4))
def init(key: jax.Array, n_tasks: int, obs_dim: int, act_dim: int, config: SACConfig = SACConfig()) -> SACState:
    """Independently initialised agents for ``n_tasks`` tasks, stacked along a leading axis."""
    return jax.vmap(lambda k: _init_task(k, obs_dim, act_dim, config))(jax.random.split(key, n_tasks))


def _apply(opt, grads, opt_state, params):
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def _gradient_step(state: SACState, batch: dict, key: jax.Array):
    """One SAC step of one task (see the module docstring)."""
    cfg, p = state.config, state.params
    opt = optax.adam(cfg.lr)
    k_next, k_pi = jax.random.split(key)
    obs, action, next_obs = batch["obs"], batch["action"], batch["next_obs"]
    alpha = jnp.exp(p["log_alpha"])

    next_action, next_logp = _sample(p["actor"], next_obs, k_next)
    next_v = _q(state.target_critic, next_obs, next_action).min(axis=0) - alpha * next_logp
    y = jax.lax.stop_gradient(batch["reward"] + cfg.gamma * (1.0 - batch["done"]) * next_v)

    def critic_loss(critic):
        q = _q(critic, obs, action)
        return 0.5 * jnp.sum(jnp.mean((q - y) ** 2, axis=-1)), q

    (loss_q, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(p["critic"])
    critic, opt_critic = _apply(opt, grads, state.opt_state["critic"], p["critic"])

    def actor_loss(actor):
        a, logp = _sample(actor, obs, k_pi)
        return jnp.mean(alpha * logp - _q(critic, obs, a).min(axis=0)), logp

    (loss_pi, logp), grads = jax.value_and_grad(actor_loss, has_aux=True)(p["actor"])
    actor, opt_actor = _apply(opt, grads, state.opt_state["actor"], p["actor"])

    act_dim = action.shape[-1]
    target_entropy = -float(act_dim) if cfg.target_entropy is None else cfg.target_entropy
    gap = jax.lax.stop_gradient(logp + target_entropy)
    loss_alpha, grads = jax.value_and_grad(lambda la: -jnp.mean(la * gap))(p["log_alpha"])
    log_alpha, opt_alpha = _apply(opt, grads, state.opt_state["log_alpha"], p["log_alpha"])

    target = optax.incremental_update(state.target_critic, critic, 1.0 - cfg.tau)  # as td3bc.soft_update
    new_state = SACState(
        {"actor": actor, "critic": critic, "log_alpha": log_alpha},
        target,
        {"actor": opt_actor, "critic": opt_critic, "log_alpha": opt_alpha},
        state.step + 1,
        cfg,
    )
    metrics = {
        "critic_loss": loss_q,
        "actor_loss": loss_pi,
        "alpha_loss": loss_alpha,
        "alpha": alpha,
        "entropy": -jnp.mean(logp),
        "q": jnp.mean(q),
    }
    return new_state, metrics


def task_keys(key: jax.Array, n_tasks: int) -> jax.Array:
    """Task ``i``'s key is ``fold_in(key, i)``: it does not depend on how many tasks there are, so an
    agent's stream is the same when the task axis is padded (:mod:`pbomac.data.collect` pads it to
    a multiple of the devices)."""
    return jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_tasks))


def _task_updates(state, batch, key):
    """``lax.scan`` of gradient steps over the batch's leading (step) axis; metrics averaged."""
    keys = jax.random.split(key, batch["reward"].shape[0])
    state, metrics = jax.lax.scan(lambda s, xs: _gradient_step(s, *xs), state, (batch, keys))
    return state, jax.tree.map(jnp.mean, metrics)


@jax.jit
def update(state: SACState, batch: dict, key: jax.Array) -> tuple[SACState, dict]:
    """``U`` gradient steps for every task at once.

    ``batch`` holds ``obs`` and ``next_obs`` ``(T, U, B, obs_dim)``, ``action`` ``(T, U, B, act_dim)``
    in ``[-1, 1]``, ``reward`` and ``done`` (1.0 where terminated) ``(T, U, B)``, for ``T`` tasks,
    ``U`` steps and ``B`` transitions per step. Returns the new state and per-task metrics ``(T,)``
    averaged over the ``U`` steps. Task ``i`` draws from :func:`task_keys` ``(key)[i]``.
    """
    return jax.vmap(_task_updates)(state, batch, task_keys(key, state.step.shape[0]))


@partial(jax.jit, static_argnames=("deterministic",))
def act(params: dict, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
    """Actions in ``[-1, 1]`` for observations ``obs`` of shape ``(T, ..., obs_dim)`` (task axis
    first): ``tanh(μ(s))`` if ``deterministic``, else a sample ``tanh(μ + σ ε)``."""
    keys = task_keys(key, obs.shape[0])

    def one_task(actor, o, k):
        if deterministic:
            return jnp.tanh(_actor_dist(actor, o)[0])
        return _sample(actor, o, k)[0]

    return jax.vmap(one_task)(params["actor"], obs, keys)
