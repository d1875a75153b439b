"""``pbomac evaluate`` / ``certify``: every ``meta_test`` and ``certificate`` field is a flag (the old
names kept), read back as one overrides mapping, checked as ``pbomac train`` checks its config, and
every post-hoc setting it changes charged ``ln 2``."""

import dataclasses

import jax
import pytest
from conftest import scripted_dataset

from pbomac import cli
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.checkpoint import save_checkpoint
from pbomac.data import save_dataset
from pbomac.errors import ConfigError
from pbomac.running.config import SECTIONS, DatasetConfig, MetaTestConfig, TrainConfig, to_dict, with_overrides
from pbomac.running.learners import make_learner
from pbomac.running.overrides import OVERRIDE_SECTIONS, overrides_from_args, window_from_args
from pbomac.running.reload import POST_HOC_SETTINGS, load_run, output_folder, overridden, post_hoc_choices
from pbomac.running.setup import Setup

FIELDS = [(s, f.name) for s in OVERRIDE_SECTIONS for f in dataclasses.fields(SECTIONS[s]) if f.name != "choices"]
OLD_FLAGS = {
    "evaluate": "--adapt --num-evals --adapt-steps --data --test-tasks --adapt-objective --adapt-lambda-ratio "
    "--adapt-init --adapt-trajectories --task-prior --latent --cert-epsilon --cert-samples --certify-on --choice",
    "certify": "--window --delta --adapt-objective --grid-size --cert-epsilon --cert-samples --certify-on "
    "--choice --data",
}
OTHER = {  # a valid value other than the default of each post-hoc setting of meta_test and certificate
    "adapt_objective": "bound",
    "adapt_steps": 3,
    "adapt_lambda_ratio": 2.0,
    "adapt_init": "trained-variance",
    "adapt_data": "online",
    "adapt_trajectories": 1,
    "task_prior": "norm",
    "final_episodes": 2,
    "online_steps": 40,
    "cert_delta": 0.1,
    "cert_epsilon": 0.25,
    "cert_samples": 10,
    "certify_on": "adapt+heldout",
    "norm_fraction": 0.2,
    "heldout_fraction": 0.3,
    "split_seed": 3,
    "loss_bound": 2.0,
}


def _subparser(command):
    return cli.build_parser()._subparsers._group_actions[0].choices[command]


@pytest.mark.parametrize("command", ["evaluate", "certify"])
def test_every_section_field_is_a_flag(command):
    actions = {a.dest: a for a in _subparser(command)._actions}
    for section, name in FIELDS:
        action = actions.get(f"{section}.{name}")
        assert action is not None, f"{command} has no flag for {section}.{name}"
        default = getattr(SECTIONS[section](), name)
        flag = action.option_strings[0]
        argv = [command, "RUN", flag] if isinstance(default, bool) else [command, "RUN", flag, str(default)]
        got = overrides_from_args(cli.build_parser().parse_args(argv))
        assert got[section][name] == default and type(got[section][name]) is type(default)


@pytest.mark.parametrize("command", ["evaluate", "certify"])
def test_old_flags_stay(command, capsys):
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args([command, "--help"])
    shown = capsys.readouterr().out
    for flag in OLD_FLAGS[command].split():
        assert flag in shown, flag


def test_old_flag_names_give_the_same_overrides():
    argv = "evaluate RUN --adapt online --num-evals 3 --adapt-steps 5 --adapt-objective bound --adapt-lambda-ratio 2 "
    argv += "--adapt-init trained-variance --adapt-trajectories 4 --task-prior norm --cert-epsilon 0.25 "
    argv += "--cert-samples 10 --certify-on adapt+heldout --choice x=3:why --latent z_fit_steps=20"
    got = overrides_from_args(cli.build_parser().parse_args(argv.split()))
    assert got == {
        "meta_test": {
            "adapt_data": "online",
            "adapt_steps": 5,
            "adapt_objective": "bound",
            "adapt_lambda_ratio": 2.0,
            "adapt_init": "trained-variance",
            "adapt_trajectories": 4,
            "task_prior": "norm",
            "num_evals": 3,
            "final_episodes": 3,  # evaluate's --num-evals: the final episodes too
        },
        "certificate": {
            "certify_on": "adapt+heldout",
            "cert_epsilon": 0.25,
            "cert_samples": 10,
            "choices": [{"name": "x", "candidates": 3, "chosen_on": "why"}],
        },
        "latent": {"z_fit_steps": 20},
    }
    args = cli.build_parser().parse_args("certify RUN --delta 0.1 --window 4 --grid-size 8".split())
    assert overrides_from_args(args) == {"certificate": {"cert_delta": 0.1}}
    assert (window_from_args(args), args.grid_size) == (4, 8)
    args = cli.build_parser().parse_args("evaluate RUN --num-evals 3 --final-episodes 7".split())
    assert overrides_from_args(args) == {"meta_test": {"num_evals": 3, "final_episodes": 7}}


def test_certifys_window_is_trains_generated_flag():
    """certify's --window is train's dataset.dgod_window flag, generated from the same field: the
    same flag name and type (its old name an alias), read back apart from the overrides."""
    train = {a.dest: a for a in _subparser("train")._actions}["dataset.dgod_window"]
    window = {a.dest: a for a in _subparser("certify")._actions}["dataset.dgod_window"]
    assert window.option_strings == [*train.option_strings, "--window"] and window.type is train.type is int
    assert not {a.dest for a in _subparser("certify")._actions} & {"dataset.sampler", "window"}
    for argv, want in (("certify RUN --window 4", 4), ("certify RUN --dgod-window -1", -1), ("certify RUN", None)):
        args = cli.build_parser().parse_args(argv.split())
        assert window_from_args(args) == want and "dataset" not in overrides_from_args(args)


