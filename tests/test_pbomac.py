import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.algos import pbomac as pb
from pbomac.algos import td3bc
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.envs import get_family
from pbomac.errors import ConfigError

TD3, CFG = TD3BCConfig(hidden=(16, 16), batch_size=32), pb.PBOMACConfig()


@pytest.fixture(scope="module")
def setup(scripted_data):
    fam = get_family("point-robot-wind")
    tasks = fam.train_tasks
    stats = td3bc.obs_stats(scripted_data, tasks)
    data = td3bc.task_arrays(scripted_data, tasks, stats, terminal_at_timeout=True)
    return tasks, stats, data


def _leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _field(state, name: str):
    """``state.actor.prior`` for ``"actor.prior"``."""
    for part in name.split("."):
        state = getattr(state, part)
    return state


def test_posteriors_start_at_the_prior_with_task_axis():
    state = pb.init_state(jax.random.PRNGKey(0), TD3, CFG, 4, 2, 2)
    for prior, post in ((state.actor.prior, state.actor.post), (state.critic.prior, state.critic.post)):
        for p, q in zip(jax.tree.leaves(prior), jax.tree.leaves(post), strict=True):
            assert q.shape == (4,) + p.shape
            assert np.array_equal(np.asarray(q[2]), np.asarray(p))
    assert state.critic.prior.mean[0]["w"].shape == (2, 4, 16)  # twin axis, (obs + act) inputs
    indep = pb.init_state(jax.random.PRNGKey(0), TD3, pb.PBOMACConfig(posterior_init="independent"), 4, 2, 2)
    assert not np.array_equal(indep.actor.post.mean[0]["w"][0], indep.actor.prior.mean[0]["w"])


def test_train_call_updates_all_parts(setup):
    tasks, _, data = setup
    state = pb.init_state(jax.random.PRNGKey(0), TD3, CFG, len(tasks), 2, 2)
    train = pb.make_train_fn(TD3, CFG, len(tasks), int(data.size.min()), 1.0, steps_per_call=20)
    new, metrics = train(state, data)
    assert int(new.step) == 20
    assert all(np.isfinite(float(v)) for v in metrics.values())
    for name in ("actor.prior", "actor.post", "critic.prior", "critic.post", "actor_target", "critic_target"):
        assert not _leaves_equal(_field(state, name), _field(new, name)), name
    # each task's posterior follows its own data: the posteriors are no longer identical
    w = np.asarray(new.actor.post.mean[-1]["w"])
    assert not np.allclose(w[0], w[1])
    assert metrics["critic_task_kl_term"] > 0 and metrics["critic_meta_kl_term"] > 0
    assert float(metrics["beta"]) == 1.0


def test_same_seed_same_result_and_different_seed_differs(setup):
    tasks, _, data = setup
    train = pb.make_train_fn(TD3, CFG, len(tasks), int(data.size.min()), 1.0, steps_per_call=10)
    runs = [train(pb.init_state(jax.random.PRNGKey(s), TD3, CFG, len(tasks), 2, 2), data) for s in (3, 3, 4)]
    assert _leaves_equal(runs[0][0], runs[1][0])
    assert {k: float(v) for k, v in runs[0][1].items()} == {k: float(v) for k, v in runs[1][1].items()}
    assert not _leaves_equal(runs[0][0].actor.post, runs[2][0].actor.post)


def test_adaptation_starts_at_prior_and_keeps_it_fixed(setup):
    tasks, _, data = setup
    state = pb.init_state(jax.random.PRNGKey(0), TD3, CFG, len(tasks), 2, 2)
    state, _ = pb.make_train_fn(TD3, CFG, len(tasks), 100, 1.0, 10)(state, data)
    start = pb.init_adapt_state(state, TD3, 3, jax.random.PRNGKey(1))
    assert np.array_equal(start.actor.post.mean[0]["w"][1], state.actor.prior.mean[0]["w"])
    sub = jax.tree.map(lambda x: x[:3], data)
    adapted = pb.make_adapt_fn(TD3, CFG, 3, 100, 1.0, 6)(state, sub, jax.random.PRNGKey(1))
    assert int(adapted.step) == 6
    assert _leaves_equal(adapted.actor.prior, state.actor.prior)
    assert _leaves_equal(adapted.critic.prior, state.critic.prior)
    assert not np.array_equal(adapted.actor.post.mean[0]["w"][0], state.actor.prior.mean[0]["w"])


def _bits(tree):
    return [np.asarray(x).tobytes() for x in jax.tree.leaves(tree)]


