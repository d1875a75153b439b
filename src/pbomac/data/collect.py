"""Expert data: train one SAC agent per task, all tasks as one vectorised computation, then record
trajectories of the stochastic policies.

:func:`collect` builds ONE Gymnasium vector env over all (task, copy) pairs
(:func:`pbomac.envs.vector.make_vector_env`, ``envs_per_task`` copies per task), acts uniformly
at random for a warm-up, then alternates vector-env steps (one batched :func:`pbomac.data.sac.act`
call for all envs) and SAC gradient steps (one :func:`pbomac.data.sac.update` call vmapped over
tasks, each task sampling its own replay buffer; the agents split over the devices, one CPU device
per core under the CLI). Afterwards it records ``n_trajectories`` full
episodes per task with sampled actions, again in one vector env, and writes ``dataset.npz`` and
``collect.json``. A checkpoint (``collect_checkpoint.npz``: agents, replay buffers, step counter,
RNG states) is written every ``checkpoint_every`` of the budget, so a killed collection resumes
when called again with the same arguments (episodes in progress restart); it is deleted once the
dataset is written. The dataset's metadata records the collection's arguments
(``extra["collect_arguments"]``): a folder that already holds a finished dataset is not collected
again (same arguments) nor overwritten (other arguments) unless ``force``.

The steps are named: :func:`_plan` (arguments checked, the checkpoint's fingerprint),
:func:`finished_collection` (a finished dataset kept), :func:`pbomac.data.sac_experts.train_experts`
(resume, the SAC loop), :func:`pbomac.data.sac_experts.record_episodes`, then :func:`_dataset`,
:func:`_report` and :func:`_write`; the replay buffers, the agents' spread over the devices and the
loop live in :mod:`pbomac.data.sac_experts`.

Episodes end when the env terminates or truncates, or after ``family.horizon`` steps. Only a true
termination stops bootstrapping: the SAC target uses ``d = terminated``; at a truncation the
replay stores the episode's final observation (``info["final_obs"]`` of the same-step
auto-reset) as ``s'``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from pbomac.data import DATASET_FILE, sac
from pbomac.data.dataset import MultiTaskDataset, TaskData, load_dataset, read_dataset_metadata, save_dataset
from pbomac.data.sac_experts import Checkpoints, ExpertSetup, Trained, record_episodes, train_experts
from pbomac.errors import ConfigError, DatasetError, RunDirError
from pbomac.io import read_json_object, write_json

REPORT_FILE = "collect.json"
CHECKPOINT_FILE = "collect_checkpoint.npz"

# Per-family defaults: env steps per task, random warm-up steps per task, SAC hyper-parameters.
DEFAULT_BUDGETS: dict[str, dict] = {
    # Point-Robot-Wind (horizon 20): 250 episodes per task; small networks and α_0 = 0.1 (α moves
    # by about lr per Adam step, so from 1.0 it would need ~10^4 steps to reach its working range)
    # give experts near the authors' (stochastic return about -2.3) in about 2 minutes on 2 cores.
    "point-robot-wind": {
        "env_steps": 5000,
        "warmup_steps": 400,
        "config": sac.SACConfig(hidden=(64, 64), init_temperature=0.1),
    },
    "cheetah-dir": {"env_steps": 300_000, "warmup_steps": 5000, "config": sac.SACConfig(hidden=(128, 128))},
    "ant-dir": {"env_steps": 300_000, "warmup_steps": 5000, "config": sac.SACConfig(hidden=(128, 128))},
    "cheetah-vel": {"env_steps": 150_000, "warmup_steps": 5000, "config": sac.SACConfig(hidden=(64, 64))},
}
"""Default collection budgets per benchmark (``pbomac collect --budget`` overrides ``env_steps``).

