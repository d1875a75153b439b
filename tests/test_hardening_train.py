"""Hardened training edges: numeric config validation, non-finite training, any --steps, the run
directory's lock, stale temporary files, resume refusals and progress lines."""

import argparse
import csv
import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.algos import pbomac as pb
from pbomac.algos.focal import FocalConfig
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.errors import ConfigError, RunDirError
from pbomac.running import train as train_mod
from pbomac.running.config import CertificateConfig, MetaTestConfig, TrainConfig, add_config_flags, resolve
from pbomac.running.learners import make_learner
from pbomac.running.setup import Setup
from pbomac.running.train import NonFiniteError, call_plan, load_run, train

NAN, INF = float("nan"), float("inf")
SMALL = TD3BCConfig(hidden=(8,), batch_size=16)


def small_config(data, steps=100, **kw):
    """Cheap runs: 5 test tasks, one episode each, no training-task evaluation, few posterior draws."""
    base = dict(
        env="point-robot-wind",
        data=str(data),
        steps=steps,
        steps_per_call=50,
        eval_every=50,
        td3bc=SMALL,
        meta_test=MetaTestConfig(
            random_episodes=1, eval_train_tasks=False, num_evals=1, final_episodes=1, adapt_steps=2
        ),
        certificate=CertificateConfig(cert_samples=20),
    )
    return TrainConfig(**{**base, **kw})


