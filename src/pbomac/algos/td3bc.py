"""The TD3+BC core shared by PBOMAC, FOCAL and the multi-task baselines (docs/theory.md §2, §5).

- data: the tasks' transitions on device (:class:`TaskArrays`), their observation normaliser
  (:class:`ObsStats`) and minibatches (:func:`sample_batch`);
- networks: the deterministic actor ``pi(s) = a_max tanh(f(s))`` and twin critics ``Q_j(s, a)``, ReLU
  MLPs on ``nets.gaussian.mean_forward``;
- the TD3+BC losses, as pure functions of network outputs, and the objectives of one deterministic
  actor-critic shared by the tasks;
- Adam with the staircase schedule (:func:`optimizers`), and one TD3 cycle (:func:`make_cycle`):
  ``policy_freq`` critic steps under ``lax.scan``, one actor step, the soft target updates.

:class:`TD3State` is the train state of every learner. What an algorithm trains is opaque to the
cycle: PBOMAC puts a named pair of posteriors and prior in the actor and critic slots
(``pbomac.Hierarchy``), FOCAL its encoder next to the critic (``focal.CriticEncoder``), the latent
learner its networks, posteriors and prior (``latent.LatentPart``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pbomac.algos.checks import check_int, check_number, check_widths
from pbomac.dgod import WindowMembers, sample_task_indices
from pbomac.nets.gaussian import Gaussian, init_gaussian_mlp, mean_forward
from pbomac.sharding import on_one_device

if TYPE_CHECKING:
    from pbomac.data.dataset import MultiTaskDataset


@dataclass(frozen=True)
class TD3BCConfig:
    """TD3+BC (Fujimoto & Gu, 2021), the actor-critic every algorithm trains (docs/theory.md §2).

    For a minibatch of ``batch_size`` transitions ``(s, a, r, s', d)`` per task:

        critic:  sum_j mean((Q_j(s, a) - y)^2),  y = r + gamma (1 - d) min_j Q_j,targ(s', a'),
                 a' = clip(pi_targ(s') + clip(eps, -c, c), -a_max, a_max),  eps ~ N(0, (sigma a_max)^2),
                 c = noise_clip a_max,  sigma = policy_noise
        actor:   -(alpha / mean|Q_1(s, pi(s))|) mean Q_1(s, pi(s)) + mean (pi(s) - a)^2,
                 once every ``policy_freq`` critic steps, then
        targets: theta_targ <- (1 - tau) theta_targ + tau theta.

    Adam at ``lr``, times 0.1 every ``decay_step`` meta-steps; ReLU MLPs of widths ``hidden``.
    Defaults follow the authors' code except where noted."""

    hidden: tuple[int, ...] = (64, 64)  # CPU default; the paper's size is (300, 300, 300) (preset)
    batch_size: int = 256  # transitions per task per meta-step
    lr: float = 3e-4  # Adam learning rate (actor and critic)
    decay_step: int = 20_000  # lr x0.1 every decay_step meta-steps
    gamma: float = 0.99  # discount
    tau: float = 0.005  # soft target update rate
    policy_noise: float = 0.1  # target policy smoothing std, x max_action
    noise_clip: float = 0.5  # target noise clip, x max_action
    policy_freq: int = 2  # actor and target updates every policy_freq critic steps
    alpha: float = 0.1  # TD3+BC alpha (the authors' 0.1; TD3+BC's paper uses 2.5)

    def __post_init__(self):
        check_widths("hidden", self.hidden)
        for name, why in (
            ("batch_size", "transitions per task per meta-step"),
            ("decay_step", "meta-steps between lr decays"),
            ("policy_freq", "critic steps per actor step"),
        ):
            check_int(name, getattr(self, name), 1, why)
        check_number("lr", self.lr, 0, why="the Adam step size", low_open=True)
        check_number("gamma", self.gamma, 0, 1, "the discount; 1 lets the TD target grow without bound", high_open=True)
        check_number("tau", self.tau, 0, 1, "the soft target update rate; 0 freezes the targets", low_open=True)
        check_number("policy_noise", self.policy_noise, 0, why="a noise std, a share of max_action")
        check_number("noise_clip", self.noise_clip, 0, why="a clip on the noise, a share of max_action")
        check_number("alpha", self.alpha, 0, why="the TD3+BC weight of the Q term")