def test_adaptation_optimises_the_pair_with_the_prior_frozen_bit_exactly(setup):
    """The adaptation's optimisers update the same ``Hierarchy(post, prior)`` as meta-training, the
    prior's leaves through ``pb.frozen``: every bit of the prior stays, a ``-0.0`` included (a
    ``+0.0`` update would make it ``+0.0``); so does the bound adaptation's."""
    tasks, _, data = setup
    state = pb.init_state(jax.random.PRNGKey(0), TD3, CFG, len(tasks), 2, 2)
    state, _ = pb.make_train_fn(TD3, CFG, len(tasks), 100, 1.0, 10)(state, data)
    prior = state.actor.prior
    first = {**prior.mean[0], "b": prior.mean[0]["b"].at[0].set(-0.0)}
    state = state._replace(actor=state.actor._replace(prior=prior._replace(mean=[first, *prior.mean[1:]])))
    sub = jax.tree.map(lambda x: x[:3], data)
    start = pb.init_adapt_state(state, TD3, 3, jax.random.PRNGKey(1))
    adapted = pb.make_adapt_fn(TD3, CFG, 3, 100, 1.0, 6)(state, sub, jax.random.PRNGKey(1))
    bound = pb.make_bound_adapt_fn(TD3, 3, 1.0, 6, 0.25, [50.0] * 3, [3.0] * 3)(state, sub, jax.random.PRNGKey(1))
    for new in (adapted, bound):
        assert jax.tree.structure(new) == jax.tree.structure(start)
        assert jax.tree.structure(new.actor) == jax.tree.structure(state.actor)
        assert _bits(new.actor.prior) == _bits(state.actor.prior)
        assert _bits(new.critic.prior) == _bits(state.critic.prior)
        assert np.signbit(np.asarray(new.actor.prior.mean[0]["b"][0]))
        assert not _leaves_equal(new.actor.post, start.actor.post)


def test_adaptation_can_start_at_the_trained_posteriors_variance(setup):
    tasks, _, data = setup
    state = pb.init_state(jax.random.PRNGKey(0), TD3, CFG, len(tasks), 2, 2)
    state, _ = pb.make_train_fn(TD3, CFG, len(tasks), 100, 1.0, 10)(state, data)
    start = pb.init_adapt_state(state, TD3, 3, jax.random.PRNGKey(1), "trained-variance")
    assert np.array_equal(start.actor.post.mean[0]["w"][2], state.actor.prior.mean[0]["w"])
    want = np.asarray(state.critic.post.log_var[1]["w"]).mean(axis=0)
    np.testing.assert_allclose(np.asarray(start.critic.post.log_var[1]["w"][0]), want, rtol=1e-6)
    assert not np.allclose(want, np.asarray(state.critic.prior.log_var[1]["w"]))
    with pytest.raises(ConfigError, match="adaptation init"):
        pb.make_adapt_fn(TD3, CFG, 3, 100, 1.0, 6, init="posterior")


def test_meta_factor_schedule():
    assert float(pb.meta_factor(jnp.array(0), (10, 20))) == 1.0
    assert float(pb.meta_factor(jnp.array(10), (10, 20))) == 0.5
    assert float(pb.meta_factor(jnp.array(25), (10, 20))) == 0.25


def test_sampler_uses_only_real_rows():
    data = td3bc.TaskArrays(
        *(jnp.zeros((2, 10, 1)) for _ in range(2)),
        jnp.zeros((2, 10)),
        jnp.zeros((2, 10, 1)),
        jnp.zeros((2, 10)),
        jnp.array([3, 10]),
    )
    data = data._replace(reward=jnp.tile(jnp.arange(10.0), (2, 1)))
    batch = td3bc.sample_batch(data, jax.random.PRNGKey(0), 500)
    assert float(batch.reward[0].max()) == 2.0 and float(batch.reward[1].max()) == 9.0


def test_config_validation():
    with pytest.raises(ConfigError):
        pb.PBOMACConfig(posterior_init="random")
    with pytest.raises(ConfigError):
        pb.PBOMACConfig(delta=1.5)


def test_the_surrogate_is_the_clipped_td_error_of_each_tasks_own_critic(setup):
    """Theorem 1's surrogate, one task at a time (``lax.map``): with a near-zero posterior variance it
    is each task's mean over its real rows of ``min((Q1_i(s, a) - y_i)^2, b)``, ``y_i`` from task i's
    targets; after training the tasks' posteriors differ, so a task mixed up with another would show."""
    tasks, _, data = setup
    train = pb.make_train_fn(TD3, CFG, len(tasks), int(data.size.min()), 1.0, steps_per_call=20)
    state, _ = train(pb.init_state(jax.random.PRNGKey(0), TD3, CFG, len(tasks), 2, 2), data)
    sharp = state.critic.post._replace(
        log_var=jax.tree.map(lambda v: jnp.full_like(v, -40.0), state.critic.post.log_var)
    )
    state = state._replace(critic=state.critic._replace(post=sharp))
    b = 0.5
    got = np.asarray(pb.make_surrogate_fn(TD3, 1.0, b)(state, data, jax.random.PRNGKey(1)))
    for i in range(len(tasks)):
        one = jax.tree.map(lambda x: x[i], (state.critic.post.mean, state.actor_target, state.critic_target))
        n = int(data.size[i])
        obs, act, rew, nxt, done = (
            np.asarray(x[i][:n]) for x in (data.obs, data.action, data.reward, data.next_obs, data.done)
        )
        nq = td3bc.twin_q(one[2], nxt, td3bc.actor(one[1], nxt, 1.0))
        y = td3bc.td_target(rew, done, nq[0], nq[1], TD3.gamma)
        q1 = td3bc.twin_q(one[0], obs, act)[0]
        assert got[i] == pytest.approx(float(jnp.mean(jnp.minimum(jnp.square(q1 - y), b))), rel=1e-4, abs=1e-6)
