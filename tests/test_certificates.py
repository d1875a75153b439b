"""The PAC-Bayes-kl certificates: kl inversion, Maurer's constant, the Monte-Carlo correction,
per-task and transfer certificates of a trained run, their validity checks."""

import json
import math
from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from pbomac.algos import certified
from pbomac.algos import pbomac as pb
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.bounds.kl import (
    cover_log_xi,
    kl_bernoulli,
    kl_inverse,
    kl_inverse_jax,
    log_xi,
    monte_carlo_upper,
    pac_bayes_kl,
)
from pbomac.running.config import CertificateConfig, MetaTestConfig, TrainConfig

TINY = dict(
    steps_per_call=50,
    eval_every=50,
    td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
    meta_test=MetaTestConfig(random_episodes=2, eval_train_tasks=False, num_evals=2, final_episodes=2, adapt_steps=4),
)


def reference_kl_inverse(q, c):
    """``sup{p in [q, 1] : kl(q||p) <= c}`` by Brent's method on ``kl(q||p) - c``."""
    if kl_bernoulli(q, 1 - 1e-15) <= c:
        return 1.0
    return brentq(lambda p: kl_bernoulli(q, p) - c, q, 1 - 1e-15, xtol=1e-15)


@pytest.mark.parametrize("q", [0.0, 1e-4, 0.01, 0.1, 0.37, 0.8, 0.999])
@pytest.mark.parametrize("c", [0.0, 1e-3, 0.05, 0.5, 3.0])
def test_kl_inverse_against_a_root_finder(q, c):
    p = kl_inverse(q, c)
    assert p == pytest.approx(reference_kl_inverse(q, c), abs=1e-8)  # kl is flat (quadratic) at p = q
    assert p >= q and (p == 1.0 or kl_bernoulli(q, p) >= c - 1e-9)


def test_kl_inverse_known_values_and_monotonicity():
    for c in (0.01, 0.1, 1.0):
        assert kl_inverse(0.0, c) == pytest.approx(1 - math.exp(-c), rel=1e-12)  # kl(0||p) = -ln(1 - p)
    assert kl_inverse(0.3, 0.0) == pytest.approx(0.3, abs=1e-8) and kl_inverse(1.0, 0.2) == 1.0
    grid = np.linspace(0, 1, 21)
    assert all(np.diff([kl_inverse(q, 0.1) for q in grid]) >= 0)
    assert all(np.diff([kl_inverse(0.2, c) for c in np.linspace(0, 2, 21)]) >= 0)
    with pytest.raises(ValueError):
        kl_inverse(1.2, 0.1)
    with pytest.raises(ValueError):
        kl_inverse(0.2, -1.0)


def test_kl_inverse_jax_value_and_gradient():
    for q, c in [(0.1, 0.05), (0.01, 0.3), (0.4, 0.02)]:
        assert float(kl_inverse_jax(jnp.float32(q), jnp.float32(c))) == pytest.approx(kl_inverse(q, c), abs=2e-6)
        dq, dc = jax.grad(kl_inverse_jax, argnums=(0, 1))(q, c)
        h = 1e-6
        assert float(dq) == pytest.approx((kl_inverse(q + h, c) - kl_inverse(q - h, c)) / (2 * h), rel=2e-3)
        assert float(dc) == pytest.approx((kl_inverse(q, c + h) - kl_inverse(q, c - h)) / (2 * h), rel=2e-3)


def test_kl_inverse_jax_gradient_is_finite_where_the_bound_saturates():
    for q, c in [(0.77, 5.0), (0.999, 0.5), (0.0, 50.0)]:
        dq, dc = jax.grad(kl_inverse_jax, argnums=(0, 1))(jnp.float32(q), jnp.float32(c))
        assert np.isfinite(float(dq)) and np.isfinite(float(dc))
        assert float(kl_inverse_jax(jnp.float32(q), jnp.float32(c))) == pytest.approx(kl_inverse(q, c), abs=1e-5)


