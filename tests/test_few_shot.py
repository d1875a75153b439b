"""The few-shot context (issue 30): ``meta_test.adapt_trajectories = K`` adapts, and certifies, on
the first ``K`` trajectories of each test task's adaptation split, fixed before training."""

import dataclasses

import jax
import numpy as np
import pytest

from pbomac.algos.td3bc import TD3BCConfig
from pbomac.data.dataset import TaskData
from pbomac.data.splits import split_task
from pbomac.errors import ConfigError
from pbomac.running.config import MetaTestConfig, TrainConfig
from pbomac.running.learners import make_learner
from pbomac.running.setup import Setup
from pbomac.running.streams import stream_key


def _ids(part):
    return np.unique(part.traj_id).tolist()


def test_k_trajectories_are_nested_and_leave_the_other_parts_alone(scripted_data):
    task = scripted_data.tasks[3]
    full = split_task(task, 3, 0.1, 0.2)
    by_k = {k: split_task(task, 3, 0.1, 0.2, adapt_trajectories=k) for k in (1, 2, 5, 7)}
    assert len(_ids(full.adapt)) == 7
    for k, split in by_k.items():
        assert len(_ids(split.adapt)) == k
        assert _ids(split.norm) == _ids(full.norm) and _ids(split.heldout) == _ids(full.heldout)
    assert set(_ids(by_k[1].adapt)) < set(_ids(by_k[2].adapt)) < set(_ids(by_k[5].adapt)) < set(_ids(by_k[7].adapt))
    assert _ids(by_k[7].adapt) == _ids(full.adapt)
    with pytest.raises(ConfigError, match="adapt_trajectories=8, but its adaptation split has 7"):
        split_task(task, 3, 0.1, 0.2, adapt_trajectories=8)


def _config(algo, k, **kw):
    return TrainConfig(
        algo=algo,
        env="point-robot-wind",
        env_options={"n_tasks": 6, "n_train": 4},
        steps=50,
        steps_per_call=50,
        td3bc=TD3BCConfig(hidden=(16, 16), batch_size=32),
        meta_test=MetaTestConfig(adapt_steps=3, adapt_trajectories=k, **kw),
    )


def test_too_many_trajectories_are_refused_before_training(scripted_data):
    with pytest.raises(ConfigError, match="task 4: adapt_trajectories=8"):
        Setup.build(_config("pbomac", 8), scripted_data.subset(range(6)))
    with pytest.raises(ConfigError, match="adapt_trajectories must be >= 0"):
        MetaTestConfig(adapt_trajectories=-1)


def _with_other_trajectories_changed(dataset, tasks, keep: dict):
    """``dataset`` with every row of ``tasks`` outside the trajectories ``keep[task]`` replaced by noise."""
    rng = np.random.default_rng(1)
    parts = dict(dataset.tasks)
    for k in tasks:
        t = parts[k]
        other = ~np.isin(t.traj_id, keep[k])
        fields = {f.name: getattr(t, f.name).copy() for f in dataclasses.fields(TaskData)}
        for name in ("obs", "action", "next_obs"):
            fields[name][other] = rng.uniform(-1, 1, fields[name][other].shape)
        fields["reward"][other] = rng.normal(size=int(other.sum()))
        parts[k] = TaskData(**fields)
    return dataclasses.replace(dataset, tasks=parts)


@pytest.mark.parametrize("algo", ["pbomac", "focal"])
def test_k_1_adapts_on_exactly_that_trajectory(scripted_data, algo):
    """Replacing every other trajectory of a test task (the rest of its adaptation split, its held-out
    part) changes nothing of the adaptation; changing that one trajectory does."""
    base = scripted_data.subset(range(6))
    setup = Setup.build(_config(algo, 1), base)
    tasks = setup.test_tasks
    first = {k: _ids(setup.split(k).adapt) for k in tasks}
    assert all(len(v) == 1 for v in first.values())
    keep = {k: first[k] + _ids(setup.split(k).norm) for k in tasks}  # the normaliser split stays too

    def adapted(dataset):
        learner = make_learner(Setup.build(_config(algo, 1), dataset))
        state = learner.init_state(stream_key(0, "init"))
        out = learner.adapt(state, tasks, jax.random.PRNGKey(3))
        return jax.tree_util.tree_leaves((out.adapted, out.data))

    reference = adapted(base)
    others_changed = adapted(_with_other_trajectories_changed(base, tasks, keep))
    assert all(np.array_equal(a, b) for a, b in zip(reference, others_changed, strict=True))
    norm_only = {k: _ids(setup.split(k).norm) for k in tasks}
    context_changed = adapted(_with_other_trajectories_changed(base, tasks, norm_only))
    assert not all(np.array_equal(a, b) for a, b in zip(reference, context_changed, strict=True))


