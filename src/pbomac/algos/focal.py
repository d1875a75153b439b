"""FOCAL: fully-offline meta-RL with distance metric learning (Li, Yang & Luo, ICLR 2021).

A deterministic context encoder ``E_phi`` maps one transition ``x = (s, a, r, s')`` to
``q = tanh(MLP(x))`` in ``R^latent_dim``; a task's latent is the mean over a context of its
transitions, ``z = (1/C) sum_c E_phi(x_c)``. The encoder is trained by the distance metric loss
alone (:func:`distance_metric_loss`, on the embeddings of ``context_size`` transitions from each
task, labelled by task), and ``z`` enters the actor and the critics through ``stop_gradient``:
task inference is decoupled from control, as in the paper.

One actor ``pi(s, z) = max_action tanh(MLP([s, z]))`` and one pair of critics ``Q_j(s, a, z)``
(with target networks) are shared by all tasks. Our choice: they are trained with TD3+BC, the
core's objectives and cycle (:mod:`~pbomac.algos.td3bc`) on observations with ``z`` appended
(:func:`conditioned`), rather than the paper's BRAC, so that the actor-critic and its regulariser
are PBOMAC's and a comparison isolates task inference; the encoder step joins the critic step (the
encoder shares the critic's slot of the :class:`~pbomac.algos.td3bc.TD3State`, :class:`CriticEncoder`). Each
meta-step draws ``batch_size`` transitions per task for the actor-critic and a separate context of
``context_size`` transitions per task (uniformly from its real rows) for the encoder and ``z``;
losses are means over tasks. At meta-test :func:`make_encode_fn` infers each new task's ``z``
from ``adapt_context`` of its offline transitions; no network is fine-tuned.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pbomac.algos import td3bc
from pbomac.algos.checks import check_int, check_number, check_widths, is_int
from pbomac.algos.td3bc import ObsStats, TaskArrays, TD3BCConfig, TD3State
from pbomac.checkpoint import older_layout
from pbomac.errors import ConfigError
from pbomac.nets.gaussian import init_gaussian_mlp, mean_forward
from pbomac.sharding import on_one_device


@dataclass(frozen=True)
class FocalConfig:
    """FOCAL-only hyperparameters; the shared TD3+BC ones come from :class:`~pbomac.algos.td3bc.TD3BCConfig`."""

    latent_dim: int = 20  # dimension of the task latent z
    encoder_hidden: tuple[int, ...] = (200, 200, 200)  # context encoder hidden widths
    context_size: int = 64  # transitions per task per meta-step for the metric loss and z
    metric_beta: float = 1.0  # weight beta of the inverse-distance term between tasks
    metric_power: float = 2.0  # power n in beta / (||q_i - q_j||^n + eps)
    metric_eps: float = 0.1  # eps in beta / (||q_i - q_j||^n + eps)
    encoder_lr: float = 3e-4  # Adam learning rate of the encoder (x0.1 every decay_step)
    adapt_context: int = 1000  # meta-test transitions encoded per task; -1 = all real rows

    def __post_init__(self):
        check_int("latent_dim", self.latent_dim, 1, "the dimension of z")
        check_widths("encoder_hidden", self.encoder_hidden)
        check_int("context_size", self.context_size, 1, "transitions per task per meta-step")
        check_number("metric_beta", self.metric_beta, 0, why="the weight of the inverse-distance term")
        check_number("metric_power", self.metric_power, 0, why="the power n of the distance", low_open=True)
        check_number("metric_eps", self.metric_eps, 0, why="it keeps beta / (d^n + eps) finite", low_open=True)
        check_number("encoder_lr", self.encoder_lr, 0, why="the encoder's Adam step size", low_open=True)
        if not (is_int(self.adapt_context) and (self.adapt_context >= 1 or self.adapt_context == -1)):
            raise ConfigError(f"adapt_context must be >= 1, or -1 for all real rows, got {self.adapt_context!r}")


class CriticEncoder(NamedTuple):
    """FOCAL's critic slot of its :class:`~pbomac.algos.td3bc.TD3State`, updated together: the twin
    critics (mean-MLP param lists, twin axis first) and the context encoder; the slot's optimiser
    state is the pair of their Adam states, named alike."""

    critic: Any
    encoder: Any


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
    return td3bc.actor(actor, _with_z(obs, z), max_action)


def conditioned(batch: TaskArrays, z) -> TaskArrays:
    """``batch`` (leading axes ``(n, B)``) with each task's ``z`` (``(n, latent_dim)``) appended to
    ``s`` and ``s'``: the TD3+BC core's objectives on it are FOCAL's, ``pi(s, z)`` and ``Q_j(s, a, z)``."""
    zb = z[:, None, :]
    return batch._replace(obs=_with_z(batch.obs, zb), next_obs=_with_z(batch.next_obs, zb))


