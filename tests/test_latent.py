"""pbomac-latent: the task-latent posterior, its certificate recomputed from the definition, and
its Gibbs policy (one latent draw per episode)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from pbomac.algos import latent as lt
from pbomac.algos import td3bc
from pbomac.algos.registry import ALGORITHMS
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.bounds.kl import monte_carlo_upper
from pbomac.errors import ConfigError
from pbomac.nets.gaussian import Gaussian
from pbomac.running.config import MetaTestConfig, TrainConfig
from pbomac.running.learners import LatentLearner
from pbomac.running.streams import stream_key
from pbomac.running.train import load_run, train

TINY = dict(
    algo="pbomac-latent",
    env="point-robot-wind",
    steps=100,
    seed=0,
    steps_per_call=50,
    eval_every=50,
    td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
    meta_test=MetaTestConfig(random_episodes=2, num_evals=2, final_episodes=2, adapt_steps=10),
)


@pytest.fixture(scope="module")
def latent_run(tmp_path_factory, scripted_data_path):
    run = tmp_path_factory.mktemp("runs") / "latent"
    summary = train(TrainConfig(data=str(scripted_data_path), **TINY), run, progress=False)
    return run, summary


def test_registered_and_validated():
    assert ALGORITHMS["pbomac-latent"].learner == "latent"
    with pytest.raises(ConfigError, match="z_dim"):
        lt.LatentConfig(z_dim=0)
    with pytest.raises(ConfigError, match="z_adapt_init"):
        lt.LatentConfig(z_adapt_init="encoder")


def test_run_trains_and_certifies_over_z(latent_run):
    run, summary = latent_run
    on_disk = json.loads((run / "summary.json").read_text())
    assert on_disk["algo"] == "pbomac-latent" and on_disk["steps"] == 100
    bound = on_disk["bound"]
    assert "paper" not in bound  # Theorem 1 is over weight posteriors; this learner has none
    assert "task latent z" in bound["posterior_over"] and bound["cert_samples"] == 2000
    for row in bound["per_task"]:
        assert 0 <= row["empirical"] <= row["empirical_upper"] <= row["value"] <= 1
        assert row["kl"] >= 0 and row["valid"]
    objective = on_disk["objective"]  # the latent learner's own objective, not PBOMAC's block
    assert objective["learner"] == "pbomac-latent" and objective["z_dim"] == 8 and "x_star_d" not in objective
    assert objective["vs_bound"] == bound["objective_vs_bound"]
    learner, state, _ = load_run(run)
    assert isinstance(learner, LatentLearner)
    assert state.actor.post.mean.shape == (10, 8) and state.actor.prior.mean.shape == (8,)


def _kl_numpy(mq, lq, mp, lp):
    return 0.5 * np.sum(lp - lq - 1 + (np.exp(lq) + (mq - mp) ** 2) * np.exp(-lp))


def _kl_inverse_numpy(q, c):
    f = lambda p: (q * np.log(q / p) if q > 0 else 0.0) + (1 - q) * np.log((1 - q) / (1 - p)) - c
    return 1.0 if f(1 - 1e-12) < 0 else brentq(f, q + 1e-15, 1 - 1e-12, xtol=1e-13)


def test_certificate_recomputed_from_definition(latent_run):
    """Each per-task row: KL(Q||P) over z by NumPy's closed form, e_hat by an independent NumPy
    Monte-Carlo estimate (its own draws, within sampling error), the chained value by scipy's root
    of kl(q||p) = (KL + const) / m_eff at the Monte-Carlo upper bound."""
    run, _ = latent_run
    learner, state, _ = load_run(run)
    setup = learner.setup
    k_adapt, k_cert = jax.random.split(stream_key(0, "certify", int(state.step)))
    adaptation = learner.adapt(state, setup.test_tasks, k_adapt)
    cert = learner.certificate(state, adaptation, k_cert)
    post, prior = adaptation.adapted.actor_post, state.actor.prior
    net = jax.tree.map(np.asarray, state.actor.net)
    eps, a_max = setup.cfg.certificate.cert_epsilon, setup.max_action
    rng = np.random.default_rng(0)
    for i, row in enumerate(cert["per_task"]):
        mq, lq = np.asarray(post.mean[i], np.float64), np.asarray(post.log_var[i], np.float64)
        kl = _kl_numpy(mq, lq, np.asarray(prior.mean, np.float64), np.asarray(prior.log_var, np.float64))
        assert row["kl"] == pytest.approx(kl, rel=1e-4, abs=1e-6)
        rows = int(adaptation.data.size[i])
        obs, act = np.asarray(adaptation.data.obs[i, :rows]), np.asarray(adaptation.data.action[i, :rows])
        losses = []
        for _ in range(400):
            z = mq + np.exp(0.5 * lq) * rng.standard_normal(mq.shape)
            x = np.concatenate([obs, np.broadcast_to(z, (rows, z.size))], axis=1)
            for j, layer in enumerate(net):
                x = x @ layer["w"] + layer["b"]
                x = np.maximum(x, 0) if j < len(net) - 1 else a_max * np.tanh(x)
            d = np.max(np.abs(x - act), axis=1) / a_max
            losses.append(np.mean(np.clip((d - eps / 2) / (eps / 2), 0, 1)))
        assert row["empirical"] == pytest.approx(np.mean(losses), abs=4 * np.std(losses) / 20 + 1e-3)
        upper = monte_carlo_upper(row["empirical"], row["mc_terms"], cert["delta"]["per_task_monte_carlo"])
        expected = _kl_inverse_numpy(upper, (row["kl"] + row["const"]) / row["m_eff"])
        assert row["value"] == pytest.approx(expected, abs=1e-7)


def test_gibbs_policy_draws_a_latent_per_episode(latent_run):
    run, _ = latent_run
    learner, state, _ = load_run(run)
    tasks = learner.setup.test_tasks[:2]
    adaptation = learner.adapt(state, tasks, jax.random.PRNGKey(0))
    episodes = 3
    obs = np.zeros((len(tasks) * episodes, learner.setup.obs_dim), np.float32)
    index = np.repeat(np.arange(len(tasks)), episodes)
    gibbs = learner.gibbs_policy(state, adaptation, episodes, jax.random.PRNGKey(1))(obs, index)
    mean = learner.policy(state, adaptation)(obs, index)
    # the mean policy acts alike in the episodes of one task; the Gibbs policy draws a z per episode
    assert np.allclose(mean[0], mean[1]) and np.allclose(mean[3], mean[5])
    assert not np.allclose(gibbs[0], gibbs[1]) and not np.allclose(gibbs[3], gibbs[4])
    # its draws follow Q: many episodes' latents have Q's mean and variance
    z = lt.draw_per_episode(adaptation.adapted.actor_post, 4000, jax.random.PRNGKey(2))
    post = adaptation.adapted.actor_post
    first = np.asarray(z[:4000])
    assert np.allclose(first.mean(0), post.mean[0], atol=4 * np.exp(0.5 * np.max(post.log_var[0])) / np.sqrt(4000))
    assert np.allclose(np.log(first.var(0)), post.log_var[0], atol=0.15)


def test_bound_adaptation_lowers_its_objective(latent_run):
    """The bound objective's adaptation ends at a lower per-task certificate than where it starts."""
    from pbomac.running.certificate import per_task_constants

    run, _ = latent_run
    learner, state, _ = load_run(run, overrides={"meta_test": {"adapt_objective": "bound", "adapt_steps": 200}})
    setup = learner.setup
    tasks = setup.test_tasks
    units, consts, _ = per_task_constants(setup, tasks)
    _, data, _ = setup.adaptation_data(tasks)
    data = data._replace(dgod=None)
    start = lt.adapt_start(state, data, setup.max_action, "best-train").actor_post
    adapted = learner.adapt(state, tasks, jax.random.PRNGKey(3)).adapted.actor_post
    gibbs = lt.make_gibbs_fn(4000, setup.max_action, setup.cfg.certificate.cert_epsilon)

    def bounds(post):
        kls = np.asarray(lt.kl_tasks(post, state.actor.prior))
        out = []
        for i in range(len(tasks)):
            e = float(gibbs(state.actor.net, post, data, i, jax.random.PRNGKey(i)))
            out.append(_kl_inverse_numpy(max(e, 1e-12), (kls[i] + consts[i]) / units[i]["units"]))
        return np.array(out)

    # the tiny run's 7 adaptation trajectories leave every bound near 1: compare task by task
    assert np.all(bounds(adapted) < bounds(start))


