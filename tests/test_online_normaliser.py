"""After online adaptation the certificate reads the normaliser the deployed policy uses (the
training tasks' average), not the norm split's, which that policy never sees."""

import jax
import jax.numpy as jnp
import numpy as np

from pbomac.algos.td3bc import ObsStats, TD3BCConfig
from pbomac.running.certificate import per_task_section, weight_posterior
from pbomac.running.config import MetaTestConfig, TrainConfig
from pbomac.running.train import load_run, train


def test_online_adaptation_certifies_the_deployed_normaliser(tmp_path, scripted_data_path):
    cfg = TrainConfig(
        env="point-robot-wind",
        data=str(scripted_data_path),
        steps=50,
        steps_per_call=50,
        eval_every=50,
        td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
        meta_test=MetaTestConfig(random_episodes=1, num_evals=1, final_episodes=1, adapt_steps=4),
    )
    train(cfg, tmp_path / "run", progress=False)
    learner, state, _ = load_run(
        tmp_path / "run", overrides={"meta_test": {"adapt_data": "online", "online_steps": 40}}
    )
    setup = learner.setup
    tasks = setup.test_tasks
    adaptation = learner.adapt(state, tasks, jax.random.PRNGKey(0))
    prior = setup.prior_stats
    deployed = ObsStats(jnp.repeat(prior.mean, len(tasks), 0), jnp.repeat(prior.std, len(tasks), 0))
    assert np.allclose(adaptation.stats.mean, deployed.mean)
    key = jax.random.PRNGKey(1)
    cert = learner.certificate(state, adaptation, key)
    posterior = weight_posterior(setup, state, adaptation)
    _, k_task = jax.random.split(key)
    with_deployed = per_task_section(setup, posterior, tasks, k_task, stats=deployed)["tasks"]
    with_norm_split = per_task_section(setup, posterior, tasks, k_task)["tasks"]
    got = [r["empirical"] for r in cert["per_task"]]
    assert got == [r["empirical"] for r in with_deployed]
    assert got != [r["empirical"] for r in with_norm_split]