# --------------------------------------------------------------------------------------------
# state


def init_state(key, cfg: FocalConfig, td3: TD3BCConfig, obs_dim: int, act_dim: int) -> TD3State:
    """Networks from PBOMAC's initialisation (``U(+-1/sqrt(fan_in))``), targets equal to them."""
    k_enc, k_actor, k_critic, k_state = jax.random.split(key, 4)
    encoder = init_gaussian_mlp(k_enc, [2 * obs_dim + act_dim + 1, *cfg.encoder_hidden, cfg.latent_dim]).mean
    actor, critic = (
        net.mean for net in td3bc.init_networks(k_actor, k_critic, obs_dim + cfg.latent_dim, act_dim, td3.hidden)
    )
    actor_tx, critic_tx = td3bc.optimizers(td3)
    return TD3State(
        actor=actor,
        critic=CriticEncoder(critic=critic, encoder=encoder),
        actor_target=actor,
        critic_target=critic,
        actor_opt=actor_tx.init(actor),
        critic_opt=CriticEncoder(critic=critic_tx.init(critic), encoder=_encoder_tx(cfg, td3).init(encoder)),
        step=jnp.zeros((), jnp.int32),
        key=k_state,
    )


def _encoder_tx(cfg: FocalConfig, td3: TD3BCConfig):
    """The encoder's Adam: it updates with the critic, so its lr decays every ``decay_step`` steps."""
    return td3bc.adam(cfg.encoder_lr, td3.decay_step)


# --------------------------------------------------------------------------------------------
# objective and compiled loops


def encoder_objective(encoder: list, *, context: TaskArrays, cfg: FocalConfig):
    """``L_dml`` over the ``n * context_size`` embeddings of a context (leading axes ``(n, C)``);
    aux: the embeddings ``(n, C, latent_dim)``."""
    q = encoder_forward(encoder, context.obs, context.action, context.reward, context.next_obs)
    n, C, d = q.shape
    labels = jnp.repeat(jnp.arange(n), C)
    loss = distance_metric_loss(q.reshape(n * C, d), labels, cfg.metric_beta, cfg.metric_power, cfg.metric_eps)
    return loss, q


def make_train_fn(cfg: FocalConfig, td3: TD3BCConfig, n: int, max_action: float, steps_per_call: int):
    """``train(state, data) -> (state, metrics)``: ``steps_per_call`` meta-steps (critic steps) in
    one compiled call. A meta-step updates the encoder on ``L_dml`` of a fresh context and the
    critics given ``z = stop_gradient(mean_c E_phi(x_c))`` of that context; every ``policy_freq``
    meta-steps the actor (on the last batch and ``z``) and the targets follow. Metrics are means."""
    enc_tx = _encoder_tx(cfg, td3)
    actor_tx, critic_tx = td3bc.optimizers(td3)

    def critic_update(state: TD3State, nets: CriticEncoder, opts: CriticEncoder, data: TaskArrays, key):
        k_ctx, k_batch, k_noise = jax.random.split(key, 3)
        context = td3bc.sample_batch(data._replace(dgod=None), k_ctx, cfg.context_size)
        encoder, encoder_opt, (m_loss, q) = td3bc.gradient_step(
            enc_tx, encoder_objective, nets.encoder, opts.encoder, context=context, cfg=cfg
        )
        z = jax.lax.stop_gradient(jnp.mean(q, axis=1))  # (n, latent_dim), from the encoder before its step
        batch = conditioned(td3bc.sample_batch(data, k_batch, td3.batch_size), z)
        critic, critic_opt, metrics = td3bc.critic_step(
            critic_tx, state, nets.critic, opts.critic, batch, k_noise, td3, max_action
        )
        intra, inter = embedding_distances(q.reshape(-1, q.shape[-1]), jnp.repeat(jnp.arange(n), q.shape[1]))
        metrics = {**metrics, "metric_loss": m_loss, "z_intra": intra, "z_inter": inter}
        return (
            CriticEncoder(critic=critic, encoder=encoder),
            CriticEncoder(critic=critic_opt, encoder=encoder_opt),
            batch,
            metrics,
        )

    def actor_update(state: TD3State, nets: CriticEncoder, batch: TaskArrays, _):
        return td3bc.actor_step(actor_tx, state, nets.critic, batch, td3, max_action)

    cycle = td3bc.make_cycle(critic_update, actor_update, td3, tracked=lambda actor, nets: (actor, nets.critic))
    return td3bc.make_train_fn(cycle, td3, steps_per_call)