def test_fit_steps_and_cloning_weight_move_the_latent_towards_the_data(latent_run):
    """``z_fit_steps`` (the means fitted on the cloning error before the bound steps) and
    ``z_adapt_bc`` (the cloning error inside the bound objective) each end with posterior means that
    imitate the adaptation data better than the bound adaptation alone; without them the adaptation
    is the one of before (same key, same result)."""
    from dataclasses import replace

    from pbomac.running.certificate import per_task_constants

    run, _ = latent_run
    learner, state, _ = load_run(run)
    setup = learner.setup
    tasks = setup.test_tasks
    units, consts, _ = per_task_constants(setup, tasks)
    units = [u["units"] for u in units]
    _, data, _ = setup.adaptation_data(tasks)
    data = data._replace(dgod=None)
    a_max, eps, td3 = setup.max_action, setup.cfg.certificate.cert_epsilon, setup.cfg.td3bc

    def error(cfg):
        adapt = lt.make_bound_adapt_fn(td3, cfg, a_max, 100, eps, units, consts)
        post = adapt(state, data, jax.random.PRNGKey(5)).actor_post
        pi = lt.actor_actions(state.actor.net, data.obs, post.mean[:, None, :], a_max)
        mask = (jnp.arange(data.obs.shape[1]) < data.size[:, None]).astype(jnp.float32)
        per_row = jnp.sum(jnp.square((pi - data.action) / a_max), axis=-1)
        return np.asarray(jnp.sum(per_row * mask, axis=1) / jnp.sum(mask, axis=1)), post

    base = setup.cfg.latent
    plain, post_plain = error(base)
    again, post_again = error(replace(base, z_fit_steps=0, z_adapt_bc=0.0))
    np.testing.assert_array_equal(np.asarray(post_plain.mean), np.asarray(post_again.mean))
    fitted, _ = error(replace(base, z_fit_steps=300))
    weighted, _ = error(replace(base, z_adapt_bc=10.0))
    assert np.mean(fitted) < np.mean(plain) and np.mean(weighted) < np.mean(plain)
    with pytest.raises(ConfigError, match="z_fit_steps"):
        lt.LatentConfig(z_fit_steps=-1)


