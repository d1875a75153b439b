"""The certified learners: PBOMAC and its ablations (:class:`PBOMACLearner`: PAC-Bayes posteriors
over the actor's and critic's weights) and ``pbomac-latent`` (:class:`LatentLearner`: posteriors
over a task latent of shared networks). Both compute their certificates
(:func:`pbomac.running.certificate.certify_run`) and share their ``summary.json`` blocks
(``_CertifiedLearner``). The protocol they implement is in :mod:`pbomac.running.learner_base`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from pbomac.algos import certified, td3bc
from pbomac.algos import latent as lt
from pbomac.algos import pbomac as pb
from pbomac.data.dataset import MultiTaskDataset, TaskData
from pbomac.running.learner_base import Adaptation, Policy, _compiled_adaptation, _jit_init, _Learner
from pbomac.running.rollout import Rollouts, rollout
from pbomac.sharding import on_devices_of, on_one_device, split_for_network

if TYPE_CHECKING:  # annotations only: the learners read a Setup, Setup imports no learner
    from pbomac.running.setup import Setup


@jax.jit
def _draw_weights_per_episode(posts, index, key):
    """Weights ``h_e ~ Q_{index[e]}`` for every episode ``e``, one compiled program (eagerly, the
    vmap of the draw is traced anew at each call: seconds per evaluation)."""
    keys = jax.random.split(key, index.shape[0])
    return jax.vmap(lambda i, k: certified.sample_weights(jax.tree.map(lambda x: x[i], posts), k))(index, keys)


class _CertifiedLearner(_Learner):
    """What the certified learners share: their summary blocks, from each one's own ``certificate``
    and ``objective_summary``."""

    certified: ClassVar[bool] = True

    def certificate(self, state, adaptation: Adaptation, key, **options) -> dict:
        raise NotImplementedError

    def objective_summary(self) -> dict:
        raise NotImplementedError

    def summary_blocks(self, state, adaptation: Adaptation, key, returns: dict, note: Callable[[str], None]) -> dict:
        """``bound``: the certificates of ``adaptation`` with key ``key`` and the return certificates;
        ``objective``: :meth:`objective_summary` beside the certificate's ``objective_vs_bound``."""
        note(
            f"  certificates: {len(self.setup.test_tasks)} per-task bounds and the transfer bound "
            f"({self.setup.cfg.certificate.cert_samples} posterior draws per row), and the return certificates"
        )
        bound = self.certificate(state, adaptation, key)
        bound["return"] = returns
        return {"bound": bound, "objective": {**self.objective_summary(), "vs_bound": bound["objective_vs_bound"]}}


