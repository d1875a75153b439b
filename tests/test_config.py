import argparse
import dataclasses
import itertools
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
    assert cfg.td3bc.hidden == (300, 300, 300) and cfg.td3bc.batch_size == 256


def _parse(argv):
    p = argparse.ArgumentParser()
    p.add_argument("--config")
    add_config_flags(p)
    return p.parse_args(argv)


def test_precedence_defaults_file_flags(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"steps": 500, "td3bc": {"alpha": 0.5, "hidden": [8, 8]}}))
    cfg = resolve(_parse(["--config", str(f), "--hidden", "4,4", "--no-eval-train-tasks"]))
    assert cfg.steps == 500 and cfg.td3bc.alpha == 0.5 and cfg.td3bc.hidden == (4, 4)
    assert cfg.meta_test.eval_train_tasks is False
    assert cfg.pbomac.kappa_prior == TrainConfig().pbomac.kappa_prior


# a config file of the earlier layout: one "pbomac" section for TD3+BC, data, meta-test and
# certificate settings, and the meta-test's switches at the top level
LEGACY = {
    "steps": 500,
    "adapt": "online",
    "random_episodes": 3,
    "pbomac": {
        "hidden": [8, 8],
        "alpha": 2.5,
        "lambda_ratio": 8,
        "snap_iter_nums": 200,
        "snap_init_steps": 100,
        "loss_bound": 2.0,
        "sampler": "dgod",
    },
    "certificate": {"choices": [{"name": "snap_iter_nums", "candidates": 2, "chosen_on": "validation"}]},
}


def test_a_config_file_of_the_earlier_layout_loads_into_the_sections():
    cfg = config_from_json(LEGACY)
    assert cfg.td3bc.hidden == (8, 8) and cfg.td3bc.alpha == 2.5 and cfg.pbomac.lambda_ratio == 8.0
    assert (cfg.meta_test.adapt_steps, cfg.meta_test.online_steps, cfg.meta_test.adapt_data) == (200, 100, "online")
    assert cfg.meta_test.random_episodes == 3 and cfg.certificate.loss_bound == 2.0 and cfg.dataset.sampler == "dgod"
    assert cfg.certificate.choices[0]["name"] == "adapt_steps"  # the choice's name follows its field
    assert to_dict(cfg)["pbomac"].keys() == to_dict(TrainConfig())["pbomac"].keys()  # written in the new layout
    assert config_from_json(to_dict(cfg)) == cfg


def test_a_field_given_in_both_layouts_with_different_values_names_both():
    with pytest.raises(ConfigError, match=r"pbomac.hidden is now td3bc.hidden.*keep td3bc.hidden"):
        config_from_json({"pbomac": {"hidden": [8]}, "td3bc": {"hidden": [16]}})
    assert config_from_json({"pbomac": {"hidden": [8]}, "td3bc": {"hidden": [8]}}).td3bc.hidden == (8,)


def test_flags_of_renamed_fields_keep_working(tmp_path):
    f = tmp_path / "old.json"
    f.write_text(json.dumps(LEGACY))
    cfg = resolve(_parse(["--config", str(f), "--snap-iter-nums", "7", "--adapt", "offline", "--snap-init-steps", "9"]))
    assert (cfg.meta_test.adapt_steps, cfg.meta_test.adapt_data, cfg.meta_test.online_steps) == (7, "offline", 9)
    new = resolve(_parse(["--adapt-steps", "5", "--adapt-data", "online", "--online-steps", "3"]))
    assert (new.meta_test.adapt_steps, new.meta_test.adapt_data, new.meta_test.online_steps) == (5, "online", 3)


