"""Run directories: training, summary, checkpoint round trip, resume, evaluate, CLI."""

import csv
import json
import math
import subprocess
import sys

import jax
import numpy as np
import pytest

from pbomac.algos import pbomac as pb
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.checkpoint import load_checkpoint, save_checkpoint
from pbomac.envs import get_family
from pbomac.running.config import DatasetConfig, MetaTestConfig, TrainConfig
from pbomac.running.train import evaluate_run, load_run, train

TINY = dict(
    steps_per_call=50,
    eval_every=50,
    td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
    meta_test=MetaTestConfig(random_episodes=2, num_evals=2, final_episodes=3, adapt_steps=4),
)
TRAIN_COLUMNS = (
    "critic_loss",
    "actor_loss",
    "critic_task_kl_term",
    "critic_meta_kl_term",
    "actor_task_kl_term",
    "actor_meta_kl_term",
    "q_mean",
    "meta_test_return",
)


def tiny_config(data, steps=100, **kw):
    return TrainConfig(env="point-robot-wind", data=str(data), steps=steps, **{"seed": 0, **TINY, **kw})


def read_metrics(run):
    with open(run / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


def theorem1_from_definition(p: dict) -> float:
    """Theorem 1 (Sun et al. 2023) recomputed with NumPy from the inputs ``paper`` logs:
    ``Lhat + X*(D) (KL_HQ + ln 2/delta) / n + X*(S) (KL_HQ + sum_i E KL_i + ln 2/delta) / (c n m)
    + (1 + c) b^2 / 8``."""
    log2d = np.log(2.0 / p["delta"])
    c, n, m, b = p["lambda_ratio"], p["n"], p["m"], p["loss_range"][1] - p["loss_range"][0]
    return float(
        p["terms"]["empirical"]
        + p["x_star_d"] * (p["kl_hyper"] + log2d) / n
        + p["x_star_s"] * (p["kl_hyper"] + p["kl_tasks_sum"] + log2d) / (c * n * m)
        + (1 + c) * b**2 / 8
    )


def tightened_from_definition(p: dict, grid_size: int) -> float:
    """The grid-``lambda`` form: per level ``min_lambda (A / lambda + lambda W b^2 / (8 K))`` over
    ``lambda = (K / W) 2^g``, ``g = -G/2 .. G/2 - 1``, with ``ln(2G/delta)`` in ``A``."""
    log_term = np.log(2.0 * grid_size / p["delta"])
    b = p["loss_range"][1] - p["loss_range"][0]

    def level(a, w, k):
        lam = k / w * 2.0 ** (np.arange(grid_size) - grid_size // 2)
        return np.min(a / lam + lam * w * b**2 / (8 * k))

    n, m = p["n"], p["m"]
    return float(
        p["terms"]["empirical"]
        + level(p["kl_hyper"] + log_term, p["x_star_d"], n)
        + level(p["kl_hyper"] + p["kl_tasks_sum"] + log_term, p["x_star_s"], n * m)
    )


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, scripted_data_path):
    run = tmp_path_factory.mktemp("runs") / "tiny"
    summary = train(tiny_config(scripted_data_path), run, progress=False, tensorboard=True)
    return run, summary


def read_scalars(folder) -> dict[str, dict[int, float]]:
    """Every scalar of the TensorBoard event files in ``folder``: ``{tag: {step: value}}`` (the
    TFRecord framing read by hand: length, its CRC, the Event proto, its CRC)."""
    import struct

    from tensorboardX.proto.event_pb2 import Event

    out: dict[str, dict[int, float]] = {}
    for path in sorted(folder.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        i = 0
        while i < len(data):
            (length,) = struct.unpack("<Q", data[i : i + 8])
            event = Event.FromString(data[i + 12 : i + 12 + length])
            i += 12 + length + 4
            for value in event.summary.value:
                out.setdefault(value.tag, {})[event.step] = value.simple_value
    return out


def test_tensorboard_holds_every_metrics_value(tiny_run):
    run, summary = tiny_run
    scalars = read_scalars(run / "tensorboard")
    rows = read_metrics(run)
    assert rows
    for row in rows:
        step = int(row["step"])
        for column, value in row.items():
            if column != "step" and value not in ("", None):
                assert scalars[column][step] == pytest.approx(float(value), rel=1e-6), (column, step)
    assert scalars["final/meta_test_return"][summary["steps"]] == pytest.approx(summary["meta_test"]["return_mean"])
    assert "meta_test_return" in scalars and len(scalars["meta_test_return"]) == sum(
        bool(r["meta_test_return"]) for r in rows
    )


def test_run_directory_contents(tiny_run, scripted_data):
    run, summary = tiny_run
    for name in ("config.json", "metrics.csv", "checkpoint.npz", "curve.png", "summary.json"):
        assert (run / name).is_file(), name
    on_disk = json.loads((run / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for key in ("env", "seed", "steps"):
        assert key in on_disk
    assert on_disk["steps"] == 100
    for block in ("meta_test", "meta_train", "random"):
        assert np.isfinite(on_disk[block]["return_mean"]) and np.isfinite(on_disk[block]["return_std"])
    assert np.isfinite(on_disk["behaviour"]["return_mean"])
    bound = on_disk["bound"]
    paper = bound["paper"]
    assert set(paper["terms"]) == {"empirical", "task_complexity", "sample_complexity", "confidence"}
    assert isinstance(paper["vacuous"], bool) and paper["valid_as_stated"] is False
    assert paper["x_star_s"] == 20 and paper["x_star_d"] == 1  # whole 20-step trajectories are cliques
    # the inputs of Theorem 1, from the data and the config rather than from the certificate code
    train_tasks = get_family("point-robot-wind").train_tasks
    assert paper["n"] == len(train_tasks) == 10
    assert paper["m"] == min(len(scripted_data.tasks[k]) for k in train_tasks) == 200
    assert paper["delta"] == bound["delta"]["paper"] and paper["lambda_ratio"] == 1.0
    assert paper["loss_range"] == [0.0, 1.0] and 0 <= paper["terms"]["empirical"] <= 1
    assert paper["kl_hyper"] > 0 and paper["kl_tasks_sum"] > 0
    assert paper["value"] == pytest.approx(theorem1_from_definition(paper), rel=1e-9)
    assert paper["tightened"]["grid_size"] == 32
    tight = tightened_from_definition(paper, 32)
    assert paper["tightened"]["value"] == pytest.approx(tight, rel=1e-9)
    # the grid holds the paper's lambda, so the tightened form is at most Theorem 1 at ln(2G/delta)
    assert tight <= theorem1_from_definition({**paper, "delta": paper["delta"] / 32}) * (1 + 1e-12)
    assert paper["vacuous"] == (paper["value"] > 1) and paper["tightened"]["vacuous"] == (tight > 1)
    assert [r["task"] for r in bound["per_task"]] == list(range(10, 15))
    for r in bound["per_task"]:
        assert r["valid"] and 0 <= r["empirical"] <= r["empirical_upper"] <= r["value"] <= 1
        assert {"task", "value", "empirical", "heldout", "kl", "m_eff"} <= set(r)
    assert set(bound["transfer"]) >= {"value", "empirical", "heldout", "n_tasks", "kl"}
    assert bound["transfer"]["n_tasks"] == 5 and bound["transfer"]["value"] >= bound["transfer"]["floor"]
    d = bound["delta"]
    assert d["paper"] + d["transfer_task_level"] + d["transfer_heldout"] + d["return_transfer"] + 5 * (
        d["per_task_sample_level"] + d["per_task_monte_carlo"] + d["return_per_task"]
    ) == pytest.approx(d["total"])
    assert bound["transfer"]["heldout_bound"]["delta"] == d["transfer_heldout"]
    assert bound["choices"] == []
    objective = dict(on_disk["objective"])
    assert objective.pop("vs_bound") == bound["objective_vs_bound"]
    assert objective == {
        "learner": "pbomac",
        "sampler": "uniform",
        "x_star_s": 1.0,
        "x_star_d": 1.0,
        "lambda_ratio": 1.0,
        "task_kl_term": True,
        "meta_kl_term": True,
        "adapt_objective": "td3bc",
        "adapt_lambda_ratio": 1.0,
        "adapt_init": "prior",
    }
    assert not bound["objective_vs_bound"]["meta_training"]["same"]
    assert on_disk["throughput"]["steps_per_s"] > 0
    rows = read_metrics(run)
    assert [int(float(r["step"])) for r in rows] == [0, 50, 100]
    assert rows[0]["meta_test_return"] != "" and rows[0]["critic_loss"] == ""
    assert all(r[c] != "" for r in rows[1:] for c in TRAIN_COLUMNS)
    # one final adaptation, the curve's last: its meta-train rollouts are the summary's; the test tasks
    # get meta_test.final_episodes episodes of the same adapted policy (the curve's num_evals differ)
    assert float(rows[-1]["meta_train_return"]) == pytest.approx(on_disk["meta_train"]["return_mean"], rel=1e-6)
    assert on_disk["meta_train"]["episodes_per_task"] == 2
    assert on_disk["meta_test"]["episodes_per_task"] == TINY["meta_test"].final_episodes == 3
    assert MetaTestConfig().final_episodes == 50  # the default: enough episodes for a per-task return bound
    ret = bound["return"]
    assert ret["policies"][0] == "mean_policy" and ret["mean_policy"]["covers"] == on_disk["meta_test"]["policy"]
    rows_r = ret["mean_policy"]["per_task"]
    assert [r["task"] for r in rows_r] == list(range(10, 15)) and all(r["episodes"] == 3 for r in rows_r)
    assert [r["return_mean"] for r in rows_r] == pytest.approx(list(on_disk["meta_test"]["per_task"].values()))
    assert [r["r_random"] for r in rows_r] == pytest.approx(list(on_disk["random"]["per_task"].values()))
    assert np.mean([r["r_data"] for r in rows_r]) == pytest.approx(on_disk["behaviour"]["return_mean"])
    assert all(0 <= r["lower"] <= r["mean"] <= 1 for r in rows_r) and ret["mean_policy"]["transfer"]["valid"]
    assert "covers" in bound and "Gibbs" in bound["covers"]["per_task"]
    assert on_disk["throughput"]["timed_steps"] == 100 and on_disk["throughput"]["compile_s"] > 0
    config = json.loads((run / "config.json").read_text())
    assert config["td3bc"]["hidden"] == [16, 16] and config["steps"] == 100


def test_checkpoint_round_trip(tmp_path):
    state = pb.init_state(jax.random.PRNGKey(5), TINY["td3bc"], pb.PBOMACConfig(), 3, 2, 2)
    save_checkpoint(tmp_path / "c.npz", state, {"step": 7})
    template = pb.init_state(jax.random.PRNGKey(0), TINY["td3bc"], pb.PBOMACConfig(), 3, 2, 2)
    back, meta = load_checkpoint(tmp_path / "c.npz", template)
    assert meta["step"] == 7
    assert jax.tree.structure(back) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(state), strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_resume_matches_uninterrupted_run(tmp_path, tiny_run, scripted_data_path):
    run_full, _ = tiny_run
    run = tmp_path / "resumed"
    train(tiny_config(scripted_data_path, steps=50), run, progress=False)  # "killed" after step 50
    train(tiny_config(scripted_data_path, steps=100), run, progress=False)  # resumes
    full, resumed = read_metrics(run_full), read_metrics(run)
    assert len(full) == len(resumed) == 3
    for a, b in zip(full[1:], resumed[1:], strict=True):
        for c in TRAIN_COLUMNS:
            assert float(a[c]) == pytest.approx(float(b[c]), rel=1e-6), c
    _, s_full, _ = load_run(run_full)
    _, s_res, _ = load_run(run)
    for a, b in zip(jax.tree.leaves(s_full), jax.tree.leaves(s_res), strict=True):
        assert np.allclose(a, b, rtol=1e-6, atol=1e-7)


def test_resume_refuses_a_different_config(tmp_path, scripted_data_path):
    from pbomac.errors import RunDirError

    run = tmp_path / "r"
    train(tiny_config(scripted_data_path, steps=50), run, progress=False)
    with pytest.raises(RunDirError, match="different config"):
        train(tiny_config(scripted_data_path, steps=100, seed=1), run, progress=False)


def test_evaluate_reloads_the_checkpoint(tiny_run):
    run, summary = tiny_run
    again = evaluate_run(run)
    assert again["meta_test"]["return_mean"] == pytest.approx(summary["meta_test"]["return_mean"], abs=1e-5)
    assert again["bound"]["paper"]["value"] == pytest.approx(summary["bound"]["paper"]["value"], rel=1e-5)


def test_evaluate_with_other_adaptation_settings_writes_beside_the_run(tiny_run):
    run, summary = tiny_run
    before = (run / "summary.json").read_text()
    other = evaluate_run(run, overrides={"meta_test": {"adapt_lambda_ratio": 1e6, "adapt_init": "trained-variance"}})
    out = run / "adapt_lambda_ratio-1e+06-adapt_init-trained-variance"
    assert other["out"] == str(out) and (out / "summary.json").is_file()
    assert other["objective"]["adapt_lambda_ratio"] == 1e6 and other["objective"]["adapt_init"] == "trained-variance"
    assert other["meta_test"]["per_task"] != summary["meta_test"]["per_task"]
    assert (run / "summary.json").read_text() == before


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "pbomac.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_cli_train_and_evaluate(tmp_path, scripted_data_path):
    run = tmp_path / "cli"
    proc = _cli(
        "train",
        "--env",
        "point-robot-wind",
        "--data",
        str(scripted_data_path.parent),
        "--out",
        str(run),
        "--steps",
        "100",
        "--steps-per-call",
        "50",
        "--eval-every",
        "50",
        "--hidden",
        "16,16",
        "--batch-size",
        "32",
        "--num-evals",
        "2",
        "--final-episodes",
        "2",
        "--snap-iter-nums",
        "4",
        "--random-episodes",
        "2",
        "--no-progress",
    )
    assert proc.returncode == 0, proc.stderr
    assert "meta-test return" in proc.stdout and "per-task certificates" in proc.stdout
    assert json.loads((run / "summary.json").read_text())["steps"] == 100
    proc = _cli("evaluate", str(run))
    assert proc.returncode == 0, proc.stderr
    assert "meta-test return" in proc.stdout
    assert "point-robot-wind" in _cli("envs").stdout


def test_cli_bad_config_is_one_line(tmp_path, scripted_data_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"pbomac": {"hiden": [8]}}))
    proc = _cli("train", "--data", str(scripted_data_path), "--out", str(tmp_path / "x"), "--config", str(bad))
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "pbomac.hiden" in proc.stderr, proc.stderr
    proc = _cli("evaluate", str(tmp_path / "nothing"))
    assert proc.returncode == 2 and "not a run directory" in proc.stderr


def test_online_adaptation(tiny_run):
    """--adapt online: the prior's mean policy collects snap_init_steps steps per test task."""
    run, _ = tiny_run
    learner, state, _ = load_run(
        run, overrides={"meta_test": {"adapt_data": "online", "num_evals": 2}}, how="in a test"
    )
    setup = learner.setup
    (returns, _, _), adapted, stats, data = learner.meta_test(state, setup.test_tasks, jax.random.PRNGKey(0))
    assert returns.shape == (5, 2) and np.isfinite(returns).all()
    assert data.reward.shape == (5, 600)  # 30 episodes of 20 steps
    assert np.allclose(stats.mean, setup.prior_stats.mean)
    summary = evaluate_run(run, overrides={"meta_test": {"adapt_data": "online", "num_evals": 2, "final_episodes": 2}})
    assert summary["meta_test"]["adapt"] == "online"


def test_certificate_kl_terms_match_numpy(tiny_run):
    """The certificate's KL terms against an independent NumPy evaluation of the closed forms."""
    from pbomac.running.certificate import theorem1_section

    run, _ = tiny_run
    learner, state, _ = load_run(run)
    setup = learner.setup
    cfg = setup.cfg.pbomac
    adapted, _, data = learner.adapt(state, setup.test_tasks, jax.random.PRNGKey(0))
    cert = theorem1_section(setup, state, adapted, data, jax.random.PRNGKey(1), window=0)
    assert cert["x_star_s"] == 1.0  # k = 0: transitions i.i.d.
    flat = lambda tree: np.concatenate([np.asarray(x, np.float64).ravel() for x in jax.tree.leaves(tree)])  # noqa: E731
    mu_p, lv_p = flat(state.critic.prior.mean), flat(state.critic.prior.log_var)
    kp, kq = cfg.kappa_prior, cfg.kappa_post
    D = 2 * mu_p.size
    kl_hq = (np.sum(mu_p**2) + np.sum(lv_p**2) + D * kq**2) / (2 * kp**2) + D * np.log(kp / kq) - D / 2
    assert cert["kl_hyper"] == pytest.approx(kl_hq, rel=1e-5)
    ekl = 0.0
    for i in range(len(setup.family.train_tasks)):
        mu_i = flat(jax.tree.map(lambda x: x[i], state.critic.post.mean))
        lv_i = flat(jax.tree.map(lambda x: x[i], state.critic.post.log_var))
        ekl += 0.5 * np.sum(lv_p - lv_i - 1 + (np.exp(lv_i) + (mu_i - mu_p) ** 2 + kq**2) * np.exp(-lv_p + kq**2 / 2))
    assert cert["kl_tasks_sum"] == pytest.approx(ekl, rel=1e-4)
    assert (
        0 <= cert["terms"]["empirical"] <= setup.cfg.certificate.loss_bound
        and 0 <= cert["meta_test_surrogate_in_sample"] <= setup.cfg.certificate.loss_bound
    )


def test_certificate_at_the_trained_lambda_ratio(tiny_run):
    """With lambda_ratio c the certificate is Theorem 1 at lambda = c n m / X*(S), and the paper's
    form (c = 1) is reported beside it, with the same KL terms."""
    from dataclasses import replace

    from pbomac.running.certificate import theorem1_section as certificate
    from pbomac.running.setup import Setup

    run, _ = tiny_run
    learner, state, _ = load_run(run)
    setup = learner.setup
    test = learner.adapt(state, setup.test_tasks, jax.random.PRNGKey(0))
    paper = certificate(setup, state, test.adapted, test.data, jax.random.PRNGKey(1))
    tempered_setup = Setup.build(replace(setup.cfg, pbomac=replace(setup.cfg.pbomac, lambda_ratio=8.0)))
    tempered = certificate(tempered_setup, state, test.adapted, test.data, jax.random.PRNGKey(1))
    assert "paper_lambda" not in paper and paper["lambda_ratio"] == 1.0 and tempered["lambda_ratio"] == 8.0
    assert tempered["paper_lambda"]["value"] == pytest.approx(paper["value"])
    assert tempered["terms"]["sample_complexity"] == pytest.approx(paper["terms"]["sample_complexity"] / 8)
    b = setup.cfg.certificate.loss_bound
    assert tempered["terms"]["confidence"] == pytest.approx(9 * b**2 / 8)
    assert tempered["terms"]["task_complexity"] == pytest.approx(paper["terms"]["task_complexity"])
    assert tempered["tightened"]["value"] == pytest.approx(paper["tightened"]["value"])  # lambda-free


def test_cli_certify(tiny_run):
    run, _ = tiny_run
    proc = _cli("certify", str(run), "--window", "4")
    assert proc.returncode == 0, proc.stderr
    cert = json.loads((run / "certificate.json").read_text())
    assert cert["paper"]["x_star_s"] == 5 and cert["paper"]["sample_graph"]["window"] == 4
    assert all(r["x_star"] == 5 and r["window"] == 4 for r in cert["per_task"])
    assert set(cert) >= {"paper", "per_task", "transfer", "delta", "choices", "return", "covers"}
    for word in ("heldout", "transfer", "Theorem 1", "delta", "return certificates", "not valid: the window"):
        assert word in proc.stdout
    # a window of 4 steps in 20-step trajectories is an assumption Markov trajectories break
    assert all(not r["valid"] and r["valid_under_assumption"] and "k = 4" in r["assumption"] for r in cert["per_task"])
    assert not cert["transfer"]["valid"] and "k = 4" in cert["transfer"]["why_not_valid"]
    assert cert["transfer"]["heldout_bound"]["valid"]  # the held-out route reads no dependency model
    # and a window chosen after training is a choice among 2
    assert [(c["name"], c["candidates"]) for c in cert["choices"]] == [("dgod_window", 2)]
    assert cert["choices"][0]["cost_nats"] == pytest.approx(math.log(2))
    for flags, word in (
        (("--delta", "5"), "delta"),
        (("--choice", "eps"), "--choice"),
        (("--cert-epsilon", "7"), "cert_epsilon"),
    ):
        bad = _cli("certify", str(run), *flags)
        assert bad.returncode != 0 and "Traceback" not in bad.stderr and word in bad.stderr, bad.stderr
    paid = _cli("certify", str(run), "--choice", "cert_epsilon=2:tried after 0.25")
    assert paid.returncode == 0, paid.stderr
    cert = json.loads((run / "certificate.json").read_text())
    assert cert["choices"] == [
        {
            "name": "cert_epsilon",
            "candidates": 2,
            "chosen_on": "tried after 0.25",
            "cost_nats": pytest.approx(0.6931471805599453),
            "paid": "ln(candidates)",
        }
    ]


def test_certify_adapts_without_rollouts(tiny_run, monkeypatch):
    """``pbomac certify`` adapts without rolling out an episode and certifies exactly what a
    meta-test's adaptation with the same key certifies; its only rollouts are those of the return
    certificate, after the adaptation: the adapted policies' final episodes and the random baseline."""
    from pbomac import cli
    from pbomac.running import certified_learners, evaluation, learner_base
    from pbomac.running.streams import stream_key

    run, _ = tiny_run
    learner, state, _ = load_run(run)
    setup = learner.setup
    k_adapt, k_cert = jax.random.split(stream_key(setup.cfg.seed, "certify", int(state.step)))
    test = learner.meta_test(state, setup.test_tasks, k_adapt)
    expected = learner.certificate(state, test.adaptation, k_cert)

    def no_rollout(*args, **kwargs):
        raise AssertionError("certify's adaptation rolled out episodes")

    real, rolled = evaluation.rollout, []

    def recorded(family, tasks, episodes, policy, seed=0, **kw):
        out = real(family, tasks, episodes, policy, seed=seed, **kw)
        rolled.append((tuple(tasks), episodes, out.returns))
        return out

    for module in (learner_base, certified_learners):  # every learner module that rolls out
        monkeypatch.setattr(module, "rollout", no_rollout)
    monkeypatch.setattr(evaluation, "rollout", recorded)
    args = cli.build_parser().parse_args(["certify", str(run)])
    assert args.fn(args) == 0
    cert = json.loads((run / "certificate.json").read_text())
    assert {k: cert[k] for k in expected} == json.loads(json.dumps(expected))
    assert set(cert) - set(expected) == {"return", "run", "steps"}
    # the return certificate reads the rollouts made after adapting: mean policy (and Gibbs), random baseline
    final, random_episodes = setup.cfg.meta_test.final_episodes, setup.cfg.meta_test.random_episodes
    ret = cert["return"]
    assert [e for _, e, _ in rolled] == [final] * len(ret["policies"]) + [random_episodes]
    assert all(t == tuple(setup.test_tasks) for t, _, _ in rolled)
    for name, (_, _, returns) in zip(ret["policies"], rolled[:-1], strict=True):
        assert [r["return_mean"] for r in ret[name]["per_task"]] == pytest.approx(list(returns.mean(axis=1)))
    assert list(ret["r_random"].values()) == pytest.approx(list(rolled[-1][2].mean(axis=1)))


def test_dgod_sampler_trains_with_graph_x_star(tmp_path, scripted_data_path, monkeypatch):
    """The DGOD sampler's sub-datasets, the objective's X*(S) and the certificate's come from one
    dependency graph of the training data, built once per run."""
    from pbomac.running import certificate_constants as certificate_mod  # where the covers are built
    from pbomac.running import setup as setup_mod

    built = []
    real = certificate_mod.checked_window_cover

    def counted(dataset, tasks, k):
        built.append(tuple(tasks))
        return real(dataset, tasks, k)

    monkeypatch.setattr(setup_mod, "checked_window_cover", counted)
    monkeypatch.setattr(certificate_mod, "checked_window_cover", counted)
    cfg = tiny_config(
        scripted_data_path,
        steps=50,
        td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
        dataset=DatasetConfig(sampler="dgod", dgod_window=3),
        meta_test=MetaTestConfig(eval_train_tasks=False, num_evals=2, final_episodes=2, adapt_steps=4),
    )
    s = train(cfg, tmp_path / "dgod", progress=False)
    objective = {k: v for k, v in s["objective"].items() if k != "vs_bound"}
    assert objective == {
        "learner": "pbomac",
        "sampler": "dgod",
        "x_star_s": 4.0,
        "x_star_d": 1.0,
        "lambda_ratio": 1.0,
        "task_kl_term": True,
        "meta_kl_term": True,
        "adapt_objective": "td3bc",
        "adapt_lambda_ratio": 1.0,
        "adapt_init": "prior",
    }
    train_tasks = tuple(get_family("point-robot-wind").train_tasks)
    assert built.count(train_tasks) == 1, built  # the per-task certificates' graphs are one test task each
    assert s["bound"]["paper"]["x_star_s"] == 4.0  # the certificate reads the same graph
    assert np.isfinite(s["meta_test"]["return_mean"])


@pytest.mark.parametrize("train_tasks, test_tasks, adaptations", [((0, 1), (0, 1), 1), ((0, 1), (2, 3), 2)])
def test_a_run_tested_on_its_training_tasks_adapts_once_per_evaluation(train_tasks, test_tasks, adaptations):
    """Fwd-Back meta-tests on its training tasks: the meta-test's rollouts serve as the meta-train
    rollouts instead of a second adaptation of the same tasks (the costly part of an evaluation)."""
    from types import SimpleNamespace

    from pbomac.running.train import evaluate_state

    calls = []

    class Counting:
        setup = SimpleNamespace(cfg=tiny_config("unused"), train_tasks=train_tasks, test_tasks=test_tasks)

        def meta_test(self, state, tasks, key, adapt=None, num_evals=None):
            calls.append(tuple(tasks))
            return SimpleNamespace(rollouts=SimpleNamespace(returns=np.full(len(tasks), float(len(calls)))))

        def train_task_rollouts(self, state, num_evals, seed):
            return None

    ev = evaluate_state(Counting(), None, jax.random.key(0))
    assert calls == [test_tasks, train_tasks][:adaptations]
    assert (ev["meta_train"] is ev["meta_test"].rollouts) == (adaptations == 1)


def test_settings_changed_after_training_are_charged(tiny_run):
    """A certificate setting that differs from the run's config.json (window, delta, epsilon,
    posterior draws, adaptation, final episodes) is a choice among 2, charged without --choice;
    one the user already names with --choice, or one left as trained, is not charged again."""
    from pbomac.running.train import post_hoc_choices

    run, _ = tiny_run
    learner, _, _ = load_run(
        run,
        overrides={"certificate": {"cert_epsilon": 0.25, "cert_delta": 0.1}, "meta_test": {"final_episodes": 7}},
        window=4,
    )
    auto = learner.setup.cfg.certificate.choices
    assert [(c["name"], c["candidates"]) for c in auto] == [
        ("final_episodes", 2),
        ("cert_delta", 2),
        ("cert_epsilon", 2),
        ("dgod_window", 2),
    ]
    assert "0.5 in the run's config.json, 0.25 here" in auto[2]["chosen_on"]
    named = {"name": "eps", "candidates": 3, "chosen_on": "tried 0.25, 0.5, 1"}
    learner, _, _ = load_run(run, overrides={"certificate": {"cert_epsilon": 0.25, "choices": [named]}}, window=None)
    assert learner.setup.cfg.certificate.choices == (named,)  # --window -1 is the trained model
    cfg = learner.setup.cfg
    assert post_hoc_choices(cfg, cfg) == ()
    from dataclasses import replace

    other = replace(cfg, meta_test=replace(cfg.meta_test, adapt_objective="bound", adapt_steps=9))
    assert [c["name"] for c in post_hoc_choices(cfg, other)] == ["adapt_objective", "adapt_steps"]


def test_final_evaluation_reuses_the_adaptation_and_rolls_out_both_policies(tiny_run, monkeypatch):
    """``summarize`` reuses training's last evaluation where its episode count is the final one,
    else rolls the same adapted mean policy out again for ``final_episodes``; a learner with a
    Gibbs policy has it rolled out as many episodes (its draws from the evaluation stream) and both
    certified, each at half the return shares of delta."""
    from pbomac.bounds.returns import episode_costs
    from pbomac.running import evaluation
    from pbomac.running.streams import stream_key
    from pbomac.running.train import evaluate_state, summarize

    run, _ = tiny_run
    learner, state, _ = load_run(run, overrides={"meta_test": {"num_evals": 3, "final_episodes": 3}})
    setup = learner.setup
    step = int(state.step)
    key = stream_key(setup.cfg.seed, "evaluation", step)
    ev = evaluate_state(learner, state, key)
    real, rolled = evaluation.rollout, []

    def recorded(family, tasks, episodes, policy, seed=0, **kw):
        out = real(family, tasks, episodes, policy, seed=seed, **kw)
        rolled.append((episodes, seed, out.returns))
        return out

    monkeypatch.setattr(evaluation, "rollout", recorded)
    monkeypatch.setattr(learner, "gibbs_policy", lambda *a: None, raising=False)
    quiet = lambda message: None  # noqa: E731
    same = summarize(learner, state, {}, log=quiet, evaluation=ev)
    assert same["meta_test"]["return_mean"] == pytest.approx(float(ev["meta_test"].returns.mean()))
    assert [e for e, _, _ in rolled] == [setup.cfg.meta_test.random_episodes]  # the random baseline only
    assert "gibbs" not in same["meta_test"] and same["bound"]["return"]["policies"] == ["mean_policy"]
    split = same["bound"]["delta"]
    assert same["bound"]["return"]["delta"]["per_task"] == pytest.approx(split["return_per_task"])

    drawn = []

    def gibbs_policy(state_, adaptation, episodes, k):
        drawn.append(episodes)
        return learner.policy(state_, adaptation)  # a stand-in: any policy of the right shape

    learner, state, _ = load_run(run, overrides={"meta_test": {"num_evals": 3, "final_episodes": 4}})
    setup = learner.setup
    monkeypatch.setattr(learner, "gibbs_policy", gibbs_policy, raising=False)
    rolled.clear()
    both = summarize(learner, state, {}, log=quiet, evaluation=ev)
    assert [e for e, _, _ in rolled] == [4, 4, setup.cfg.meta_test.random_episodes] and drawn == [4]
    (_, _, mean), (_, _, gibbs), (_, _, rand) = rolled
    assert both["meta_test"]["episodes_per_task"] == 4 and both["meta_test"]["gibbs"]["episodes_per_task"] == 4
    assert both["meta_test"]["gibbs"]["return_mean"] == pytest.approx(float(gibbs.mean()))
    assert rolled[0][1] != rolled[1][1]  # the Gibbs episodes have environment seeds of their own
    ret = both["bound"]["return"]
    assert ret["policies"] == ["mean_policy", "gibbs_policy"] and "draw" in ret["gibbs_policy"]["covers"]
    assert ret["delta"]["per_task"] == pytest.approx(split["return_per_task"] / 2)
    r_data = [setup.dataset.tasks[t].trajectory_returns().mean() for t in setup.test_tasks]
    for name, returns in (("mean_policy", mean), ("gibbs_policy", gibbs)):
        for row, r, lo, hi in zip(ret[name]["per_task"], returns, rand.mean(axis=1), r_data, strict=True):
            c = episode_costs(r, lo, hi)
            want = 1 - _reference_kl_inverse(c.mean(), math.log(1 / ret["delta"]["per_task"]) / 4)
            assert row["lower"] == pytest.approx(want, abs=1e-9) and row["episodes"] == 4
    from pbomac.running.report import format_summary

    table = format_summary(both)
    assert "Gibbs policy" in table and "lower bound (gibbs policy)" in table and "held-out losses" in table


def _reference_kl_inverse(q, c):
    from scipy.optimize import brentq

    from pbomac.bounds.kl import kl_bernoulli

    if kl_bernoulli(q, 1 - 1e-15) <= c:
        return 1.0
    return brentq(lambda p: kl_bernoulli(q, p) - c, q, 1 - 1e-15, xtol=1e-15)


def test_metrics_values_reach_the_sink_once_also_across_a_resume(tmp_path):
    from pbomac.running.train import MetricsLog

    class Sink:
        def __init__(self):
            self.sent = []

        def emit(self, step, values):
            self.sent += [(step, k, v) for k, v in values.items()]

    log, sink = MetricsLog(tmp_path / "metrics.csv"), Sink()
    log.sink = sink
    log.append({"step": 50, "critic_loss": 1.5})
    log.write()
    log.update_last({"meta_test_return": -3.0})
    log.write()
    log.write()
    assert sink.sent == [(50, "critic_loss", 1.5), (50, "meta_test_return", -3.0)]
    resumed, later = MetricsLog.load(tmp_path / "metrics.csv", 50), Sink()
    resumed.sink = later
    resumed.append({"step": 100, "critic_loss": 1.0})
    resumed.write()
    assert later.sent == [(100, "critic_loss", 1.0)]  # the rows read back were sent by the first run