def read_metrics(run):
    with open(run / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


# --------------------------------------------------------------------------------------------
# numeric fields at the boundary


def _rejects(cls, field, value, match):
    with pytest.raises(ConfigError, match=match):
        cls(**{field: value})


def _holder(field):
    """The config class (TrainConfig or one of its sections) that holds ``field``."""
    from pbomac.running.config import SECTIONS

    return next(c for c in (TrainConfig, *SECTIONS.values()) if field in {f.name for f in dataclasses.fields(c)})


@pytest.mark.parametrize(
    "field,value",
    [
        ("lr", NAN),
        ("lr", INF),
        ("lr", 0.0),
        ("lr", -1e-3),
        ("gamma", 1.0),
        ("gamma", -0.1),
        ("gamma", NAN),
        ("tau", 0.0),
        ("tau", 1.5),
        ("alpha", -1.0),
        ("alpha", INF),
        ("policy_noise", -0.1),
        ("noise_clip", -1.0),
        ("noise_clip", NAN),
    ],
)
def test_td3bc_fields_are_finite_and_in_range(field, value):
    _rejects(TD3BCConfig, field, value, rf"^{field} must be a finite number .*\(.+\), got ")


@pytest.mark.parametrize(
    "field,value",
    [
        ("kappa_prior", 0.0),
        ("kappa_prior", INF),
        ("kappa_post", NAN),
        ("kappa_post", -1.0),
        ("delta", 0.0),
        ("delta", 1.0),
        ("delta", NAN),
        ("loss_bound", 0.0),
        ("loss_bound", NAN),
        ("lambda_ratio", 0.0),
        ("lambda_ratio", INF),
        ("x_star_s", 0.5),
        ("x_star_d", NAN),
        ("log_var_init_mean", INF),
        ("log_var_init_std", -0.1),
        ("log_var_init_std", NAN),
    ],
)
def test_pbomac_bound_fields_are_finite_and_in_range(field, value):
    _rejects(_holder(field), field, value, rf"^{field} must be a finite number")


def test_nan_message_says_why():
    with pytest.raises(ConfigError) as exc:
        TD3BCConfig(lr=NAN)
    assert str(exc.value) == "lr must be a finite number > 0 (the Adam step size), got nan"


@pytest.mark.parametrize(
    "field,value",
    [
        ("batch_size", 0),
        ("decay_step", 0),
        ("policy_freq", 0),
        ("adapt_steps", -1),
        ("online_steps", -1),
        ("num_evals", 0),
        ("dgod_window", -2),
        ("batch_size", 2.5),
        ("num_evals", True),
    ],
)
def test_pbomac_integer_fields(field, value):
    _rejects(_holder(field), field, value, rf"^{field} must be ")


@pytest.mark.parametrize("schedule", [(10, 5), (5, 5), (-1, 10), (1.5,)])
def test_meta_schedule_is_increasing_and_non_negative(schedule):
    _rejects(pb.PBOMACConfig, "meta_schedule", schedule, "meta_schedule must be increasing meta-steps >= 0")


@pytest.mark.parametrize(
    "field,value",
    [
        ("metric_beta", NAN),
        ("metric_beta", -1.0),
        ("metric_power", 0.0),
        ("metric_power", INF),
        ("metric_eps", INF),
        ("metric_eps", 0.0),
        ("encoder_lr", NAN),
        ("encoder_lr", 0.0),
        ("latent_dim", 0),
        ("context_size", 0),
        ("adapt_context", -2),
        ("adapt_context", 1.5),
    ],
)
def test_focal_fields(field, value):
    _rejects(FocalConfig, field, value, rf"^{field} must be")


@pytest.mark.parametrize(
    "field,value",
    [
        ("norm_fraction", NAN),
        ("heldout_fraction", 1.0),
        ("heldout_fraction", -0.1),
        ("cert_delta", NAN),
        ("cert_delta", 1.0),
        ("cert_epsilon", INF),
        ("cert_epsilon", 0.0),
        ("cert_samples", 0),
        ("split_seed", -1),
    ],
)
def test_certificate_fields(field, value):
    _rejects(CertificateConfig, field, value, rf"^{field} must be")


@pytest.mark.parametrize(
    "field,value",
    [
        ("steps", -1),
        ("seed", -1),
        ("steps_per_call", 0),
        ("eval_every", 0),
        ("random_episodes", 0),
        ("train_task_limit", -1),
        ("validation_tasks", -1),
        ("steps", 1.5),
    ],
)
def test_train_fields(field, value):
    _rejects(_holder(field), field, value, rf"^{field} must be")


def test_policy_freq_multiples_suggest_valid_values():
    with pytest.raises(ConfigError, match=r"steps=101 must be a multiple of policy_freq=2 .*try 100 or 102"):
        TrainConfig(steps=101)
    with pytest.raises(ConfigError, match=r"steps_per_call=7 must be a multiple of policy_freq=2 .*try 6 or 8"):
        TrainConfig(steps_per_call=7)
    TrainConfig(steps=130, steps_per_call=50, eval_every=30)  # neither needs to be a multiple any more


def test_flags_reach_the_checks():
    parser = argparse.ArgumentParser()
    add_config_flags(parser)
    with pytest.raises(ConfigError, match="lr must be a finite number > 0"):
        resolve(parser.parse_args(["--lr", "nan"]))
    with pytest.raises(ConfigError, match="cert_epsilon must be a finite number"):
        resolve(parser.parse_args(["--cert-epsilon", "inf"]))


def test_random_episodes_0_is_caught_before_training(scripted_data_path):
    """It used to fail only after training, leaving a run that refused the corrected rerun."""
    parser = argparse.ArgumentParser()
    add_config_flags(parser)
    with pytest.raises(ConfigError, match="random_episodes must be >= 1"):
        resolve(parser.parse_args(["--data", str(scripted_data_path), "--random-episodes", "0"]))


# --------------------------------------------------------------------------------------------
# any --steps: calls end at multiples of steps_per_call and at steps


def test_call_plan():
    plan = lambda *args: list(call_plan(*args))  # noqa: E731
    assert plan(0, 100, 50, 50) == [(50, True), (100, True)]
    assert plan(0, 130, 50, 100) == [(50, False), (100, True), (130, True)]
    assert plan(0, 100, 50, 30) == [(50, True), (100, True)]  # first boundary at or after 30, 60 and 90
    assert plan(40, 100, 50, 50) == [(50, True), (100, True)]  # a resumed run retraces the calls
    assert plan(0, 40, 50, 50) == [(40, True)]
    assert plan(100, 100, 50, 50) == []
    # lazily planned: the first call of the largest allowed run comes at once, no list of 10^7 calls
    assert next(call_plan(0, 10**9, 100, 1000)) == (100, False)


@pytest.fixture(scope="module")
def resumed_runs(tmp_path_factory, scripted_data_path):
    """``--steps 100`` in one go, and ``--steps 40`` resumed to 100."""
    root = tmp_path_factory.mktemp("any-steps")
    logs = {"full": [], "resumed": []}
    cfg = small_config(scripted_data_path, steps=100)
    learner = make_learner(Setup.build(cfg))  # shared by the two runs of this config (its compiled functions too)
    train(cfg, root / "full", progress=False, learner=learner, log=logs["full"].append)
    train(small_config(scripted_data_path, steps=40), root / "resumed", progress=False)
    train(cfg, root / "resumed", progress=False, learner=learner, log=logs["resumed"].append)
    return root / "full", root / "resumed", logs


def test_any_steps_resumed_equals_uninterrupted(resumed_runs):
    full, resumed, _ = resumed_runs
    _, s_full, _ = load_run(full)
    _, s_res, _ = load_run(resumed)
    assert int(s_full.step) == int(s_res.step) == 100
    for a, b in zip(jax.tree.leaves(s_full), jax.tree.leaves(s_res), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    rows_full = {r["step"]: r for r in read_metrics(full)}
    rows_res = {r["step"]: r for r in read_metrics(resumed)}
    assert list(rows_full) == ["0", "50", "100"] and list(rows_res) == ["0", "40", "50", "100"]
    for step in ("0", "50", "100"):  # evaluations at the same steps, with the same keys
        assert rows_full[step]["meta_test_return"] == rows_res[step]["meta_test_return"]
    for column in ("critic_loss", "actor_loss", "q_mean", "critic_task_kl_term"):  # the same last call
        assert rows_full["100"][column] == rows_res["100"][column]
    s1, s2 = (json.loads((run / "summary.json").read_text()) for run in (full, resumed))
    assert s1["meta_test"] == s2["meta_test"] and s1["bound"]["per_task"] == s2["bound"]["per_task"]


def test_metrics_steps_stay_integers_after_resume(resumed_runs):
    _, resumed, _ = resumed_runs
    text = (resumed / "metrics.csv").read_text()
    assert [line.split(",")[0] for line in text.splitlines()] == ["step", "0", "40", "50", "100"]


def test_progress_lines_for_every_phase(resumed_runs):
    _, _, logs = resumed_runs
    full = "\n".join(logs["full"])
    for phase in (
        "step 0: evaluating the untrained prior",
        "meta-testing the 5 test tasks",
        "step 0: compiling the 50-step training call",
        "step 50: evaluating",
        "step 100: meta-test return",
        "final evaluation at step 100",
        "random policy: 1 episodes",
        "certificates: 5 per-task bounds",
    ):
        assert phase in full, phase
    resumed = "\n".join(logs["resumed"])
    assert "from step 40" in resumed and "step 40: compiling the 10-step training call" in resumed


# --------------------------------------------------------------------------------------------
# non-finite training


def test_nan_injection_stops_and_keeps_the_last_good_checkpoint(tmp_path, scripted_data_path):
    cfg = small_config(scripted_data_path, steps=40, steps_per_call=10, eval_every=10)
    learner = make_learner(Setup.build(cfg))
    make = learner.make_train_fn

    def poisoned(n):  # the second call puts a NaN into the critic prior's weights
        fn = make(n)

        def call(state, data):
            state, metrics = fn(state, data)
            if int(state.step) > 10:
                poisoned = jax.tree.map(lambda x: x * jnp.nan, state.critic.prior)
                state = state._replace(critic=state.critic._replace(prior=poisoned))
            return state, metrics

        return call

    learner.make_train_fn = poisoned
    run = tmp_path / "nan"
    with pytest.raises(NonFiniteError, match=r"steps 10-20: critic\.prior\.\S+ is not finite.*checkpoint at step 10"):
        train(cfg, run, progress=False, learner=learner, log=lambda _: None)
    state, meta = load_checkpoint(run / "checkpoint.npz", learner.init_state(jax.random.PRNGKey(0)))
    assert meta["step"] == 10 and all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state))
    assert not (run / "summary.json").exists() and not (run / ".lock").exists()
    assert [r["step"] for r in read_metrics(run)] == ["0", "10"]