def test_maurer_constant():
    assert math.exp(log_xi(1)) == pytest.approx(2.0) and math.exp(log_xi(2)) == pytest.approx(2.5)
    for m in (8, 9, 20, 140, 1000, 5000):
        assert math.sqrt(m) <= math.exp(log_xi(m)) <= 2 * math.sqrt(m)
    # a cover of equal sets has the constant of one set; unequal sets average xi with weights w_j / W
    assert cover_log_xi([35] * 20, np.ones(20)) == pytest.approx(log_xi(35))
    mixed = cover_log_xi([10, 40], [1.0, 3.0])
    assert mixed == pytest.approx(math.log(0.25 * math.exp(log_xi(10)) + 0.75 * math.exp(log_xi(40))))


def _violation_rate(bound_fn, p, trials, rng):
    return np.mean([bound_fn(rng) < p for _ in range(trials)])


def test_monte_carlo_correction_covers_the_gibbs_risk():
    """``kl^-1(mean of L draws, ln(1/delta)/L)`` lies above the true mean in >= 1 - delta of repeats."""
    rng = np.random.default_rng(0)
    delta, L = 0.1, 200
    for p in (0.02, 0.3):
        rate = _violation_rate(lambda r: monte_carlo_upper(r.binomial(L, p) / L, L, delta), p, 2000, rng)
        assert rate <= delta
    assert monte_carlo_upper(0.0, 10_000, 0.001) == pytest.approx(1 - math.exp(-math.log(1000) / 10_000))
    assert monte_carlo_upper(0.1, 100, 0.05) > 0.1


def test_monte_carlo_correction_covers_independent_terms_that_differ():
    """The per-row estimate's terms are independent but not identically distributed (each row has
    its own loss distribution): the kl form still covers the mean of their means (Hoeffding 1963)."""
    rng = np.random.default_rng(2)
    delta = 0.1
    means = np.concatenate([np.full(150, 0.01), np.full(50, 0.6)])  # mean of means 0.1575
    rate = _violation_rate(
        lambda r: monte_carlo_upper(float(np.mean(r.random(means.size) < means)), means.size, delta),
        float(means.mean()),
        2000,
        rng,
    )
    assert rate <= delta


class _Rows(NamedTuple):
    obs: jax.Array
    action: jax.Array
    size: jax.Array


def _one_pass_spread(gibbs_pass):
    """The spread over keys of one pass's estimate on 2,000 identical rows."""
    return float(np.std([float(gibbs_pass(jax.random.PRNGKey(s))) for s in range(12)]))


def test_gibbs_estimates_draw_independently_for_every_row():
    """One pass of the Gibbs estimate on identical rows averages over as many draws as rows (an
    independent draw per row, so ``cert_samples * rows`` terms count in the correction): its spread
    over keys is near zero, where one draw shared by the rows would give a loss of 0 or 1."""
    from pbomac.algos import latent as lt

    rows = 2000
    obs, action = jnp.zeros((1, rows, 1)), jnp.zeros((1, rows, 1))
    data = _Rows(obs, action, jnp.array([rows]))
    net = [{"w": jnp.array([[0.0], [10.0]]), "b": jnp.zeros(1)}]  # pi(s, z) = tanh(10 z)
    posts = certified.Gaussian(jnp.zeros((1, 1)), jnp.zeros((1, 1)))  # z ~ N(0, 1)
    gibbs = lt.make_gibbs_fn(1, 1.0, 1.0)
    assert _one_pass_spread(lambda k: gibbs(net, posts, data, 0, k)) < 0.02
    weights = certified.Gaussian(
        [{"w": jnp.zeros((1, 1)), "b": jnp.zeros(1)}], [{"w": jnp.zeros((1, 1)), "b": jnp.zeros(1)}]
    )
    mask = jnp.ones(rows)
    one = lambda k: certified.gibbs_losses(weights, obs[0], action[0], mask, k, 1, 1.0, 1.0)[0]  # noqa: E731
    assert 0.2 < float(one(jax.random.PRNGKey(0))) < 0.8 and _one_pass_spread(one) < 0.02


