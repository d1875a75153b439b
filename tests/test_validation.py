"""The validation protocol: ``validation_tasks``, the experiment ``select`` block, and choices made
on validation tasks, which the meta-test certificates do not pay for."""

import json
import math
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from pbomac.algos.td3bc import TD3BCConfig
from pbomac.envs import get_family
from pbomac.errors import ConfigError
from pbomac.running import expansion
from pbomac.running import experiment as ex
from pbomac.running.certificate import choices_cost
from pbomac.running.config import (
    CertificateConfig,
    MetaTestConfig,
    TrainConfig,
    config_from_json,
    load_config_file,
    to_dict,
)
from pbomac.running.learners import make_learner
from pbomac.running.setup import Setup, merge_datasets, run_tasks
from pbomac.running.train import train

TINY = dict(
    steps_per_call=50,
    eval_every=50,
    td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
    meta_test=MetaTestConfig(random_episodes=2, num_evals=2, final_episodes=2, adapt_steps=4),
)
PRESETS = sorted(Path("configs").glob("*.json"))


def test_validation_tasks_are_the_last_training_tasks():
    family = get_family("point-robot-wind")
    train_tasks, test = run_tasks(TrainConfig(validation_tasks=3), family)
    assert test == family.train_tasks[-3:] and train_tasks == family.train_tasks[:-3]
    assert not set(train_tasks) & set(test)
    # the limit counts among the remaining tasks; the validation tasks stay the same
    limited, test2 = run_tasks(TrainConfig(validation_tasks=3, train_task_limit=2), family)
    assert limited == family.train_tasks[:2] and test2 == test


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(validation_tasks=-1), "validation_tasks must be >= 0"),
        (dict(validation_tasks=2, test_tasks="10-12"), "exclude each other"),
    ],
)
def test_bad_validation_settings_are_config_errors(kw, match):
    with pytest.raises(ConfigError, match=match):
        TrainConfig(**kw)


def test_train_tasks_pick_among_the_training_tasks_and_leave_a_carve_out_to_test_on():
    family = get_family("cheetah-vel", n_tasks=100, n_train=80)
    cfg = TrainConfig(env="cheetah-vel", env_options={"n_tasks": 100, "n_train": 80}, train_tasks="0-29,50-79")
    train, _ = run_tasks(replace(cfg, test_tasks="30-49"), family)
    assert train == tuple(range(30)) + tuple(range(50, 80))
    with pytest.raises(ConfigError, match="overlap the meta-training"):
        run_tasks(replace(cfg, test_tasks="25-34"), family)
    with pytest.raises(ConfigError, match=r"tasks \[80, 81\] are not training tasks"):
        run_tasks(replace(cfg, train_tasks="0-10,80-81"), family)
    with pytest.raises(ConfigError, match="train_tasks must look like"):
        run_tasks(replace(cfg, train_tasks="a-b"), family)
    limited, _ = run_tasks(replace(cfg, train_task_limit=35, test_tasks="30-49"), family)
    assert limited == tuple(range(30)) + tuple(range(50, 55))


def test_validation_leaving_no_training_task_is_a_config_error():
    family = get_family("point-robot-wind")
    with pytest.raises(ConfigError, match="leaves none"):
        run_tasks(TrainConfig(validation_tasks=len(family.train_tasks)), family)
    with pytest.raises(ConfigError, match="left after 3 validation tasks"):
        run_tasks(TrainConfig(validation_tasks=3, train_task_limit=len(family.train_tasks)), family)


