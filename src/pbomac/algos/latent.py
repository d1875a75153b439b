"""PBOMAC-latent: the PAC-Bayes posterior on a low-dimensional task latent (docs/theory.md §8).

The hypothesis of a task is a latent ``z`` in ``R^d``. One deterministic actor
``pi_theta(s, z) = a_max tanh(f_theta([s, z]))`` and one pair of deterministic critics
``Q_phi,j(s, a, z')`` are shared by all tasks; actor and critics read their own latents (``z`` and
``z'``), each with

- a meta-learned Gaussian prior ``P(z) = N(mu_P, diag(exp(l_P)))``, and
- per-task Gaussian posteriors ``Q_i(z) = N(mu_i, diag(exp(l_i)))``.

Meta-training takes, for the critic at every step and for the actor every ``policy_freq`` steps
(the TD3 cycle of :mod:`~pbomac.algos.td3bc`), a gradient step jointly in the shared network, the
posteriors and the prior on

    J = (1/n) sum_i E_{z~Q_i} lhat_i(theta, z) + X*(S) sum_i E_{P~HQ} KL(Q_i||P) / (c n m)
        + beta_t (X*(S)/(c n m) + X*(D)/n) (KL(HQ||HP) + ln(2/delta)),

PBOMAC's objective (:mod:`~pbomac.algos.pbomac`) with the weight posteriors replaced by latent
posteriors: ``lhat_i`` the TD3+BC losses of task ``i`` with ``z`` drawn from ``Q_i`` per row
(reparameterised), ``X*(S)`` the training data's fractional chromatic number under the
certificate's dependency model (so ``m / X*(S)`` is its number of independent units), ``HP``,
``HQ`` the hyper-prior and hyper-posterior over ``(mu_P, l_P)`` (``2d`` numbers). The shared
network is a point estimate the objective does not pay for (docs/theory.md §8 says where this
departs from Theorem 1); it is learned on the training tasks only, so for a meta-test task it is
fixed in advance, like the prior.

Meta-testing fits each new task's ``Q(z)`` on its adaptation split with every network frozen,
starting at the prior or at the best training posterior on that split (``adapt_init``), by

- ``td3bc``: ``E_{z~Q} lhat(theta, z) + KL(Q||P) / (c' u)`` (actor and critic latents), ``u`` the
  task's independent units (``m_eff`` of its certificate), ``c' = adapt_lambda_ratio``; or
- ``bound``: the per-task certificate itself, ``kl^-1(e_hat(Q), (KL(Q||P) + const) / u)``, on the
  actor's latent.

With ``meta_test.task_prior = "norm"`` each new task first gets a prior of its own, fitted on its
normaliser split, which adaptation and certificate never count (a data-dependent prior, Perez-Ortiz
et al. 2021): the actor network ``theta_i`` and a latent ``z_i``,
from ``theta`` and the best training posterior's mean, take ``prior_fit_steps`` Adam steps on the
cloning error of ``pi_theta_i(s, z_i)`` there, and ``P_i = N(z_i, diag(exp(z_post_log_var)))``; the
bound adaptation then fits ``Q_i(z)`` on the rest with ``KL(Q_i||P_i)`` and ``theta_i`` frozen.

Targets (TD target, smoothed target action) read the posterior means, without gradient.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pbomac.algos import certified, td3bc
from pbomac.algos import pbomac as pb
from pbomac.algos.checks import check_int, check_number
from pbomac.algos.td3bc import ObsStats, TaskArrays, TD3BCConfig, TD3State
from pbomac.errors import ConfigError
from pbomac.nets.gaussian import Gaussian
from pbomac.sharding import on_one_device

ADAPT_INITS = ("best-train", "prior")


@dataclass(frozen=True)
class LatentConfig:
    """The task latent of ``pbomac-latent`` (the PAC-Bayes weights of ``J`` are the ``pbomac``
    section's: ``kappa_prior``, ``kappa_post``, ``delta``, ``meta_schedule``, ``lambda_ratio``)."""

    z_dim: int = 8  # dimension d of the task latent z (actor and critics each have one)
    z_prior_log_var: float = 0.0  # the prior P(z) starts at N(0, exp(this) I)
    z_post_log_var: float = -4.0  # each training posterior Q_i(z) starts with this log-variance ...
    z_post_mean_std: float = 1.0  # ... and its mean drawn from N(0, this^2 I) (breaks the tasks' symmetry)
    z_adapt_lr: float = 1e-2  # Adam step size on Q(z) at meta-test (networks frozen)
    z_adapt_init: str = "best-train"  # Q(z) of a new task starts at: "best-train" posterior on its data, or "prior"
    z_fit_steps: int = 0  # then Adam steps of its mean on the behaviour-cloning error, before the bound adaptation
    z_adapt_bc: float = 0.0  # weight of the behaviour-cloning error added to the bound adaptation's objective
    prior_fit_steps: int = 5000  # Adam steps of a test task's own prior (meta_test.task_prior "norm")
    prior_fit_lr: float = 3e-5  # their step size, on the actor network and the latent
    prior_fit_obs_noise: float = 0.0  # std of Gaussian noise on its normalised observations (0: none)
    prior_fit_start_steps: int = 20  # a trajectory's first steps (its start transient) ...
    prior_fit_start_copies: int = 0  # ... counted this many extra times in the fit (0: every row once)
    prior_fit_neighbours: int = 0  # the fit also reads this many training tasks (those imitating it best) ...
    prior_fit_neighbour_trajectories: int = 5  # ... their first trajectories, this many each
    prior_fit_ensemble: int = 1  # networks fitted per task (independent minibatches); it acts by their mean action
    prior_fit_q_weight: float = 0.0  # weight w of the critic's -Q1(s, pi) / mean|Q1| in the fit (0: cloning only)

    def __post_init__(self):
        check_int("z_dim", self.z_dim, 1, "the dimension of z")
        check_number("z_prior_log_var", self.z_prior_log_var, -20, 20, "a log-variance")
        check_number("z_post_log_var", self.z_post_log_var, -20, 20, "a log-variance")
        check_number("z_post_mean_std", self.z_post_mean_std, 0, why="a std")
        check_number("z_adapt_lr", self.z_adapt_lr, 0, why="the Adam step size of adaptation", low_open=True)
        check_int("z_fit_steps", self.z_fit_steps, 0, "Adam steps of the latent mean on the cloning error")
        check_number("z_adapt_bc", self.z_adapt_bc, 0, why="the weight of the cloning error in the bound adaptation")
        check_int("prior_fit_steps", self.prior_fit_steps, 0, "Adam steps of a test task's own prior")
        check_number("prior_fit_lr", self.prior_fit_lr, 0, why="the Adam step size of a task's prior", low_open=True)
        check_number("prior_fit_obs_noise", self.prior_fit_obs_noise, 0, 10, "a std, in data standard deviations")
        check_int("prior_fit_start_steps", self.prior_fit_start_steps, 0, "the first steps of a trajectory")
        check_int("prior_fit_start_copies", self.prior_fit_start_copies, 0, "extra copies of the start steps", 1000)
        check_int("prior_fit_neighbours", self.prior_fit_neighbours, 0, "training tasks read by a task's prior fit")
        check_int("prior_fit_neighbour_trajectories", self.prior_fit_neighbour_trajectories, 1, "trajectories each")
        check_int("prior_fit_ensemble", self.prior_fit_ensemble, 1, "networks fitted per task", 64)
        check_number("prior_fit_q_weight", self.prior_fit_q_weight, 0, 1000, "the weight of the critic term in the fit")
        if self.z_adapt_init not in ADAPT_INITS:
            raise ConfigError(f"latent.z_adapt_init must be one of {', '.join(ADAPT_INITS)}, got {self.z_adapt_init!r}")


# the fields of a test task's own-prior fit (meta_test.task_prior "norm"), in LatentConfig's order
PRIOR_FIT_FIELDS = tuple(f.name for f in fields(LatentConfig) if f.name.startswith("prior_fit_"))


class LatentPart(NamedTuple):
    """One side (actor or critics) of the latent learner: the shared network, the training tasks'
    posteriors ``Q_i(z)`` (leaves ``(n, d)``) and the prior ``P(z)`` (leaves ``(d,)``)."""

    net: list
    post: Gaussian
    prior: Gaussian


class Adapted(NamedTuple):
    """New tasks' latent posteriors (leaves ``(n_new, d)``): the actor's and the critics'; with
    per-task priors (``task_prior = "norm"``) also each task's actor network (leaves with a leading
    ``n_new`` axis) and prior ``P_i(z)`` (``(n_new, d)``), else ``None`` (the shared ones)."""

    actor_post: Gaussian
    critic_post: Gaussian
    actor_net: list | None = None
    actor_prior: Gaussian | None = None


# --------------------------------------------------------------------------------------------
# state


def init_state(key, td3: TD3BCConfig, cfg: LatentConfig, n_tasks: int, obs_dim: int, act_dim: int) -> TD3State:
    """A :class:`~pbomac.algos.td3bc.TD3State` whose actor and critic slots are :class:`LatentPart`:
    networks on ``[s, z]`` (PBOMAC's initialisation of the means), ``P = N(0, exp(z_prior_log_var))``,
    ``Q_i = N(mu_i, exp(z_post_log_var))`` with ``mu_i ~ N(0, z_post_mean_std^2)``."""
    k_actor, k_critic, k_za, k_zc, k_state = jax.random.split(key, 5)
    d = cfg.z_dim
    actor, critic = (net.mean for net in td3bc.init_networks(k_actor, k_critic, obs_dim + d, act_dim, td3.hidden))

    def part(net, k):
        prior = Gaussian(jnp.zeros(d), jnp.full(d, cfg.z_prior_log_var))
        post = Gaussian(
            cfg.z_post_mean_std * jax.random.normal(k, (n_tasks, d)), jnp.full((n_tasks, d), cfg.z_post_log_var)
        )
        return LatentPart(net=net, post=post, prior=prior)

    actor_part, critic_part = part(actor, k_za), part(critic, k_zc)
    actor_tx, critic_tx = td3bc.optimizers(td3)
    return TD3State(
        actor=actor_part,
        critic=critic_part,
        actor_target=actor,
        critic_target=critic,
        actor_opt=actor_tx.init(actor_part),
        critic_opt=critic_tx.init(critic_part),
        step=jnp.zeros((), jnp.int32),
        key=k_state,
    )


# --------------------------------------------------------------------------------------------
# pure numerics


def with_z(obs, z):
    """``[s, z]``: ``z`` of shape ``obs.shape[:-1] + (d,)``, or broadcast to it."""
    return jnp.concatenate([obs, jnp.broadcast_to(z, obs.shape[:-1] + z.shape[-1:])], axis=-1)


def sample_z(post: Gaussian, key, rows: int):
    """``z = mu_i + exp(l_i / 2) eps`` for ``rows`` draws per task: ``(n, rows, d)`` from posteriors ``(n, d)``."""
    eps = jax.random.normal(key, (post.mean.shape[0], rows, post.mean.shape[-1]))
    return post.mean[:, None, :] + jnp.exp(0.5 * post.log_var)[:, None, :] * eps


def kl_tasks(post: Gaussian, prior: Gaussian):
    """``KL(Q_i||P)`` of every task (``(n,)``): the closed form of :func:`certified.kl_gaussian` over
    ``z``; ``prior`` one for all (leaves ``(d,)``) or one per task (``(n, d)``)."""
    return jax.vmap(certified.kl_gaussian, in_axes=(0, 0 if prior.mean.ndim == 2 else None))(post, prior)


def actor_actions(net: list, obs, z, max_action: float):
    """``pi_theta(s, z) = a_max tanh(f_theta([s, z]))``; for an ensemble (leaves with a leading ``K``
    axis: a task's own networks, ``prior_fit_ensemble``) their mean action
    ``(1/K) sum_k a_max tanh(f_theta_k([s, z]))``."""
    if is_ensemble(net):
        return jnp.mean(jax.vmap(lambda member: td3bc.actor(member, with_z(obs, z), max_action))(net), axis=0)
    return td3bc.actor(net, with_z(obs, z), max_action)


def is_ensemble(net: list) -> bool:
    """Whether ``net``'s layers carry a leading member axis (weights ``(K, fan_in, fan_out)``)."""
    return net[0]["w"].ndim == 3


def task_actions(net: list, nets: list | None, obs, z, max_action: float):
    """:func:`actor_actions` of every task (leading axis of ``obs`` and ``z``): the shared ``net``,
    or task ``i``'s own ``nets[i]`` where ``nets`` (per-task priors) is given."""
    if nets is None:
        return actor_actions(net, obs, z, max_action)
    return jax.vmap(lambda p, o, zz: actor_actions(p, o, zz, max_action))(nets, obs, z)


def critic_losses(
    critic_net, z_critic, *, actor_target, critic_target, za_bar, zc_bar, batch: TaskArrays, key, td3, max_action
):
    """Per task the TD3+BC critic loss with ``Q_phi(s, a, z')``, ``z'`` given per row ``(n, B, d)``;
    the target reads the posterior means ``za_bar``, ``zc_bar`` ``(n, 1, d)``. Returns ``(losses (n,), mean Q1)``."""
    noise = td3.policy_noise * max_action * jax.random.normal(key, batch.action.shape)
    next_pi = actor_actions(actor_target, batch.next_obs, za_bar, max_action)
    next_a = td3bc.target_action(next_pi, noise, max_action, td3.noise_clip * max_action)
    nq = td3bc.twin_q(critic_target, with_z(batch.next_obs, zc_bar), next_a)
    y = td3bc.td_target(batch.reward, batch.done, nq[0], nq[1], td3.gamma)
    q = td3bc.twin_q(critic_net, with_z(batch.obs, z_critic), batch.action)
    return jax.vmap(td3bc.critic_loss)(q[0], q[1], y), jnp.mean(q[0])


def actor_losses(actor_net, z_actor, *, critic_net, zc_bar, batch: TaskArrays, td3, max_action):
    """Per task the TD3+BC actor loss of ``pi_theta(s, z)``, ``z`` per row, against
    ``Q_phi,1(s, pi, zc_bar)`` (no gradient into the critic). Returns ``(losses (n,), bc mse)``."""
    pi = actor_actions(actor_net, batch.obs, z_actor, max_action)
    q = td3bc.q1(jax.lax.stop_gradient(critic_net), with_z(batch.obs, zc_bar), pi)
    losses = jax.vmap(lambda p, a, qq: td3bc.actor_loss(p, a, qq, td3.alpha))(pi, batch.action, q)
    return losses, jnp.mean(jnp.square(pi - batch.action))


def _bar(post: Gaussian):
    """The posterior means as targets read them: ``(n, 1, d)``, no gradient."""
    return jax.lax.stop_gradient(post.mean)[:, None, :]


# --------------------------------------------------------------------------------------------
# meta-training


def make_train_fn(td3: TD3BCConfig, cfg: pb.PBOMACConfig, n: int, m: int, max_action: float, steps_per_call: int):
    """``train(state, data) -> (state, metrics)``: ``steps_per_call`` meta-steps of ``J`` (module
    docstring) in one compiled call; ``cfg.x_star_s`` is the training data's ``X*(S)``, ``m`` the
    transitions per task. Metrics are means over the call."""
    coefs = pb.complexity_coefs(cfg, n, m)
    actor_tx, critic_tx = td3bc.optimizers(td3)
    B = td3.batch_size

    def cycle(state: TD3State, data: TaskArrays):
        beta = pb.meta_factor(state.step, cfg.meta_schedule)

        def critic_update(view: TD3State, critic: LatentPart, opt, data: TaskArrays, key):
            k_batch, k_z, k_noise = jax.random.split(key, 3)
            batch = td3bc.sample_batch(data, k_batch, B)

            def objective(part: LatentPart):
                z = sample_z(part.post, k_z, B)
                losses, q_mean = critic_losses(
                    part.net,
                    z,
                    actor_target=view.actor_target,
                    critic_target=view.critic_target,
                    za_bar=_bar(view.actor.post),
                    zc_bar=_bar(part.post),
                    batch=batch,
                    key=k_noise,
                    td3=td3,
                    max_action=max_action,
                )
                task_term, meta_term, ekl, kl_hq = pb.complexity_terms(part.post, part.prior, cfg, coefs, beta, True)
                loss = jnp.mean(losses)
                return loss + task_term + meta_term, {
                    "critic_loss": loss,
                    "critic_task_kl_term": task_term,
                    "critic_meta_kl_term": meta_term,
                    "critic_kl_tasks": ekl,
                    "critic_kl_hyper": kl_hq,
                    "q_mean": q_mean,
                }

            critic, opt, (_, metrics) = td3bc.gradient_step(critic_tx, objective, critic, opt)
            return critic, opt, batch, metrics

        def actor_update(view: TD3State, critic: LatentPart, batch: TaskArrays, key):
            def objective(part: LatentPart):
                z = sample_z(part.post, key, B)
                losses, bc = actor_losses(
                    part.net,
                    z,
                    critic_net=critic.net,
                    zc_bar=_bar(critic.post),
                    batch=batch,
                    td3=td3,
                    max_action=max_action,
                )
                task_term, meta_term, ekl, kl_hq = pb.complexity_terms(part.post, part.prior, cfg, coefs, beta, True)
                loss = jnp.mean(losses)
                return loss + task_term + meta_term, {
                    "actor_loss": loss,
                    "bc_mse": bc,
                    "actor_task_kl_term": task_term,
                    "actor_meta_kl_term": meta_term,
                    "actor_kl_tasks": ekl,
                    "actor_kl_hyper": kl_hq,
                    "z_std": jnp.mean(jnp.exp(0.5 * part.post.log_var)),
                    "z_spread": jnp.mean(jnp.std(part.post.mean, axis=0)),
                }

            actor, opt, (_, metrics) = td3bc.gradient_step(actor_tx, objective, view.actor, view.actor_opt)
            return actor, opt, metrics

        run = td3bc.make_cycle(
            critic_update,
            actor_update,
            td3,
            tracked=lambda actor, critic: (actor.net, critic.net),
            actor_key=True,
            critic_metrics=lambda x: x[-1],
        )
        new, metrics = run(state, data)
        return new, {**metrics, "beta": jnp.asarray(beta, jnp.float32)}

    return td3bc.make_train_fn(cycle, td3, steps_per_call)


# --------------------------------------------------------------------------------------------
# meta-testing


def _take(post: Gaussian, index):
    return Gaussian(post.mean[index], post.log_var[index])


def train_ranking(state: TD3State, data: TaskArrays, max_action: float):
    """For each task of ``data``, the training posteriors ordered by how well their mean latents
    imitate its real rows, best first: ``argsort_j mean_rows ||pi(s, mu_j) - a||^2`` (``(n_new, n_train)``)."""
    M = data.obs.shape[1]
    mus = state.actor.post.mean

    def task(args):
        obs, action, size = args
        mask = (jnp.arange(M) < size).astype(jnp.float32)

        def err(mu):
            pi = actor_actions(state.actor.net, obs, mu, max_action)
            return jnp.sum(jnp.sum(jnp.square(pi - action), -1) * mask) / jnp.maximum(size, 1)

        return jnp.argsort(jax.lax.map(err, mus))

    return jax.lax.map(task, (data.obs, data.action, data.size))


def best_train_index(state: TD3State, data: TaskArrays, max_action: float):
    """For each task of ``data``, the training posterior whose mean latent imitates its real rows
    best (``(n_new,)``; the first of :func:`train_ranking`, ties to the lower index)."""
    return train_ranking(state, data, max_action)[:, 0]


def adapt_start(state: TD3State, data: TaskArrays, max_action: float, init: str) -> Adapted:
    """Where the new tasks' posteriors start: the priors, or the best training task's posteriors."""
    n_new = data.size.shape[0]
    if init == "prior":
        return Adapted(*(td3bc.stack_tasks(p.prior, n_new) for p in (state.actor, state.critic)))
    j = best_train_index(state, data, max_action)
    return Adapted(_take(state.actor.post, j), _take(state.critic.post, j))


def _adam_steps(tx, objective, start, data: TaskArrays, key, steps: int, batch_size: int):
    """``steps`` steps of ``tx`` on ``objective(params, batch, key)`` from ``start``, each on a fresh
    minibatch of ``batch_size`` rows per task of ``data``; returns the parameters."""

    def step(carry, k):
        params, opt = carry
        kb, kl = jax.random.split(k)
        grads = jax.grad(objective)(params, td3bc.sample_batch(data, kb, batch_size), kl)
        updates, opt = tx.update(grads, opt, params)
        return (optax.apply_updates(params, updates), opt), None

    (params, _), _ = jax.lax.scan(step, (start, tx.init(start)), jax.random.split(key, steps))
    return params


def make_adapt_fn(td3: TD3BCConfig, cfg: LatentConfig, max_action: float, steps: int, kl_weights):
    """``adapt(state, data, key) -> Adapted`` with ``adapt_objective = "td3bc"``: every network frozen,
    each new task's latent posteriors take ``steps`` Adam steps (lr ``z_adapt_lr``) on
    ``E_{z~Q} lhat(theta, z) + kl_weights[i] KL(Q_i||P)`` for actor and critic latents."""
    weights = jnp.asarray(kl_weights, jnp.float32)
    tx = optax.adam(cfg.z_adapt_lr)
    B = td3.batch_size

    def adapt(state: TD3State, data: TaskArrays, key):
        start = adapt_start(state, data, max_action, cfg.z_adapt_init)

        def objective(post: Adapted, batch, k):
            k_zc, k_za, k_noise = jax.random.split(k, 3)
            c_losses, _ = critic_losses(
                state.critic.net,
                sample_z(post.critic_post, k_zc, B),
                actor_target=state.actor_target,
                critic_target=state.critic_target,
                za_bar=_bar(post.actor_post),
                zc_bar=_bar(post.critic_post),
                batch=batch,
                key=k_noise,
                td3=td3,
                max_action=max_action,
            )
            a_losses, _ = actor_losses(
                state.actor.net,
                sample_z(post.actor_post, k_za, B),
                critic_net=state.critic.net,
                zc_bar=_bar(post.critic_post),
                batch=batch,
                td3=td3,
                max_action=max_action,
            )
            kl = kl_tasks(post.actor_post, state.actor.prior) + kl_tasks(post.critic_post, state.critic.prior)
            return jnp.sum(c_losses + a_losses + weights * kl)

        return _adam_steps(tx, objective, start, data, key, steps, B)

    return td3bc.compiled(adapt)


def cloning_error(pi, action, max_action: float):
    """``mean_rows ||(pi(s, z) - a) / a_max||^2`` per task (the last axis is the action's)."""
    return jnp.mean(jnp.sum(jnp.square((pi - action) / max_action), axis=-1), axis=-1)


def fit_means(
    tx, state: TD3State, post: Gaussian, data: TaskArrays, key, steps: int, B: int, max_action: float, nets=None
):
    """``post`` with each task's mean latent moved by ``steps`` Adam steps on the cloning error of
    ``pi(s, mu_i)`` (the variances unchanged; ``nets``: per-task actors, :func:`task_actions`): a
    start for the bound adaptation that the certified ramp loss cannot find alone, since it is flat
    wherever ``d < eps / 2``."""

    def objective(mean, batch, _):
        pi = task_actions(state.actor.net, nets, batch.obs, mean[:, None, :], max_action)
        return jnp.sum(cloning_error(pi, batch.action, max_action))

    return post._replace(mean=_adam_steps(tx, objective, post.mean, data, key, steps, B))


def fit_task_priors(state: TD3State, fit: TaskArrays, key, cfg: LatentConfig, B: int, max_action: float) -> Adapted:
    """Each new task's own prior from the trajectories ``fit`` (its normaliser split; module
    docstring): ``(theta_i, z_i)`` from ``(theta, mu_j)``, ``j`` the best training posterior there,
    after ``prior_fit_steps`` Adam steps (lr ``prior_fit_lr``) of ``sum_i`` cloning error of
    ``pi_theta_i(s + sigma xi, z_i)`` on minibatches of ``fit`` (``xi ~ N(0, I)`` per row,
    ``sigma = prior_fit_obs_noise`` in units of the normalised observation: the expert's action
    near the states it visited, for the states a rollout drifts to); ``P_i = N(z_i,
    exp(z_post_log_var) I)``. The posteriors start at the priors; the critic latents at the best
    training posteriors (the bound adaptation does not move them). With ``prior_fit_ensemble`` K > 1
    each task fits K networks ``theta_ik`` from the same start, each on its own minibatches and
    noise, sharing ``z_i`` (the objective sums their cloning errors); the task then acts by their
    mean action (:func:`actor_actions`). With ``prior_fit_q_weight`` w > 0 each task's fit objective
    also has TD3+BC's critic term, ``- w mean_rows Q_phi,1(s, pi_i(s), z'_i) / mean_rows |Q_phi,1|``
    (the normaliser without gradient, the meta-trained critic frozen, ``z'_i`` the best training
    critic posterior's mean): the cloning error alone does not say which of the actions near the
    expert's keep the body level, the critic learned on the training tasks does."""
    start = adapt_start(state, fit, max_action, "best-train")
    n, K = fit.size.shape[0], cfg.prior_fit_ensemble
    net = state.actor.net if K == 1 else td3bc.stack_tasks(state.actor.net, K)
    params = (td3bc.stack_tasks(net, n), start.actor_post.mean)

    sigma = cfg.prior_fit_obs_noise

    def member_actions(member, obs, z):
        return td3bc.actor(member, with_z(obs, z), max_action)

    def objective(p, batch, k):
        nets, z = p
        obs = batch.obs + sigma * jax.random.normal(k, batch.obs.shape) if sigma > 0 else batch.obs
        if K == 1:
            pi, action = task_actions(state.actor.net, nets, obs, z[:, None, :], max_action), batch.action
        else:  # member k of task i on rows k B .. (k + 1) B - 1 of the task's minibatch
            obs, action = (x.reshape(n, K, B, x.shape[-1]) for x in (obs, batch.action))
            per_task = jax.vmap(member_actions, in_axes=(0, 0, None))  # over the members
            pi = jax.vmap(per_task)(nets, obs, z[:, None, :])
        loss = jnp.sum(cloning_error(pi, action, max_action))
        if cfg.prior_fit_q_weight:
            flat_obs, flat_pi = (x.reshape(n, -1, x.shape[-1]) for x in (obs, pi))
            q = td3bc.q1(critic, with_z(flat_obs, zc), flat_pi)
            loss -= cfg.prior_fit_q_weight * jnp.sum(jnp.mean(q, -1) / jax.lax.stop_gradient(jnp.mean(jnp.abs(q), -1)))
        return loss

    critic, zc = jax.lax.stop_gradient(state.critic.net), start.critic_post.mean[:, None, :]
    tx = optax.adam(cfg.prior_fit_lr)
    nets, z = _adam_steps(tx, objective, params, fit, key, cfg.prior_fit_steps, K * B)
    prior = Gaussian(z, jnp.full_like(z, cfg.z_post_log_var))
    return Adapted(prior, start.critic_post, nets, prior)


def make_bound_adapt_fn(td3: TD3BCConfig, cfg: LatentConfig, max_action: float, steps: int, eps: float, units, consts):
    """``adapt(state, data, key) -> Adapted`` with ``adapt_objective = "bound"``: each new task's actor
    latent posterior takes ``steps`` Adam steps on its own per-task certificate
    ``kl^-1(e_hat(Q_i), (KL(Q_i||P) + consts[i]) / units[i]) + z_adapt_bc * E_{z~Q_i} cloning error``,
    ``e_hat`` the certified loss on a minibatch with one ``z ~ Q_i`` per row, after ``z_fit_steps``
    steps of the means on the cloning error alone (:func:`fit_means`); the critic latents stay where
    they start. Any ``Q_i`` is certified the same way: the cloning terms only choose which."""
    units, consts = jnp.asarray(units, jnp.float32), jnp.asarray(consts, jnp.float32)
    tx = optax.adam(cfg.z_adapt_lr)
    B = td3.batch_size

    def adapt(state: TD3State, data: TaskArrays, key, fit: TaskArrays | None = None):
        if fit is not None:  # each task's own prior, from trajectories no certificate counts
            start = fit_task_priors(state, fit, jax.random.fold_in(key, 2), cfg, B, max_action)
        else:
            start = adapt_start(state, data, max_action, cfg.z_adapt_init)
        nets, prior = start.actor_net, state.actor.prior if start.actor_prior is None else start.actor_prior
        if cfg.z_fit_steps:  # its own key: the bound steps draw from ``key`` as without the fit
            k_fit = jax.random.fold_in(key, 1)
            fitted = fit_means(tx, state, start.actor_post, data, k_fit, cfg.z_fit_steps, B, max_action, nets)
            start = start._replace(actor_post=fitted)

        def objective(post: Gaussian, batch, k):
            pi = task_actions(state.actor.net, nets, batch.obs, sample_z(post, k, B), max_action)
            e_hat = jnp.mean(certified.ramp_loss(certified.deviation(pi, batch.action, max_action), eps), axis=-1)
            kl = kl_tasks(post, prior)
            bound = jnp.sum(jax.vmap(certified.task_bound)(e_hat, kl, units, consts))
            return bound + cfg.z_adapt_bc * jnp.sum(cloning_error(pi, batch.action, max_action))

        return start._replace(actor_post=_adam_steps(tx, objective, start.actor_post, data, key, steps, B))

    return td3bc.compiled(adapt)


@functools.lru_cache(maxsize=16)
def make_gibbs_fn(samples: int, max_action: float, eps: float, activations: int = 2**24):
    """``gibbs(net, posts, data, i, key) -> e_hat``: the mean over ``samples`` passes of the certified
    loss of ``pi_theta(s_r, z_{l,r})`` on task ``i``'s real rows ``r`` of ``data``, with an
    independent ``z_{l,r} ~ Q_i`` for every row of every pass (so the ``samples * rows`` terms are
    independent, and the Monte-Carlo correction counts them all). Passes are evaluated in chunks of
    about ``activations`` hidden units over all rows at once (the values do not depend on the chunk)."""

    def gibbs(net, posts: Gaussian, data: TaskArrays, i, key):
        width = max(layer["b"].shape[-1] for layer in net)
        chunk = int(min(samples, max(10, activations // (data.obs.shape[1] * width))))
        mask = (jnp.arange(data.obs.shape[1]) < data.size[i]).astype(jnp.float32)
        mean, log_var = posts.mean[i], posts.log_var[i]
        obs, action = data.obs[i], data.action[i]

        def one(k):
            z = mean + jnp.exp(0.5 * log_var) * jax.random.normal(k, obs.shape[:1] + mean.shape)
            loss = certified.ramp_loss(
                certified.deviation(actor_actions(net, obs, z, max_action), action, max_action), eps
            )
            return jnp.sum(loss * mask) / jnp.sum(mask)

        return jnp.mean(jax.lax.map(one, jax.random.split(key, samples), batch_size=min(chunk, samples)))

    return jax.jit(gibbs)


# --------------------------------------------------------------------------------------------
# policies


@functools.partial(jax.jit, static_argnums=6)
def _act(net, nets, z, mean, std, obs, max_action: float):
    """Actions of ``E`` envs, env ``e`` with latent ``z[e]``, normaliser ``(mean[e], std[e])`` and the
    shared ``net`` or, with ``nets`` (leaves with a leading ``E`` axis), its own actor ``nets[e]``."""
    return task_actions(net, nets, (obs - mean) / std, z, max_action)


def make_policy(net: list, z, stats: ObsStats, max_action: float, per_env: bool = False, nets: list | None = None):
    """``policy(obs, index)``: ``pi_theta(s_norm, z)`` with task ``index[e]``'s normaliser and, per env,
    ``z[index[e]]`` (``z`` ``(n, d)``: one latent per task) or, with ``per_env``, ``z[e]`` (``(E, d)``:
    one draw per env, i.e. per episode, the Gibbs policy); with ``nets`` (per-task actors, leading
    axis ``n``) task ``index[e]``'s own actor instead of the shared ``net``."""
    net, z, nets = on_one_device((net, jnp.asarray(z, jnp.float32), nets))

    def policy(obs, index):
        index = np.asarray(index)
        rows = np.arange(len(index)) if per_env else index
        obs, mean, std = jnp.asarray(obs, jnp.float32), stats.mean[index], stats.std[index]
        own = None if nets is None else jax.tree.map(lambda w: w[index], nets)
        return np.asarray(_act(net, own, z[rows], mean, std, obs, max_action))

    return policy


def draw_per_episode(post: Gaussian, episodes: int, key):
    """One ``z ~ Q_i`` per episode, in the rollout's env order (task-major): ``(n * episodes, d)``."""
    n, d = post.mean.shape
    index = np.repeat(np.arange(n), episodes)
    eps = jax.random.normal(key, (len(index), d))
    return post.mean[index] + jnp.exp(0.5 * post.log_var[index]) * eps