@pytest.mark.parametrize("algo", ["pbomac-latent", "focal"])
def test_a_collected_context_comes_from_the_stated_policy(scripted_data, algo):
    """``online``: K episodes per task of the learner's own policy before adaptation; ``random``: K
    episodes of uniform random actions, which that policy would not have taken."""
    for source in ("online", "random"):
        learner = make_learner(Setup.build(_config(algo, 2, adapt_data=source), scripted_data.subset(range(6))))
        setup = learner.setup
        state = learner.init_state(stream_key(0, "init"))
        tasks = setup.test_tasks
        context = learner.context(state, tasks, jax.random.PRNGKey(5))
        policy = learner.context_policy(state, len(tasks), context.stats)
        for i, k in enumerate(tasks):
            t = context.collected.tasks[k]
            assert len(np.unique(t.traj_id)) == 2 and len(t) == 2 * setup.family.horizon
            own = policy(t.obs, np.full(len(t), i))
            assert np.all(np.abs(t.action) <= setup.max_action)
            assert np.allclose(own, t.action, atol=1e-5) is (source == "online")
        assert context.m == 2 * setup.family.horizon


def _fake_data(env):
    return f"/data/{env}"


def test_the_few_shot_spec_expands_to_the_stated_grid():
    from pbomac.running import experiment as ex

    spec = "configs/experiments/few-shot.json"
    selection = ex.expand_selection(spec, data_fn=_fake_data, check_paths=False)
    assert selection and all(t["config"]["meta_test"]["adapt_trajectories"] == 1 for t in selection)
    assert all(
        t["config"]["meta_test"]["adapt_data"] == "offline" and t["config"]["validation_tasks"] == 3 for t in selection
    )
    # every selected pair: a choice of adapt_steps, then the whole grid with it
    groups = []
    for algo, bench in {(t["algo"], t["benchmark"]) for t in selection}:
        grid = sorted(
            {t["vary"]["meta_test.adapt_steps"] for t in selection if (t["algo"], t["benchmark"]) == (algo, bench)}
        )
        group = {
            "algo": algo,
            "benchmark": bench,
            "env": bench,
            "grid": {"meta_test.adapt_steps": grid},
            "at": {"meta_test.adapt_trajectories": 1},
        }
        groups.append(
            {
                **group,
                "metric": "meta_test_return",
                "chosen": {"meta_test.adapt_steps": grid[0]},
                "validation_task_ids": [7, 8, 9],
            }
        )
        if bench == "cheetah-vel":
            groups += [{**groups[-1], "benchmark": b, "applied_from": bench} for b in ("cheetah-dir", "ant-dir")]
    trials = ex.expand_spec(spec, data_fn=_fake_data, check_paths=False, selection={"groups": groups})
    algos = ("pbomac", "pbomac-latent", "pretrain-finetune", "focal", "mt-td3bc")
    benches = ("point-robot-wind", "cheetah-vel", "cheetah-dir", "ant-dir", "metaworld-reach")
    points = {(k, c) for k in (1, 2, 5, 10, 0) for c in ("offline", "online")}
    assert len(trials) == len(algos) * len(benches) * len(points) * 3
    for algo in algos:
        for bench in benches:
            mine = [t for t in trials if (t["algo"], t["benchmark"]) == (algo, bench)]
            got = {
                (t["config"]["meta_test"]["adapt_trajectories"], t["config"]["meta_test"]["adapt_data"]) for t in mine
            }
            assert got == points and {t["seed"] for t in mine} == {0, 1, 2}
            if algo == "pbomac-latent":  # its own preset on every benchmark
                assert all(
                    t["config"]["latent"] and t["config"]["meta_test"]["adapt_objective"] == "bound" for t in mine
                )
            if algo in ("pbomac", "pretrain-finetune", "pbomac-latent"):
                choice = [c for c in mine[0]["config"]["certificate"]["choices"] if c["name"] == "adapt_steps"][-1]
                assert "at meta_test.adapt_trajectories = 1" in choice["chosen_on"]


def test_spec_fields_for_few_shot_refuse_bad_input(tmp_path):
    from pbomac.running import experiment as ex

    base = {"name": "x", "benchmarks": [{"id": "p", "config": "point-robot-wind"}], "algos": ["pbomac"], "seeds": [0]}
    cases = [
        (
            {"benchmarks": [{"id": "p", "config": "point-robot-wind", "algo_configs": {"focal": {}}}]},
            "not in the spec's algos",
        ),
        (
            {"benchmarks": [{"id": "p", "config": "point-robot-wind", "algo_configs": {"pbomac": "cheetah-vel"}}]},
            "is not the benchmark's",
        ),
        (
            {
                "select": {
                    "vary": {"meta_test.adapt_steps": [1, 2]},
                    "validation_tasks": 3,
                    "at": {"meta_test.adapt_steps": 1},
                }
            },
            "both fixed and selected",
        ),
        (
            {"select": {"vary": {"meta_test.adapt_steps": [1, 2]}, "validation_tasks": 3, "at": {"nope": 1}}},
            "not a config field",
        ),
    ]
    for change, message in cases:
        with pytest.raises(ConfigError, match=message):
            ex.expand_spec({**base, **change}, data_fn=_fake_data, check_paths=False)
