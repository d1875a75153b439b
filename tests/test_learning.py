"""Learning checks: PBOMAC must beat the random policy by a wide margin, and (slow) match the data."""

import pytest
from conftest import OFFICIAL, POINT_ROBOT_DATA, needs_official

from pbomac.algos import pbomac as pb
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.running.config import MetaTestConfig, TrainConfig
from pbomac.running.train import train


def test_short_run_beats_random_by_a_wide_margin(tmp_path, scripted_data_path):
    cfg = TrainConfig(
        env="point-robot-wind",
        data=str(scripted_data_path),
        steps=1000,
        steps_per_call=250,
        eval_every=500,
        td3bc=TD3BCConfig(hidden=(64, 64)),
        meta_test=MetaTestConfig(eval_train_tasks=False, random_episodes=5, num_evals=2, final_episodes=2),
    )
    s = train(cfg, tmp_path / "run", progress=False)
    random, test = s["random"]["return_mean"], s["meta_test"]["return_mean"]
    assert random < -15
    assert test > random + 10, (test, random)
    assert test > -4.0, test  # the scripted noisy expert itself scores about -7.3


def test_latent_short_run_beats_random_and_the_data(tmp_path, scripted_data_path):
    """pbomac-latent (networks frozen at meta-test, only Q(z) fitted) on the same budget: far above the
    random policy, above the noisy scripted expert, and its Gibbs policy too."""
    cfg = TrainConfig(
        algo="pbomac-latent",
        env="point-robot-wind",
        data=str(scripted_data_path),
        steps=1000,
        steps_per_call=250,
        eval_every=1000,
        td3bc=TD3BCConfig(hidden=(64, 64)),
        meta_test=MetaTestConfig(
            eval_train_tasks=False, random_episodes=5, num_evals=2, final_episodes=5, adapt_steps=200
        ),
    )
    s = train(cfg, tmp_path / "run", progress=False)
    random, test = s["random"]["return_mean"], s["meta_test"]["return_mean"]
    assert test > random + 10, (test, random)
    assert test > s["behaviour"]["return_mean"], (test, s["behaviour"]["return_mean"])
    assert s["meta_test"]["gibbs"]["return_mean"] > random + 10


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


@pytest.mark.slow
@needs_official(OFFICIAL / "cheetah_dir_new_norm")
def test_cheetah_dir_learns_from_the_authors_data(tmp_path):
    """A short MuJoCo check: 4,000 meta-steps on the authors' Half-Cheetah-Fwd-Back data take the
    meta-test return far above both the random policy and the untrained prior (about -6 and -2)."""
    cfg = TrainConfig(
        env="cheetah-dir",
        data=str(OFFICIAL / "cheetah_dir_new_norm"),
        steps=4000,
        steps_per_call=500,
        eval_every=4000,
        td3bc=TD3BCConfig(hidden=(64, 64), decay_step=50000),
        pbomac=pb.PBOMACConfig(log_var_init_mean=-6.0),
        meta_test=MetaTestConfig(
            eval_train_tasks=False, random_episodes=4, num_evals=3, final_episodes=3, adapt_steps=200
        ),
    )
    s = train(cfg, tmp_path / "run", progress=False)
    test, random = s["meta_test"]["return_mean"], s["random"]["return_mean"]
    assert test > random + 150 and test > 150, (test, random)


@pytest.mark.slow
def test_reach_success_rate_far_above_random(tmp_path):
    """MetaWorld Reach: PBOMAC on a little scripted-expert data (5 trajectories per task) reaches
    the held-out targets far more often than the random policy, and scores a higher return."""
    import warnings

    from pbomac.data.scripted import collect_scripted
    from pbomac.envs import get_family

    options = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        collect_scripted(get_family("metaworld-reach", **options), tmp_path / "data", n_trajectories=5, seed=0)
        cfg = TrainConfig(
            env="metaworld-reach",
            env_options=options,
            data=str(tmp_path / "data"),
            steps=5000,
            steps_per_call=500,
            eval_every=5000,
            td3bc=TD3BCConfig(hidden=(64, 64)),
            meta_test=MetaTestConfig(
                eval_train_tasks=False, random_episodes=4, num_evals=4, final_episodes=4, adapt_steps=100
            ),
        )
        s = train(cfg, tmp_path / "run", progress=False)
    test, random = s["meta_test"], s["random"]
    assert test["success_rate"] >= random["success_rate"] + 0.5, (test["success_rate"], random["success_rate"])
    assert test["return_mean"] > random["return_mean"] + 200, (test["return_mean"], random["return_mean"])