@pytest.mark.parametrize("section, name", [(s, n) for s, n, _ in POST_HOC_SETTINGS if s in OVERRIDE_SECTIONS])
def test_every_post_hoc_override_is_charged(section, name):
    trained = TrainConfig(algo="pbomac-latent") if name == "task_prior" else TrainConfig()
    cfg, given = overridden(trained, trained, {section: {name: OTHER[name]}})
    assert getattr(getattr(cfg, section), name) == OTHER[name] and given == []
    assert [(c["name"], c["candidates"]) for c in post_hoc_choices(trained, cfg)] == [(name, 2)]
    named = [{"name": name, "candidates": 4, "chosen_on": "a grid"}]  # a --choice naming it pays instead
    overrides: dict = {section: {name: OTHER[name]}}
    overrides.setdefault("certificate", {})["choices"] = named
    cfg, given = overridden(trained, trained, overrides)
    assert post_hoc_choices(trained, cfg, given) == () and cfg.certificate.choices == tuple(named)


def test_overrides_are_checked_as_train_checks_a_config():
    trained = TrainConfig()
    for overrides, expect in (
        ({"meta_test": {"num_evals": 0}}, "num_evals must be >= 1"),
        ({"certificate": {"cert_delta": 5.0}}, "cert_delta must be a finite number in (0, 1)"),
        ({"certificate": {"heldout_fraction": 0.0, "certify_on": "adapt+heldout"}}, "needs a held-out split"),
        ({"meta_test": {"steps": 3}}, "unknown config field(s) meta_test.steps"),
        ({"dataset": {"dgod_window": 3}}, "dataset cannot change after training"),
        ({"latent": {"z_dim": 3}}, "are read by meta-training"),
    ):
        with pytest.raises(ConfigError, match=expect.replace("(", r"\(").replace(")", r"\)")):
            overridden(trained, trained, overrides)
    with pytest.raises(ConfigError, match="with dataset.prior_fraction > 0 the splits"):
        shared = TrainConfig(dataset=DatasetConfig(prior_fraction=0.5))
        overridden(shared, shared, {"certificate": {"split_seed": 1}})
    assert with_overrides(trained, {}) == trained  # the round trip through the config dict is exact


def test_output_folder_names_what_changed():
    trained = TrainConfig()
    overrides = {
        "meta_test": {
            "adapt_data": "online",
            "adapt_objective": "bound",
            "adapt_lambda_ratio": 2048.0,
            "adapt_steps": 3,
        },
        "latent": {"z_fit_steps": 20},
        "certificate": {"cert_epsilon": 0.25, "cert_samples": 5, "split_seed": 3, "choices": [{}]},
    }
    folder = output_folder(trained, "80-82,90", overrides)
    assert folder == "test-80-82_90-adapt-bound-adapt_lambda_ratio-2048-z_fit_steps-20-eps0.25-split_seed-3"
    same = {"meta_test": {"adapt_objective": "td3bc", "adapt_data": "random", "num_evals": 3, "final_episodes": 3}}
    assert output_folder(trained, None, same) == ""  # unchanged values and these settings keep RUN itself


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run directory holding only the checkpoint of an untrained PBOMAC state."""
    data = tmp_path_factory.mktemp("data")
    save_dataset(scripted_dataset(n_trajectories=2), data / "dataset.npz")
    cfg = TrainConfig(
        data=str(data),
        steps=50,
        steps_per_call=50,
        eval_every=50,
        td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
        meta_test=MetaTestConfig(random_episodes=1, num_evals=1, final_episodes=1, adapt_steps=2),
    )
    run = tmp_path_factory.mktemp("runs") / "run"
    state = make_learner(Setup.build(cfg)).init_state(jax.random.PRNGKey(0))
    save_checkpoint(run / "checkpoint.npz", state, {"step": 0, "config": to_dict(cfg)})
    return run


def test_load_run_charges_the_overrides(run):
    overrides = {"meta_test": {"online_steps": 40, "num_evals": 3}, "certificate": {"split_seed": 3}}
    learner, _, _ = load_run(run, overrides=overrides, window=4)
    cfg = learner.setup.cfg
    assert (cfg.meta_test.online_steps, cfg.meta_test.num_evals, cfg.certificate.split_seed) == (40, 3, 3)
    assert [c["name"] for c in cfg.certificate.choices] == ["online_steps", "split_seed", "dgod_window"]


def test_bad_values_are_trains_one_line_errors(run, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PBOMAC_NO_COMPILE_CACHE", "1")

    def error(*argv):
        capsys.readouterr()
        assert cli.main([str(a) for a in argv]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("pbomac: error: "), lines
        return lines[0]

    for flags in (["--cert-delta", "5"], ["--final-episodes", "0"], ["--certify-on", "all"]):
        line = error("train", "--out", tmp_path / "x", *flags)
        assert error("evaluate", run, *flags) == line
        assert error("certify", run, *flags) == line
    assert error("certify", run, "--delta", "5") == error("train", "--out", tmp_path / "x", "--cert-delta", "5")
    line = error("train", "--out", tmp_path / "x", "--dgod-window", "-3")
    assert error("certify", run, "--window", "-3") == error("certify", run, "--dgod-window", "-3") == line
    assert not (tmp_path / "x").exists()