def test_non_finite_summary_is_not_written():
    with pytest.raises(NonFiniteError, match=r"meta_test\.per_task\.3 = nan"):
        train_mod.check_summary({"steps": 5, "meta_test": {"return_mean": 1.0, "per_task": {"3": NAN}}})
    train_mod.check_summary({"steps": 5, "meta_test": {"return_mean": 1.0}, "throughput": {"steps_per_s": None}})


def _pbomac_cli():
    script = Path(sys.executable).parent / "pbomac"
    return [str(script)] if script.exists() else [sys.executable, "-m", "pbomac.cli"]


def test_cli_divergence_is_one_line(tmp_path, scripted_data_path):
    run = tmp_path / "lr1e6"
    proc = subprocess.run(
        _pbomac_cli()
        + [
            "train",
            "--env",
            "point-robot-wind",
            "--data",
            str(scripted_data_path),
            "--out",
            str(run),
            "--steps",
            "100",
            "--steps-per-call",
            "50",
            "--eval-every",
            "50",
            "--hidden",
            "8",
            "--batch-size",
            "16",
            "--num-evals",
            "1",
            "--final-episodes",
            "1",
            "--snap-iter-nums",
            "2",
            "--random-episodes",
            "1",
            "--no-eval-train-tasks",
            "--lr",
            "1e6",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr, proc.stderr
    assert "training diverged in steps 0-50" in proc.stderr and "is not finite" in proc.stderr
    assert "step 0: evaluating the untrained prior" in proc.stdout  # --no-progress still says what it does
    assert not (run / "summary.json").exists() and not (run / ".lock").exists()
    if (run / "checkpoint.npz").exists():  # only a finite, earlier one
        with np.load(run / "checkpoint.npz") as npz:
            assert all(np.isfinite(npz[k]).all() for k in npz.files if k.startswith("leaf"))


# --------------------------------------------------------------------------------------------
# the run directory


def _fake_checkpoint(run, cfg, step):
    """A checkpoint whose metadata says ``step`` and ``cfg`` (the refusals read only that)."""
    save_checkpoint(
        run / "checkpoint.npz", {"w": np.zeros(2, np.float32)}, {"step": step, "config": train_mod._resolved(cfg)}
    )


def test_steps_below_the_checkpoint_are_refused(tmp_path, scripted_data_path):
    run = tmp_path / "r"
    run.mkdir()
    _fake_checkpoint(run, small_config(scripted_data_path, steps=100), 100)
    (run / "config.json").write_text('{"steps": 100}')
    with pytest.raises(RunDirError, match=r"checkpoint is at step 100, beyond --steps 50; resume with --steps >= 100"):
        train(small_config(scripted_data_path, steps=50), run, progress=False)
    assert (run / "config.json").read_text() == '{"steps": 100}'  # not rewritten
    assert read_checkpoint_metadata(run / "checkpoint.npz")["step"] == 100


def test_different_config_names_the_fields(tmp_path, scripted_data_path):
    run = tmp_path / "r"
    run.mkdir()
    _fake_checkpoint(run, small_config(scripted_data_path, steps=50), 50)
    other = small_config(scripted_data_path, steps=100, seed=3, td3bc=TD3BCConfig(**{**SMALL.__dict__, "lr": 1e-3}))
    with pytest.raises(RunDirError, match=r"different config \(seed: 0 -> 3; td3bc\.lr: 0\.0003 -> 0\.001\)"):
        train(other, run, progress=False)


def test_a_second_process_is_refused(tmp_path, scripted_data_path):
    run = tmp_path / "r"
    run.mkdir()
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        (run / ".lock").write_text(f"{owner.pid} {socket.gethostname()}\n")
        with pytest.raises(RunDirError, match=rf"PID {owner.pid} is training into it"):
            train(small_config(scripted_data_path), run, progress=False)
        assert (run / ".lock").read_text().split()[0] == str(owner.pid)  # the owner's lock stays
        assert not (run / "config.json").exists()
    finally:
        owner.kill()
        owner.wait()


def test_a_stale_lock_is_taken_over_and_released(tmp_path, scripted_data_path):
    run = tmp_path / "r"
    run.mkdir()
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    (run / ".lock").write_text(f"{gone.pid} {socket.gethostname()}\n")
    _fake_checkpoint(run, small_config(scripted_data_path, steps=100), 100)
    with pytest.raises(RunDirError, match="beyond --steps"):  # got past the lock, released it on the error
        train(small_config(scripted_data_path, steps=50), run, progress=False)
    assert not (run / ".lock").exists()


def test_lock_holds_this_pid_and_is_released_on_error(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    with pytest.raises(KeyError):
        with train_mod.run_lock(run):
            assert (run / ".lock").read_text().split() == [str(os.getpid()), socket.gethostname()]
            raise KeyError("boom")
    assert not (run / ".lock").exists()


def test_stale_temp_files_are_removed(tmp_path, scripted_data_path):
    run = tmp_path / "r"
    run.mkdir()
    _fake_checkpoint(run, small_config(scripted_data_path, steps=100), 100)
    for name in (".metrics.csv.k2j3h4.tmp", ".checkpoint.npz.a8b7c6.tmp"):
        (run / name).write_text("half a write")
    (run / "notes.txt").write_text("mine")
    messages = []
    with pytest.raises(RunDirError, match="beyond --steps"):
        train(small_config(scripted_data_path, steps=50), run, progress=False, log=messages.append)
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.npz", "notes.txt"]
    assert any("stale temporary files" in m for m in messages)


def test_a_hand_edited_config_json_is_refused_by_evaluate_and_certify(tmp_path, scripted_data_path, capsys):
    from pbomac import cli

    run = tmp_path / "r"
    run.mkdir()
    cfg = small_config(scripted_data_path, steps=50)
    _fake_checkpoint(run, cfg, 50)
    resolved = train_mod._resolved(cfg)
    edited = json.loads(json.dumps(resolved))
    edited["env"], edited["meta_test"]["adapt_steps"] = "cheetah-vel", 7
    (run / "config.json").write_text(json.dumps(edited))
    with pytest.raises(RunDirError, match=r"config\.json differs from .* in env, meta_test\.adapt_steps"):
        load_run(run)
    for command in (["evaluate", str(run)], ["certify", str(run)]):
        assert cli.main(command) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "differs from the config the checkpoint was trained with" in err
    (run / "config.json").write_text(json.dumps({k: v for k, v in resolved.items() if k != "latent"}))
    train_mod._check_config_file(run, train_mod.config_from_json(resolved))  # a default left out is no edit


def test_a_trial_another_experiment_runs_is_waited_for_and_taken_as_it_finished(tmp_path, monkeypatch):
    """Two experiments into one folder: the one that loses the race for a trial's lock (``RunLocked``
    from the trial: another live process trains into it) waits for that process, then takes its
    finished summary instead of failing the trial or running it again."""
    import threading

    from pbomac.errors import RunLocked
    from pbomac.running import execution

    run = tmp_path / "trial"
    run.mkdir()
    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(3)"])
    threading.Thread(target=owner.wait, daemon=True).start()  # reaped as it ends (a zombie looks alive)
    calls = []

    def trial_fn(cfg, out):
        calls.append(out)
        (Path(out) / ".lock").write_text(f"{owner.pid} {socket.gethostname()}\n")
        (Path(out) / "summary.json").write_text(json.dumps({"meta_test": {"return_mean": -1.5}}))
        raise RunLocked(f"{out}: PID {owner.pid} is training into it")

    monkeypatch.setattr(execution, "_finished_conflict", lambda _run, _config: None)  # its config is ours
    try:
        result = execution._execute(trial_fn, {"seed": 0}, str(run))
    finally:
        owner.kill()
    assert result["ok"] and result["meta_test_return"] == -1.5 and calls == [str(run)]