def test_pac_bayes_kl_covers_a_fixed_hypothesis():
    """With KL = 0 (posterior = prior) the bound holds with probability >= 1 - delta (i.i.d. data)."""
    rng = np.random.default_rng(1)
    m, delta = 60, 0.1
    for p in (0.05, 0.25):
        rate = _violation_rate(lambda r: pac_bayes_kl(r.binomial(m, p) / m, 0.0, m, log_xi(m), delta), p, 2000, rng)
        assert rate <= delta / 4  # ln xi makes it conservative
    # Maurer's form: (KL + ln(2 sqrt(m)/delta)) / m is never tighter than ours
    assert pac_bayes_kl(0.1, 3.0, m, log_xi(m), delta) <= kl_inverse(0.1, (3 + math.log(2 * math.sqrt(m) / delta)) / m)


def test_certified_loss_is_a_ramp_between_two_indicators():
    d = jnp.linspace(0, 1, 101)
    g = certified.ramp_loss(d, 0.4)
    assert bool(jnp.all((d >= 0.4) <= g)) and bool(jnp.all(g <= (d > 0.2)))
    assert float(certified.ramp_loss(jnp.array(0.3), 0.4)) == pytest.approx(0.5)


def test_kl_gaussian_matches_numpy():
    td3 = TD3BCConfig(hidden=(8,))
    q = pb.init_state(jax.random.PRNGKey(0), td3, pb.PBOMACConfig(), 1, 2, 2).actor.prior
    p = pb.init_state(jax.random.PRNGKey(1), td3, pb.PBOMACConfig(log_var_init_mean=-6), 1, 2, 2).actor.prior
    flat = lambda t: np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(t)])  # noqa: E731
    mq, lq, mp, lp = flat(q.mean), flat(q.log_var), flat(p.mean), flat(p.log_var)
    ref = 0.5 * np.sum(lp - lq - 1 + (np.exp(lq) + (mq - mp) ** 2) * np.exp(-lp))
    assert float(certified.kl_gaussian(q, p)) == pytest.approx(ref, rel=1e-5)
    assert float(certified.kl_gaussian(p, p)) == pytest.approx(0.0, abs=1e-3)


# --------------------------------------------------------------------------------------------
# a trained run


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, scripted_data_path):
    from pbomac.running.train import load_run, train

    run = tmp_path_factory.mktemp("runs") / "cert"
    cfg = TrainConfig(
        env="point-robot-wind",
        data=str(scripted_data_path),
        steps=100,
        seed=0,
        certificate=CertificateConfig(cert_samples=500),
        **TINY,
    )
    summary = train(cfg, run, progress=False)
    learner, state, _ = load_run(run)
    setup = learner.setup
    setup.run_dir = run
    _LEARNERS[id(setup)] = setup, learner
    return setup, state, summary


_LEARNERS: dict = {}  # id(setup) -> (setup, its learner): one learner (and its compiled adaptation) per setup


def _learner(setup):
    from pbomac.running.learners import make_learner

    if id(setup) not in _LEARNERS or _LEARNERS[id(setup)][0] is not setup:
        _LEARNERS[id(setup)] = setup, make_learner(setup)
    return _LEARNERS[id(setup)][1]


def _certify(setup, state, key=1):
    from pbomac.running.certificate import certify_run

    adaptation = _learner(setup).adapt(state, setup.test_tasks, jax.random.PRNGKey(0))
    return certify_run(setup, state, adaptation, jax.random.PRNGKey(key))


def test_the_bound_lies_above_the_heldout_loss_on_every_test_task(tiny):
    setup, state, summary = tiny
    per_task = summary["bound"]["per_task"]
    assert [r["task"] for r in per_task] == list(setup.test_tasks)
    for r in per_task:
        assert r["valid"] and r["heldout_rows"] > 0
        assert r["heldout"] <= r["value"] <= 1
        assert r["m_eff"] == pytest.approx(r["samples"] / 20)  # whole 20-step trajectories: X* = 20
    assert summary["bound"]["heldout_below_bound"] is True
    t = summary["bound"]["transfer"]
    assert t["heldout"] <= t["value"] and t["per_task_mean"] <= t["value"]