SAC does one gradient step per env step and task, so on a CPU the updates set the pace: on 2
shared cores (measured with the collect report's ``throughput``, cheetah-dir, 2 tasks vmapped,
batch 256) the tasks together run 125 gradient steps/s at hidden (256, 256), 274 at (128, 128) and
490-540 at (64, 64); the vector env with the batched policy call alone does ~3,600-4,100 env
steps/s. cheetah-vel's 15 tasks run ~230 (128, 128) or ~610 (64, 64) gradient steps/s together,
ant-dir's 2 ~225 at (128, 128). Returns reached (stochastic policy, 200 steps; authors' data in
brackets): cheetah-dir tasks 0/1 588/265 after 25k steps at (256, 256), 676/532 after 30k at
(128, 128), 693/280 after 30k and 991/981 after 120k at (64, 64) [2025/1888]; ant-dir 108/124
after 30k at (128, 128) [895/671]; cheetah-vel tasks 0/7 -66/-394 after 30k at (128, 128)
[-11/-43]. That is the usual SAC learning curve (about 5 reward per step at 100k steps on
Half-Cheetah); the authors' returns (about 10 per step) need roughly 0.8-1M env steps per task
(their data are 800k-step checkpoints), i.e. about 1 h per task at (128, 128) and 2.2 h per task
at (256, 256) on 2 cores.

