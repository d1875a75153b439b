"""Presets ship inside the package (pbomac.presets): train presets and experiment specs by name,
from any working directory; paths keep working as paths."""

from __future__ import annotations

import json
import tomllib
from fnmatch import fnmatch
from importlib import resources
from pathlib import Path

import pytest

from pbomac import cli
from pbomac.errors import ConfigError
from pbomac.presets import config_path, experiment_specs, spec_path, train_presets
from pbomac.running import experiment as ex
from pbomac.running.config import resolve

REPO = Path(__file__).resolve().parents[1]
PRESETS = REPO / "src" / "pbomac" / "presets"


def fake_data(env: str) -> str:
    return f"/data/{env}"


def test_the_package_holds_the_presets_and_configs_links_to_them():
    root = resources.files("pbomac.presets")
    names = {p.name for p in root.iterdir()}
    assert {"point-robot-wind.json", "cheetah-vel.json", "experiments"} <= names
    assert {"figure3-point-robot-wind.json", "figure3-cpu.json"} <= {
        p.name for p in root.joinpath("experiments").iterdir()
    }
    assert "point-robot-wind" in train_presets() and "figure3-point-robot-wind" in experiment_specs()
    # the wheel carries what pyproject's package-data globs match: every preset and spec
    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["pbomac.presets"]
    files = [p.relative_to(PRESETS).as_posix() for p in PRESETS.rglob("*.json")]
    assert len(files) == len(train_presets()) + len(experiment_specs())
    assert all(any(fnmatch(f, g) and f.count("/") == g.count("/") for g in globs) for f in files)
    # configs/ is no copy: a link, so configs/NAME.json paths (docs, results) keep working
    link = REPO / "configs"
    assert link.is_symlink() and link.resolve() == PRESETS.resolve()


def test_train_preset_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = cli.build_parser().parse_args(["train", "--out", "run", "--config", "point-robot-wind", "--steps", "8"])
    cfg = resolve(args)
    assert (cfg.env, cfg.steps, cfg.td3bc.hidden) == ("point-robot-wind", 8, (64, 64))
    assert config_path("cheetah-vel") == PRESETS / "cheetah-vel.json"


def test_paths_stay_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # a .json suffix or a slash makes a path, even if a preset has that stem
    assert config_path("point-robot-wind.json") == Path("point-robot-wind.json")
    assert config_path("sub/point-robot-wind") == Path("sub/point-robot-wind")
    # an existing file of a preset's name wins over the preset
    (tmp_path / "point-robot-wind").write_text(json.dumps({"env": "point-robot-wind", "steps": 4}))
    assert config_path("point-robot-wind") == Path("point-robot-wind")
    args = cli.build_parser().parse_args(["train", "--out", "run", "--config", "point-robot-wind"])
    assert resolve(args).steps == 4
    # a folder of a preset's name (a run directory, say) does not hide the preset
    (tmp_path / "cheetah-vel").mkdir()
    assert config_path("cheetah-vel") == PRESETS / "cheetah-vel.json"
    # the repository's link still works as a path from the repository root
    monkeypatch.chdir(REPO)
    assert config_path("configs/point-robot-wind.json").read_text() == config_path("point-robot-wind").read_text()