def test_certificate_reads_no_target_network(tiny):
    """Replacing every target network by random weights changes neither certificate."""
    setup, state, _ = tiny
    rand = lambda tree, k: jax.tree.map(lambda x: jax.random.normal(k, x.shape), tree)  # noqa: E731
    scrambled = state._replace(
        actor_target=rand(state.actor_target, jax.random.PRNGKey(7)),
        critic_target=rand(state.critic_target, jax.random.PRNGKey(8)),
    )
    a, b = _certify(setup, state), _certify(setup, scrambled)
    # the adaptation (td3bc) reads the targets only through the critic; certify the same adapted
    # posteriors by adapting with the bound objective, which reads no critic at all
    assert a["paper"]["value"] != b["paper"]["value"]  # the paper's loss does read them
    bound_setup = _with(setup, meta_test={"adapt_objective": "bound"})
    a, b = _certify(bound_setup, state), _certify(bound_setup, scrambled)
    assert [r["value"] for r in a["per_task"]] == [r["value"] for r in b["per_task"]]
    assert a["transfer"]["value"] == b["transfer"]["value"]


def _with(setup, **sections):
    from pbomac.running.setup import Setup

    cfg = setup.cfg
    for name, values in sections.items():
        cfg = replace(cfg, **{name: replace(getattr(cfg, name), **values)})
    return Setup.build(cfg, dataset=setup.dataset)


def test_candidates_raise_the_bound_by_their_ln_k_share(tiny):
    setup, state, _ = tiny
    base = _certify(setup, state)
    chosen = _certify(
        _with(
            setup,
            certificate={"choices": ({"name": "lambda_ratio", "candidates": 4, "chosen_on": "validation tasks"},)},
        ),
        state,
    )
    assert chosen["choices"][0]["cost_nats"] == pytest.approx(math.log(4))
    for r0, r1 in zip(base["per_task"], chosen["per_task"], strict=True):
        assert r1["const"] == pytest.approx(r0["const"] + math.log(4))
        assert r1["value"] == pytest.approx(
            kl_inverse(r0["empirical_upper"], (r0["kl"] + r0["const"] + math.log(4)) / r0["m_eff"]), abs=1e-12
        )
        assert r1["value"] > r0["value"]
    t0, t1 = base["transfer"], chosen["transfer"]
    assert t1["kl"] == pytest.approx(t0["kl"] + math.log(4))


def test_bound_objective_is_the_certified_expression(tiny):
    """With adapt_objective 'bound' the adaptation minimises the certificate's own expression: at
    the final state, the objective's value (same units, constants, KL) equals bound_at_estimate."""
    from pbomac.running.certificate import per_task_constants

    setup, state, _ = tiny
    bound_setup = _with(setup, meta_test={"adapt_objective": "bound", "adapt_steps": 30})
    tasks = tuple(bound_setup.test_tasks)
    test = _learner(bound_setup).adapt(state, tasks, jax.random.PRNGKey(0))
    from pbomac.running.certificate import certify_run

    cert = certify_run(bound_setup, state, test, jax.random.PRNGKey(1))
    units, consts, _ = per_task_constants(bound_setup, tasks)
    assert cert["objective_vs_bound"]["adaptation"]["same"]
    for i, r in enumerate(cert["per_task"]):
        post = jax.tree.map(lambda x: x[i], test.adapted.actor.post)
        kl = certified.kl_gaussian(post, state.actor.prior)
        value = certified.task_bound(jnp.float32(r["empirical"]), kl, units[i]["units"], consts[i])
        assert float(value) == pytest.approx(r["bound_at_estimate"], abs=1e-6)
        assert r["value"] >= r["bound_at_estimate"]  # the Monte-Carlo correction is the only difference
    # the objective moved the posteriors only where the bound gains: it is no larger than at the prior
    prior_setup = _with(setup, meta_test={"adapt_objective": "bound", "adapt_steps": 0})
    at_prior = certify_run(
        prior_setup,
        state,
        _learner(prior_setup).adapt(state, tasks, jax.random.PRNGKey(0)),
        jax.random.PRNGKey(1),
    )
    assert (
        np.mean([r["bound_at_estimate"] for r in cert["per_task"]])
        <= np.mean([r["bound_at_estimate"] for r in at_prior["per_task"]]) + 1e-3
    )