The defaults trade quality for time: 300k steps at (128, 128) for cheetah-dir and ant-dir (about
40-45 min each for both tasks on 2 cores) and 150k at (64, 64) for cheetah-vel's 15 tasks (about
1 h); by the curve above that should give roughly half to most of the authors' returns (not
measured at these budgets). Pass ``--budget 1000000`` for data at the authors' level.
Warm-up 5000 random steps; α_0 = 1 (SAC's default; α is near 0.01-0.1 after 30k steps).
"""


def default_budget(family) -> dict:
    """``{"env_steps", "warmup_steps", "config"}`` for ``family``; families without an entry in
    :data:`DEFAULT_BUDGETS` get ``500 * horizon`` steps (at least 10k) and a ``10 * horizon``
    warm-up (at least one batch)."""
    if family.id in DEFAULT_BUDGETS:
        return dict(DEFAULT_BUDGETS[family.id])
    config = sac.SACConfig()
    return {
        "env_steps": max(10_000, 500 * family.horizon),
        "warmup_steps": max(config.batch_size, 10 * family.horizon),
        "config": config,
    }


# --- the collection record: refuse to redo or overwrite a finished dataset ---------------------

ARGUMENTS_KEY = "collect_arguments"
_FLAGS = {
    "expert": "--expert",
    "env": "--env",
    "seed": "--seed",
    "env_steps": "--budget",
    "trajectories": "--trajectories",
    "envs_per_task": "--envs-per-task",
    "action_noise": "--action-noise",
    "sac_config.hidden": "--hidden",
}


def family_fields(family):
    """The family's settings (its dataclass fields), JSON-ready."""
    is_instance = dataclasses.is_dataclass(family) and not isinstance(family, type)
    fields = dataclasses.asdict(family) if is_instance else repr(family)
    return json.loads(json.dumps(fields, sort_keys=True, default=str))


def json_ready(arguments: dict) -> dict:
    """``arguments`` as they read back from JSON (tuples become lists, other objects strings)."""
    return json.loads(json.dumps(arguments, default=str))


def argument_differences(stored: dict, current: dict, prefix: str = "") -> list[str]:
    """``"NAME: A in the dataset, B now"`` for every argument (nested ones dotted) that differs."""
    out = []
    for key in sorted(set(stored) | set(current), key=str):
        a, b = stored.get(key, "(absent)"), current.get(key, "(absent)")
        if isinstance(a, dict) and isinstance(b, dict):
            out += argument_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{_FLAGS.get(prefix + key, prefix + key)}: {a} in the dataset, {b} now")
    return out


def finished_collection(out_dir, arguments: dict, force: bool = False) -> MultiTaskDataset | None:
    """The dataset already collected in ``out_dir`` with ``arguments`` (``None``: none there, or
    ``force``). A finished dataset collected with other arguments, or with unrecorded ones, raises
    :class:`RunDirError` saying which arguments differ."""
    path = Path(out_dir) / DATASET_FILE
    if force or not path.exists():
        return None
    try:
        stored = read_dataset_metadata(path).get("extra", {}).get(ARGUMENTS_KEY)
    except DatasetError as exc:
        raise RunDirError(f"{exc}; pass --force to collect it again, or choose another --out") from None
    if stored is None:
        raise RunDirError(
            f"{path}: holds a finished dataset whose collection arguments are not recorded; "
            f"pass --force to overwrite it, or choose another --out"
        )
    differ = argument_differences(stored, json_ready(arguments))
    if differ:
        raise RunDirError(
            f"{path}: holds a finished dataset collected with other arguments "
            f"({'; '.join(differ)}); pass --force to overwrite it, or choose another --out"
        )
    return load_dataset(path)


def record_arguments(dataset: MultiTaskDataset, arguments: dict) -> MultiTaskDataset:
    """Rewrite ``dataset`` (at ``dataset.source``, written by another collector) with ``arguments``
    in its metadata, so that :func:`finished_collection` recognises it."""
    dataset = dataclasses.replace(dataset, extra={**dataset.extra, ARGUMENTS_KEY: json_ready(arguments)})
    save_dataset(dataset, dataset.source)
    return dataset


def _stored_report(out_dir: Path) -> dict:
    try:
        return read_json_object(out_dir / REPORT_FILE, "collection report", RunDirError)
    except RunDirError:
        return {}


# --- collect -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Plan:
    """One collection, its arguments checked: the experts to train, their checkpoints, and what the
    finished dataset records."""

    setup: ExpertSetup
    checkpoints: Checkpoints
    out_dir: Path
    n_trajectories: int
    arguments: dict  # JSON-ready, the dataset's extra[ARGUMENTS_KEY]

    @property
    def behaviour(self) -> str:
        setup = self.setup
        return (
            f"SAC experts, stochastic policy (per-task SAC with automatic temperature, "
            f"{setup.n_steps} env steps per task incl. {setup.warmup_steps} random warm-up, "
            f"hidden {list(setup.config.hidden)})"
        )


def collect(
    family,
    out_dir,
    *,
    seed: int = 0,
    env_steps: int | None = None,
    n_trajectories: int = 50,
    envs_per_task: int = 1,
    progress: bool = True,
    tasks=None,
    config: sac.SACConfig | None = None,
    warmup_steps: int | None = None,
    checkpoint_every: float = 0.1,
    asynchronous: bool = False,
    callback: Callable[[int], None] | None = None,
    force: bool = False,
    log: Callable[[str], None] = lambda line: None,
) -> tuple[MultiTaskDataset, dict]:
    """Train per-task SAC experts on ``family``'s ``tasks`` (default ``family.all_tasks``) and record
    ``n_trajectories`` episodes per task of their stochastic policies.

    ``env_steps`` (per task, over its ``envs_per_task`` copies), ``warmup_steps`` and ``config``
    default to :func:`default_budget`. ``checkpoint_every`` is the fraction of the budget between
    checkpoints; ``callback(env_steps_done)`` runs after every training iteration (after any
    checkpoint). ``asynchronous`` steps the envs in worker processes (same results). Writes
    ``out_dir/dataset.npz`` and ``out_dir/collect.json``; returns the dataset and the report
    (per-task mean and std of the recorded returns, env steps, throughput, wall time).

    When ``out_dir`` already holds the dataset of a collection with the same arguments, that
    dataset and its stored report (with ``"already_collected": True``) are returned without any
    work; one with other arguments raises :class:`RunDirError` (see :func:`finished_collection`).
    ``force`` collects again and overwrites it (ignoring a checkpoint of other arguments).
    ``log`` receives one line per phase.
    """
    start = time.perf_counter()
    plan = _plan(
        family,
        Path(out_dir),
        tasks,
        seed=seed,
        env_steps=env_steps,
        n_trajectories=n_trajectories,
        envs_per_task=envs_per_task,
        config=config,
        warmup_steps=warmup_steps,
        checkpoint_every=checkpoint_every,
        asynchronous=asynchronous,
        progress=progress,
    )
    existing = finished_collection(plan.out_dir, plan.arguments, force)
    if existing is not None:
        log(f"{plan.out_dir / DATASET_FILE} is already collected with these arguments (pass --force to collect again)")
        return existing, {**_stored_report(plan.out_dir), "already_collected": True}
    trained = train_experts(plan.setup, plan.checkpoints, start=start, force=force, callback=callback, log=log)
    log(f"recording {n_trajectories} trajectories per task of the stochastic policies")
    t0 = time.perf_counter()
    records = record_episodes(plan.setup, trained.state.params, trained.key, n_trajectories)
    record_time = time.perf_counter() - t0
    dataset = _dataset(plan, records)
    report = _report(plan, dataset, trained, record_time, start)
    _write(plan, dataset, report, log)
    return dataset, report


def _check_arguments(tasks: tuple, env_steps, n_trajectories, envs_per_task, warmup_steps, checkpoint_every) -> None:
    if not tasks or len(set(tasks)) != len(tasks):
        raise ConfigError(f"collect: tasks must be distinct and non-empty, got {tasks}")
    if env_steps < 1 or n_trajectories < 1 or envs_per_task < 1 or warmup_steps < 0:
        raise ConfigError("collect: env_steps, n_trajectories and envs_per_task must be >= 1, warmup_steps >= 0")
    if not 0.0 < checkpoint_every <= 1.0:
        raise ConfigError(f"collect: checkpoint_every must be in (0, 1], got {checkpoint_every}")


def _plan(
    family,
    out_dir: Path,
    tasks,
    *,
    seed: int,
    env_steps: int | None,
    n_trajectories: int,
    envs_per_task: int,
    config: sac.SACConfig | None,
    warmup_steps: int | None,
    checkpoint_every: float,
    asynchronous: bool,
    progress: bool,
) -> _Plan:
    """:func:`collect`'s arguments with their defaults filled in and checked; the checkpoint's
    fingerprint (what training depends on) and the arguments the finished dataset records."""
    tasks = tuple(int(k) for k in (family.all_tasks if tasks is None else tasks))
    budget = default_budget(family)
    env_steps = int(budget["env_steps"] if env_steps is None else env_steps)
    warmup_steps = int(budget["warmup_steps"] if warmup_steps is None else warmup_steps)
    config = budget["config"] if config is None else config
    _check_arguments(tasks, env_steps, n_trajectories, envs_per_task, warmup_steps, checkpoint_every)

    n_iters = math.ceil(env_steps / envs_per_task)  # one iteration steps every env once
    setup = ExpertSetup(family, tasks, envs_per_task, seed, n_iters, warmup_steps, config, asynchronous, progress)
    settings = {
        "family": family_fields(family),
        "tasks": tasks,
        "seed": seed,
        "env_steps": setup.n_steps,
        "envs_per_task": envs_per_task,
        "warmup_steps": warmup_steps,
    }
    sac_config = dataclasses.asdict(config)
    fingerprint = json.dumps({**settings, "config": sac_config}, sort_keys=True, default=str)
    arguments = json_ready(
        {"expert": "sac", "env": family.id, **settings, "sac_config": sac_config, "trajectories": n_trajectories}
    )
    checkpoints = Checkpoints(out_dir / CHECKPOINT_FILE, fingerprint, max(1, round(checkpoint_every * n_iters)))
    return _Plan(setup, checkpoints, out_dir, n_trajectories, arguments)


def _dataset(plan: _Plan, records: list[TaskData]) -> MultiTaskDataset:
    """The recorded episodes as the dataset to write (at ``out_dir/dataset.npz``)."""
    setup = plan.setup
    extra = {
        "collector": "pbomac.data.collect",
        "env_steps_per_task": setup.n_steps,
        "warmup_steps": setup.warmup_steps,
        "envs_per_task": setup.copies,
        "stochastic_policy": True,
        "sac_config": dataclasses.asdict(setup.config),
        ARGUMENTS_KEY: plan.arguments,
    }
    return MultiTaskDataset(
        env=setup.family.id,
        tasks=dict(zip(setup.tasks, records, strict=True)),
        task_params={k: setup.family.task_params(k) for k in setup.tasks},
        behaviour=plan.behaviour,
        seed=setup.seed,
        source=str(plan.out_dir / DATASET_FILE),
        extra=extra,
    )


def _report(plan: _Plan, dataset: MultiTaskDataset, trained: Trained, record_time: float, start: float) -> dict:
    """``collect.json``: the collection's settings, per-task returns, rates and times."""
    setup = plan.setup
    per_task = {}
    for k, data in dataset.tasks.items():
        returns = data.trajectory_returns()
        per_task[str(k)] = {
            "mean_return": float(returns.mean()),
            "std_return": float(returns.std()),
            "n_trajectories": int(len(returns)),
            "n_transitions": len(data),
        }
    wall = time.perf_counter() - start
    rates = throughput(
        setup.n_tasks,
        trained.env_steps_run,
        trained.grad_steps_run,
        trained.train_time,
        trained.timing,
        trained.timed_updates,
    )
    return {
        "env": setup.family.id,
        "behaviour": plan.behaviour,
        "seed": setup.seed,
        "tasks": list(setup.tasks),
        "env_steps_per_task": setup.n_steps,
        "warmup_steps": setup.warmup_steps,
        "envs_per_task": setup.copies,
        "asynchronous": setup.asynchronous,
        "devices": trained.devices,  # the agents' updates were split over this many devices
        "gradient_steps_per_task": int(np.asarray(trained.state.step)[0]),
        "n_trajectories": plan.n_trajectories,
        "sac_config": dataclasses.asdict(setup.config),
        "arguments": plan.arguments,
        "mean_return": float(np.mean([v["mean_return"] for v in per_task.values()])),
        "per_task": per_task,
        "resumed_from_env_step": trained.resumed_from,
        "throughput": rates,
        "train_time_s": trained.train_time,
        "record_time_s": record_time,
        "wall_time_s": wall,
        "total_wall_time_s": trained.elapsed_before + wall,
    }


def _write(plan: _Plan, dataset: MultiTaskDataset, report: dict, log: Callable[[str], None]) -> None:
    """Write the dataset and the report (each atomically), then delete the checkpoint."""
    path = plan.out_dir / DATASET_FILE
    log(f"writing {path} and {plan.out_dir / REPORT_FILE}")
    save_dataset(dataset, path)
    write_json(plan.out_dir / REPORT_FILE, report)
    plan.checkpoints.path.unlink(missing_ok=True)


def throughput(
    n_tasks: int, env_steps: int, grad_steps: int, train_time: float, timing: dict, timed_updates: int
) -> dict:
    """Rates of one training call. ``env_steps`` and ``grad_steps`` are per task (all tasks run in
    parallel); ``*_per_s`` rates divide by the whole training time, ``env_steps_per_env_s`` by the
    time spent acting and stepping envs and ``gradient_steps_per_update_s`` by the time spent in
    SAC updates, both without the first (compiling) calls (``compile_s``)."""
    rate = lambda a, b: a / b if b > 0 else None
    return {
        "env_steps_per_s": rate(n_tasks * env_steps, train_time),
        "env_steps_per_s_per_task": rate(env_steps, train_time),
        "gradient_steps_per_s_per_task": rate(grad_steps, train_time),
        "gradient_steps_per_s": rate(n_tasks * grad_steps, train_time),
        "env_steps_per_env_s": rate(n_tasks * env_steps, timing["env_s"]),
        "gradient_steps_per_update_s_per_task": rate(timed_updates, timing["update_s"]),
        "env_s": timing["env_s"],
        "update_s": timing["update_s"],
        "compile_s": timing["compile_s"],
    }