class PBOMACLearner(_CertifiedLearner):
    """PBOMAC and its ablations (docs/theory.md §5, §6)."""

    def __init__(self, setup: Setup):
        super().__init__(setup)
        self._adapt_cache: dict = {}

    def init_state(self, key) -> td3bc.TD3State:
        s = self.setup
        return _jit_init(pb.init_state, key, s.cfg.td3bc, s.cfg.pbomac, len(s.train_tasks), s.obs_dim, s.act_dim)

    def make_train_fn(self, steps_per_call: int):
        s = self.setup
        m = s.m(s.train_tasks)
        return pb.make_train_fn(s.cfg.td3bc, s.pbomac, len(s.train_tasks), m, s.max_action, steps_per_call)

    def _adapt_fn(self, n_new: int, m_new: int):
        if (n_new, m_new) not in self._adapt_cache:
            s = self.setup
            self._adapt_cache[(n_new, m_new)] = pb.make_adapt_fn(
                s.cfg.td3bc,
                s.adapt_pbomac,
                n_new,
                m_new,
                s.max_action,
                s.cfg.meta_test.adapt_steps,
                s.cfg.meta_test.adapt_init,
            )
        return self._adapt_cache[(n_new, m_new)]

    def _bound_adapt_fn(self, tasks, collected: MultiTaskDataset | None = None):
        """Adaptation on each task's own per-task certificate (``adapt_objective = "bound"``), with
        the constants of the data it adapts on (a collected context's own; those compile anew)."""
        from pbomac.running.certificate import per_task_constants

        def build():
            s = self.setup
            units, consts, _ = per_task_constants(s, tasks, part=collected)
            return pb.make_bound_adapt_fn(
                s.cfg.td3bc,
                len(tasks),
                s.max_action,
                s.cfg.meta_test.adapt_steps,
                s.cfg.certificate.cert_epsilon,
                [u["units"] for u in units],
                consts,
            )

        return _compiled_adaptation(self._adapt_cache, ("bound", tasks), collected, build)

    def adapt(self, state: td3bc.TD3State, tasks, key) -> Adaptation:
        """Algorithm 2 on ``tasks``: posteriors start at the prior and adapt on the task's context
        (:meth:`context`: its offline adaptation split, or episodes collected online)."""
        tasks = tuple(tasks)
        state, context = self.placed_context(state, tasks, key)
        if self.setup.cfg.meta_test.adapt_objective == "bound":
            adapted = self._bound_adapt_fn(tasks, context.collected)(state, context.data, key)
        else:
            adapted = self._adapt_fn(len(tasks), context.m)(state, context.data, key)
        return Adaptation(adapted, context.stats, context.data)

    def context_policy(self, state: td3bc.TD3State, n_tasks: int, stats: td3bc.ObsStats) -> Policy:
        """The prior's mean policy."""
        return td3bc.make_policy(td3bc.stack_tasks(state.actor.prior.mean, n_tasks), stats, self.setup.max_action)

    def policy(self, state: td3bc.TD3State, adaptation: Adaptation) -> Policy:
        """The adapted posteriors' mean policies."""
        return td3bc.make_policy(adaptation.adapted.actor.post.mean, adaptation.stats, self.setup.max_action)

    def gibbs_policy(self, state: td3bc.TD3State, adaptation: Adaptation, episodes: int, key) -> Policy:
        """Env ``e`` (task ``e // episodes``) acts with its own weights ``h_e ~ Q_task`` (one draw per episode)."""
        posts = adaptation.adapted.actor.post
        n = adaptation.data.size.shape[0]
        index = np.repeat(np.arange(n), episodes)
        weights = _draw_weights_per_episode(posts, jnp.asarray(index), key)
        stats = td3bc.ObsStats(adaptation.stats.mean[index], adaptation.stats.std[index])
        policy = td3bc.make_policy(weights, stats, self.setup.max_action)
        return lambda obs, _index: policy(obs, np.arange(len(obs)))

    def train_task_rollouts(self, state: td3bc.TD3State, num_evals: int, seed: int) -> Rollouts:
        """The meta-trained posteriors themselves on their training tasks."""
        training = self.setup.training_data
        policy = td3bc.make_policy(state.actor.post.mean, training.stats, self.setup.max_action)
        return rollout(self.setup.family, training.tasks, num_evals, policy, seed=seed)

    def certificate(self, state: td3bc.TD3State, adaptation: Adaptation, key, **options) -> dict:
        from pbomac.running.certificate import certify_run

        state = on_devices_of(state, adaptation.data, adaptation.data.size.shape[0])  # the adaptation's devices
        return certify_run(self.setup, state, adaptation, key, **options)

    def objective_summary(self) -> dict:
        """The objective as trained and adapted, for ``summary.json``'s ``objective``: X*, lambda and
        the switches (``task_/meta_kl_term``: J's term on or off)."""
        s, trained = self.setup, self.setup.pbomac
        return {
            "learner": "pbomac",
            "sampler": s.cfg.dataset.sampler,
            "x_star_s": trained.x_star_s,
            "x_star_d": trained.x_star_d,
            "lambda_ratio": trained.lambda_ratio,
            "task_kl_term": trained.task_kl_term,
            "meta_kl_term": trained.meta_kl_term,
            "adapt_objective": s.cfg.meta_test.adapt_objective,
            "adapt_lambda_ratio": s.adapt_pbomac.lambda_ratio,
            "adapt_init": s.cfg.meta_test.adapt_init,
        }