def test_splits_are_disjoint_and_fixed_by_the_seed(scripted_data):
    from pbomac.data.splits import split_task

    task = scripted_data.tasks[10]
    a = split_task(task, 10, 0.1, 0.2, seed=0)[:3]  # norm, adapt, heldout (no prior part at prior_fraction 0)
    b = split_task(task, 10, 0.1, 0.2, seed=0)[:3]
    ids = [set(np.unique(p.traj_id)) for p in a]
    assert [len(s) for s in ids] == [1, 7, 2]
    assert not (ids[0] & ids[1]) and not (ids[1] & ids[2]) and not (ids[0] & ids[2])
    assert all(np.array_equal(x.obs, y.obs) for x, y in zip(a, b, strict=True))
    c = split_task(task, 10, 0.1, 0.2, seed=1)[:3]
    assert any(set(np.unique(x.traj_id)) != set(np.unique(y.traj_id)) for x, y in zip(a, c, strict=True))


def test_evaluate_on_test_tasks_held_elsewhere(tiny, tmp_path):
    """``evaluate RUN --data DIR --test-tasks A-B``: the meta-test tasks come from another folder."""
    from conftest import scripted_dataset

    from pbomac.data import save_dataset
    from pbomac.errors import ConfigError, DatasetError
    from pbomac.running.train import evaluate_run

    setup, _, _ = tiny
    other = tmp_path / "other"
    other.mkdir()
    save_dataset(scripted_dataset(n_trajectories=10, seed=5, tasks=[12, 13, 14]), other / "dataset.npz")
    summary = evaluate_run(
        setup.run_dir,
        data=str(other),
        test_tasks="12-14",
        overrides={"meta_test": {"num_evals": 1, "final_episodes": 1}},
    )
    out = setup.run_dir / "test-12-14"
    assert summary["meta_test"]["tasks"] == [12, 13, 14] and summary["test_data"] == str(other)
    cert = json.loads((out / "certificate.json").read_text())
    assert [r["task"] for r in cert["per_task"]] == [12, 13, 14] and cert["transfer"]["n_tasks"] == 3
    assert json.loads((out / "summary.json").read_text())["bound"] == cert
    with pytest.raises(ConfigError, match="overlap"):
        evaluate_run(setup.run_dir, data=str(other), test_tasks="8-12")
    with pytest.raises(DatasetError, match="meta-test task.* missing"):
        evaluate_run(setup.run_dir, data=str(other), test_tasks="10-11")


# --------------------------------------------------------------------------------------------
# return certificates (test-set bounds) and the transfer bound from held-out losses


def test_delta_shares_sum_to_one_and_split_as_documented():
    from pbomac.running.certificate import DELTA_SHARES, delta_split

    assert sum(DELTA_SHARES.values()) == pytest.approx(1.0, abs=1e-12)
    d = delta_split(0.05, 5)
    per_task = ("per_task_sample_level", "per_task_monte_carlo", "return_per_task")
    assert sum(d[k] * (5 if k in per_task else 1) for k in DELTA_SHARES) == pytest.approx(0.05)
    assert d["return_per_task"] == pytest.approx(0.05 * DELTA_SHARES["return_per_task"] / 5)