def test_kl_tasks_matches_closed_form():
    post = Gaussian(jnp.array([[0.5, -1.0], [0.0, 0.0]]), jnp.array([[-2.0, 0.3], [0.0, 0.0]]))
    prior = Gaussian(jnp.array([0.1, 0.2]), jnp.array([0.5, -0.5]))
    got = np.asarray(lt.kl_tasks(post, prior))
    for i in range(2):
        expected = _kl_numpy(
            np.asarray(post.mean[i]), np.asarray(post.log_var[i]), np.asarray(prior.mean), np.asarray(prior.log_var)
        )
        assert got[i] == pytest.approx(expected, rel=1e-5)


def test_pbomac_gibbs_policy_draws_weights_per_episode(tmp_path, scripted_data_path):
    """PBOMAC's certified policy: every episode acts with its own weight draw from Q."""
    cfg = TrainConfig(data=str(scripted_data_path), **{**TINY, "algo": "pbomac", "steps": 50})
    train(cfg, tmp_path / "pbomac", progress=False)
    learner, state, _ = load_run(tmp_path / "pbomac")
    tasks = learner.setup.test_tasks[:2]
    adaptation = learner.adapt(state, tasks, jax.random.PRNGKey(0))
    # widen the posteriors so that one draw's actions differ visibly from another's
    actor = adaptation.adapted.actor
    wide_post = actor.post._replace(log_var=jax.tree.map(jnp.zeros_like, actor.post.log_var))
    wide = adaptation._replace(adapted=adaptation.adapted._replace(actor=actor._replace(post=wide_post)))
    episodes = 3
    obs = np.zeros((len(tasks) * episodes, learner.setup.obs_dim), np.float32)
    index = np.repeat(np.arange(len(tasks)), episodes)
    gibbs = learner.gibbs_policy(state, wide, episodes, jax.random.PRNGKey(1))(obs, index)
    again = learner.gibbs_policy(state, wide, episodes, jax.random.PRNGKey(1))(obs, index)
    assert np.array_equal(gibbs, again)  # the draws are fixed for an episode: one per env, by the key
    assert not np.allclose(gibbs[0], gibbs[1]) and not np.allclose(gibbs[3], gibbs[4])
    mean = learner.policy(state, adaptation)(obs, index)
    assert np.allclose(mean[0], mean[1])