def test_validation_tasks_are_never_trained_on(scripted_data, scripted_data_path):
    """Replacing the validation tasks' data by other data leaves the meta-trained state unchanged."""
    from tests.conftest import scripted_dataset

    cfg = TrainConfig(
        env="point-robot-wind", data=str(scripted_data_path), steps=100, seed=0, validation_tasks=3, **TINY
    )
    base = Setup.build(cfg)
    validation = base.test_tasks
    other = scripted_dataset(n_trajectories=10, noise=0.9, seed=7, tasks=list(validation))
    swapped = Setup(cfg, base.family, merge_datasets(base.dataset, other))
    assert not np.allclose(swapped.dataset.tasks[validation[0]].action, base.dataset.tasks[validation[0]].action)

    def trained(setup):
        learner = make_learner(setup)
        state = learner.init_state(jax.random.PRNGKey(0))
        fn = learner.make_train_fn(50)
        for _ in range(2):
            state, _ = fn(state, setup.training_data.arrays)
        return jax.tree_util.tree_leaves(state)

    for a, b in zip(trained(base), trained(swapped), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert set(base.train_tasks).isdisjoint(validation)


def test_adaptation_options_change_adaptation_alone(scripted_data_path):
    """``meta_test.adapt_lambda_ratio``: unset (0), adaptation takes training's ``c`` (the paper's
    Algorithm 2); set, only adaptation's ``c`` changes, and a looser pull lets the new tasks'
    posteriors move farther from the prior. ``meta_test.adapt_init`` reaches the adaptation too."""

    def setup(c):
        meta = replace(TINY["meta_test"], adapt_lambda_ratio=c, adapt_steps=40)
        cfg = TrainConfig(
            env="point-robot-wind", data=str(scripted_data_path), steps=50, seed=0, **{**TINY, "meta_test": meta}
        )
        return Setup.build(replace(cfg, pbomac=replace(cfg.pbomac, lambda_ratio=2.0)))

    paper, loose = setup(0.0), setup(1e6)
    assert paper.adapt_pbomac == paper.pbomac and paper.adapt_pbomac.lambda_ratio == 2.0
    assert loose.pbomac == paper.pbomac and loose.adapt_pbomac.lambda_ratio == 1e6
    learner = make_learner(paper)
    state, _ = learner.make_train_fn(50)(learner.init_state(jax.random.PRNGKey(0)), paper.training_data.arrays)
    tasks = paper.test_tasks[:2]

    def distance(s):
        adapted = make_learner(s).adapt(state, tasks, jax.random.PRNGKey(1)).adapted
        return sum(
            float(np.sum((np.asarray(q) - np.asarray(p)[None]) ** 2))
            for q, p in zip(
                jax.tree.leaves(adapted.actor.post.mean), jax.tree.leaves(state.actor.prior.mean), strict=True
            )
        )

    assert distance(loose) > 1.5 * distance(paper)
    narrow = Setup(
        replace(paper.cfg, meta_test=replace(paper.cfg.meta_test, adapt_init="trained-variance")),
        paper.family,
        paper.dataset,
    )
    started = make_learner(narrow).adapt(state, tasks, jax.random.PRNGKey(1)).adapted
    as_paper = make_learner(paper).adapt(state, tasks, jax.random.PRNGKey(1)).adapted
    assert not np.allclose(
        np.asarray(started.actor.post.log_var[0]["w"]), np.asarray(as_paper.actor.post.log_var[0]["w"])
    )
    with pytest.raises(ConfigError, match="adapt_lambda_ratio"):
        MetaTestConfig(adapt_lambda_ratio=-1.0)


def test_validation_run_reports_its_role(tmp_path, scripted_data_path):
    cfg = TrainConfig(
        env="point-robot-wind",
        data=str(scripted_data_path),
        steps=50,
        seed=0,
        validation_tasks=2,
        **{**TINY, "meta_test": replace(TINY["meta_test"], eval_train_tasks=True)},
    )
    summary = train(cfg, tmp_path / "run", progress=False)
    family = get_family("point-robot-wind")
    assert summary["meta_test"]["role"] == "validation"
    assert summary["meta_test"]["tasks"] == list(family.train_tasks[-2:])
    assert set(summary["meta_train"]["tasks"]).isdisjoint(summary["meta_test"]["tasks"])
    assert summary["protocol"].startswith("validation")


@pytest.mark.parametrize("preset", PRESETS, ids=lambda p: p.stem)
def test_presets_are_unchanged_by_the_new_options_switched_off(preset):
    """The new options' defaults (no validation tasks) leave every preset, the paper's included, exactly
    as it was: same config, same task roles. A preset's choice without the tasks it looked at costs
    its union bound; those it records as made on validation tasks (the MuJoCo CPU presets' choices on
    Half-Cheetah-Vel's tasks 7-9) are free on its meta-test tasks, which they never saw; those it
    records as made on its meta-test tasks (Half-Cheetah-Vel's first picks on tasks 10-14) are paid."""
    data = load_config_file(preset)
    cfg = config_from_json(data)
    off = config_from_json({**data, "validation_tasks": 0})
    assert to_dict(off) == to_dict(cfg) and cfg.validation_tasks == 0
    family = get_family(cfg.env, **cfg.env_options)
    train_tasks, test = run_tasks(cfg, family)
    limit = cfg.train_task_limit
    assert train_tasks == (family.train_tasks[:limit] if limit else family.train_tasks)
    if not cfg.test_tasks:
        assert test == (family.train_tasks if family.test_on_train else family.test_tasks)
    setup = SimpleNamespace(cfg=cfg, test_tasks=test)
    _, cost = choices_cost(setup)
    seen = [
        c for c in cfg.certificate.choices if c.get("env", cfg.env) == cfg.env and set(c.get("tasks", test)) & set(test)
    ]
    assert all("first pick" in c["name"] for c in seen if c.get("tasks"))
    assert cost == pytest.approx(sum(math.log(c["candidates"]) for c in seen))


def test_a_choice_on_disjoint_tasks_is_free_and_on_the_certified_tasks_paid():
    choices = (
        {"name": "lambda_ratio", "candidates": 4, "chosen_on": "validation", "tasks": [7, 8, 9]},
        {"name": "snap_iter_nums", "candidates": 2, "chosen_on": "meta-test tasks", "tasks": [10, 11]},
        {"name": "eps", "candidates": 3, "chosen_on": "unknown"},
    )
    cfg = TrainConfig(certificate=CertificateConfig(choices=choices))
    rows, cost = choices_cost(SimpleNamespace(cfg=cfg, test_tasks=(10, 11, 12)))
    assert [r["cost_nats"] for r in rows] == [0.0, pytest.approx(math.log(2)), pytest.approx(math.log(3))]
    assert cost == pytest.approx(math.log(6))
    with pytest.raises(ConfigError, match="tasks"):
        CertificateConfig(choices=({"name": "x", "candidates": 2, "chosen_on": "", "tasks": ["a"]},))


# --------------------------------------------------------------------------------------------
# the experiment's select block, on a synthetic grid

SCORE = {1.0: -3.0, 8.0: -1.0, 64.0: -2.0}  # validation return of each lambda_ratio: 8 is best


def synthetic_trial(config: dict, out: str) -> dict:
    """A fake trial: the validation return is SCORE[lambda_ratio] plus a seed-dependent wobble
    that never changes the order; the certificate is best (lowest) at lambda_ratio 64."""
    cfg = config_from_json(config)
    family = get_family(cfg.env, **cfg.env_options)
    _, tasks = run_tasks(cfg, family)
    c = cfg.pbomac.lambda_ratio
    summary = {
        "env": cfg.env,
        "seed": cfg.seed,
        "config": config,
        "meta_test": {"return_mean": SCORE[c] + 0.1 * cfg.seed, "tasks": list(tasks)},
        "behaviour": {"return_mean": 0.0},
        "random": {"return_mean": -10.0},
        "bound": {"per_task": [{"value": 1 / c}, {"value": 0.5 / c}]},
    }
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "config.json").write_text(json.dumps(config))
    (Path(out) / "summary.json").write_text(json.dumps(summary))
    return summary


