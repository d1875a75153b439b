"""FOCAL: fully-offline meta-RL with distance metric learning (Li, Yang & Luo, ICLR 2021).

A deterministic context encoder ``E_phi`` maps one transition ``x = (s, a, r, s')`` to
``q = tanh(MLP(x))`` in ``R^latent_dim``; a task's latent is the mean over a context of its
transitions, ``z = (1/C) sum_c E_phi(x_c)``. The encoder is trained by the distance metric loss
alone (:func:`distance_metric_loss`, on the embeddings of ``context_size`` transitions from each
task, labelled by task), and ``z`` enters the actor and the critics through ``stop_gradient``:
task inference is decoupled from control, as in the paper.

One actor ``pi(s, z) = max_action tanh(MLP([s, z]))`` and one pair of critics ``Q_j(s, a, z)``
(with target networks) are shared by all tasks. Our choice: they are trained with TD3+BC
(``td3bc``: target policy smoothing, clipped double-Q targets, delayed actor and target updates,
behaviour-cloning regulariser with ``alpha``) rather than the paper's BRAC, so that the
actor-critic and its regulariser are PBOMAC's and a comparison isolates task inference. Each
meta-step draws ``batch_size`` transitions per task for the actor-critic and a separate context of
``context_size`` transitions per task (uniformly from its real rows) for the encoder and ``z``;
losses are means over tasks. At meta-test :func:`make_encode_fn` infers each new task's ``z``
from ``adapt_context`` of its offline transitions; no network is fine-tuned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pbomac.algos import pbomac as pb
from pbomac.algos import td3bc
from pbomac.algos.pbomac import ObsStats, PBOMACConfig, TaskArrays
from pbomac.nets.gaussian import init_gaussian_mlp, mean_forward


@dataclass(frozen=True)
class FocalConfig:
    """FOCAL-only hyperparameters; the shared TD3+BC ones come from :class:`PBOMACConfig`."""

    latent_dim: int = 20  # dimension of the task latent z
    encoder_hidden: tuple[int, ...] = (200, 200, 200)  # context encoder hidden widths
    context_size: int = 64  # transitions per task per meta-step for the metric loss and z
    metric_beta: float = 1.0  # weight beta of the inverse-distance term between tasks
    metric_power: float = 2.0  # power n in beta / (||q_i - q_j||^n + eps)
    metric_eps: float = 0.1  # eps in beta / (||q_i - q_j||^n + eps)
    encoder_lr: float = 3e-4  # Adam learning rate of the encoder (x0.1 every decay_step)
    adapt_context: int = 1000  # meta-test transitions encoded per task; -1 = all real rows

    def __post_init__(self):
        from pbomac.errors import ConfigError

        pb.check_int("latent_dim", self.latent_dim, 1, "the dimension of z")
        pb.check_widths("encoder_hidden", self.encoder_hidden)
        pb.check_int("context_size", self.context_size, 1, "transitions per task per meta-step")
        pb.check_number("metric_beta", self.metric_beta, 0, why="the weight of the inverse-distance term")
        pb.check_number("metric_power", self.metric_power, 0, why="the power n of the distance", low_open=True)
        pb.check_number("metric_eps", self.metric_eps, 0, why="it keeps beta / (d^n + eps) finite", low_open=True)
        pb.check_number("encoder_lr", self.encoder_lr, 0, why="the encoder's Adam step size", low_open=True)
        if not (pb.is_int(self.adapt_context) and (self.adapt_context >= 1 or self.adapt_context == -1)):
            raise ConfigError(f"adapt_context must be >= 1, or -1 for all real rows, got {self.adapt_context!r}")


class FocalState(NamedTuple):
    """Everything meta-training updates; networks are mean-MLP param lists, critic leaves carry
    the twin axis (size 2) first. ``step`` counts critic steps."""

    encoder: list
    actor: list
    critic: list
    actor_target: list
    critic_target: list
    encoder_opt: optax.OptState
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array
    key: jax.Array


# --------------------------------------------------------------------------------------------
# pure numerics


def _pair_masks(labels):
    """Masks ``(N, N)`` over pairs ``i < j``: all pairs, same-label pairs, different-label pairs."""
    N = labels.shape[0]
    upper = jnp.triu(jnp.ones((N, N), bool), k=1)
    same = labels[:, None] == labels[None, :]
    return upper, upper & same, upper & ~same


def _sq_dists(q):
    """``||q_i - q_j||^2`` for all pairs, ``(N, N)``, via the Gram matrix (no ``(N, N, d)`` tensor)."""
    sq = jnp.sum(jnp.square(q), axis=-1)
    return jnp.maximum(sq[:, None] + sq[None, :] - 2.0 * q @ q.T, 0.0)


def distance_metric_loss(q, labels, beta, power, eps):
    """``L_dml = mean_{i<j} [ 1{y_i = y_j} ||q_i - q_j||^2 + 1{y_i != y_j} beta / (||q_i - q_j||^n + eps) ]``
    over embeddings ``q`` ``(N, d)`` with integer task labels ``(N,)``, ``n = power``."""
    upper, same, diff = _pair_masks(labels)
    d2 = _sq_dists(q)
    # ||.||^n = (d2)^(n/2); the floor keeps the gradient finite at d2 = 0 (diagonal, duplicates)
    dn = jnp.power(jnp.maximum(d2, 1e-12), power / 2.0)
    terms = jnp.where(same, d2, 0.0) + jnp.where(diff, beta / (dn + eps), 0.0)
    return jnp.sum(terms) / jnp.maximum(jnp.sum(upper), 1)


def embedding_distances(q, labels):
    """Mean ``||q_i - q_j||`` over same-label pairs and over different-label pairs ``i < j``
    (0 where a kind of pair is absent)."""
    _, same, diff = _pair_masks(labels)
    d = jnp.sqrt(_sq_dists(q))
    return (
        jnp.sum(jnp.where(same, d, 0.0)) / jnp.maximum(jnp.sum(same), 1),
        jnp.sum(jnp.where(diff, d, 0.0)) / jnp.maximum(jnp.sum(diff), 1),
    )


def transition_input(obs, action, reward, next_obs):
    """The encoder's input ``x = [s, a, r, s']`` (last axis)."""
    return jnp.concatenate([obs, action, reward[..., None], next_obs], axis=-1)


def encoder_forward(encoder: list, obs, action, reward, next_obs):
    """Per-transition embeddings ``q = E_phi(s, a, r, s') = tanh(MLP([s, a, r, s']))``."""
    return mean_forward(encoder, transition_input(obs, action, reward, next_obs), out_act=jnp.tanh)


def _with_z(obs, z):
    """``[s, z]`` with one ``z`` (last axis ``latent_dim``) broadcast over the rows of ``obs``."""
    return jnp.concatenate([obs, jnp.broadcast_to(z, obs.shape[:-1] + z.shape[-1:])], axis=-1)


def actor_forward(actor: list, obs, z, max_action: float):
    """``pi(s, z) = max_action tanh(MLP([s, z]))``."""
    return pb.actor_mean(actor, _with_z(obs, z), max_action)


def twin_q(critic: list, obs, action, z):
    """``Q_j(s, a, z)`` of both critics, shape ``(2, ...)``."""
    return pb.twin_q_mean(critic, _with_z(obs, z), action)


# --------------------------------------------------------------------------------------------
# state and optimisers


def _adam(lr: float, decay_step: int):
    """Adam with the learning rate x0.1 every ``decay_step`` updates (as PBOMAC's optimisers)."""
    return optax.adam(optax.exponential_decay(lr, transition_steps=decay_step, decay_rate=0.1, staircase=True))


def _optimizers(cfg: FocalConfig, td3: PBOMACConfig):
    """Encoder and critic update every critic step, the actor every ``policy_freq``-th."""
    return (
        _adam(cfg.encoder_lr, td3.decay_step),
        _adam(td3.lr, max(1, td3.decay_step // td3.policy_freq)),
        _adam(td3.lr, td3.decay_step),
    )


def init_state(key, cfg: FocalConfig, td3: PBOMACConfig, obs_dim: int, act_dim: int) -> FocalState:
    """Networks from PBOMAC's initialisation (``U(+-1/sqrt(fan_in))``), targets equal to them."""
    k_enc, k_actor, k_critic, k_state = jax.random.split(key, 4)
    encoder = init_gaussian_mlp(k_enc, [2 * obs_dim + act_dim + 1, *cfg.encoder_hidden, cfg.latent_dim]).mean
    actor = init_gaussian_mlp(k_actor, [obs_dim + cfg.latent_dim, *td3.hidden, act_dim]).mean
    critic = jax.vmap(lambda k: init_gaussian_mlp(k, [obs_dim + cfg.latent_dim + act_dim, *td3.hidden, 1]).mean)(
        jax.random.split(k_critic, 2)
    )
    enc_tx, actor_tx, critic_tx = _optimizers(cfg, td3)
    return FocalState(
        encoder,
        actor,
        critic,
        actor,
        critic,
        enc_tx.init(encoder),
        actor_tx.init(actor),
        critic_tx.init(critic),
        jnp.zeros((), jnp.int32),
        k_state,
    )


# --------------------------------------------------------------------------------------------
# objectives


def encoder_objective(encoder: list, context: TaskArrays, cfg: FocalConfig):
    """``L_dml`` over the ``n * context_size`` embeddings of a context (leading axes ``(n, C)``);
    aux: the embeddings ``(n, C, latent_dim)``."""
    q = encoder_forward(encoder, context.obs, context.action, context.reward, context.next_obs)
    n, C, d = q.shape
    labels = jnp.repeat(jnp.arange(n), C)
    loss = distance_metric_loss(q.reshape(n * C, d), labels, cfg.metric_beta, cfg.metric_power, cfg.metric_eps)
    return loss, q


def critic_objective(
    critic: list,
    actor_target: list,
    critic_target: list,
    batch: TaskArrays,
    z,
    key,
    td3: PBOMACConfig,
    max_action: float,
):
    """Mean over tasks of the TD3 critic loss ``sum_j mean((Q_j(s,a,z) - y)^2)`` with
    ``y = r + gamma (1 - done) min_j Q_j,targ(s', a', z)``, ``a'`` the smoothed target action."""
    zb = z[:, None, :]
    noise = td3.policy_noise * max_action * jax.random.normal(key, batch.action.shape)
    next_a = td3bc.target_action(
        actor_forward(actor_target, batch.next_obs, zb, max_action), noise, max_action, td3.noise_clip * max_action
    )
    nq = twin_q(critic_target, batch.next_obs, next_a, zb)  # (2, n, B)
    y = td3bc.td_target(batch.reward, batch.done, nq[0], nq[1], td3.gamma)
    q = twin_q(critic, batch.obs, batch.action, zb)
    losses = jax.vmap(td3bc.critic_loss)(q[0], q[1], y)  # per task
    return jnp.mean(losses), jnp.mean(q[0])


def actor_objective(actor: list, critic: list, batch: TaskArrays, z, td3: PBOMACConfig, max_action: float):
    """Mean over tasks of ``td3bc.actor_loss`` with ``Q_1(s, pi(s, z), z)``; aux: ``mean (pi - a)^2``."""
    zb = z[:, None, :]
    pi = actor_forward(actor, batch.obs, zb, max_action)
    q = twin_q(critic, batch.obs, pi, zb)[0]
    losses = jax.vmap(lambda p, a, qq: td3bc.actor_loss(p, a, qq, td3.alpha))(pi, batch.action, q)
    return jnp.mean(losses), jnp.mean(jnp.square(pi - batch.action))


# --------------------------------------------------------------------------------------------
# compiled loops


def _soft_update(target, online, tau: float):
    return jax.tree.map(lambda t, o: (1 - tau) * t + tau * o, target, online)


def make_train_fn(cfg: FocalConfig, td3: PBOMACConfig, n: int, max_action: float, steps_per_call: int):
    """``train(state, data) -> (state, metrics)``: ``steps_per_call`` meta-steps (critic steps) in
    one compiled call. A meta-step updates the encoder on ``L_dml`` of a fresh context and the
    critics given ``z = stop_gradient(mean_c E_phi(x_c))`` of that context; every ``policy_freq``
    meta-steps the actor (on the last batch and ``z``) and the targets follow. Metrics are means."""
    if steps_per_call % td3.policy_freq:
        raise ValueError(f"steps_per_call={steps_per_call} must be a multiple of policy_freq={td3.policy_freq}")
    enc_tx, actor_tx, critic_tx = _optimizers(cfg, td3)

    def critic_step(carry, key, state: FocalState, data: TaskArrays):
        encoder, encoder_opt, critic, critic_opt, _, _ = carry
        k_ctx, k_batch, k_noise = jax.random.split(key, 3)
        context = pb.sample_batch(data._replace(dgod=None), k_ctx, cfg.context_size)
        (m_loss, q), g_enc = jax.value_and_grad(encoder_objective, has_aux=True)(encoder, context, cfg)
        z = jax.lax.stop_gradient(jnp.mean(q, axis=1))  # (n, latent_dim)
        batch = pb.sample_batch(data, k_batch, td3.batch_size)
        (c_loss, q_mean), g_critic = jax.value_and_grad(critic_objective, has_aux=True)(
            critic, state.actor_target, state.critic_target, batch, z, k_noise, td3, max_action
        )
        updates, encoder_opt = enc_tx.update(g_enc, encoder_opt, encoder)
        encoder = optax.apply_updates(encoder, updates)
        updates, critic_opt = critic_tx.update(g_critic, critic_opt, critic)
        critic = optax.apply_updates(critic, updates)
        intra, inter = embedding_distances(q.reshape(-1, q.shape[-1]), jnp.repeat(jnp.arange(n), q.shape[1]))
        metrics = {"critic_loss": c_loss, "q_mean": q_mean, "metric_loss": m_loss, "z_intra": intra, "z_inter": inter}
        return (encoder, encoder_opt, critic, critic_opt, batch, z), metrics

    def cycle(state: FocalState, data: TaskArrays):
        key, k_critic = jax.random.split(state.key)
        empty = pb.sample_batch(data, k_critic, td3.batch_size)  # shape template of the carry
        z0 = jnp.zeros((n, cfg.latent_dim))
        (encoder, encoder_opt, critic, critic_opt, batch, z), c_metrics = jax.lax.scan(
            lambda c, k: critic_step(c, k, state, data),
            (state.encoder, state.encoder_opt, state.critic, state.critic_opt, empty, z0),
            jax.random.split(k_critic, td3.policy_freq),
        )
        (a_loss, bc), g_actor = jax.value_and_grad(actor_objective, has_aux=True)(
            state.actor, jax.lax.stop_gradient(critic), batch, z, td3, max_action
        )
        updates, actor_opt = actor_tx.update(g_actor, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, updates)
        new = FocalState(
            encoder,
            actor,
            critic,
            _soft_update(state.actor_target, actor, td3.tau),
            _soft_update(state.critic_target, critic, td3.tau),
            encoder_opt,
            actor_opt,
            critic_opt,
            state.step + td3.policy_freq,
            key,
        )
        return new, {**jax.tree.map(jnp.mean, c_metrics), "actor_loss": a_loss, "bc_mse": bc}

    def train(state: FocalState, data: TaskArrays):
        state, metrics = jax.lax.scan(
            lambda s, _: cycle(s, data), state, None, length=steps_per_call // td3.policy_freq
        )
        return state, jax.tree.map(jnp.mean, metrics)

    return pb._compiled(train)


def make_encode_fn(cfg: FocalConfig):
    """``encode(state, data, key) -> (n, latent_dim)``: per task ``z = mean E_phi(x)`` over
    ``adapt_context`` transitions drawn uniformly (with replacement) from its real rows, or over
    all its real rows (a masked mean, one task at a time) when ``adapt_context == -1``."""

    def encode(state: FocalState, data: TaskArrays, key):
        if cfg.adapt_context > 0:
            ctx = pb.sample_batch(data._replace(dgod=None), key, cfg.adapt_context)
            q = encoder_forward(state.encoder, ctx.obs, ctx.action, ctx.reward, ctx.next_obs)
            return jnp.mean(q, axis=1)
        M = data.reward.shape[1]

        def task(args):
            obs, action, reward, next_obs, size = args
            q = encoder_forward(state.encoder, obs, action, reward, next_obs)
            mask = (jnp.arange(M) < size).astype(q.dtype)[:, None]
            return jnp.sum(q * mask, axis=0) / jnp.maximum(size, 1).astype(q.dtype)

        return jax.lax.map(task, (data.obs, data.action, data.reward, data.next_obs, data.size))

    return pb._compiled(encode)


def make_policy(state: FocalState, z, stats: ObsStats, max_action: float):
    """``policy(obs, index)``: ``pi(s_norm, z[index])`` with ``s_norm = (s - mean[index]) / std[index]``
    for ``E`` envs at once (one jitted call); ``obs`` raw ``(E, obs_dim)``, ``index`` ``(E,)``."""
    actor, z = state.actor, jnp.asarray(z, jnp.float32)

    @jax.jit
    def act(obs, index):
        norm = (obs - stats.mean[index]) / stats.std[index]
        return actor_forward(actor, norm, z[index], max_action)

    return lambda obs, index: np.asarray(act(jnp.asarray(obs, jnp.float32), jnp.asarray(index)))