# --------------------------------------------------------------------------------------------
# data on device


class TaskArrays(NamedTuple):
    """A multi-task dataset on device, padded to a common length ``M``: leading axes ``(n, M)``."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    size: jax.Array  # (n,) number of real rows per task
    dgod: WindowMembers | None = None  # the DGOD sub-datasets per task (sampler "dgod")


class ObsStats(NamedTuple):
    """Per-task observation normalisation ``(s - mean) / std``, shapes ``(n, obs_dim)``."""

    mean: jax.Array
    std: jax.Array


def obs_stats(dataset: MultiTaskDataset, tasks, eps: float = 1e-3) -> ObsStats:
    """Mean and ``std + eps`` of each task's observations (real rows only)."""
    mean = np.stack([dataset.tasks[k].obs.mean(0) for k in tasks])
    std = np.stack([dataset.tasks[k].obs.std(0) + eps for k in tasks])
    return ObsStats(jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32))


def pooled_obs_stats(dataset: MultiTaskDataset, pool, eps: float = 1e-3) -> ObsStats:
    """Mean and ``std + eps`` of the observations of tasks ``pool`` taken together (one row: one
    normaliser, so that a state reads the same to every task; :func:`repeat_stats` for ``n`` tasks)."""
    obs = np.concatenate([dataset.tasks[k].obs for k in pool])
    return ObsStats(jnp.asarray(obs.mean(0)[None], jnp.float32), jnp.asarray(obs.std(0)[None] + eps, jnp.float32))


def repeat_stats(stats: ObsStats, n: int) -> ObsStats:
    """One row of statistics ``(1, d)`` as the statistics of each of ``n`` tasks."""
    return ObsStats(jnp.repeat(stats.mean, n, 0), jnp.repeat(stats.std, n, 0))


def task_arrays(
    dataset: MultiTaskDataset, tasks, stats: ObsStats, terminal_at_timeout: bool, dgod: WindowMembers | None = None
) -> TaskArrays:
    """Stack tasks ``tasks`` (normalised by ``stats``) into padded device arrays, with ``dgod`` (the
    DGOD sub-datasets of these tasks, :func:`pbomac.dgod.window_members`) for the sampler."""
    sizes = [len(dataset.tasks[k]) for k in tasks]
    M = max(sizes)

    def pad(x):
        return np.concatenate([x, np.zeros((M - len(x),) + x.shape[1:], x.dtype)])

    fields: dict[str, list[Any]] = {"obs": [], "action": [], "reward": [], "next_obs": [], "done": []}
    for i, k in enumerate(tasks):
        t = dataset.tasks[k]
        mean, std = np.asarray(stats.mean[i]), np.asarray(stats.std[i])
        fields["obs"].append(pad((t.obs - mean) / std))
        fields["next_obs"].append(pad((t.next_obs - mean) / std))
        fields["action"].append(pad(t.action))
        fields["reward"].append(pad(t.reward))
        fields["done"].append(pad(t.done(terminal_at_timeout).astype(np.float32)))
    return TaskArrays(
        **{k: jnp.asarray(np.stack(v), jnp.float32) for k, v in fields.items()},
        size=jnp.asarray(sizes, jnp.int32),
        dgod=dgod,
    )


