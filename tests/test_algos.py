"""The algorithm registry, PBOMAC's ablation switches and the multi-task baselines."""

import subprocess
import sys
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.algos import multitask, td3bc
from pbomac.algos import pbomac as pb
from pbomac.algos.registry import ALGORITHMS, get_algo
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.errors import ConfigError
from pbomac.running.config import TrainConfig

REQUIRED = ("pbomac", "focal", "mt-td3bc", "pretrain-finetune", "pbomac-no-task-kl", "pbomac-no-meta-kl")


def test_registry_lists_every_required_algorithm():
    assert set(REQUIRED) <= set(ALGORITHMS)
    with pytest.raises(ConfigError, match="unknown algorithm 'td4'.*pbomac"):
        get_algo("td4")
    with pytest.raises(ConfigError, match="unknown algorithm"):
        TrainConfig(algo="nope")
    proc = subprocess.run([sys.executable, "-m", "pbomac.cli", "algos", "-v"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for algo in REQUIRED:
        assert any(line.startswith(algo + " ") for line in proc.stdout.splitlines()), algo
    assert proc.stdout.count("isolates:") == len(ALGORITHMS)


def _toy_arrays(n=3, M=40, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(rng.standard_normal(s), jnp.float32)  # noqa: E731
    return td3bc.TaskArrays(
        f(n, M, obs_dim),
        jnp.tanh(f(n, M, act_dim)),
        f(n, M),
        f(n, M, obs_dim),
        jnp.zeros((n, M)),
        jnp.full((n,), M, jnp.int32),
    )


@pytest.mark.parametrize("switch", ["task_kl_term", "meta_kl_term"])
def test_ablation_switch_removes_exactly_its_term(switch):
    data = _toy_arrays()
    td3, cfg = TD3BCConfig(hidden=(8,), batch_size=16), pb.PBOMACConfig(posterior_init="independent")
    off = replace(cfg, **{switch: False})
    state = pb.init_state(jax.random.PRNGKey(0), td3, cfg, 3, 3, 2)
    coefs = pb.complexity_coefs(cfg, 3, 40)
    batch = td3bc.sample_batch(data, jax.random.PRNGKey(1), 16)
    inputs = dict(
        actor_target=state.actor_target,
        critic_target=state.critic_target,
        batch=batch,
        key=jax.random.PRNGKey(2),
        beta=1.0,
        td3=td3,
        coefs=coefs,
        max_action=1.0,
        learn_prior=True,
    )
    total_on, m_on = pb.critic_objective(state.critic, cfg=cfg, **inputs)
    total_off, m_off = pb.critic_objective(state.critic, cfg=off, **inputs)
    name = "critic_task_kl_term" if switch == "task_kl_term" else "critic_meta_kl_term"
    other = "critic_meta_kl_term" if switch == "task_kl_term" else "critic_task_kl_term"
    assert float(m_on[name]) > 0 and float(m_off[name]) == 0.0
    assert float(m_off[other]) == pytest.approx(float(m_on[other]))
    assert float(total_on - total_off) == pytest.approx(float(m_on[name]), rel=1e-4)


def test_lambda_ratio_divides_the_sample_level_weights():
    base, tempered = pb.PBOMACConfig(), pb.PBOMACConfig(lambda_ratio=8.0)
    c1, c8 = pb.complexity_coefs(base, 10, 1000), pb.complexity_coefs(tempered, 10, 1000)
    assert c8.task == pytest.approx(c1.task / 8)
    assert c8.meta == pytest.approx(1 / (8 * 10 * 1000) + 1 / 10)  # the task level (X*(D)/n) is unchanged
    with pytest.raises(ConfigError, match="lambda_ratio"):
        pb.PBOMACConfig(lambda_ratio=0.0)


def _adapted_distance(td3, cfg, data, state):
    adapted = pb.make_adapt_fn(td3, cfg, 3, 40, 1.0, 60)(state, data, jax.random.PRNGKey(5))
    d = jax.tree.map(lambda q, p: q - p[None], adapted.actor.post.mean, state.actor.prior.mean)
    return float(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(d)))


def test_a_larger_lambda_ratio_lets_adaptation_move_further_from_the_prior():
    data = _toy_arrays()
    td3, cfg = TD3BCConfig(hidden=(16,), batch_size=16, lr=1e-2), pb.PBOMACConfig(log_var_init_mean=-8.0)
    state = pb.init_state(jax.random.PRNGKey(0), td3, cfg, 3, 3, 2)
    tight, loose = (_adapted_distance(td3, replace(cfg, lambda_ratio=c), data, state) for c in (1.0, 1e3))
    assert loose > 3 * tight > 0


def test_multitask_training_and_per_task_finetuning():
    data = _toy_arrays()
    td3 = TD3BCConfig(hidden=(16, 16), batch_size=16, lr=1e-3)
    state = multitask.init_state(jax.random.PRNGKey(0), td3, 3, 2)
    train = multitask.make_train_fn(td3, 1.0, 100)
    first, m0 = train(state, data)
    trained, m1 = train(first, data)
    assert int(trained.step) == 200 and float(m1["critic_loss"]) < float(m0["critic_loss"])
    tuned = multitask.make_finetune_fn(td3, 1.0, 20)(trained, data, jax.random.PRNGKey(3))
    w = lambda tree: np.asarray(tree[0]["w"])  # noqa: E731
    assert w(tuned.actor).shape == (3,) + w(trained.actor).shape
    assert not np.allclose(w(tuned.actor)[0], w(trained.actor))  # fine-tuning moved the actor
    assert not np.allclose(w(tuned.actor)[0], w(tuned.actor)[1])  # each task on its own data
    assert np.all(np.asarray(tuned.step) == 20)
    same = multitask.make_finetune_fn(td3, 1.0, 0)(trained, data, jax.random.PRNGKey(3))
    np.testing.assert_allclose(w(same.actor)[2], w(trained.actor))