def test_return_certificate_against_a_root_finder():
    """Made-up returns on two tasks: costs by hand, kl^-1 by Brent's method (episodes: ln(1/delta)/N;
    tasks: (ln K + ln(1/delta))/n)."""
    from pbomac.bounds.returns import chernoff_kl_upper, episode_costs, return_certificate

    returns = np.array([[-10.0, 0.0, 5.0, 10.0, 12.0, 2.5], [1.0, 1.0, 3.0, -4.0, 2.0, 2.0]])
    r_random, r_data = [-10.0, -2.0], [10.0, 2.0]
    # task 10: normalised (R + 10) / 20 = 0, 0.5, 0.75, 1, 1.1 -> 1, 0.625; task 11: (R + 2) / 4
    costs = [np.array([1.0, 0.5, 0.25, 0.0, 0.0, 0.375]), np.array([0.25, 0.25, 0.0, 1.0, 0.0, 0.0])]
    for r, lo, hi, want in zip(returns, r_random, r_data, costs, strict=True):
        assert episode_costs(r, lo, hi) == pytest.approx(want)
    delta_task, delta_transfer, log_k = 0.01, 0.02, math.log(3)
    cert = return_certificate(returns, (10, 11), r_random, r_data, delta_task, delta_transfer, log_k)
    for row, c in zip(cert["per_task"], costs, strict=True):
        upper = reference_kl_inverse(c.mean(), math.log(1 / delta_task) / 6)
        assert row["lower"] == pytest.approx(1 - upper, abs=1e-9)
        assert row["mean"] == pytest.approx(1 - c.mean()) and row["episodes"] == 6
        assert row["lower"] <= row["mean"]
    assert [row["r_random"] for row in cert["per_task"]] == r_random
    assert [row["r_data"] for row in cert["per_task"]] == r_data
    mean_cost = np.mean([c.mean() for c in costs])
    upper = reference_kl_inverse(mean_cost, (log_k + math.log(1 / delta_transfer)) / 2)
    t = cert["transfer"]
    assert t["lower"] == pytest.approx(1 - upper, abs=1e-9) and t["n_tasks"] == 2
    assert t["mean"] == pytest.approx(1 - mean_cost)
    assert t["ceiling"] == pytest.approx(math.exp(-(log_k + math.log(1 / delta_transfer)) / 2))
    # a task whose data are no better than random has no scale: its cost is the step 1{R < max}
    assert list(episode_costs([0.0, 1.0, 2.0], 1.0, 1.0)) == [1.0, 0.0, 0.0]
    with pytest.raises(ValueError):
        chernoff_kl_upper([0.2, 1.5], 0.1)
    with pytest.raises(ValueError):
        return_certificate(returns[:1], (10, 11), r_random, r_data, 0.1, 0.1)


def test_return_certificate_covers_the_expected_cost():
    """Over repeats of N i.i.d. episodes, the per-task lower bound lies above the expected
    normalised return in at most a share delta of them."""
    from pbomac.bounds.returns import return_certificate

    rng = np.random.default_rng(3)
    delta, n_eps = 0.1, 40
    expected = np.mean(np.clip(rng.normal(0.6, 0.3, 2_000_000), 0, 1))  # E clip(R, 0, 1), R ~ N(0.6, 0.3)
    misses = 0
    for _ in range(1000):
        returns = rng.normal(0.6, 0.3, (1, n_eps))
        row = return_certificate(returns, (0,), [0.0], [1.0], delta, 0.5)["per_task"][0]
        misses += row["lower"] > expected
    assert misses / 1000 <= delta