def sample_batch(data: TaskArrays, key, batch_size: int) -> TaskArrays:
    """``batch_size`` rows per task: leading axes ``(n, B)``. Uniformly from each task's real rows,
    or, with DGOD sub-datasets, from one sub-dataset ``S_j`` per task drawn with probability
    ``w_j |C_j| / K`` (so a batch holds no two dependent transitions; §3.5)."""
    n = data.size.shape[0]
    if data.dgod is not None:
        _, idx = sample_task_indices(key, data.dgod, batch_size)
    else:
        u = jax.random.uniform(key, (n, batch_size))
        idx = jnp.minimum((u * data.size[:, None]).astype(jnp.int32), data.size[:, None] - 1)

    def take(x):
        return jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)

    return data._replace(
        obs=take(data.obs),
        action=take(data.action),
        reward=take(data.reward),
        next_obs=take(data.next_obs),
        done=take(data.done),
        dgod=None,
    )


def stack_tasks(tree, n: int):
    """``n`` copies of ``tree`` along a new leading task axis."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), tree)


# --------------------------------------------------------------------------------------------
# networks


def init_networks(
    key_actor, key_critic, obs_dim: int, act_dim: int, hidden, log_var_init=(-10.0, 0.1)
) -> tuple[Gaussian, Gaussian]:
    """Gaussians over an actor ``obs_dim -> hidden -> act_dim`` and twin critics
    ``obs_dim + act_dim -> hidden -> 1`` (twin axis first), as ``nets.gaussian.init_gaussian_mlp``
    draws them (§1); deterministic networks are their ``.mean``."""
    actor = init_gaussian_mlp(key_actor, [obs_dim, *hidden, act_dim], *log_var_init)
    critic = jax.vmap(lambda k: init_gaussian_mlp(k, [obs_dim + act_dim, *hidden, 1], *log_var_init))(
        jax.random.split(key_critic, 2)
    )
    return actor, critic


def actor(params: list, obs, max_action: float):
    """``pi(s) = a_max tanh(f(s))``, ``f`` the mean network ``params``."""
    return max_action * mean_forward(params, obs, out_act=jnp.tanh)


def twin_q(critic: list, obs, action):
    """``Q_j(s, a)`` of both mean critics (twin axis first), shape ``(2, ...)``."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.vmap(lambda m: mean_forward(m, x)[..., 0])(critic)


def q1(critic: list, obs, action):
    """``Q_1(s, a)`` of the first mean critic alone (the actor's objective): the second twin's
    matmuls are not computed, where ``twin_q(...)[0]`` would compute both and drop one."""
    return mean_forward(jax.tree.map(lambda w: w[0], critic), jnp.concatenate([obs, action], axis=-1))[..., 0]


@partial(jax.jit, static_argnums=5)
def act_per_task(actors: list, mean, std, obs, index, max_action: float):
    """Actions of ``E`` envs: env ``e`` acts with task ``index[e]``'s actor (``actors`` stacked over
    tasks) on its observation normalised by that task's statistics. Compiled once per shape: the
    weights are arguments, not constants."""
    params = jax.tree.map(lambda x: x[index], actors)
    norm = (obs - mean[index]) / std[index]
    return jax.vmap(lambda p, o: actor(p, o, max_action))(params, norm)


def make_policy(actors: list, stats: ObsStats, max_action: float):
    """``policy(obs, index)`` of :func:`act_per_task` for these ``actors`` and ``stats`` (NumPy in and out),
    on one device."""
    actors = on_one_device(actors)
    return lambda obs, index: np.asarray(
        act_per_task(actors, stats.mean, stats.std, jnp.asarray(obs, jnp.float32), jnp.asarray(index), max_action)
    )


# --------------------------------------------------------------------------------------------
# losses (§2)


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


def critic_objective(
    critic: list, *, actor_target: list, critic_target: list, batch: TaskArrays, key, cfg: TD3BCConfig, max_action
):
    """Mean over tasks of ``critic_loss`` for one deterministic actor-critic shared by the tasks of
    ``batch`` (leading axes ``(n, B)``), ``a'`` the smoothed target action; aux: ``mean Q1(s, a)``."""
    noise = cfg.policy_noise * max_action * jax.random.normal(key, batch.action.shape)
    next_a = target_action(
        actor(actor_target, batch.next_obs, max_action), noise, max_action, cfg.noise_clip * max_action
    )
    nq = twin_q(critic_target, batch.next_obs, next_a)  # (2, n, B)
    y = td_target(batch.reward, batch.done, nq[0], nq[1], cfg.gamma)
    q = twin_q(critic, batch.obs, batch.action)
    return jnp.mean(jax.vmap(critic_loss)(q[0], q[1], y)), jnp.mean(q[0])


