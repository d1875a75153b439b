"""PBOMAC: PAC-Bayesian offline meta-RL over TD3+BC agents (docs/theory.md §1, §2, §5, §6).

The actor and the twin critics each carry a prior ``P`` (a :class:`Gaussian` over weights, the
mean ``theta_P_bar`` of the hyper-posterior) and per-task posteriors ``Q_i``, stored as one
stacked :class:`Gaussian` with a leading task axis. One meta-step takes a gradient step on

    J = (1/n) sum_i lhat_i(Q_i) + X*(S) sum_i E_{P~HQ} KL(Q_i||P) / (n m)
        + beta_t (X*(S)/(n m) + X*(D)/n) (KL(HQ||HP) + ln(2/delta))

jointly in the posteriors and the prior, for the critic at every step and for the actor every
``policy_freq`` steps (followed by the soft target update): the TD3 cycle of the TD3+BC core
(:mod:`~pbomac.algos.td3bc`) on a :class:`~pbomac.algos.td3bc.TD3State` whose actor and critic
slots are :class:`Hierarchy` pairs ``(post, prior)``.
:func:`make_train_fn` compiles many meta-steps into one call with ``lax.scan``; :func:`make_adapt_fn`
is meta-testing's inner loop (Algorithm 2): posteriors of new tasks start at the prior and take
``adapt_steps`` steps on ``lhat(Q_new) + X*(S) E KL(Q_new||P) / (c m_new)`` with the prior held fixed
(the same ``(post, prior)`` pair optimised, the prior's updates zero: :func:`optimizers`).

Our choices (the paper leaves them open): posteriors start equal to the prior
(``posterior_init="prior"``); target networks keep only means and are evaluated as mean networks;
the critic inside the actor loss is the posterior's mean network.

``lambda_ratio = c`` (ours, default 1 = the paper): the sample-level PAC-Bayes inequality holds for
any ``lambda`` fixed in advance, ``(KL + log)/lambda + lambda W (b-a)^2/(8K)``; the paper takes
``lambda = K/W``, we allow ``lambda = c K/W``, which divides the ``X*(S)/(n m)`` weights above
(task complexity, and that part of the meta complexity) by ``c`` in training and in adaptation
and multiplies the sample level's constant ``(b-a)^2/8`` by ``c`` in the certificate.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from pbomac.algos import td3bc
from pbomac.algos.checks import check_number, is_int
from pbomac.algos.td3bc import TaskArrays, TD3BCConfig, stack_tasks
from pbomac.bounds.pac_bayes import expected_kl_posterior_prior, kl_hyper, meta_complexity_coef
from pbomac.checkpoint import older_layout
from pbomac.errors import ConfigError
from pbomac.nets.gaussian import Gaussian, mlp_forward


@dataclass(frozen=True)
class PBOMACConfig:
    """The PAC-Bayesian part of PBOMAC: hyper-prior, hyper-posterior and the weights of ``J``
    (docs/theory.md §1, §5). For ``n`` tasks of ``m`` samples and ``c = lambda_ratio``,

        J = (1/n) sum_i lhat_i(Q_i) + X*(S) sum_i E_{P~HQ} KL(Q_i||P) / (c n m)
            + beta_t (X*(S)/(c n m) + X*(D)/n) (KL(HQ||HP) + ln(2/delta)),

    ``HP = N(0, kappa_prior^2 I)``, ``HQ = N(theta_P, kappa_post^2 I)``, ``beta_t`` halving at each
    step of ``meta_schedule``. The TD3+BC losses ``lhat_i`` are :class:`~pbomac.algos.td3bc.TD3BCConfig`'s."""

    kappa_prior: float = 2000.0  # hyper-prior std kappa_p
    kappa_post: float = 1e-3  # hyper-posterior std kappa_q
    delta: float = 0.1  # confidence parameter of the bound
    log_var_init_mean: float = -10.0  # initial log-variance ~ N(mean, std^2)
    log_var_init_std: float = 0.1  # ... and its std
    meta_schedule: tuple[int, ...] = (10_000, 20_000, 40_000)  # beta_t halves at each of these steps
    posterior_init: str = "prior"  # "prior" (ours: KL starts at 0) or "independent" (authors')
    x_star_s: float = 1.0  # fractional chromatic number of the sample graph X*(S)
    x_star_d: float = 1.0  # fractional chromatic number of the task graph X*(D)
    lambda_ratio: float = 1.0  # c = lambda W / K (1: Theorem 1 as stated; c > 1 divides the task KL weight by c)
    task_kl_term: bool = True  # J's posterior-to-prior term X*(S) sum_i E KL(Q_i||P)/(c n m) (off: ablation)
    meta_kl_term: bool = True  # J's hyper-posterior term beta_t (...)(KL(HQ||HP) + ln 2/delta) (off: ablation)

    def __post_init__(self):
        check_number("kappa_prior", self.kappa_prior, 0, why="the hyper-prior std", low_open=True)
        check_number("kappa_post", self.kappa_post, 0, why="the hyper-posterior std", low_open=True)
        check_number("delta", self.delta, 0, 1, "the bound's confidence parameter", low_open=True, high_open=True)
        check_number("log_var_init_mean", self.log_var_init_mean, why="the initial log-variance's mean")
        check_number("log_var_init_std", self.log_var_init_std, 0, why="the initial log-variance's std")
        schedule = self.meta_schedule
        if (
            not isinstance(schedule, (tuple, list))
            or not all(is_int(s) and s >= 0 for s in schedule)
            or any(a >= b for a, b in itertools.pairwise(schedule))
        ):
            raise ConfigError(
                f"meta_schedule must be increasing meta-steps >= 0 (beta_t halves at each), got {self.meta_schedule}"
            )
        if self.posterior_init not in ("prior", "independent"):
            raise ConfigError(f"posterior_init must be 'prior' or 'independent', got {self.posterior_init!r}")
        for name in ("x_star_s", "x_star_d"):
            check_number(name, getattr(self, name), 1, why="a fractional chromatic number is at least 1")
        check_number("lambda_ratio", self.lambda_ratio, 0, why="c = lambda W / K", low_open=True)


