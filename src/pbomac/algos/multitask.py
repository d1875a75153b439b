"""Multi-task TD3+BC: one deterministic actor-critic for all training tasks (a no-bound baseline).

The networks, losses and optimisers are FOCAL's (:mod:`pbomac.algos.focal`) with an empty latent
(``z`` has zero width), i.e. TD3+BC (``td3bc``) on minibatches of ``batch_size`` transitions from
every task, losses averaged over tasks:

    critic:  (1/n) sum_i sum_j mean((Q_j(s,a) - y)^2),   y = r + gamma (1 - d) min_j Q_j,targ(s', a')
    actor:   (1/n) sum_i [ -lambda mean Q_1(s, pi(s)) + mean (pi(s) - a)^2 ]   every policy_freq steps

``mt-td3bc`` meta-tests the trained policy as it is; ``pretrain-finetune`` copies it for each test
task and takes ``snap_iter_nums`` steps of the same updates on that task's data alone
(:func:`make_finetune_fn`), the budget PBOMAC's adaptation gets.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from pbomac.algos import focal
from pbomac.algos import pbomac as pb
from pbomac.algos.pbomac import PBOMACConfig, TaskArrays
from pbomac.nets.gaussian import init_gaussian_mlp


class MultitaskState(NamedTuple):
    """One actor, twin critics (twin axis first), their targets and optimisers; ``step`` counts
    critic steps."""

    actor: list
    critic: list
    actor_target: list
    critic_target: list
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array
    key: jax.Array


def _optimizers(td3: PBOMACConfig):
    return (focal._adam(td3.lr, max(1, td3.decay_step // td3.policy_freq)), focal._adam(td3.lr, td3.decay_step))


def init_state(key, td3: PBOMACConfig, obs_dim: int, act_dim: int) -> MultitaskState:
    k_actor, k_critic, k_state = jax.random.split(key, 3)
    actor = init_gaussian_mlp(k_actor, [obs_dim, *td3.hidden, act_dim]).mean
    critic = jax.vmap(lambda k: init_gaussian_mlp(k, [obs_dim + act_dim, *td3.hidden, 1]).mean)(
        jax.random.split(k_critic, 2)
    )
    actor_tx, critic_tx = _optimizers(td3)
    return MultitaskState(
        actor, critic, actor, critic, actor_tx.init(actor), critic_tx.init(critic), jnp.zeros((), jnp.int32), k_state
    )


def make_cycle(td3: PBOMACConfig, max_action: float):
    """``cycle(state, data) -> (state, metrics)``: ``policy_freq`` critic steps, one actor step
    and the soft target update, on the tasks of ``data`` (leading axis ``n``)."""
    actor_tx, critic_tx = _optimizers(td3)

    def critic_step(carry, key, state: MultitaskState, data: TaskArrays, z):
        critic, critic_opt, _ = carry
        k_batch, k_noise = jax.random.split(key)
        batch = pb.sample_batch(data, k_batch, td3.batch_size)
        (loss, q_mean), grads = jax.value_and_grad(focal.critic_objective, has_aux=True)(
            critic, state.actor_target, state.critic_target, batch, z, k_noise, td3, max_action
        )
        updates, critic_opt = critic_tx.update(grads, critic_opt, critic)
        return (optax.apply_updates(critic, updates), critic_opt, batch), {"critic_loss": loss, "q_mean": q_mean}

    def cycle(state: MultitaskState, data: TaskArrays):
        z = jnp.zeros((data.size.shape[0], 0))
        key, k_critic = jax.random.split(state.key)
        empty = pb.sample_batch(data, k_critic, td3.batch_size)
        (critic, critic_opt, batch), c_metrics = jax.lax.scan(
            lambda c, k: critic_step(c, k, state, data, z),
            (state.critic, state.critic_opt, empty),
            jax.random.split(k_critic, td3.policy_freq),
        )
        (a_loss, bc), grads = jax.value_and_grad(focal.actor_objective, has_aux=True)(
            state.actor, jax.lax.stop_gradient(critic), batch, z, td3, max_action
        )
        updates, actor_opt = actor_tx.update(grads, state.actor_opt, state.actor)
        actor = optax.apply_updates(state.actor, updates)
        new = MultitaskState(
            actor,
            critic,
            focal._soft_update(state.actor_target, actor, td3.tau),
            focal._soft_update(state.critic_target, critic, td3.tau),
            actor_opt,
            critic_opt,
            state.step + td3.policy_freq,
            key,
        )
        return new, {**jax.tree.map(jnp.mean, c_metrics), "actor_loss": a_loss, "bc_mse": bc}

    return cycle


def make_train_fn(td3: PBOMACConfig, max_action: float, steps_per_call: int):
    """``train(state, data) -> (state, metrics)``: ``steps_per_call`` critic steps in one call."""
    if steps_per_call % td3.policy_freq:
        raise ValueError(f"steps_per_call={steps_per_call} must be a multiple of policy_freq={td3.policy_freq}")
    cycle = make_cycle(td3, max_action)

    def train(state: MultitaskState, data: TaskArrays):
        state, metrics = jax.lax.scan(
            lambda s, _: cycle(s, data), state, None, length=steps_per_call // td3.policy_freq
        )
        return state, jax.tree.map(jnp.mean, metrics)

    return pb._compiled(train)


def make_finetune_fn(td3: PBOMACConfig, max_action: float):
    """``finetune(state, data, key) -> states``: for each of the ``n`` tasks of ``data`` an
    independent copy of ``state`` (fresh optimisers) takes ``snap_iter_nums`` critic steps (and the
    interleaved actor steps) on that task's data alone; leaves get a leading task axis."""
    cycle = make_cycle(td3, max_action)
    cycles = -(-td3.snap_iter_nums // td3.policy_freq)
    actor_tx, critic_tx = _optimizers(td3)

    def one(state: MultitaskState, task_data: TaskArrays, key):
        fresh = state._replace(
            actor_opt=actor_tx.init(state.actor),
            critic_opt=critic_tx.init(state.critic),
            step=jnp.zeros((), jnp.int32),
            key=key,
        )
        single = jax.tree.map(lambda x: x[None], task_data)
        return jax.lax.scan(lambda s, _: cycle(s, single), fresh, None, length=cycles)[0]

    def finetune(state: MultitaskState, data: TaskArrays, key):
        n = data.size.shape[0]
        return jax.vmap(one, in_axes=(None, 0, 0))(state, data._replace(dgod=None), jax.random.split(key, n))

    return pb._compiled(finetune)


def make_policy(actors: list, stats: pb.ObsStats, max_action: float):
    """``policy(obs, index)`` with task ``index``'s actor (``actors`` stacked over tasks)."""
    return pb.make_mean_policy(actors, stats, max_action)