def prior_fit_data(norm: MultiTaskDataset, cfg: lt.LatentConfig, neighbours=None) -> MultiTaskDataset:
    """What each test task's own prior is fitted on: its normaliser split ``norm``, then the
    trajectories ``neighbours[task]`` (training tasks' data, :meth:`LatentLearner.neighbour_data`),
    each trajectory's first ``cfg.prior_fit_start_steps`` rows counted ``1 + cfg.prior_fit_start_copies``
    times."""
    neighbours = neighbours or {}
    steps, copies = cfg.prior_fit_start_steps, cfg.prior_fit_start_copies
    if not copies and not neighbours:
        return norm
    tasks = {k: TaskData.concatenated([t, *neighbours.get(k, ())]) for k, t in norm.tasks.items()}
    return dataclasses.replace(norm, tasks={k: t.with_starts_repeated(steps, copies) for k, t in tasks.items()})


_train_ranking = jax.jit(lt.train_ranking, static_argnums=2)


class LatentLearner(_CertifiedLearner):
    """``pbomac-latent``: PAC-Bayes posteriors over a task latent ``z`` of shared networks
    (:mod:`pbomac.algos.latent`; docs/theory.md §8). Its certificates are over ``z`` alone."""

    def __init__(self, setup: Setup):
        super().__init__(setup)
        self._adapt_cache: dict = {}

    @functools.cached_property
    def objective_cfg(self) -> pb.PBOMACConfig:
        """The ``pbomac`` section with ``X*(S)`` of the training data under the certificate's
        dependency model (``dataset.dgod_window``): ``m / X*(S)`` independent units per task."""
        return dataclasses.replace(self.setup.pbomac, x_star_s=self.setup.sample_x_star["x_star"])

    def init_state(self, key) -> td3bc.TD3State:
        s = self.setup
        return _jit_init(lt.init_state, key, s.cfg.td3bc, s.cfg.latent, len(s.train_tasks), s.obs_dim, s.act_dim)

    def make_train_fn(self, steps_per_call: int):
        s = self.setup
        n, m = len(s.train_tasks), s.m(s.train_tasks)
        return lt.make_train_fn(s.cfg.td3bc, self.objective_cfg, n, m, s.max_action, steps_per_call)

    def _adapt_fn(self, tasks, collected: MultiTaskDataset | None = None):
        """The compiled adaptation of ``tasks`` (the objective's constants are per task: those of the
        data it adapts on, a collected context's own, which compile anew)."""
        from pbomac.running.certificate import per_task_constants

        s = self.setup
        objective = s.cfg.meta_test.adapt_objective

        def build():
            units, consts, _ = per_task_constants(s, tasks, part=collected)
            units = [u["units"] for u in units]
            steps, lcfg = s.cfg.meta_test.adapt_steps, s.cfg.latent
            if objective == "bound":
                return lt.make_bound_adapt_fn(
                    s.cfg.td3bc, lcfg, s.max_action, steps, s.cfg.certificate.cert_epsilon, units, consts
                )
            c = s.cfg.meta_test.adapt_lambda_ratio or s.cfg.pbomac.lambda_ratio
            return lt.make_adapt_fn(s.cfg.td3bc, lcfg, s.max_action, steps, [1.0 / (c * u) for u in units])

        return _compiled_adaptation(self._adapt_cache, (objective, tasks), collected, build)

    def adapt(self, state: td3bc.TD3State, tasks, key) -> Adaptation:
        """Each task's latent posteriors fitted on its context (:meth:`context`), networks frozen;
        with ``meta_test.task_prior = "norm"`` after each task's own prior is fitted on its normaliser
        split (:func:`~pbomac.algos.latent.fit_task_priors`), which no certificate counts."""
        tasks = tuple(tasks)
        state, context = self.placed_context(state, tasks, key)
        fn = self._adapt_fn(tasks, context.collected)
        if self.setup.cfg.meta_test.task_prior == "none":
            return Adaptation(fn(state, context.data, key), context.stats, context.data)
        s = self.setup
        norm = s.part(tasks, "norm")
        neighbours = self.neighbour_data(state, tasks, context.stats, norm) if s.cfg.latent.prior_fit_neighbours else {}
        fit_data = prior_fit_data(norm, s.cfg.latent, neighbours)
        fit = split_for_network(s.arrays(tasks, context.stats, fit_data), len(tasks), s.cfg.td3bc.hidden)
        return Adaptation(fn(state, context.data, key, fit), context.stats, context.data)

    def neighbour_data(self, state: td3bc.TD3State, tasks, stats: td3bc.ObsStats, norm: MultiTaskDataset) -> dict:
        """Each test task's ``latent.prior_fit_neighbours`` training tasks whose posterior mean latents
        imitate its normaliser split best (:func:`~pbomac.algos.latent.train_ranking`), their first
        ``prior_fit_neighbour_trajectories`` trajectories each (what meta-training read of them):
        data no certificate of the task counts."""
        s, cfg = self.setup, self.setup.cfg.latent
        ranking = np.asarray(_train_ranking(state, s.arrays(tasks, stats, norm), s.max_action))
        train, dataset = s.train_tasks, s.training_dataset
        n = cfg.prior_fit_neighbour_trajectories
        out = {}
        for i, task in enumerate(tasks):
            picked = [dataset.tasks[train[j]] for j in ranking[i, : cfg.prior_fit_neighbours]]
            out[task] = [t.select_trajectories(np.unique(t.traj_id)[:n]) for t in picked]
        return out

    def context_policy(self, state: td3bc.TD3State, n_tasks: int, stats: td3bc.ObsStats) -> Policy:
        """The policy of the prior's mean latent."""
        z = jnp.repeat(state.actor.prior.mean[None], n_tasks, 0)
        return lt.make_policy(state.actor.net, z, stats, self.setup.max_action)

    def policy(self, state: td3bc.TD3State, adaptation: Adaptation) -> Policy:
        """The posterior-mean latent's policy of each task."""
        adapted = adaptation.adapted
        return lt.make_policy(
            state.actor.net, adapted.actor_post.mean, adaptation.stats, self.setup.max_action, nets=adapted.actor_net
        )

    def gibbs_policy(self, state: td3bc.TD3State, adaptation: Adaptation, episodes: int, key) -> Policy:
        """Env ``e`` acts with its own ``z_e ~ Q_task`` (one draw per episode)."""
        adapted = adaptation.adapted
        z = lt.draw_per_episode(adapted.actor_post, episodes, key)
        return lt.make_policy(
            state.actor.net, z, adaptation.stats, self.setup.max_action, per_env=True, nets=adapted.actor_net
        )

    def train_task_rollouts(self, state: td3bc.TD3State, num_evals: int, seed: int) -> Rollouts:
        """The meta-trained posteriors' mean latents on their training tasks."""
        training = self.setup.training_data
        policy = lt.make_policy(state.actor.net, state.actor.post.mean, training.stats, self.setup.max_action)
        return rollout(self.setup.family, training.tasks, num_evals, policy, seed=seed)

    def certificate(self, state: td3bc.TD3State, adaptation: Adaptation, key, **options) -> dict:
        from pbomac.running.certificate import CertifiedPosterior, certify_run

        cfg = self.setup.cfg.certificate
        state = on_devices_of(state, adaptation.data, adaptation.data.size.shape[0])  # the adaptation's devices
        # the Gibbs estimates index one task at a time: on one device, not split over the task axis
        adapted = adaptation.adapted
        posts, net, nets = on_one_device((adapted.actor_post, state.actor.net, adapted.actor_net))
        prior = on_one_device(state.actor.prior if adapted.actor_prior is None else adapted.actor_prior)
        gibbs = lt.make_gibbs_fn(cfg.cert_samples, self.setup.max_action, cfg.cert_epsilon)

        def net_of(i):
            return net if nets is None else jax.tree.map(lambda w: w[i], nets)

        what = (
            "the network fixed, learned on the training tasks only"
            if nets is None
            else "the network and the prior P_i(z) of each task fitted on its normaliser split, which no "
            "certificate counts, from the network learned on the training tasks"
        )
        posterior = CertifiedPosterior(
            np.asarray(lt.kl_tasks(posts, prior), np.float64),
            lambda data, i, k: float(gibbs(net_of(i), posts, on_one_device(data), i, k)),
            f"the actor's task latent z (d = {self.setup.cfg.latent.z_dim}; {what})",
        )
        options.pop("grid_size", None)
        cert = certify_run(self.setup, state, adaptation, key, posterior=posterior, **options)
        cert["objective_vs_bound"] = self.objective_vs_bound(cert["per_task"])
        return cert

    def objective_summary(self) -> dict:
        """The objective as trained and adapted, for ``summary.json``'s ``objective``: J over the
        latents (``X*(S)`` of the data's graph, lambda, the switches) and the latent's adaptation."""
        s, obj, latent = self.setup, self.objective_cfg, self.setup.cfg.latent
        return {
            "learner": "pbomac-latent",
            "sampler": s.cfg.dataset.sampler,
            "x_star_s": obj.x_star_s,
            "lambda_ratio": obj.lambda_ratio,
            "task_kl_term": obj.task_kl_term,
            "meta_kl_term": obj.meta_kl_term,
            "z_dim": latent.z_dim,
            "adapt_objective": s.cfg.meta_test.adapt_objective,
            "adapt_steps": s.cfg.meta_test.adapt_steps,
            "z_adapt_lr": latent.z_adapt_lr,
            "z_adapt_init": latent.z_adapt_init,
            "z_fit_steps": latent.z_fit_steps,
            "z_adapt_bc": latent.z_adapt_bc,
            "task_prior": s.cfg.meta_test.task_prior,
            **(
                {name: getattr(latent, name) for name in lt.PRIOR_FIT_FIELDS}
                if s.cfg.meta_test.task_prior != "none"
                else {}
            ),
        }

    def objective_vs_bound(self, per_task: list[dict]) -> dict:
        """Where meta-training's ``J`` and the adaptation objective differ from the certified
        expressions, exactly (docs/theory.md §9)."""
        from pbomac.running.certificate import heldout_difference

        s, obj = self.setup, self.objective_cfg
        meta = {
            "certified_expression": "none for meta-training: the certificates are per meta-test task, over z, "
            "with the networks and P fixed (docs/theory.md §9)",
            "objective": "Theorem 1's right-hand side (less (b-a)^2/4) with hypotheses z ~ Q_i, D = 2 z_dim",
            "objective_x_star_s": obj.x_star_s,
            "objective_lambda_ratio": obj.lambda_ratio,
            "meta_schedule": list(obj.meta_schedule),
            "same": False,
            "differences": [
                "the shared networks theta, phi are point estimates that J does not pay for (Theorem 1 would "
                "charge their weights in KL(HQ||HP)): J bounds nothing about transfer; the transfer "
                "certificate is computed on meta-test tasks",
                "the losses are the unclipped TD3+BC losses, not a bounded g(h, z)",
            ]
            + (
                [f"J multiplies the meta complexity by beta_t, halved at steps {list(obj.meta_schedule)}"]
                if obj.meta_schedule
                else []
            ),
        }
        if s.cfg.meta_test.adapt_objective == "bound":
            adapt = {
                "objective": "bound",
                "same": True,
                "expression": "kl^-1(e_hat(Q), (KL(Q||P) + const_i) / m_eff_i) over the actor's latent, the same "
                "m_eff_i, const_i and epsilon as per_task",
                "differences": [
                    f"the objective estimates e_hat on minibatches of {s.cfg.td3bc.batch_size} rows with one "
                    f"z ~ Q per row; the certificate uses every row with {s.cfg.certificate.cert_samples} independent "
                    f"draws per row, then adds the Monte-Carlo correction over those terms"
                ]
                + heldout_difference(s.cfg),
            }
        else:
            c = s.cfg.meta_test.adapt_lambda_ratio or s.cfg.pbomac.lambda_ratio
            adapt = {
                "objective": "td3bc",
                "same": False,
                "differences": [
                    f"adaptation minimises the TD3+BC losses over z ~ Q, z' ~ Q' + (KL(Q||P) + KL(Q'||P')) / "
                    f"({c:g} m_eff); the certificate is kl^-1(e_hat, (KL + const) / m_eff) for the actor's "
                    f"certified loss (adapt_objective 'bound' makes them the same)"
                ],
            }
        return {"meta_training": meta, "adaptation": adapt}