def select_spec(**select):
    return {
        "name": "sel",
        "benchmarks": [{"id": "prw", "config": "configs/point-robot-wind.json", "data": "/d"}],
        "algos": ["pbomac", "mt-td3bc"],
        "seeds": [0, 1],
        "select": {
            "vary": {"pbomac.lambda_ratio": [1, 8, 64]},
            "validation_tasks": 3,
            "seeds": [0, 1],
            "algos": ["pbomac"],
            **select,
        },
    }


def run_select(tmp_path, spec):
    return ex.run_experiment(spec, tmp_path, trial_fn=synthetic_trial, ray_mode=False, progress=False, data_fn=str)


def test_select_picks_the_best_validation_setting(tmp_path, monkeypatch):
    monkeypatch.setattr(expansion, "_resolve_data", lambda bench, cfg, where, data_fn, check: "/d")
    records = run_select(tmp_path, select_spec())
    exp = json.loads((tmp_path / "sel" / "experiment.json").read_text())
    validation_tasks = list(get_family("point-robot-wind").train_tasks[-3:])
    (group,) = exp["selection"]["groups"]
    assert group["chosen"] == {"pbomac.lambda_ratio": 8}
    assert group["validation_task_ids"] == validation_tasks
    assert [s["mean"] for s in group["scores"]] == pytest.approx([-2.95, -0.95, -1.95])
    # validation trials: every grid point x select seed, held out of training
    val = exp["selection"]["trials"]
    assert len(val) == 6 and all(t["config"]["validation_tasks"] == 3 for t in val)
    assert all(t["id"].startswith("select/pbomac/prw/") for t in val)
    # the experiment's own trials: chosen setting on all training tasks, meta-tested once
    final = exp["trials"]
    assert len(final) == 4 and all(t["config"]["validation_tasks"] == 0 for t in final)
    ours = [t for t in final if t["algo"] == "pbomac"]
    assert all(t["config"]["pbomac"]["lambda_ratio"] == 8 and t["selected"] == {"pbomac.lambda_ratio": 8} for t in ours)
    choice = [c for c in ours[0]["config"]["certificate"]["choices"] if c["name"] == "lambda_ratio"]
    assert choice == [
        {
            "name": "lambda_ratio",
            "candidates": 3,
            "tasks": validation_tasks,
            "chosen_on": f"validation tasks {validation_tasks} by meta_test_return (experiment select)",
        }
    ]
    base = [t for t in final if t["algo"] == "mt-td3bc"]
    assert all("selected" not in t and t["config"]["pbomac"]["lambda_ratio"] != 8 for t in base)
    assert not ex.failed(records)


