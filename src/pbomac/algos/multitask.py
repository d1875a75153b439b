"""Multi-task TD3+BC: one deterministic actor-critic for all training tasks (a no-bound baseline).

The TD3+BC core (:mod:`pbomac.algos.td3bc`, docs/theory.md §2) as it is: minibatches of
``batch_size`` transitions from every task, losses averaged over tasks,

    critic:  (1/n) sum_i sum_j mean((Q_j(s,a) - y)^2),   y = r + gamma (1 - d) min_j Q_j,targ(s', a')
    actor:   (1/n) sum_i [ -lambda mean Q_1(s, pi(s)) + mean (pi(s) - a)^2 ]   every policy_freq steps

``mt-td3bc`` meta-tests the trained policy as it is; ``pretrain-finetune`` copies it for each test
task and takes ``adapt_steps`` steps of the same updates on that task's data alone
(:func:`make_finetune_fn`), the budget PBOMAC's adaptation gets.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pbomac.algos import td3bc
from pbomac.algos.td3bc import TaskArrays, TD3BCConfig, TD3State

MultitaskState = TD3State  # one actor, twin critics (twin axis first), their targets and optimisers


def init_state(key, td3: TD3BCConfig, obs_dim: int, act_dim: int) -> TD3State:
    k_actor, k_critic, k_state = jax.random.split(key, 3)
    actor, critic = (net.mean for net in td3bc.init_networks(k_actor, k_critic, obs_dim, act_dim, td3.hidden))
    actor_tx, critic_tx = td3bc.optimizers(td3)
    return TD3State(
        actor=actor,
        critic=critic,
        actor_target=actor,
        critic_target=critic,
        actor_opt=actor_tx.init(actor),
        critic_opt=critic_tx.init(critic),
        step=jnp.zeros((), jnp.int32),
        key=k_state,
    )


def make_cycle(td3: TD3BCConfig, max_action: float):
    """``cycle(state, data) -> (state, metrics)``: one TD3 cycle on the tasks of ``data``."""
    actor_tx, critic_tx = td3bc.optimizers(td3)

    def critic_update(state: TD3State, critic, critic_opt, data: TaskArrays, key):
        k_batch, k_noise = jax.random.split(key)
        batch = td3bc.sample_batch(data, k_batch, td3.batch_size)
        critic, critic_opt, metrics = td3bc.critic_step(
            critic_tx, state, critic, critic_opt, batch, k_noise, td3, max_action
        )
        return critic, critic_opt, batch, metrics

    def actor_update(state: TD3State, critic, batch: TaskArrays, _):
        return td3bc.actor_step(actor_tx, state, critic, batch, td3, max_action)

    return td3bc.make_cycle(critic_update, actor_update, td3)


def make_train_fn(td3: TD3BCConfig, max_action: float, steps_per_call: int):
    """``train(state, data) -> (state, metrics)``: ``steps_per_call`` critic steps in one call."""
    return td3bc.make_train_fn(make_cycle(td3, max_action), td3, steps_per_call)


def make_finetune_fn(td3: TD3BCConfig, max_action: float, steps: int):
    """``finetune(state, data, key) -> states``: for each of the ``n`` tasks of ``data`` an
    independent copy of ``state`` (fresh optimisers) takes ``steps`` critic steps (and the
    interleaved actor steps) on that task's data alone; leaves get a leading task axis."""
    cycle, cycles = make_cycle(td3, max_action), td3bc.adapt_cycles(steps, td3)
    actor_tx, critic_tx = td3bc.optimizers(td3)

    def one(state: TD3State, task_data: TaskArrays, key):
        fresh = state._replace(
            actor_opt=actor_tx.init(state.actor),
            critic_opt=critic_tx.init(state.critic),
            step=jnp.zeros((), jnp.int32),
            key=key,
        )
        single = jax.tree.map(lambda x: x[None], task_data)
        return td3bc.run_cycles(cycle, fresh, single, cycles)[0]

    def finetune(state: TD3State, data: TaskArrays, key):
        n = data.size.shape[0]
        return jax.vmap(one, in_axes=(None, 0, 0))(state, data._replace(dgod=None), jax.random.split(key, n))

    return td3bc.compiled(finetune)
