import argparse
import json
from pathlib import Path

import pytest

from pbomac.errors import ConfigError
from pbomac.running.config import TrainConfig, add_config_flags, config_from_json, load_config_file, resolve, to_dict

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.json"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_preset_loads(path):
    cfg = config_from_json(load_config_file(path))
    assert cfg.env and cfg.steps > 0
    assert config_from_json(to_dict(cfg)) == cfg


def test_paper_preset_has_the_paper_size():
    cfg = config_from_json(load_config_file(Path(CONFIGS[0]).parent / "point-robot-wind-paper.json"))
    assert cfg.pbomac.hidden == (300, 300, 300) and cfg.pbomac.batch_size == 256


def _parse(argv):
    p = argparse.ArgumentParser()
    p.add_argument("--config")
    add_config_flags(p)
    return p.parse_args(argv)


def test_precedence_defaults_file_flags(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"steps": 500, "pbomac": {"alpha": 0.5, "hidden": [8, 8]}}))
    cfg = resolve(_parse(["--config", str(f), "--hidden", "4,4", "--no-eval-train-tasks"]))
    assert cfg.steps == 500 and cfg.pbomac.alpha == 0.5 and cfg.pbomac.hidden == (4, 4)
    assert cfg.eval_train_tasks is False
    assert cfg.pbomac.kappa_prior == TrainConfig().pbomac.kappa_prior


@pytest.mark.parametrize(
    "data,match",
    [
        ({"stepz": 3}, "stepz"),
        ({"steps": "many"}, "expected an integer"),
        ({"pbomac": {"hidden": "64"}}, "pbomac.hidden"),
        ({"steps": 333}, "multiple of policy_freq.*try 332 or 334"),
        ({"adapt": "sideways"}, "adapt"),
    ],
)
def test_bad_configs_raise_config_error(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_json(data)


@pytest.mark.parametrize(
    "env, decay, schedule, num_evals, snap",
    [
        ("cheetah-vel", 20000, (10000, 20000, 40000), 4, 3),
        ("cheetah-dir", 50000, (2000, 10000, 20000, 40000), 10, 20),
        ("ant-dir", 50000, (25000, 50000, 75000, 100000), 4, 20),
    ],
)
def test_mujoco_paper_presets_have_the_authors_hyperparameters(env, decay, schedule, num_evals, snap):
    """BENCHMARKS.md 7.2: 400k meta-steps, (300, 300, 300) stochastic layers, per-env schedules."""
    folder = Path(CONFIGS[0]).parent
    cfg = config_from_json(load_config_file(folder / f"{env}-paper.json"))
    p = cfg.pbomac
    assert cfg.env == env and cfg.steps == 400_000 and p.hidden == (300, 300, 300) and p.batch_size == 256
    assert (p.decay_step, p.meta_schedule, p.num_evals, p.snap_iter_nums) == (decay, schedule, num_evals, snap)
    assert (p.lr, p.gamma, p.tau, p.alpha, p.kappa_prior, p.kappa_post, p.delta) == (
        3e-4,
        0.99,
        0.005,
        0.1,
        2000.0,
        1e-3,
        0.1,
    )
    assert p.lambda_ratio == 1.0  # Theorem 1 as the paper states it
    cpu = config_from_json(load_config_file(folder / f"{env}.json"))
    assert cpu.env == env and cpu.pbomac.decay_step == decay and cpu.pbomac.meta_schedule == schedule
    assert cpu.pbomac.lambda_ratio == {"cheetah-vel": 64.0}.get(env, 1.0)  # results/mujoco/README.md


@pytest.mark.parametrize("task", ["reach", "door-close", "drawer-open"])
def test_metaworld_presets_load(task):
    """The paper's size (appendix C.4 gives no other values: the authors' defaults, THEORY.md) and a
    CPU preset for each MetaWorld benchmark; both meta-test with several episodes."""
    folder = Path(CONFIGS[0]).parent
    paper = config_from_json(load_config_file(folder / f"metaworld-{task}-paper.json"))
    cpu = config_from_json(load_config_file(folder / f"metaworld-{task}.json"))
    assert paper.env == cpu.env == f"metaworld-{task}"
    assert paper.steps == 400_000 and paper.pbomac.hidden == (300, 300, 300) and paper.pbomac.snap_iter_nums == 20
    assert cpu.pbomac.hidden == (64, 64) and cpu.steps <= 50_000 and cpu.pbomac.num_evals >= 3