def make_encode_fn(cfg: FocalConfig):
    """``encode(state, data, key) -> (n, latent_dim)``: per task ``z = mean E_phi(x)`` over
    ``adapt_context`` transitions drawn uniformly (with replacement) from its real rows, or over
    all its real rows (a masked mean, one task at a time) when ``adapt_context == -1``."""

    def encode(state: TD3State, data: TaskArrays, key):
        if cfg.adapt_context > 0:
            ctx = td3bc.sample_batch(data._replace(dgod=None), key, cfg.adapt_context)
            q = encoder_forward(state.critic.encoder, ctx.obs, ctx.action, ctx.reward, ctx.next_obs)
            return jnp.mean(q, axis=1)
        M = data.reward.shape[1]

        def task(args):
            obs, action, reward, next_obs, size = args
            q = encoder_forward(state.critic.encoder, obs, action, reward, next_obs)
            mask = (jnp.arange(M) < size).astype(q.dtype)[:, None]
            return jnp.sum(q * mask, axis=0) / jnp.maximum(size, 1).astype(q.dtype)

        return jax.lax.map(task, (data.obs, data.action, data.reward, data.next_obs, data.size))

    return td3bc.compiled(encode)


def make_policy(state: TD3State, z, stats: ObsStats, max_action: float):
    """``policy(obs, index)``: ``pi(s_norm, z[index])`` with ``s_norm = (s - mean[index]) / std[index]``
    for ``E`` envs at once (one jitted call); ``obs`` raw ``(E, obs_dim)``, ``index`` ``(E,)``."""
    z, actor = on_one_device((jnp.asarray(z, jnp.float32), state.actor))
    return lambda obs, index: np.asarray(
        _act(actor, z, stats.mean, stats.std, jnp.asarray(obs, jnp.float32), jnp.asarray(index), max_action)
    )


@partial(jax.jit, static_argnums=6)
def _act(actor, z, mean, std, obs, index, max_action: float):
    """:func:`make_policy`'s actions, compiled once per shape (the weights are arguments)."""
    return actor_forward(actor, (obs - mean[index]) / std[index], z[index], max_action)


class _StateV2(NamedTuple):
    """The fields of FOCAL's train state in checkpoints before version 3, in their order."""

    encoder: Any
    actor: Any
    critic: Any
    actor_target: Any
    critic_target: Any
    encoder_opt: Any
    actor_opt: Any
    critic_opt: Any
    step: Any
    key: Any


@older_layout
def checkpoint_v2_layout(state) -> _StateV2 | None:
    """``state`` laid out as checkpoints before version 3 stored FOCAL's (its own state type, the
    encoder and its optimiser state fields of their own), or ``None`` if it is not FOCAL's: the
    renames of :func:`pbomac.checkpoint.load_checkpoint`."""
    if not (isinstance(state, TD3State) and isinstance(state.critic, CriticEncoder)):
        return None
    return _StateV2(
        encoder=state.critic.encoder,
        actor=state.actor,
        critic=state.critic.critic,
        actor_target=state.actor_target,
        critic_target=state.critic_target,
        encoder_opt=state.critic_opt.encoder,
        actor_opt=state.actor_opt,
        critic_opt=state.critic_opt.critic,
        step=state.step,
        key=state.key,
    )