class Hierarchy(NamedTuple):
    """The actor's or the twin critics' side of PBOMAC's :class:`~pbomac.algos.td3bc.TD3State`: the
    per-task posteriors ``Q_i`` (leaves with a leading task axis; critic leaves the twin axis after
    it) and the prior ``P``. ``post`` comes first, so the leaves are in the order of the optimised
    ``(post, prior)`` tuple of checkpoints before version 3."""

    post: Gaussian
    prior: Gaussian


def frozen() -> optax.GradientTransformation:
    """Updates ``-0.0`` for every leaf: ``apply_updates`` leaves them bit-exactly as they are
    (``x + (-0.0) = x`` for every float ``x``, ``-0.0`` included; ``+0.0`` would turn ``-0.0`` into
    ``+0.0``); the prior's gradients, which nothing reads then, are dropped by XLA."""

    def update(updates, state, params=None):
        return jax.tree.map(lambda u: jnp.full_like(u, -0.0), updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def optimizers(td3: TD3BCConfig, learn_prior: bool = True):
    """``(actor_tx, critic_tx)`` over a :class:`Hierarchy`: :func:`td3bc.optimizers`' Adam on the
    posteriors and the prior, or, with ``learn_prior=False`` (meta-test adaptation), on the posteriors
    with the prior frozen (``optax.multi_transform`` with :func:`frozen` on its leaves)."""
    txs = td3bc.optimizers(td3)
    if learn_prior:
        return txs
    labels = Hierarchy(post="post", prior="prior")  # type: ignore[arg-type]  # multi_transform's tree of labels
    return tuple(optax.multi_transform({"post": tx, "prior": frozen()}, labels) for tx in txs)


def _init_nets(key, td3: TD3BCConfig, cfg: PBOMACConfig, obs_dim: int, act_dim: int):
    lv = (cfg.log_var_init_mean, cfg.log_var_init_std)
    key_actor, key_critic = jax.random.split(key)
    return td3bc.init_networks(key_actor, key_critic, obs_dim, act_dim, td3.hidden, lv)


def init_state(key, td3: TD3BCConfig, cfg: PBOMACConfig, n_tasks: int, obs_dim: int, act_dim: int) -> td3bc.TD3State:
    """Prior from the authors' initialisation; posteriors equal to the prior (or independent draws);
    targets at the posteriors' means."""
    k_prior, k_post, k_state = jax.random.split(key, 3)
    actor_prior, critic_prior = _init_nets(k_prior, td3, cfg, obs_dim, act_dim)
    if cfg.posterior_init == "prior":
        actor_post, critic_post = stack_tasks(actor_prior, n_tasks), stack_tasks(critic_prior, n_tasks)
    else:
        actor_post, critic_post = jax.vmap(lambda k: _init_nets(k, td3, cfg, obs_dim, act_dim))(
            jax.random.split(k_post, n_tasks)
        )
    actor, critic = Hierarchy(post=actor_post, prior=actor_prior), Hierarchy(post=critic_post, prior=critic_prior)
    actor_tx, critic_tx = optimizers(td3)
    return td3bc.TD3State(
        actor=actor,
        critic=critic,
        actor_target=actor_post.mean,
        critic_target=critic_post.mean,
        actor_opt=actor_tx.init(actor),
        critic_opt=critic_tx.init(critic),
        step=jnp.zeros((), jnp.int32),
        key=k_state,
    )


# --------------------------------------------------------------------------------------------
# forward passes with weights drawn from a posterior (docs/theory.md §1)


def actor_forward(actor: Gaussian, obs, max_action: float, key):
    """``max_action * tanh(f(s))`` through the local reparameterisation trick."""
    return max_action * mlp_forward(actor, obs, key, out_act=jnp.tanh)


def twin_q(critic: Gaussian, obs, action, key):
    """Both critics through the local reparameterisation trick, shape ``(2, B)``."""
    x = jnp.concatenate([obs, action], axis=-1)
    return jax.vmap(lambda p, k: mlp_forward(p, x, k)[..., 0])(critic, jax.random.split(key, 2))


# --------------------------------------------------------------------------------------------
# objectives (docs/theory.md §5)


class Coefs(NamedTuple):
    """Weights of the complexity terms for ``n`` tasks of ``m`` samples (``c = lambda_ratio``)."""

    task: float  # X*(S) / (c n m)
    meta: float  # X*(S)/(c n m) + X*(D)/n
    log_term: float  # ln(2/delta)


def complexity_coefs(cfg: PBOMACConfig, n: int, m: int) -> Coefs:
    c = cfg.lambda_ratio
    return Coefs(
        cfg.x_star_s / (c * n * m), meta_complexity_coef(n, m, cfg.x_star_s, cfg.x_star_d, c), math.log(2 / cfg.delta)
    )


def complexity_terms(post: Gaussian, prior: Gaussian, cfg: PBOMACConfig, coefs: Coefs, beta, learn_prior: bool):
    ekl = jax.vmap(expected_kl_posterior_prior, in_axes=(0, 0, None, None, None))(
        post.mean, post.log_var, prior.mean, prior.log_var, cfg.kappa_post
    )
    task_term = coefs.task * jnp.sum(ekl) if cfg.task_kl_term else 0.0
    kl_hq = kl_hyper(prior.mean, prior.log_var, cfg.kappa_prior, cfg.kappa_post)
    meta_term = beta * coefs.meta * (kl_hq + coefs.log_term) if learn_prior and cfg.meta_kl_term else 0.0
    return task_term, meta_term, jnp.sum(ekl), kl_hq


def critic_objective(
    critic: Hierarchy,
    *,
    actor_target: list,
    critic_target: list,
    batch: TaskArrays,
    key,
    beta,
    td3: TD3BCConfig,
    cfg: PBOMACConfig,
    coefs: Coefs,
    max_action: float,
    learn_prior: bool,
):
    """``J`` of the critic and its parts: ``(1/n) sum_i lhat_i(Q_i) + coefs.task sum_i E KL(Q_i||P)
    + beta coefs.meta (KL(HQ||HP) + ln(2/delta))`` (the last term only with ``learn_prior``),
    ``lhat_i`` the TD3+BC critic loss with both critics drawn from ``Q_i``."""
    n = batch.obs.shape[0]

    def task_loss(post, a_targ, c_targ, obs, action, reward, next_obs, done, k):
        k_noise, k_q = jax.random.split(k)
        noise = td3.policy_noise * max_action * jax.random.normal(k_noise, action.shape)
        next_a = td3bc.target_action(
            td3bc.actor(a_targ, next_obs, max_action), noise, max_action, td3.noise_clip * max_action
        )
        nq = td3bc.twin_q(c_targ, next_obs, next_a)
        y = td3bc.td_target(reward, done, nq[0], nq[1], td3.gamma)
        q = twin_q(post, obs, action, k_q)
        return td3bc.critic_loss(q[0], q[1], y), jnp.mean(q[0])

    losses, q_means = jax.vmap(task_loss)(
        critic.post,
        actor_target,
        critic_target,
        batch.obs,
        batch.action,
        batch.reward,
        batch.next_obs,
        batch.done,
        jax.random.split(key, n),
    )
    task_term, meta_term, ekl, kl_hq = complexity_terms(critic.post, critic.prior, cfg, coefs, beta, learn_prior)
    loss = jnp.mean(losses)
    total = loss + task_term + meta_term
    return total, {
        "critic_loss": loss,
        "critic_task_kl_term": task_term,
        "critic_meta_kl_term": meta_term,
        "critic_kl_tasks": ekl,
        "critic_kl_hyper": kl_hq,
        "q_mean": jnp.mean(q_means),
    }


def actor_objective(
    actor: Hierarchy,
    *,
    critic_post: Gaussian,
    batch: TaskArrays,
    key,
    beta,
    td3: TD3BCConfig,
    cfg: PBOMACConfig,
    coefs: Coefs,
    max_action: float,
    learn_prior: bool,
):
    """``J`` of the actor and its parts, :func:`critic_objective`'s terms with ``lhat_i`` the TD3+BC
    actor loss of an actor drawn from ``Q_i`` against ``Q_1`` of the critic posterior's mean (no
    gradient into it)."""
    n = batch.obs.shape[0]

    def task_loss(post, critic_mean, obs, action, k):
        pi = actor_forward(post, obs, max_action, k)
        q = td3bc.q1(critic_mean, obs, pi)
        return td3bc.actor_loss(pi, action, q, td3.alpha), jnp.mean(jnp.square(pi - action))

    losses, bc = jax.vmap(task_loss)(
        actor.post, jax.lax.stop_gradient(critic_post.mean), batch.obs, batch.action, jax.random.split(key, n)
    )
    task_term, meta_term, ekl, kl_hq = complexity_terms(actor.post, actor.prior, cfg, coefs, beta, learn_prior)
    loss = jnp.mean(losses)
    total = loss + task_term + meta_term
    return total, {
        "actor_loss": loss,
        "bc_mse": jnp.mean(bc),
        "actor_task_kl_term": task_term,
        "actor_meta_kl_term": meta_term,
        "actor_kl_tasks": ekl,
        "actor_kl_hyper": kl_hq,
    }


def meta_factor(step, schedule: tuple[int, ...]):
    """``beta_t = 0.5 ** #{s in schedule : step >= s}``."""
    if not schedule:
        return jnp.ones(())
    return 0.5 ** jnp.sum(step >= jnp.asarray(schedule))


# --------------------------------------------------------------------------------------------
# compiled update loops


def make_step_fn(td3: TD3BCConfig, cfg: PBOMACConfig, n: int, m: int, max_action: float, learn_prior: bool = True):
    """One TD3 cycle (:func:`td3bc.make_cycle`) on a state of :class:`Hierarchy` slots:
    ``policy_freq`` critic steps, then one actor step and the soft target update of the posterior
    means, each step a gradient step on ``J`` in posteriors and prior.

    With ``learn_prior=False`` (meta-test adaptation) the prior is frozen (:func:`optimizers`) and
    ``J`` has no meta term.
    """
    coefs = complexity_coefs(cfg, n, m)
    actor_tx, critic_tx = optimizers(td3, learn_prior)

    def step_fn(state: td3bc.TD3State, data: TaskArrays):
        beta = meta_factor(state.step, cfg.meta_schedule) if learn_prior else jnp.zeros(())
        settings = dict(beta=beta, td3=td3, cfg=cfg, coefs=coefs, max_action=max_action, learn_prior=learn_prior)

        def critic_update(state: td3bc.TD3State, critic: Hierarchy, opt_state, data: TaskArrays, key):
            k_batch, k_loss = jax.random.split(key)
            batch = td3bc.sample_batch(data, k_batch, td3.batch_size)
            critic, opt_state, (_, metrics) = td3bc.gradient_step(
                critic_tx,
                critic_objective,
                critic,
                opt_state,
                actor_target=state.actor_target,
                critic_target=state.critic_target,
                batch=batch,
                key=k_loss,
                **settings,
            )
            return critic, opt_state, batch, metrics

        def actor_update(state: td3bc.TD3State, critic: Hierarchy, batch: TaskArrays, key):
            actor, opt_state, (_, metrics) = td3bc.gradient_step(
                actor_tx,
                actor_objective,
                state.actor,
                state.actor_opt,
                critic_post=critic.post,
                batch=batch,
                key=key,
                **settings,
            )
            return actor, opt_state, metrics

        # PBOMAC's actor step draws its own key, and its critic metrics are the cycle's last step's
        cycle = td3bc.make_cycle(
            critic_update,
            actor_update,
            td3,
            tracked=lambda actor, critic: (actor.post.mean, critic.post.mean),
            actor_key=True,
            critic_metrics=lambda x: x[-1],
        )
        new, metrics = cycle(state, data)
        return new, {**metrics, "beta": jnp.asarray(beta, jnp.float32)}

    return step_fn


def make_train_fn(td3: TD3BCConfig, cfg: PBOMACConfig, n: int, m: int, max_action: float, steps_per_call: int):
    """``train(state, data) -> (state, metrics)`` running ``steps_per_call`` meta-steps (critic
    steps) in one compiled call; metrics are means over the call."""
    return td3bc.make_train_fn(make_step_fn(td3, cfg, n, m, max_action, learn_prior=True), td3, steps_per_call)


ADAPT_INITS = ("prior", "trained-variance")


def adapt_start(prior: Gaussian, trained_post: Gaussian, init: str = "prior") -> Gaussian:
    """Where a new task's posterior starts: the prior (``"prior"``, Algorithm 2), or the prior's
    means with the meta-trained posteriors' mean log-variance per weight (``"trained-variance"``,
    ours: the prior's variance grows where the training tasks disagree, which is cheap room for the
    KL but weight noise a posterior has to shrink before it fits one task)."""
    if init == "prior":
        return prior
    return Gaussian(prior.mean, jax.tree.map(lambda v: jnp.mean(v, axis=0), trained_post.log_var))


def init_adapt_state(state: td3bc.TD3State, td3: TD3BCConfig, n_new: int, key, init: str = "prior") -> td3bc.TD3State:
    """Posteriors of ``n_new`` new tasks at :func:`adapt_start` beside ``state``'s priors, targets at
    their means, fresh optimisers that hold the priors fixed (``optimizers(td3, learn_prior=False)``)."""

    def side(part: Hierarchy) -> Hierarchy:
        return part._replace(post=stack_tasks(adapt_start(part.prior, part.post, init), n_new))

    actor, critic = side(state.actor), side(state.critic)
    actor_tx, critic_tx = optimizers(td3, learn_prior=False)
    return td3bc.TD3State(
        actor=actor,
        critic=critic,
        actor_target=actor.post.mean,
        critic_target=critic.post.mean,
        actor_opt=actor_tx.init(actor),
        critic_opt=critic_tx.init(critic),
        step=jnp.zeros((), jnp.int32),
        key=key,
    )


def make_adapt_fn(
    td3: TD3BCConfig, cfg: PBOMACConfig, n_new: int, m_new: int, max_action: float, steps: int, init: str = "prior"
):
    """``adapt(state, data, key) -> adapted`` (Algorithm 2): posteriors for the ``n_new`` tasks of
    ``data`` start at ``state``'s prior (:func:`adapt_start`) and take ``steps`` critic steps (and the
    interleaved actor steps) on ``lhat(Q_new) + X*(S) E KL(Q_new||P) / (c m_new)``."""
    if init not in ADAPT_INITS:
        raise ConfigError(f"adaptation init must be one of {', '.join(ADAPT_INITS)}, got {init!r}")
    step_fn = make_step_fn(td3, cfg, n_new, m_new, max_action, learn_prior=False)
    cycles = td3bc.adapt_cycles(steps, td3)

    def adapt(state: td3bc.TD3State, data: TaskArrays, key):
        return td3bc.run_cycles(step_fn, init_adapt_state(state, td3, n_new, key, init), data, cycles)[0]

    return td3bc.compiled(adapt)


def make_bound_adapt_fn(td3: TD3BCConfig, n_new: int, max_action: float, steps: int, eps: float, units, consts):
    """``adapt(state, data, key) -> adapted`` with ``adapt_objective = "bound"``: each new task's actor
    posterior starts at the prior and takes ``steps`` Adam steps on its own per-task
    certificate ``kl^-1(e_hat(Q_i), (KL(Q_i||P) + consts[i]) / units[i])`` (:func:`certified.bound_objective`,
    ``e_hat`` on a minibatch of ``batch_size`` rows); the critic posteriors stay at the prior."""
    from pbomac.algos import certified

    units, consts = jnp.asarray(units, jnp.float32), jnp.asarray(consts, jnp.float32)
    tx = optimizers(td3, learn_prior=False)[0]

    def total(actor: Hierarchy, batch, key):
        values, _, _ = jax.vmap(certified.bound_objective, in_axes=(0, None, 0, 0, 0, 0, 0, None, None))(
            actor.post,
            actor.prior,
            batch.obs,
            batch.action,
            jax.random.split(key, n_new),
            units,
            consts,
            max_action,
            eps,
        )
        return jnp.sum(values)

    def adapt(state: td3bc.TD3State, data: TaskArrays, key):
        new = init_adapt_state(state, td3, n_new, key)

        def step(carry, k):
            actor, opt = carry
            kb, kl = jax.random.split(k)
            batch = td3bc.sample_batch(data, kb, td3.batch_size)
            updates, opt = tx.update(jax.grad(total)(actor, batch, kl), opt, actor)
            return (optax.apply_updates(actor, updates), opt), None

        (actor, opt), _ = jax.lax.scan(step, (new.actor, new.actor_opt), jax.random.split(key, steps))
        return new._replace(actor=actor, actor_target=actor.post.mean, actor_opt=opt)

    return td3bc.compiled(adapt)


@functools.lru_cache(maxsize=8)
def make_surrogate_fn(td3: TD3BCConfig, max_action: float, loss_bound: float, mc_samples: int = 4):
    """``surrogate(state, data, key) -> (n,)``: per task, the mean over its transitions of the
    bounded surrogate loss ``min((Q1(s,a) - y)^2, b)`` with ``b = loss_bound``, ``Q1 ~ Q_i`` (local
    reparameterisation, ``mc_samples`` draws) and ``y = r + gamma (1 - done) min_j Q_j,targ(s', pi_targ(s'))``."""
    b = loss_bound

    @jax.jit
    def surrogate(state: td3bc.TD3State, data: TaskArrays, key):
        n, M = data.reward.shape
        mask = (jnp.arange(M)[None, :] < data.size[:, None]).astype(jnp.float32)

        def task(post, a_targ, c_targ, obs, action, reward, next_obs, done, m, k):
            nq = td3bc.twin_q(c_targ, next_obs, td3bc.actor(a_targ, next_obs, max_action))
            y = td3bc.td_target(reward, done, nq[0], nq[1], td3.gamma)
            x = jnp.concatenate([obs, action], axis=-1)
            first = jax.tree.map(lambda leaf: leaf[0], post)

            def one(kk):
                return jnp.minimum(jnp.square(mlp_forward(first, x, kk)[..., 0] - y), b)

            loss = jnp.mean(jax.vmap(one)(jax.random.split(k, mc_samples)), axis=0)
            return jnp.sum(loss * m) / jnp.sum(m)

        # one task at a time: vmapped, the (task, sample, row, unit) activations of every task at
        # once were the run's peak memory at the paper's size (+460 MB on Point-Robot-Wind)
        return jax.lax.map(
            lambda args: task(*args),
            (
                state.critic.post,
                state.actor_target,
                state.critic_target,
                data.obs,
                data.action,
                data.reward,
                data.next_obs,
                data.done,
                mask,
                jax.random.split(key, n),
            ),
        )

    return surrogate


# --------------------------------------------------------------------------------------------
# checkpoints before version 3


class _StateV2(NamedTuple):
    """The fields of PBOMAC's train state in checkpoints before version 3, in their order."""

    actor_prior: Any
    actor_post: Any
    actor_target: Any
    critic_prior: Any
    critic_post: Any
    critic_target: Any
    actor_opt: Any
    critic_opt: Any
    step: Any
    key: Any


@older_layout
def checkpoint_v2_layout(state) -> _StateV2 | None:
    """``state`` laid out as checkpoints before version 3 stored PBOMAC's (its own state type, the
    optimised pairs ``(post, prior)`` tuples), or ``None`` if it is not PBOMAC's: the renames of
    :func:`pbomac.checkpoint.load_checkpoint`."""
    if not (isinstance(state, td3bc.TD3State) and isinstance(state.actor, Hierarchy)):
        return None

    def pairs(opt):
        is_pair = lambda x: isinstance(x, Hierarchy)  # noqa: E731
        return jax.tree.map(lambda x: tuple(x) if is_pair(x) else x, opt, is_leaf=is_pair)

    return _StateV2(
        actor_prior=state.actor.prior,
        actor_post=state.actor.post,
        actor_target=state.actor_target,
        critic_prior=state.critic.prior,
        critic_post=state.critic.post,
        critic_target=state.critic_target,
        actor_opt=pairs(state.actor_opt),
        critic_opt=pairs(state.critic_opt),
        step=state.step,
        key=state.key,
    )
