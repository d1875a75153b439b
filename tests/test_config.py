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


@pytest.mark.parametrize("data,match", [
    ({"stepz": 3}, "stepz"),
    ({"steps": "many"}, "expected an integer"),
    ({"pbomac": {"hidden": "64"}}, "pbomac.hidden"),
    ({"steps": 333}, "multiple of steps_per_call"),
    ({"adapt": "sideways"}, "adapt"),
])
def test_bad_configs_raise_config_error(data, match):
    with pytest.raises(ConfigError, match=match):
        config_from_json(data)
