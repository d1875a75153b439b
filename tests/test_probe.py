"""A probe task with an analytic optimum tests meta-training and meta-test adaptation end to end.

The probe family (:mod:`pbomac.envs.probe`) is one step long: observe ``s``, act ``a``, reward
``-||s + a - g_k||^2`` with a hidden per-task target ``g_k`` on a circle of radius 0.6. The best
action ``a*(s) = g_k - s`` is known in closed form, and the observation does not reveal the task,
so no task-blind policy can be near ``a*`` on every task: only adaptation to a task's data can.
``pbomac train`` meta-trains on tasks 0-7 from a noisy expert's data and meta-tests on tasks 8-11;
the test then checks the adapted policy's actions against ``a*`` computed from the family's task
parameters (never from the data).
"""

from __future__ import annotations

import csv
import itertools
import json

import numpy as np
import pytest

from pbomac.algos import pbomac as pb
from pbomac.algos import td3bc
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.data import save_dataset
from pbomac.data.dataset import MultiTaskDataset, TaskData
from pbomac.envs import get_family
from pbomac.running.config import CertificateConfig, MetaTestConfig, TrainConfig
from pbomac.running.streams import stream_key
from pbomac.running.train import load_run, train

EXPERT_NOISE = 0.1  # std of the expert's Gaussian action noise; its data return is about -2 EXPERT_NOISE^2 = -0.02


def targets(family, tasks) -> np.ndarray:
    """The tasks' targets ``g_k`` from the family's task parameters, shape ``(len(tasks), 2)``."""
    return np.array([family.task_params(k)["target"] for k in tasks])