def test_every_benchmark_preset_has_a_latent_preset():
    """``<benchmark>-latent`` for every benchmark preset: the same benchmark, tasks and networks, trained
    by pbomac-latent; each loads through the config checks."""
    from pbomac.presets import config_path, train_presets
    from pbomac.running.config import config_from_json, load_config_file

    bases = [p for p in train_presets() if not p.endswith(("-paper", "-latent", "-own"))]
    assert len(bases) >= 9
    for own in (p for p in train_presets() if p.endswith("-own")):  # a benchmark preset on our own data
        with_own = config_from_json(load_config_file(config_path(own)))
        base = config_from_json(load_config_file(config_path(own.removesuffix("-own"))))
        assert with_own.data == "own" and dataclasses.replace(with_own, data=base.data) == base, own
    for base in bases:
        assert f"{base}-latent" in train_presets(), base
        latent = config_from_json(load_config_file(config_path(f"{base}-latent")))
        plain = config_from_json(load_config_file(config_path(base)))
        assert latent.algo == "pbomac-latent"
        assert (latent.env, latent.env_options, latent.td3bc.hidden) == (
            plain.env,
            plain.env_options,
            plain.td3bc.hidden,
        )
        assert latent.test_tasks == plain.test_tasks or base == "cheetah-vel-100"


def test_certify_on_adapt_and_heldout_counts_both_splits(latent_run):
    """``certify_on = "adapt+heldout"`` (set after training here, so charged ln 2): each task's
    certificate covers its adaptation and held-out trajectories, with the Monte-Carlo correction
    over one draw per row and pass of both, and the held-out loss still reported beside it."""
    run, _ = latent_run
    learner, state, _ = load_run(
        run,
        overrides={"meta_test": {"adapt_objective": "bound"}, "certificate": {"certify_on": "adapt+heldout"}},
        how="in a test",
    )
    setup = learner.setup
    k_adapt, k_cert = jax.random.split(stream_key(0, "certify", int(state.step)))
    adaptation = learner.adapt(state, setup.test_tasks, k_adapt)
    cert = learner.certificate(state, adaptation, k_cert)
    assert {"certify_on", "adapt_objective"} <= {c["name"] for c in cert["choices"]}
    assert cert["splits"]["certified_on"] == "adapt+heldout"
    for task, row in zip(setup.test_tasks, cert["per_task"], strict=True):
        split = setup.split(task)
        n_traj = len(np.unique(split.adapt.traj_id)) + len(np.unique(split.heldout.traj_id))
        assert row["m_eff"] == pytest.approx(n_traj)
        assert row["mc_terms"] == row["cert_samples"] * (len(split.adapt.obs) + len(split.heldout.obs))
        assert "heldout" in row and row["valid"]
        expected = _kl_inverse_numpy(row["empirical_upper"], (row["kl"] + row["const"]) / row["m_eff"])
        assert row["value"] == pytest.approx(expected, abs=1e-7)
    assert "held-out trajectories" in " ".join(cert["objective_vs_bound"]["adaptation"]["differences"])