def test_select_by_the_certificate_minimises_it(tmp_path, monkeypatch):
    monkeypatch.setattr(expansion, "_resolve_data", lambda bench, cfg, where, data_fn, check: "/d")
    run_select(tmp_path, select_spec(metric="per_task_bound"))
    exp = json.loads((tmp_path / "sel" / "experiment.json").read_text())
    assert exp["selection"]["groups"][0]["chosen"] == {"pbomac.lambda_ratio": 64}


def test_select_blocks_choose_per_benchmark_and_algorithm(tmp_path, monkeypatch):
    """Two blocks: lambda_ratio for pbomac, the adaptation steps for mt-td3bc, each on its own grid
    (given by the earlier layout's name, pbomac.snap_iter_nums: it varies meta_test.adapt_steps)."""
    monkeypatch.setattr(expansion, "_resolve_data", lambda bench, cfg, where, data_fn, check: "/d")
    spec = select_spec()
    spec["select"] = [
        spec["select"],
        {
            "vary": {"pbomac.snap_iter_nums": [5, 50]},
            "validation_tasks": 2,
            "algos": ["mt-td3bc"],
            "metric": "per_task_bound",
        },
    ]
    run_select(tmp_path, spec)
    exp = json.loads((tmp_path / "sel" / "experiment.json").read_text())
    groups = {g["algo"]: g for g in exp["selection"]["groups"]}
    assert groups["pbomac"]["chosen"] == {"pbomac.lambda_ratio": 8}
    assert groups["mt-td3bc"]["chosen"] == {"meta_test.adapt_steps": 5}  # ties: the first grid point
    assert groups["mt-td3bc"]["validation_tasks"] == 2 and len(groups["mt-td3bc"]["validation_task_ids"]) == 2
    assert len(exp["selection"]["trials"]) == 6 + 2
    mt = [t for t in exp["trials"] if t["algo"] == "mt-td3bc"]
    assert all(t["config"]["meta_test"]["adapt_steps"] == 5 for t in mt)
    # only one benchmark of a spec: the same trials, the blocks cut to it
    only = ex.only_benchmarks(spec, ["prw"])
    assert [t["id"] for t in ex.expand_selection(only, check_paths=False)] == [
        t["id"] for t in ex.expand_selection(spec, check_paths=False)
    ]