def probe_dataset(family, n_trajectories: int, noise: float = EXPERT_NOISE, seed: int = 0) -> MultiTaskDataset:
    """Every task's data from the family's env: ``a = clip(g_k - s + noise N(0, I), -1, 1)``."""
    out = {}
    for k in family.all_tasks:
        rng = np.random.default_rng([seed, k])
        (g,) = targets(family, [k])
        env = family.make(k)
        episodes = []
        for _ in range(n_trajectories):
            s, _ = env.reset(seed=int(rng.integers(2**31)))
            a = np.clip(g - s + noise * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
            s2, r, terminated, truncated, _ = env.step(a)
            episodes.append([(s, a, r, s2, terminated, truncated and not terminated)])
        env.close()
        out[k] = TaskData.from_episodes(episodes)
    params = {k: family.task_params(k) for k in out}
    return MultiTaskDataset(family.id, out, params, behaviour=f"probe expert, noise {noise}", seed=seed)


def shared_policy_error_floor(g: np.ndarray) -> float:
    """A lower bound on the mean (over tasks) action error ``||a - a*_k||`` of any policy that acts
    the same in every task: at any ``s``, ``||a - (g_j - s)|| + ||a - (g_k - s)|| >= ||g_j - g_k||``
    (triangle inequality), so pairing the tasks up bounds the error sum by the pairs' distances."""
    n = len(g)
    best = 0.0
    for order in itertools.permutations(range(n)):
        pairs = [(order[i], order[i + 1]) for i in range(0, n - 1, 2)]
        best = max(best, sum(np.linalg.norm(g[i] - g[j]) for i, j in pairs) / n)
    return best


def test_probe_family_optimum_is_analytic():
    """The env's reward is ``-||a - a*(s)||^2`` with ``a* = g_k - s`` from the task parameters:
    zero at ``a*`` and worse by exactly the squared distance elsewhere; one step ends the episode."""
    family = get_family("probe")
    assert family.spaces() == (2, 2, 1.0)
    assert set(family.train_tasks).isdisjoint(family.test_tasks)
    rng = np.random.default_rng(0)
    for k in family.all_tasks:
        (g,) = targets(family, [k])
        assert abs(np.linalg.norm(g) - family.radius) < 1e-12
        for seed in range(3):
            env = family.make(k)
            s, _ = env.reset(seed=seed)
            assert np.all(np.abs(s) <= family.start_range)
            opt = g - s
            assert np.all(np.abs(opt) <= 1.0)  # inside the action bound: radius + start_range <= 1
            d = rng.uniform(-0.1, 0.1, 2)  # |a* + d| <= 0.9 + 0.1: no clipping
            _, r_opt, term, _, _ = env.step(opt)
            assert term and abs(r_opt) < 1e-12
            env.reset(seed=seed)
            _, r, _, _, _ = env.step(opt + d)
            assert r == pytest.approx(-np.sum(d**2), rel=1e-9, abs=1e-12)


STEPS = 1000


@pytest.fixture(scope="module")
def probe_data(tmp_path_factory):
    """500 one-step trajectories per task (each task's adaptation split keeps 70% of them)."""
    family = get_family("probe")
    return save_dataset(probe_dataset(family, n_trajectories=500), tmp_path_factory.mktemp("probe") / "dataset.npz")


def probe_config(data, algo: str = "pbomac") -> TrainConfig:
    return TrainConfig(
        env="probe",
        algo=algo,
        data=str(data),
        steps=STEPS,
        steps_per_call=250,
        eval_every=STEPS,
        td3bc=TD3BCConfig(hidden=(32, 32), batch_size=64, lr=1e-3),
        pbomac=pb.PBOMACConfig(log_var_init_mean=-6.0),
        meta_test=MetaTestConfig(
            eval_train_tasks=False, random_episodes=20, num_evals=20, final_episodes=20, adapt_steps=300
        ),
        certificate=CertificateConfig(cert_samples=200),
    )


def adapted_action_errors(run, cfg: TrainConfig):
    """``||pi(s) - a*(s)||`` of the run's adapted policy on 100 fresh states (not the data's) per
    meta-test task, and each state's task index; also the learner and its checkpointed state."""
    first, state, _ = load_run(run)
    learner = getattr(first, "learner", first)  # load_run returns the learner (older trees: the setup)
    family = learner.setup.family
    tasks = tuple(learner.setup.test_tasks)
    assert tasks == family.test_tasks
    states = np.random.default_rng(123).uniform(-family.start_range, family.start_range, (len(tasks) * 100, 2))
    index = np.repeat(np.arange(len(tasks)), 100)
    optimum = targets(family, tasks)[index] - states
    adaptation = learner.adapt(state, tasks, stream_key(cfg.seed, "evaluation", cfg.steps))
    actions = np.asarray(learner.policy(state, adaptation)(states, index))
    return np.linalg.norm(actions - optimum, axis=1), index, (learner, state, adaptation, states, optimum)


def meta_test_curve(run) -> dict[int, float]:
    with open(run / "metrics.csv") as fh:
        rows = [row for row in csv.DictReader(fh) if row["meta_test_return"]]
    return {int(row["step"]): float(row["meta_test_return"]) for row in rows}


def test_pbomac_adapts_to_the_analytic_optimum(tmp_path, probe_data):
    """Meta-train PBOMAC on the 8 training tasks, adapt to each test task's offline data, and check
    the adapted mean policy against ``a*`` on fresh states, against every task-blind policy, and in
    the run's own files against the random policy and the untrained prior (step 0)."""
    cfg = probe_config(probe_data)
    summary = train(cfg, tmp_path / "run", progress=False, log=lambda message: None)
    error, index, (learner, state, adaptation, states, optimum) = adapted_action_errors(tmp_path / "run", cfg)
    per_task = np.array([error[index == j].mean() for j in range(index.max() + 1)])
    n = len(per_task)
    prior = td3bc.make_policy(td3bc.stack_tasks(state.actor.prior.mean, n), adaptation.stats, learner.setup.max_action)
    prior_error = np.linalg.norm(np.asarray(prior(states, index)) - optimum, axis=1).mean()
    floor = shared_policy_error_floor(targets(learner.setup.family, learner.setup.test_tasks))

    # Observed (CPU; seeds 0, 1, 2): mean error 0.08, 0.06, 0.07 (per task 0.04-0.11, max over
    # states 0.15); the meta-trained prior, not adapted, 0.59; any task-blind policy at least 0.56
    # (the floor). Without adaptation (snap_iter_nums 0) the error is 0.59; without meta-training
    # (2 meta-steps) 0.29. The tolerances leave about 2x room and stay far below both.
    assert floor > 0.5, floor
    assert per_task.max() < 0.2, per_task
    assert error.mean() < 0.15, error.mean()
    assert error.mean() < floor / 3, (error.mean(), floor)
    assert prior_error > 0.4, prior_error  # the adaptation, not the prior, finds each task's target

    # Returns: the optimum scores 0 and the mean policy's return is -E||a - a*||^2. Observed: -0.007,
    # -0.005, -0.005 (the noisy expert's data -0.020), random -0.93 to -1.15, the untrained prior
    # adapted at step 0 -0.09 to -0.13 (after 2 meta-steps -0.10).
    test, random = summary["meta_test"]["return_mean"], summary["random"]["return_mean"]
    assert random < -0.7, random
    assert test > random + 0.6, (test, random)
    assert test > -0.04, test  # near the optimum's 0: RMS action error below 0.2
    curve = meta_test_curve(tmp_path / "run")
    assert sorted(curve) == [0, STEPS]
    assert curve[STEPS] == pytest.approx(test)
    assert curve[STEPS] > curve[0] + 0.03, curve  # meta-training, not adaptation alone, gets it there
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["meta_test"]["return_mean"] == test


@pytest.mark.slow
def test_task_blind_multitask_baseline_stays_at_the_floor(tmp_path, probe_data):
    """Multi-task TD3+BC learns one policy for every task: on the same data and budget it learns
    ``a = -s + c`` but cannot find the test tasks' targets, so its action error stays at the
    task-blind floor and its return far below PBOMAC's (observed: error 0.58, floor 0.56, return
    -0.35 against PBOMAC's -0.007). Its policy sees each task's observation normaliser, which
    carries only sampling noise about the task-independent start states, hence the 0.9."""
    cfg = probe_config(probe_data, algo="mt-td3bc")
    summary = train(cfg, tmp_path / "run", progress=False, log=lambda message: None)
    error, _, (learner, *_) = adapted_action_errors(tmp_path / "run", cfg)
    floor = shared_policy_error_floor(targets(learner.setup.family, learner.setup.test_tasks))
    assert error.mean() > 0.9 * floor, (error.mean(), floor)
    test, random = summary["meta_test"]["return_mean"], summary["random"]["return_mean"]
    assert test > random + 0.3, (test, random)  # it does learn the task-independent part
    assert test < -0.2, test  # -E||a - a*||^2 <= -(mean error)^2, about -0.3 at the floor
