"""Learning checks: PBOMAC must beat the random policy by a wide margin, and (slow) match the data."""

import pytest

from conftest import POINT_ROBOT_DATA, needs_official
from pbomac.algos import pbomac as pb
from pbomac.running.config import TrainConfig
from pbomac.running.train import train


def test_short_run_beats_random_by_a_wide_margin(tmp_path, scripted_data_path):
    cfg = TrainConfig(env="point-robot-wind", data=str(scripted_data_path), steps=1000, steps_per_call=250,
                      eval_every=500, eval_train_tasks=False, random_episodes=5,
                      pbomac=pb.PBOMACConfig(hidden=(64, 64), num_evals=2))
    s = train(cfg, tmp_path / "run", progress=False)
    random, test = s["random"]["return_mean"], s["meta_test"]["return_mean"]
    assert random < -15
    assert test > random + 10, (test, random)
    assert test > -4.0, test   # the scripted noisy expert itself scores about -7.3


@pytest.mark.slow
@needs_official()
def test_default_budget_reaches_the_authors_data_return(tmp_path):
    """The issue's acceptance check: on the authors' Point-Robot-Wind data, the CPU default
    reaches at least the dataset's own mean return on the meta-test tasks (about -2.3)."""
    cfg = TrainConfig(env="point-robot-wind", data=str(POINT_ROBOT_DATA))
    s = train(cfg, tmp_path / "run", progress=False)
    assert s["meta_test"]["return_mean"] >= s["behaviour"]["return_mean"], s["meta_test"]
    assert s["meta_test"]["return_mean"] > s["random"]["return_mean"] + 20


@pytest.mark.slow
def test_default_budget_beats_data_from_pbomac_collect(tmp_path):
    """The same check on our own expert data: `pbomac collect`'s default budget, then the CPU default."""
    from pbomac.data.collect import collect
    from pbomac.envs import get_family

    family = get_family("point-robot-wind")
    collect(family, tmp_path / "data", seed=1, progress=False, tasks=family.all_tasks)
    cfg = TrainConfig(env="point-robot-wind", data=str(tmp_path / "data"), seed=1)
    s = train(cfg, tmp_path / "run", progress=False)
    assert s["meta_test"]["return_mean"] >= s["behaviour"]["return_mean"], (s["meta_test"], s["behaviour"])
    assert s["meta_test"]["return_mean"] > s["random"]["return_mean"] + 20