def test_each_section_holds_only_its_concern():
    """The learners take only what they use: no TD3+BC field in the PBOMAC section, no meta-test
    or data field in either (the split this layout was made for)."""
    from pbomac.algos.pbomac import PBOMACConfig
    from pbomac.algos.td3bc import TD3BCConfig
    from pbomac.running.config import SECTIONS

    names = {section: {f.name for f in dataclasses.fields(cls)} for section, cls in SECTIONS.items()}
    for a, b in itertools.combinations(names, 2):
        assert not names[a] & names[b], (a, b, names[a] & names[b])  # one flag per field, no clash
    assert {"hidden", "alpha", "policy_freq"} <= {f.name for f in dataclasses.fields(TD3BCConfig)}
    assert {"kappa_prior", "lambda_ratio", "delta"} <= {f.name for f in dataclasses.fields(PBOMACConfig)}
    top = {f.name for f in dataclasses.fields(TrainConfig)}
    assert not top & set().union(*names.values())


@pytest.mark.parametrize(
    "data,match",
    [
        ({"stepz": 3}, "stepz"),
        ({"steps": "many"}, "expected an integer"),
        ({"td3bc": {"hidden": "64"}}, "td3bc.hidden"),
        ({"pbomac": {"hidden": "64"}}, "td3bc.hidden"),
        ({"steps": 333}, "multiple of policy_freq.*try 332 or 334"),
        ({"adapt": "sideways"}, "adapt_data"),
        ({"meta_test": {"adapt_steps": -1}}, "adapt_steps must be >= 0"),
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
    p, t, mt = cfg.pbomac, cfg.td3bc, cfg.meta_test
    assert cfg.env == env and cfg.steps == 400_000 and t.hidden == (300, 300, 300) and t.batch_size == 256
    assert (t.decay_step, p.meta_schedule, mt.num_evals, mt.adapt_steps) == (decay, schedule, num_evals, snap)
    assert (t.lr, t.gamma, t.tau, t.alpha, p.kappa_prior, p.kappa_post, p.delta) == (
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
    assert cpu.env == env and cpu.td3bc.decay_step == decay and cpu.pbomac.meta_schedule == schedule
    # the CPU presets carry the settings chosen on Half-Cheetah-Vel's validation tasks 7-9, each choice recorded
    mt = cpu.meta_test
    assert (cpu.pbomac.lambda_ratio, mt.adapt_steps, mt.adapt_lambda_ratio, mt.adapt_init) == (
        64.0,
        20000,
        2048.0,
        "trained-variance",
    )
    choices = {c["name"]: c for c in cpu.certificate.choices}
    validated = {"lambda_ratio", "adapt_steps", "adapt_lambda_ratio", "adapt_init"}
    # the first picks of lambda_ratio and adapt_steps on Half-Cheetah-Vel's meta-test tasks keep paying
    assert set(choices) == validated | {"lambda_ratio (first pick)", "adapt_steps (first pick)"}
    assert all(choices[n]["tasks"] == [7, 8, 9] and "validation tasks" in choices[n]["chosen_on"] for n in validated)
    assert all(choices[f"{n} (first pick)"]["tasks"] == [10, 11, 12, 13, 14] for n in ("lambda_ratio", "adapt_steps"))


@pytest.mark.parametrize("task", ["reach", "door-close", "drawer-open"])
def test_metaworld_presets_load(task):
    """The paper's size (appendix C.4 gives no other values: the authors' defaults, docs/theory.md) and a
    CPU preset for each MetaWorld benchmark; both meta-test with several episodes."""
    folder = Path(CONFIGS[0]).parent
    paper = config_from_json(load_config_file(folder / f"metaworld-{task}-paper.json"))
    cpu = config_from_json(load_config_file(folder / f"metaworld-{task}.json"))
    assert paper.env == cpu.env == f"metaworld-{task}"
    assert paper.steps == 400_000 and paper.td3bc.hidden == (300, 300, 300) and paper.meta_test.adapt_steps == 20
    assert cpu.td3bc.hidden == (64, 64) and cpu.steps <= 50_000 and cpu.meta_test.num_evals >= 3