def actor_objective(actor_params: list, *, critic: list, batch: TaskArrays, cfg: TD3BCConfig, max_action):
    """Mean over tasks of ``actor_loss`` with ``Q_1(s, pi(s))``; aux: ``mean (pi(s) - a)^2``."""
    pi = actor(actor_params, batch.obs, max_action)
    q = q1(critic, batch.obs, pi)
    losses = jax.vmap(lambda p, a, qq: actor_loss(p, a, qq, cfg.alpha))(pi, batch.action, q)
    return jnp.mean(losses), jnp.mean(jnp.square(pi - batch.action))


# --------------------------------------------------------------------------------------------
# optimisers and the TD3 cycle (§5)


def adam(lr: float, decay_step: int):
    """Adam with ``lr_t = lr 0.1^floor(t / decay_step)``, ``t`` its own update count."""
    return optax.adam(optax.exponential_decay(lr, transition_steps=decay_step, decay_rate=0.1, staircase=True))


def optimizers(cfg: TD3BCConfig):
    """``(actor_tx, critic_tx)``: the critic's lr decays every ``decay_step`` critic steps; the actor,
    updated once per ``policy_freq`` critic steps, every ``decay_step // policy_freq`` of its own
    updates, so both decay at the same meta-step."""
    return adam(cfg.lr, max(1, cfg.decay_step // cfg.policy_freq)), adam(cfg.lr, cfg.decay_step)


def gradient_step(tx, objective: Callable, params, opt_state, **inputs):
    """One step of ``tx`` on ``objective(params, **inputs) -> (value, aux)`` (the gradient in ``params``
    alone): ``(params, opt_state, (value, aux))``."""
    out, grads = jax.value_and_grad(objective, has_aux=True)(params, **inputs)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, out


def soft_update(target, online, tau: float):
    """``theta_targ <- (1 - tau) theta_targ + tau theta``. ``optax.incremental_update`` is called with
    the target as its "new" tensors and step ``1 - tau``, so it computes exactly this expression:
    ``incremental_update(online, target, tau)`` computes ``tau theta + (1 - tau) theta_targ``, which
    XLA rounds differently (about 1 ulp), and results would stop being bit-identical to earlier runs."""
    return optax.incremental_update(target, online, 1.0 - tau)


class TD3State(NamedTuple):
    """The train state of every learner. ``actor`` and ``critic`` are what the two optimisers update
    (mean MLPs, or an algorithm's own named pytrees); the targets are mean networks (with a leading
    task axis where each task has its own); ``step`` counts critic steps."""

    actor: Any
    critic: Any
    actor_target: list
    critic_target: list
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array
    key: jax.Array


def critic_step(tx, state: TD3State, critic, opt_state, batch: TaskArrays, key, cfg: TD3BCConfig, max_action):
    """One step of ``tx`` on :func:`critic_objective` against ``state``'s targets."""
    critic, opt_state, (loss, q_mean) = gradient_step(
        tx,
        critic_objective,
        critic,
        opt_state,
        actor_target=state.actor_target,
        critic_target=state.critic_target,
        batch=batch,
        key=key,
        cfg=cfg,
        max_action=max_action,
    )
    return critic, opt_state, {"critic_loss": loss, "q_mean": q_mean}


def actor_step(tx, state: TD3State, critic, batch: TaskArrays, cfg: TD3BCConfig, max_action):
    """One step of ``tx`` on :func:`actor_objective` against the (fixed) ``critic``."""
    actor_params, opt_state, (loss, bc) = gradient_step(
        tx,
        actor_objective,
        state.actor,
        state.actor_opt,
        critic=jax.lax.stop_gradient(critic),
        batch=batch,
        cfg=cfg,
        max_action=max_action,
    )
    return actor_params, opt_state, {"actor_loss": loss, "bc_mse": bc}


def make_cycle(
    critic_update: Callable,
    actor_update: Callable,
    cfg: TD3BCConfig,
    tracked: Callable = lambda actor, critic: (actor, critic),
    actor_key: bool = False,
    critic_metrics: Callable = jnp.mean,
):
    """``cycle(state, data) -> (state, metrics)``, one TD3 cycle on a :class:`TD3State`:

    1. ``policy_freq`` critic steps under ``lax.scan``, each
       ``critic_update(state, critic, critic_opt, data, key) -> (critic, critic_opt, actor_input, metrics)``;
    2. one actor step on the last critic step's ``actor_input``,
       ``actor_update(state, critic, actor_input, key) -> (actor, actor_opt, metrics)`` (``key`` is
       ``None`` unless ``actor_key``: the state's key is then split in three rather than two);
    3. the soft target updates (:func:`soft_update`) toward the mean networks ``tracked(actor, critic)``.

    Critic metrics are reduced over the cycle's steps by ``critic_metrics``."""

    def cycle(state: TD3State, data):
        if actor_key:
            key, k_critic, k_actor = jax.random.split(state.key, 3)
        else:
            (key, k_critic), k_actor = jax.random.split(state.key), None

        def step(carry, k):
            critic, critic_opt, actor_input, metrics = critic_update(state, *carry, data, k)
            return (critic, critic_opt), (actor_input, metrics)

        (critic, critic_opt), (inputs, c_metrics) = jax.lax.scan(
            step, (state.critic, state.critic_opt), jax.random.split(k_critic, cfg.policy_freq)
        )
        last = jax.tree.map(lambda x: x[-1], inputs)
        actor_params, actor_opt, a_metrics = actor_update(state, critic, last, k_actor)
        online_actor, online_critic = tracked(actor_params, critic)
        new = state._replace(
            actor=actor_params,
            critic=critic,
            actor_target=soft_update(state.actor_target, online_actor, cfg.tau),
            critic_target=soft_update(state.critic_target, online_critic, cfg.tau),
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            step=state.step + cfg.policy_freq,
            key=key,
        )
        return new, {**jax.tree.map(critic_metrics, c_metrics), **a_metrics}

    return cycle


def run_cycles(cycle: Callable, state, data, cycles: int):
    """``cycles`` calls of ``cycle`` under ``lax.scan``; the metrics stacked over them."""
    return jax.lax.scan(lambda s, _: cycle(s, data), state, None, length=cycles)


def adapt_cycles(steps: int, cfg: TD3BCConfig) -> int:
    """``ceil(steps / policy_freq)``: the cycles of a meta-test adaptation of ``steps`` critic steps (§6)."""
    return -(-steps // cfg.policy_freq)


def make_train_fn(cycle: Callable, cfg: TD3BCConfig, steps_per_call: int):
    """``train(state, data) -> (state, metrics)``: ``steps_per_call`` critic steps (``steps_per_call /
    policy_freq`` cycles) in one compiled call; metrics are means over its cycles."""
    if steps_per_call % cfg.policy_freq:
        raise ValueError(f"steps_per_call={steps_per_call} must be a multiple of policy_freq={cfg.policy_freq}")

    def train(state, data):
        state, metrics = run_cycles(cycle, state, data, steps_per_call // cfg.policy_freq)
        return state, jax.tree.map(jnp.mean, metrics)

    return compiled(train)


def compiled(fn):
    """``jax.jit`` with XLA:CPU's YNNPACK fusions off: on jaxlib 0.10.2 they take the reductions
    over the task axis (the prior's KL gradients) and cost 1.25-1.33x at the paper's size
    (``benchmarks/throughput.py``). The option is experimental: re-check it when upgrading jaxlib."""
    options = {"xla_cpu_experimental_ynn_fusion_type": ""} if jax.default_backend() == "cpu" else None
    return jax.jit(fn, compiler_options=options)