def test_evaluate_changes_a_latent_adaptation_field_and_pays_for_it(latent_run, capsys):
    """``pbomac evaluate RUN --latent z_fit_steps=20`` retests into ``RUN/z_fit_steps-20/`` with the
    change charged ln 2; fields that meta-training read, and malformed values, get one line."""
    from pbomac import cli

    run, _ = latent_run
    assert cli.main(["evaluate", str(run), "--latent", "z_fit_steps=20", "--num-evals", "2"]) == 0
    cert = json.loads((run / "z_fit_steps-20" / "certificate.json").read_text())
    assert "z_fit_steps" in {c["name"] for c in cert["choices"]}
    for bad in ("z_dim=4", "z_fit_steps=abc", "z_fit_steps=-3", "z_fit_steps"):
        capsys.readouterr()
        assert cli.main(["evaluate", str(run), "--latent", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err


def _actions_numpy(net, obs, z, a_max):
    x = np.concatenate([obs, np.broadcast_to(z, (obs.shape[0], z.size))], axis=1)
    for j, layer in enumerate(net):
        x = x @ np.asarray(layer["w"], np.float64) + np.asarray(layer["b"], np.float64)
        x = np.maximum(x, 0) if j < len(net) - 1 else a_max * np.tanh(x)
    return x


def _with_task_prior(run):
    """``run`` reloaded with each test task's own prior (30 fit steps, set after training: charged)."""
    learner, state, _ = load_run(
        run,
        overrides={"meta_test": {"adapt_objective": "bound", "task_prior": "norm"}, "latent": {"prior_fit_steps": 30}},
        how="in a test",
    )
    return learner, state


def test_task_prior_is_fitted_on_the_normaliser_split_and_certified_against(latent_run):
    """``meta_test.task_prior = "norm"`` (set after training here, so charged): each test task's own
    network and prior ``P_i(z)`` come from its normaliser split alone, whose trajectories no
    certificate counts; the certificate's KL is to ``P_i``, its Gibbs loss and the deployed policy
    use the task's own network."""
    run, _ = latent_run
    learner, state = _with_task_prior(run)
    setup = learner.setup
    tasks = setup.test_tasks
    k_adapt, k_cert = jax.random.split(stream_key(0, "certify", int(state.step)))
    adaptation = learner.adapt(state, tasks, k_adapt)
    adapted = adaptation.adapted
    assert adapted.actor_net is not None and adapted.actor_prior.mean.shape == (len(tasks), 8)
    # the prior is a function of the normaliser split (and the trained state) alone
    norm = setup.arrays(tasks, adaptation.stats, setup.part(tasks, "norm"))
    again = lt.fit_task_priors(
        state, norm, jax.random.fold_in(k_adapt, 2), setup.cfg.latent, setup.cfg.td3bc.batch_size, setup.max_action
    )
    assert np.allclose(again.actor_prior.mean, adapted.actor_prior.mean, atol=1e-5)
    # observation noise in the fit (prior_fit_obs_noise) changes the prior; its range is checked
    from dataclasses import replace

    from pbomac.running.certified_learners import LatentLearner, prior_fit_data
    from pbomac.running.setup import Setup

    noisy_cfg = replace(setup.cfg.latent, prior_fit_obs_noise=0.5)
    noisy = lt.fit_task_priors(
        state, norm, jax.random.fold_in(k_adapt, 2), noisy_cfg, setup.cfg.td3bc.batch_size, setup.max_action
    )
    assert not np.allclose(noisy.actor_prior.mean, again.actor_prior.mean, atol=1e-5)
    with pytest.raises(ConfigError, match="prior_fit_obs_noise"):
        replace(setup.cfg.latent, prior_fit_obs_noise=-0.1)
    # the start transient counted again (prior_fit_start_copies) adds rows of the normaliser split only
    starts_cfg = replace(setup.cfg.latent, prior_fit_start_steps=5, prior_fit_start_copies=3)
    norm_data = setup.part(tasks, "norm")
    fit_data = prior_fit_data(norm_data, starts_cfg)
    assert prior_fit_data(norm_data, setup.cfg.latent) is norm_data  # off by default
    for task in tasks:
        t, n = fit_data.tasks[task], norm_data.tasks[task]
        assert len(t) == len(n) + 3 * int(np.sum(n.step < 5)) and set(t.traj_id) == set(n.traj_id)
    with pytest.raises(ConfigError, match="prior_fit_start_copies"):
        replace(setup.cfg.latent, prior_fit_start_copies=-1)
    # neighbours: the training tasks ranked best on the normaliser split alone, their first trajectories
    near_cfg = replace(setup.cfg.latent, prior_fit_neighbours=2, prior_fit_neighbour_trajectories=1)
    near = LatentLearner(Setup(replace(setup.cfg, latent=near_cfg), setup.family, setup.dataset))
    neighbours = near.neighbour_data(state, tasks, adaptation.stats, norm_data)
    ranking = np.asarray(lt.train_ranking(state, setup.arrays(tasks, adaptation.stats, norm_data), setup.max_action))
    assert np.array_equal(ranking[:, 0], np.asarray(lt.best_train_index(state, norm, setup.max_action)))
    for i, task in enumerate(tasks):
        want = [setup.training_dataset.tasks[setup.train_tasks[j]] for j in ranking[i, :2]]
        got = neighbours[task]
        assert len(got) == 2 and all(g.n_trajectories == 1 for g in got)
        assert all(np.array_equal(g.obs, w.obs[w.traj_id == w.traj_id[0]]) for g, w in zip(got, want, strict=True))
        merged = prior_fit_data(norm_data, near_cfg, neighbours).tasks[task]
        assert len(merged) == len(norm_data.tasks[task]) + sum(len(g) for g in got)
    assert near.adapt(state, tasks, k_adapt).adapted.actor_prior.mean.shape == adapted.actor_prior.mean.shape
    moved = jax.tree.map(
        lambda a, b: float(np.max(np.abs(np.asarray(a[0]) - np.asarray(b)))), adapted.actor_net, state.actor.net
    )
    assert max(jax.tree.leaves(moved)) > 0  # the task's network left the shared one
    for task in tasks:
        split = setup.split(task)
        certified = set(np.unique(split.adapt.traj_id)) | set(np.unique(split.heldout.traj_id))
        assert not certified & set(np.unique(split.norm.traj_id))
    cert = learner.certificate(state, adaptation, k_cert)
    assert "normaliser split" in cert["posterior_over"]
    assert {"task_prior", "prior_fit_steps", "adapt_objective"} <= {c["name"] for c in cert["choices"]}
    eps, a_max = setup.cfg.certificate.cert_epsilon, setup.max_action
    rng = np.random.default_rng(0)
    post, prior = adapted.actor_post, adapted.actor_prior
    for i, row in enumerate(cert["per_task"]):
        mq, lq = np.asarray(post.mean[i], np.float64), np.asarray(post.log_var[i], np.float64)
        kl = _kl_numpy(mq, lq, np.asarray(prior.mean[i], np.float64), np.asarray(prior.log_var[i], np.float64))
        assert row["kl"] == pytest.approx(kl, rel=1e-4, abs=1e-6)
        own = [jax.tree.map(lambda w: np.asarray(w[i]), layer) for layer in adapted.actor_net]
        rows = int(adaptation.data.size[i])
        obs, act = np.asarray(adaptation.data.obs[i, :rows]), np.asarray(adaptation.data.action[i, :rows])
        losses = []
        for _ in range(200):
            z = mq + np.exp(0.5 * lq) * rng.standard_normal(mq.shape)
            d = np.max(np.abs(_actions_numpy(own, obs, z, a_max) - act), axis=1) / a_max
            losses.append(np.mean(np.clip((d - eps / 2) / (eps / 2), 0, 1)))
        assert row["empirical"] == pytest.approx(np.mean(losses), abs=4 * np.std(losses) / np.sqrt(200) + 1e-3)
        # the deployed mean policy is the task's own network at the posterior mean
        raw = np.asarray(adaptation.data.obs[i, :3]) * np.asarray(adaptation.stats.std[i]) + np.asarray(
            adaptation.stats.mean[i]
        )
        acted = learner.policy(state, adaptation)(raw, np.full(3, i))
        assert np.allclose(acted, _actions_numpy(own, np.asarray(adaptation.data.obs[i, :3]), mq, a_max), atol=1e-4)


def test_task_prior_ensemble_acts_and_is_certified_by_the_mean_of_its_networks(latent_run):
    """``prior_fit_ensemble`` K: each test task fits K networks (independent minibatches, one shared
    ``z_i``); the deployed policy and the certificate's Gibbs loss both use their mean action."""
    from dataclasses import replace

    run, _ = latent_run
    fit = {"prior_fit_steps": 30, "prior_fit_ensemble": 3, "prior_fit_lr": 1e-2}  # members far apart
    learner, state, _ = load_run(
        run, overrides={"meta_test": {"adapt_objective": "bound", "task_prior": "norm"}, "latent": fit}, how="in a test"
    )
    setup = learner.setup
    tasks = setup.test_tasks
    k_adapt, k_cert = jax.random.split(stream_key(0, "certify", int(state.step)))
    adaptation = learner.adapt(state, tasks, k_adapt)
    adapted = adaptation.adapted
    for own, shared in zip(jax.tree.leaves(adapted.actor_net), jax.tree.leaves(state.actor.net), strict=True):
        assert own.shape == (len(tasks), 3, *shared.shape)
        assert float(jnp.max(jnp.abs(own[:, 0] - own[:, 1]))) > 0  # members fitted on their own minibatches
    with pytest.raises(ConfigError, match="prior_fit_ensemble"):
        replace(setup.cfg.latent, prior_fit_ensemble=0)
    cert = learner.certificate(state, adaptation, k_cert)
    eps, a_max = setup.cfg.certificate.cert_epsilon, setup.max_action
    rng = np.random.default_rng(0)
    post = adapted.actor_post
    for i, row in enumerate(cert["per_task"]):
        members = [
            [jax.tree.map(lambda w, k=k: np.asarray(w[i, k]), layer) for layer in adapted.actor_net] for k in range(3)
        ]
        mq, lq = np.asarray(post.mean[i], np.float64), np.asarray(post.log_var[i], np.float64)

        def mean_action(obs, z, members=members):
            return np.mean([_actions_numpy(m, obs, z, a_max) for m in members], axis=0)

        rows = int(adaptation.data.size[i])
        obs, act = np.asarray(adaptation.data.obs[i, :rows]), np.asarray(adaptation.data.action[i, :rows])
        losses = []
        for _ in range(100):
            z = mq + np.exp(0.5 * lq) * rng.standard_normal(mq.shape)
            d = np.max(np.abs(mean_action(obs, z) - act), axis=1) / a_max
            losses.append(np.mean(np.clip((d - eps / 2) / (eps / 2), 0, 1)))
        assert row["empirical"] == pytest.approx(np.mean(losses), abs=4 * np.std(losses) / np.sqrt(100) + 1e-3)
        raw = np.asarray(adaptation.data.obs[i, :3]) * np.asarray(adaptation.stats.std[i]) + np.asarray(
            adaptation.stats.mean[i]
        )
        acted = learner.policy(state, adaptation)(raw, np.full(3, i))
        wanted = mean_action(np.asarray(adaptation.data.obs[i, :3]), mq)
        assert np.allclose(acted, wanted, atol=1e-4)
        one = _actions_numpy(members[0], np.asarray(adaptation.data.obs[i, :3]), mq, a_max)
        assert np.max(np.abs(one - wanted)) > 1e-3  # a single member would not pass


def test_task_prior_critic_term_raises_the_critics_value_of_the_fitted_actions(latent_run):
    """``prior_fit_q_weight`` w > 0 adds TD3+BC's ``-w Q1(s, pi_i(s), z'_i) / mean|Q1|`` to the fit:
    from the same start and draws, the fitted actions score higher under the frozen critic."""
    from dataclasses import replace

    run, _ = latent_run
    learner, state = _with_task_prior(run)
    setup = learner.setup
    tasks = setup.test_tasks
    stats = learner.adapt(state, tasks, jax.random.PRNGKey(0)).stats
    norm = setup.arrays(tasks, stats, setup.part(tasks, "norm"))
    key, B, a_max = jax.random.PRNGKey(3), setup.cfg.td3bc.batch_size, setup.max_action

    def fitted_q(weight):
        cfg = replace(setup.cfg.latent, prior_fit_lr=1e-2, prior_fit_q_weight=weight)
        fit = lt.fit_task_priors(state, norm, key, cfg, B, a_max)
        pi = lt.task_actions(state.actor.net, fit.actor_net, norm.obs, fit.actor_prior.mean[:, None, :], a_max)
        zc = fit.critic_post.mean[:, None, :]
        return float(jnp.mean(td3bc.q1(state.critic.net, lt.with_z(norm.obs, zc), pi)))

    assert fitted_q(20.0) > fitted_q(0.0) + 1e-3
    with pytest.raises(ConfigError, match="prior_fit_q_weight"):
        replace(setup.cfg.latent, prior_fit_q_weight=-1.0)


def test_pooled_normaliser_is_the_training_tasks_together_for_every_task(latent_run, tmp_path, scripted_data_path):
    """``dataset.normaliser = "pooled"``: one mean and std, of the meta-training tasks' observations
    taken together, normalise every task, training and meta-test alike; a meta-test task's own data
    do not move it. A run trains and meta-tests with it."""
    from dataclasses import replace

    from pbomac.running.config import DatasetConfig
    from pbomac.running.setup import Setup

    run, _ = latent_run
    learner, _, _ = load_run(run, how="in a test")
    own = learner.setup
    pooled = Setup(replace(own.cfg, dataset=replace(own.cfg.dataset, normaliser="pooled")), own.family, own.dataset)
    obs = np.concatenate([own.training_dataset.tasks[k].obs for k in own.train_tasks])
    train_stats = pooled.stats(own.train_tasks)
    test_stats, _, _ = pooled.adaptation_data(own.test_tasks)
    for stats, n in ((train_stats, len(own.train_tasks)), (test_stats, len(own.test_tasks))):
        assert np.asarray(stats.mean).shape == (n, obs.shape[1])
        assert np.allclose(stats.mean, obs.mean(0), atol=1e-5) and np.allclose(stats.std, obs.std(0) + 1e-3, atol=1e-5)
    assert not np.allclose(
        own.stats(own.train_tasks).mean[0], own.stats(own.train_tasks).mean[1]
    )  # "task": each its own
    test = own.test_tasks[0]
    moved = {**own.dataset.tasks, test: replace(own.dataset.tasks[test], obs=own.dataset.tasks[test].obs + 5.0)}
    other = Setup(pooled.cfg, own.family, replace(own.dataset, tasks=moved))
    assert np.allclose(other.adaptation_data(own.test_tasks)[0].mean, test_stats.mean)
    with pytest.raises(ConfigError, match="normaliser"):
        DatasetConfig(normaliser="global")
    cfg = TrainConfig(data=str(scripted_data_path), **{**TINY, "dataset": DatasetConfig(normaliser="pooled")})
    summary = train(cfg, tmp_path / "pooled", progress=False)
    assert np.isfinite(summary["meta_test"]["return_mean"])


def test_task_prior_refuses_what_it_cannot_certify(tmp_path, scripted_data_path):
    from pbomac.running.setup import Setup

    with pytest.raises(ConfigError, match="task_prior"):
        MetaTestConfig(task_prior="context")
    base = dict(TINY, data=str(scripted_data_path))
    for change, match in (
        (dict(algo="pbomac"), "pbomac-latent's"),
        (dict(meta_test=MetaTestConfig(task_prior="norm")), "adapt_objective 'bound'"),
        (dict(meta_test=MetaTestConfig(task_prior="norm", adapt_objective="bound", adapt_data="online")), "offline"),
    ):
        cfg = TrainConfig(**{**base, "meta_test": MetaTestConfig(task_prior="norm", adapt_objective="bound"), **change})
        with pytest.raises(ConfigError, match=match):
            Setup.build(cfg)


def test_evaluate_with_a_task_prior_from_the_command_line(latent_run):
    from pbomac import cli

    run, _ = latent_run
    argv = ["evaluate", str(run), "--task-prior", "norm", "--adapt-objective", "bound", "--num-evals", "2"]
    assert cli.main([*argv, "--latent", "prior_fit_steps=20"]) == 0
    (found,) = [p for p in run.glob("*/certificate.json") if "task_prior-norm" in p.parent.name]
    cert = json.loads(found.read_text())
    assert "normaliser split" in cert["posterior_over"]
    assert {"task_prior", "prior_fit_steps", "adapt_objective"} <= {c["name"] for c in cert["choices"]}
    summary = json.loads((found.parent / "summary.json").read_text())
    assert summary["objective"]["task_prior"] == "norm" and summary["objective"]["prior_fit_steps"] == 20


def test_a_choice_named_again_replaces_the_runs_only_if_it_pays_no_less():
    from pbomac.running.reload import renewed_choices

    run = ({"name": "looks", "candidates": 3, "chosen_on": "x"}, {"name": "shape", "candidates": 4, "tasks": [7]})
    looks4 = {"name": "looks", "candidates": 4, "chosen_on": "y"}
    assert renewed_choices(run, (looks4,)) == run[1:]
    assert renewed_choices(run, ({"name": "other", "candidates": 2},)) == run
    for cheaper in ({"name": "looks", "candidates": 2}, {"name": "looks", "candidates": 9, "tasks": [7, 8]}):
        with pytest.raises(ConfigError, match="pay no less"):
            renewed_choices(run, (cheaper,))
    assert renewed_choices(run, ({"name": "shape", "candidates": 4, "tasks": [8]},)) == run[:1]
