"""A data-dependent prior for benchmarks meta-tested on their training tasks (Fwd-Back): meta-training
reads only each task's ``prior`` split, the certified splits come from the rest, and only then is a
per-task certificate valid."""

import numpy as np
import pytest

from pbomac.algos.td3bc import TD3BCConfig
from pbomac.data.splits import split_task
from pbomac.errors import ConfigError
from pbomac.running.config import DatasetConfig, MetaTestConfig, TrainConfig
from pbomac.running.setup import Setup
from pbomac.running.train import train

ON_TRAIN = {"n_tasks": 4, "n_train": 4, "test_on_train": True}


def _ids(part):
    return set() if part is None else set(np.unique(part.traj_id).tolist())


def test_prior_split_is_disjoint_fixed_and_complete(scripted_data):
    task = scripted_data.tasks[0]
    a = split_task(task, 0, 0.1, 0.2, seed=0, prior_fraction=0.4)
    b = split_task(task, 0, 0.1, 0.2, seed=0, prior_fraction=0.4)
    parts = [_ids(p) for p in (a.prior, a.norm, a.adapt, a.heldout)]
    assert len(parts[0]) == 4 and sum(map(len, parts)) == 10 and set().union(*parts) == set(range(10))
    assert all(not (x & y) for i, x in enumerate(parts) for y in parts[i + 1 :])
    assert _ids(a.prior) == _ids(b.prior) and _ids(a.adapt) == _ids(b.adapt)
    assert split_task(task, 0, 0.1, 0.2).prior is None
    with pytest.raises(ConfigError, match="prior_fraction"):
        DatasetConfig(prior_fraction=1.0)


def _config(data, prior_fraction):
    return TrainConfig(
        algo="pbomac-latent",
        env="point-robot-wind",
        env_options=ON_TRAIN,
        data=str(data),
        steps=50,
        steps_per_call=50,
        eval_every=50,
        td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
        dataset=DatasetConfig(prior_fraction=prior_fraction),
        meta_test=MetaTestConfig(
            random_episodes=1, num_evals=1, final_episodes=1, adapt_steps=4, eval_train_tasks=False
        ),
    )


def test_meta_training_reads_only_the_prior_split(scripted_data_path):
    setup = Setup.build(_config(scripted_data_path, 0.4))
    assert set(setup.train_tasks) == set(setup.test_tasks) == set(range(4))
    assert setup.prior_split_tasks == frozenset(range(4)) and not setup.meta_trained_on_certified
    for k in setup.train_tasks:
        trained = _ids(setup.training_dataset.tasks[k])
        split = setup.split(k)
        assert trained == _ids(split.prior)
        assert not trained & (_ids(split.norm) | _ids(split.adapt) | _ids(split.heldout))
    assert setup.m(setup.train_tasks) == 4 * 20  # 4 of 10 trajectories of 20 steps
    assert setup.training_data.arrays.size.tolist() == [80] * 4


@pytest.mark.parametrize("prior_fraction, valid", [(0.4, True), (0.0, False)])
def test_certificate_valid_only_with_a_prior_split(tmp_path, scripted_data_path, prior_fraction, valid):
    summary = train(_config(scripted_data_path, prior_fraction), tmp_path / "run", progress=False)
    rows = summary["bound"]["per_task"]
    assert all(r["valid"] is valid for r in rows)
    if not valid:
        assert all("meta-trained on this task" in r["why_not_valid"] for r in rows)
    # the transfer statements need tasks independent of the prior: a prior split of them is enough to void them
    transfer = summary["bound"]["transfer"]
    assert transfer["valid"] is False and "not independent of it" in transfer["why_not_valid"]
    assert transfer["heldout_bound"]["valid"] is False