def test_transfer_from_heldout_losses_against_a_hand_computed_value():
    from pbomac.running.certificate import transfer_section

    rows = [
        {"task": t, "value": v, "empirical": e, "heldout": h, "valid": True}
        for t, v, e, h in [(10, 0.5, 0.02, 0.03), (11, 0.6, 0.01, 0.05), (12, 0.4, 0.0, 0.01)]
    ]
    out = transfer_section(rows, 3, 0.0075, math.log(2), delta_heldout=0.005)
    h = out["heldout_bound"]
    c = (math.log(2) + math.log(1 / 0.005)) / 3
    assert h["value"] == pytest.approx(reference_kl_inverse(0.03, c), abs=1e-9)
    assert h["heldout_mean"] == pytest.approx(0.03) and h["valid"] and h["delta"] == 0.005
    assert h["floor"] == pytest.approx(1 - math.exp(-c))
    assert out["value"] == pytest.approx(reference_kl_inverse(0.5, (math.log(2) + math.log(1 / 0.0075)) / 3))
    # a window assumption voids the per-task route, not the held-out one; a seen task voids both
    assumed = [
        {**r, "valid": False, "assumption": "k", "valid_under_assumption": True, "why_not_valid": "k"} for r in rows
    ]
    out = transfer_section(assumed, 3, 0.0075, 0.0, delta_heldout=0.005)
    assert not out["valid"] and out["why_not_valid"] == "k" and out["heldout_bound"]["valid"]
    seen = [{**assumed[0], "valid_under_assumption": False, "why_not_valid": "seen; k"}, *assumed[1:]]
    out = transfer_section(seen, 3, 0.0075, 0.0, delta_heldout=0.005)
    assert not out["heldout_bound"]["valid"] and out["heldout_bound"]["why_not_valid"] == "seen"
    assert "heldout_bound" not in transfer_section(rows, 3, 0.0075, 0.0)  # no share given: none
    # valid per-task rows (a prior split of these tasks: a data-dependent prior) still void the task level
    out = transfer_section(rows, 3, 0.0075, 0.0, delta_heldout=0.005, prior_saw=[10, 11, 12])
    assert not out["valid"] and not out["heldout_bound"]["valid"] and "not independent" in out["why_not_valid"]


def _poisson_binomial(p) -> np.ndarray:
    """The exact distribution of a sum of independent Bernoulli(p_i) variables."""
    pmf = np.array([1.0])
    for pi in p:
        pmf = np.convolve(pmf, [1 - pi, pi])
    return pmf


def _maurer_moment(pmf: np.ndarray, mean: float) -> float:
    """``E exp(m kl(S / m || mean))`` for ``S`` with distribution ``pmf`` on ``0..m``."""
    m = len(pmf) - 1
    return float(np.sum(pmf * np.exp(m * kl_bernoulli(np.arange(m + 1) / m, mean))))


def test_maurer_lemma_per_sub_dataset_needs_its_own_mean():
    """docs/certificates.md (A) step 4: ``E exp(|C_j| kl(e_hat_j || e_j)) <= xi(|C_j|)`` holds for
    independent losses of different means at their average ``e_j`` (Hoeffding 1956), exactly; at a
    mean other than the sub-dataset's own (the pooled ``e`` of every step) it does not, so steps 1-2
    must compare each ``e_hat_j`` with ``e_j``, not with ``e``."""
    m = 25
    p = np.linspace(0.02, 0.7, m)  # independent, not identically distributed
    assert _maurer_moment(_poisson_binomial(p), p.mean()) <= math.exp(log_xi(m)) * (1 + 1e-12)
    # two sub-datasets (steps) of i.i.d. losses with means 0.1 and 0.4; the pooled mean is 0.25
    at_own = _maurer_moment(_poisson_binomial([0.1] * m), 0.1)
    at_pooled = _maurer_moment(_poisson_binomial([0.1] * m), 0.25)
    assert at_own == pytest.approx(math.exp(log_xi(m)), rel=1e-9) and at_pooled > 10 * math.exp(log_xi(m))


def test_per_task_bound_covers_trajectories_whose_steps_differ():
    """The chromatic bound at a fixed hypothesis (KL = 0) over dependent trajectories whose steps
    have different loss rates (cliques: one sub-dataset per step, m_eff = trajectories) lies above
    the expected loss averaged over the steps in at least 1 - delta of repeats."""
    rng = np.random.default_rng(5)
    steps, n_traj, delta = 4, 30, 0.1
    rates = np.array([0.05, 0.15, 0.3, 0.5])
    misses = 0
    for _ in range(2000):
        u = rng.uniform(size=(n_traj, 1))  # one draw per trajectory: its steps' losses are dependent
        losses = (u < rates).astype(float)
        bound = pac_bayes_kl(losses.mean(), 0.0, n_traj, cover_log_xi([n_traj] * steps, np.ones(steps)), delta)
        misses += bound < rates.mean()
    assert misses / 2000 <= delta