def test_unknown_names_give_one_clear_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"no train preset 'nosuch' .*cheetah-vel, .*point-robot-wind"):
        config_path("nosuch")
    with pytest.raises(ConfigError, match=r"no experiment spec 'nosuch' .*figure3-point-robot-wind"):
        spec_path("nosuch")
    assert cli.main(["train", "--out", "run", "--config", "nosuch"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("pbomac: error: no train preset 'nosuch'") and "ant-dir" in err
    assert cli.main(["experiment", "nosuch", "--aggregate-only"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "figure3-cpu" in err
    spec = {"name": "x", "benchmarks": [{"id": "b", "config": "nosuch"}], "algos": ["pbomac"], "seeds": [0]}
    with pytest.raises(ConfigError, match=r"benchmarks\[0\]\.config: no train preset 'nosuch'"):
        ex.expand_spec(spec, data_fn=fake_data, check_paths=False)


def test_every_packaged_spec_expands_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in experiment_specs():
        raw = ex.load_spec(name)
        assert raw["_path"] == str(PRESETS / "experiments" / f"{name}.json")
        # the shipped specs name their train presets
        assert all(b["config"] in train_presets() for b in raw["benchmarks"]), name
        trials = ex.expand_spec(name, data_fn=fake_data, check_paths=False)  # those that need no choice
        trials += ex.expand_selection(name, data_fn=fake_data, check_paths=False)
        # data "" is the hook's; "own" (our collected data) is resolved on each worker
        assert trials and all(t["config"]["data"] in (fake_data(t["config"]["env"]), "own") for t in trials), name
    trials = ex.expand_spec("figure3-point-robot-wind", data_fn=fake_data, check_paths=False)
    assert len(trials) == 18 and trials[0]["config"]["steps"] == 4000


def test_spec_paths_resolve_against_the_cwd_then_the_spec_folder(tmp_path, monkeypatch):
    folder = tmp_path / "specs"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "mine.json").write_text(json.dumps({"env": "point-robot-wind", "steps": 10}))
    spec = {
        "name": "mine",
        "base": "point-robot-wind",
        "benchmarks": [{"id": "b", "config": "sub/mine.json"}],
        "algos": ["pbomac"],
        "seeds": [0],
    }
    (folder / "spec.json").write_text(json.dumps(spec))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    [trial] = ex.expand_spec(folder / "spec.json", data_fn=fake_data, check_paths=False)
    assert trial["config"]["steps"] == 10 and trial["config"]["td3bc"]["hidden"] == [64, 64]  # base: the preset
    # a file of that relative path under the working directory comes first (as before)
    (elsewhere / "sub").mkdir()
    (elsewhere / "sub" / "mine.json").write_text(json.dumps({"env": "point-robot-wind", "steps": 12}))
    [trial] = ex.expand_spec(folder / "spec.json", data_fn=fake_data, check_paths=False)
    assert trial["config"]["steps"] == 12
    # a spec given as a dict has no folder: its relative paths resolve against the working directory only
    (elsewhere / "sub" / "mine.json").unlink()
    with pytest.raises(ConfigError, match=r"benchmarks\[0\]\.config: .*no such config file"):
        ex.expand_spec(spec, data_fn=fake_data, check_paths=False)


def test_presets_command_lists_both_kinds(capsys):
    assert cli.main(["presets"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in train_presets() + experiment_specs())


FIRST_PICK = {"lambda_ratio (first pick)": 4, "adapt_steps (first pick)": 2}  # on cheetah-vel tasks 10-14


def _fake_selection(spec: dict) -> dict:
    """A selection of every select block of ``spec``: the first grid point, chosen on tasks 7-9."""
    groups = []
    for block in spec["select"]:
        for algo in block["algos"]:
            for bench in block["benchmarks"]:
                env = next(b for b in spec["benchmarks"] if b["id"] == bench).get("config")
                group = {
                    "algo": algo,
                    "benchmark": bench,
                    "env": "cheetah-vel" if env == "cheetah-vel" else env,
                    "grid": block["vary"],
                    "metric": block["metric"],
                    "chosen": {k: v[0] for k, v in block["vary"].items()},
                    "validation_task_ids": [7, 8, 9],
                }
                groups.append(group)
                groups += [{**group, "benchmark": t, "applied_from": bench} for t in block["apply_to"]]
    return {"groups": groups}


def test_settings_first_picked_on_cheetah_vel_meta_test_tasks_keep_paying():
    """Half-Cheetah-Vel's lambda_ratio and adaptation budget were first picked on its meta-test
    tasks 10-14 among {1, 8, 64, 512} x {200, 2000}, before the validation grids existed: every
    preset and packaged trial certified on those tasks pays ln 4 + ln 2 for them, selected trials
    included (a selection on validation tasks replaces a recorded validation choice, not that one);
    on Fwd-Back the record is free (another benchmark's tasks)."""
    import math
    from types import SimpleNamespace

    from pbomac.running.certificate import choices_cost
    from pbomac.running.config import config_from_json, load_config_file

    tasks = (10, 11, 12, 13, 14)
    cfg = config_from_json(load_config_file(config_path("cheetah-vel")))
    rows, cost = choices_cost(SimpleNamespace(cfg=cfg, test_tasks=tasks))
    assert {r["name"]: r["candidates"] for r in rows if r["cost_nats"] > 0} == FIRST_PICK
    assert cost == pytest.approx(math.log(8))
    for name in ("cheetah-dir", "ant-dir"):
        cfg = config_from_json(load_config_file(config_path(name)))
        assert FIRST_PICK.keys() <= {c["name"] for c in cfg.certificate.choices}
        assert choices_cost(SimpleNamespace(cfg=cfg, test_tasks=(0, 1)))[1] == 0.0
    checked = set()
    for name in experiment_specs():
        spec = ex.validate_spec(ex.load_spec(name))
        trials = ex.expand_spec(spec, data_fn=fake_data, check_paths=False, selection=_fake_selection(spec))
        for t in trials:
            c = t["config"]
            if c["env"] != "cheetah-vel" or c["env_options"] or c["test_tasks"] or c["validation_tasks"]:
                continue
            _, cost = choices_cost(SimpleNamespace(cfg=config_from_json(c), test_tasks=tasks))
            assert cost >= math.log(8) - 1e-12, (name, t["id"], c["certificate"]["choices"])
            checked.add(name)
    assert checked == {
        "few-shot",
        "figure3-cpu",
        "figure3-mujoco",
        "fwd-back-adaptation",
        "fwd-back-capacity",
        "overfitting-cheetah-vel",
        "pbomac-adaptation",
    }


def test_the_half_cheetah_vel_latent_accounts_pay_every_look():
    """The Half-Cheetah-Vel latent presets fit each test task's own prior (chosen on validation tasks
    7-9: free) and pay ln 4 for the four statements made on their meta-test tasks; the 100-task
    preset's own-prior step size, chosen on tasks 50-59, is free on its meta-test tasks. The carve-out
    30-49 (results/latent/) meta-trains on the other 60 training tasks and pays ln 6 for its sixth
    look (the fit's step size, noise and start weight chosen on 50-59, its step count on another
    validation run, after its earlier statements were seen)."""
    import math
    from types import SimpleNamespace

    from pbomac.envs import get_family
    from pbomac.running.certificate import choices_cost
    from pbomac.running.config import config_from_json, load_config_file
    from pbomac.running.setup import run_tasks

    for name, tasks in (("cheetah-vel-latent", tuple(range(10, 15))), ("cheetah-vel-100-latent", tuple(range(60, 80)))):
        cfg = config_from_json(load_config_file(config_path(name)))
        assert cfg.meta_test.task_prior == "norm"
        rows, _ = choices_cost(SimpleNamespace(cfg=cfg, test_tasks=tasks))
        paid = {r["name"]: r["cost_nats"] for r in rows}
        assert paid["looks"] == pytest.approx(math.log(4)) and paid["task_prior"] == 0.0
        assert cfg.latent.prior_fit_lr == (1e-4 if name == "cheetah-vel-100-latent" else 3e-5)
        assert paid.get("prior_fit_lr", 0.0) == 0.0 and paid.get("prior_fit_obs_noise", 0.0) == 0.0
        if name == "cheetah-vel-100-latent":  # chosen on a run that read tasks 0-59: free on 60-79, paid on 30-49
            rows, _ = choices_cost(SimpleNamespace(cfg=cfg, test_tasks=tuple(range(30, 50))))
            assert {r["name"]: r["cost_nats"] for r in rows}["prior_fit_lr"] == pytest.approx(math.log(3))
        assert cfg.latent.prior_fit_start_copies == (4 if name == "cheetah-vel-100-latent" else 0)
    cfg = config_from_json(load_config_file(REPO / "results" / "latent" / "cheetah-vel-100-latent-tasks30-49.json"))
    train, test = run_tasks(cfg, get_family(cfg.env, **cfg.env_options))
    assert test == tuple(range(30, 50)) and train == tuple(range(30)) + tuple(range(50, 80))
    rows, _ = choices_cost(SimpleNamespace(cfg=cfg, test_tasks=test))
    paid = {r["name"]: r["cost_nats"] for r in rows}
    assert paid["looks"] == pytest.approx(math.log(7))
    # its own-prior fit chosen again on validation runs that read no task of 30-49 (0-29, 60-79 -> 50-59;
    # 50 tasks of 0-29 and 50-79 -> 8, 14, 28, 53, 54, 56-58, 60, 77)
    fit_choices = ("prior_fit_lr", "prior_fit_obs_noise", "prior_fit_start_copies", "prior_fit_neighbours")
    fit_choices += ("prior_fit_steps", "prior_fit_start_steps", "prior_fit_ensemble", "prior_fit_q_weight")
    fit_choices += ("normaliser",)  # one normaliser for every task, chosen on the same validation run
    assert cfg.latent.prior_fit_steps == 15000 and all(n in paid for n in fit_choices)
    assert cfg.dataset.normaliser == "pooled"
    assert all(paid[n] == 0.0 for n in fit_choices)
    assert all(not set(r["tasks"]) & set(range(30, 50)) for r in rows if r["name"] in fit_choices)
    latent = cfg.latent
    assert cfg.meta_test.task_prior == "norm" and latent.prior_fit_neighbours == 0
    assert (latent.prior_fit_lr, latent.prior_fit_obs_noise, latent.prior_fit_start_copies) == (3e-4, 0.1, 4)