def test_select_resumes_and_waits_for_unfinished_validation(tmp_path, monkeypatch):
    monkeypatch.setattr(expansion, "_resolve_data", lambda bench, cfg, where, data_fn, check: "/d")
    calls = []

    def flaky(config, out):
        calls.append(out)
        if config["validation_tasks"] and config["pbomac"]["lambda_ratio"] == 64 and config["seed"] == 1:
            raise RuntimeError("killed")
        return synthetic_trial(config, out)

    records = ex.run_experiment(select_spec(), tmp_path, trial_fn=flaky, ray_mode=False, progress=False, data_fn=str)
    exp = json.loads((tmp_path / "sel" / "experiment.json").read_text())
    assert exp["selection"]["groups"][0]["chosen"] is None
    assert {t["algo"] for t in exp["trials"]} == {"mt-td3bc"}  # pbomac waits for its choice
    assert any(r["id"] == "pbomac/prw" and r["status"] == "failed" for r in records)
    calls.clear()
    ex.run_experiment(
        select_spec(),
        tmp_path,
        trial_fn=lambda c, o: (calls.append(o), synthetic_trial(c, o))[1],
        ray_mode=False,
        progress=False,
        data_fn=str,
    )
    # resumed: the failed validation trial and pbomac's two trials ran, nothing else
    assert len(calls) == 3 and sum("/select/" in c for c in calls) == 1
    exp = json.loads((tmp_path / "sel" / "experiment.json").read_text())
    assert exp["selection"]["groups"][0]["chosen"] == {"pbomac.lambda_ratio": 8}
    assert sum(t["status"] == "skipped" for t in exp["selection"]["trials"]) == 5
    assert sum(t["status"] == "skipped" for t in exp["trials"]) == 2


@pytest.mark.parametrize(
    "select, match",
    [
        ({"vary": {}, "validation_tasks": 3}, "non-empty grid"),
        ({"vary": {"pbomac.lambda_ratio": [1, 8]}, "validation_tasks": 0}, "validation_tasks"),
        ({"vary": {"pbomac.lambda_ratio": [1, 8]}, "validation_tasks": 3, "metric": "luck"}, "unknown metric"),
        ({"vary": {"pbomac.lambda_ratio": [1, 8]}, "validation_tasks": 3, "algos": ["focal"]}, "select.algos"),
        ({"vary": {"pbomac.lambda_ratio": [1, 8]}, "validation_tasks": 3, "grid": 1}, "unknown key"),
        ({"vary": {"seed": [1, 2]}, "validation_tasks": 3}, "cannot be varied"),
        (
            [
                {"vary": {"pbomac.lambda_ratio": [1, 8]}, "validation_tasks": 3},
                {"vary": {"pbomac.alpha": [0.1, 2.5]}, "validation_tasks": 3, "algos": ["pbomac"]},
            ],
            "already chosen",
        ),
    ],
)
def test_bad_select_blocks_are_one_line_errors(select, match):
    spec = {**select_spec(), "select": select}
    with pytest.raises(ConfigError, match=match):
        ex.expand_selection(spec, check_paths=False, data_fn=str)


def test_a_choice_applied_to_a_benchmark_without_validation_tasks(tmp_path, monkeypatch):
    """``apply_to``: Fwd-Back has no held-out task, so it takes the point chosen on another
    benchmark's validation tasks; its certificates do not pay for a choice on another family."""
    monkeypatch.setattr(expansion, "_resolve_data", lambda bench, cfg, where, data_fn, check: "/d")
    spec = select_spec(apply_to=["cd"])
    spec["benchmarks"].append({"id": "cd", "config": "configs/cheetah-dir.json", "data": "/d"})
    run_select(tmp_path, spec)
    exp = json.loads((tmp_path / "sel" / "experiment.json").read_text())
    groups = {g["benchmark"]: g for g in exp["selection"]["groups"]}
    assert groups["cd"]["applied_from"] == "prw" and groups["cd"]["chosen"] == {"pbomac.lambda_ratio": 8}
    assert all("/prw/" in t["id"] for t in exp["selection"]["trials"])  # no validation trial on cd
    (target,) = [t for t in exp["trials"] if t["algo"] == "pbomac" and t["benchmark"] == "cd" and t["seed"] == 0]
    assert target["config"]["pbomac"]["lambda_ratio"] == 8
    (choice,) = [c for c in target["config"]["certificate"]["choices"] if c["name"] == "lambda_ratio"]
    assert choice["env"] == "point-robot-wind" and "of prw" in choice["chosen_on"]
    cfg = config_from_json(target["config"])
    rows, cost = choices_cost(SimpleNamespace(cfg=cfg, test_tasks=tuple(choice["tasks"])))  # same ids, other family
    assert cost == 0.0 and "another benchmark" in rows[-1]["paid"]
    same_family = {**choice, "env": cfg.env}
    cfg2 = TrainConfig(env=cfg.env, certificate=CertificateConfig(choices=(same_family,)))
    assert choices_cost(SimpleNamespace(cfg=cfg2, test_tasks=tuple(choice["tasks"])))[1] == pytest.approx(math.log(3))
    base = [t for t in exp["trials"] if t["algo"] == "mt-td3bc" and t["benchmark"] == "cd"]
    assert base and all("selected" not in t for t in base)
    # running the target alone would lose its source's validation trials
    with pytest.raises(ConfigError, match="add prw to --benchmarks"):
        ex.only_benchmarks(spec, ["cd"])
    assert len(ex.expand_selection(ex.only_benchmarks(spec, ["prw", "cd"]), check_paths=False)) == 6
    from pbomac.running.aggregate import selection_csv, selection_markdown

    text = selection_markdown(exp["selection"], [])
    assert "### cd, pbomac" in text and "takes the choice made on prw, `pbomac.lambda_ratio=8`" in text
    assert selection_csv(exp["selection"]).count(",prw,") == 6  # 3 grid rows each for prw and cd


@pytest.mark.parametrize(
    "apply_to, benchmarks, match",
    [
        (["nope"], ["prw"], "apply_to"),
        (["prw"], ["prw"], "apply_to"),
        (["cd"], ["prw", "cd2"], "made on one benchmark"),
    ],
)
def test_bad_apply_to_is_a_one_line_error(apply_to, benchmarks, match):
    spec = select_spec(apply_to=apply_to, benchmarks=benchmarks)
    for bench in ("cd", "cd2"):
        spec["benchmarks"].append({"id": bench, "config": "configs/cheetah-dir.json", "data": "/d"})
    with pytest.raises(ConfigError, match=match):
        ex.expand_selection(spec, check_paths=False, data_fn=str)
