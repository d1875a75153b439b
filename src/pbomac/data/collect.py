"""Expert data: train one SAC agent per task, all tasks as one vectorised computation, then record
trajectories of the stochastic policies.

:func:`collect` builds ONE Gymnasium vector env over all (task, copy) pairs
(:func:`pbomac.envs.vector.make_vector_env`, ``envs_per_task`` copies per task), acts uniformly
at random for a warm-up, then alternates vector-env steps (one batched :func:`pbomac.data.sac.act`
call for all envs) and SAC gradient steps (one :func:`pbomac.data.sac.update` call vmapped over
tasks, each task sampling its own replay buffer; the agents split over the devices, one CPU device
per core under the CLI, see :class:`_Spread`). Afterwards it records ``n_trajectories`` full
episodes per task with sampled actions, again in one vector env, and writes ``dataset.npz`` and
``collect.json``. A checkpoint (``collect_checkpoint.npz``: agents, replay buffers, step counter,
RNG states) is written every ``checkpoint_every`` of the budget, so a killed collection resumes
when called again with the same arguments (episodes in progress restart); it is deleted once the
dataset is written. The dataset's metadata records the collection's arguments
(``extra["collect_arguments"]``): a folder that already holds a finished dataset is not collected
again (same arguments) nor overwritten (other arguments) unless ``force``.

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
from collections import deque
from pathlib import Path
from typing import Any, Callable, cast

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from tqdm.auto import tqdm

from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.data import DATASET_FILE, sac
from pbomac.data.dataset import MultiTaskDataset, TaskData, load_dataset, read_dataset_metadata, save_dataset
from pbomac.envs.vector import make_vector_env, step_observations
from pbomac.errors import ConfigError, DatasetError, RunDirError
from pbomac.io import read_json_object, write_json
from pbomac.sharding import on_one_device, shard_tasks, task_mesh, worth_splitting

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


# --- replay buffers ----------------------------------------------------------------------------


class _Replay:
    """Per-task circular replay buffers as NumPy arrays of shape ``(T, capacity, ...)``.

    All tasks receive the same number of transitions per env step, so they share ``ptr`` and ``size``.
    """

    FIELDS = ("obs", "action", "reward", "next_obs", "done")

    def __init__(self, n_tasks, capacity, obs_dim, act_dim):
        self.capacity, self.ptr, self.size = capacity, 0, 0
        shapes = {"obs": (obs_dim,), "action": (act_dim,), "reward": (), "next_obs": (obs_dim,), "done": ()}
        self.data = {k: np.zeros((n_tasks, capacity, *s), np.float32) for k, s in shapes.items()}

    def add(self, **batch):
        """Add ``E`` transitions per task; each value has shape ``(T, E, ...)``."""
        n = batch["reward"].shape[1]
        idx = (self.ptr + np.arange(n)) % self.capacity
        for k in self.FIELDS:
            self.data[k][:, idx] = batch[k]
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, rng: np.random.Generator, n_steps: int, batch_size: int, n_padded: int | None = None) -> dict:
        """Independent uniform batches: each field ``(T, n_steps, batch_size, ...)``; with
        ``n_padded`` > T, ``(n_padded, ...)``, the last task's batch repeated (the draws of the
        first T do not depend on the padding)."""
        n_tasks = self.data["reward"].shape[0]
        idx = rng.integers(0, self.size, (n_tasks, n_steps, batch_size))
        rows = np.arange(n_tasks)
        if n_padded is not None and n_padded > n_tasks:
            rows = np.minimum(np.arange(n_padded), n_tasks - 1)
            idx = idx[rows]
        return {k: v[rows[:, None, None], idx] for k, v in self.data.items()}


# --- agents spread over devices ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Spread:
    """The agents' task axis padded to a multiple of the device count (copies of the last agent, fed
    the last task's batches) and split over the devices (:mod:`pbomac.sharding`), so that each
    core updates its share of the agents. The real agents' numbers do not depend on the padding
    (per-task keys are :func:`pbomac.data.sac.task_keys`); checkpoints and datasets hold only them."""

    n_tasks: int
    n_padded: int
    mesh: Mesh | None  # None: one device, nothing to spread

    @classmethod
    def over_devices(cls, n_tasks: int, hidden) -> "_Spread":
        """Over every device, for SAC networks of widths ``hidden`` that gain from it
        (:func:`pbomac.sharding.worth_splitting`); on one device otherwise."""
        devices = len(jax.local_devices()) if worth_splitting(hidden) else 1
        n_padded = -(-n_tasks // devices) * devices if devices > 1 and n_tasks > 1 else n_tasks
        return cls(n_tasks, n_padded, task_mesh(n_padded))

    @property
    def devices(self) -> int:
        return 1 if self.mesh is None else int(self.mesh.devices.size)

    def pad(self, x):
        """``x`` (leading task axis) with the last task repeated up to ``n_padded``."""
        extra = self.n_padded - self.n_tasks
        if not extra:
            return x
        xp = np if isinstance(x, np.ndarray) else jnp
        return xp.concatenate([x, xp.repeat(x[-1:], extra, axis=0)])

    def place(self, state: sac.SACState) -> sac.SACState:
        return shard_tasks(jax.tree.map(self.pad, state), self.n_padded, self.mesh)

    def real(self, tree):
        """The real agents' part of a padded tree."""
        if self.n_padded == self.n_tasks:
            return tree
        return jax.tree.map(lambda x: x[: self.n_tasks], tree)

    def gather(self, tree):
        """The real agents' part of a padded tree, on one device (the policy acts there)."""
        return on_one_device(self.real(tree))


# --- envs --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Box:
    """The shared action box of a vector env's sub-envs, and the flat dimensions."""

    low: np.ndarray
    high: np.ndarray
    shape: tuple
    dtype: np.dtype
    obs_dim: int

    @property
    def act_dim(self) -> int:
        return int(self.low.size)

    @classmethod
    def of(cls, venv: gym.vector.VectorEnv, family_id: str) -> "_Box":
        space = venv.single_action_space
        if not isinstance(space, gym.spaces.Box):
            raise ConfigError(f"{family_id}: SAC needs a Box action space, got {space}")
        low = np.asarray(space.low, np.float64).reshape(-1)
        high = np.asarray(space.high, np.float64).reshape(-1)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ConfigError(f"{family_id}: SAC needs a bounded action box")
        obs_dim = int(np.prod(cast(tuple[int, ...], venv.single_observation_space.shape)))
        return cls(low, high, tuple(space.shape), space.dtype, obs_dim)


def to_env_action(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Rescale actions ``(..., act_dim)`` from ``[-1, 1]`` to the box ``[low, high]``."""
    return low + 0.5 * (np.asarray(action, np.float64) + 1.0) * (high - low)


def _step(venv, box: _Box, actions: np.ndarray):
    """Step every sub-env with its ``[-1, 1]`` action ``(N, act_dim)``. Returns the flat float32
    observations after the step (next episode's first one where an episode ended), the flat
    ``s'`` of the step, the env-box actions, rewards, terminated and truncated flags."""
    n = actions.shape[0]
    env_actions = to_env_action(actions, box.low, box.high).astype(box.dtype)
    obs, reward, terminated, truncated, info = venv.step(env_actions.reshape(n, *box.shape))
    done = np.logical_or(terminated, truncated)
    next_obs = step_observations(obs, done, info)
    flat = lambda x: np.asarray(x, np.float32).reshape(n, box.obs_dim)
    return (
        flat(obs),
        flat(next_obs),
        env_actions.reshape(n, -1),
        np.asarray(reward, np.float64),
        np.asarray(terminated, bool),
        np.asarray(truncated, bool),
    )


def _reset_seeds(seed: int, phase: int, offset: int, shape) -> np.ndarray:
    """Deterministic env-reset seeds for a phase (0 training, 1 recording) and a resume offset."""
    return np.random.default_rng([seed, phase, offset]).integers(0, 2**31 - 1, size=shape)


def _reset(venv, box: _Box, seeds: np.ndarray) -> np.ndarray:
    obs, _ = venv.reset(seed=[int(s) for s in np.ravel(seeds)])
    return np.asarray(obs, np.float32).reshape(venv.num_envs, box.obs_dim)


# --- checkpoints -------------------------------------------------------------------------------


def _save_checkpoint(path, fingerprint, state, replay, iteration, credit, key, rng, elapsed):
    meta = {
        "fingerprint": fingerprint,
        "iteration": iteration,
        "credit": credit,
        "ptr": replay.ptr,
        "size": replay.size,
        "rng": rng.bit_generator.state,
        "elapsed": elapsed,
    }
    save_checkpoint(path, (state, replay.data, key), meta)


def _load_checkpoint(path, fingerprint, template, replay):
    """Restore onto ``template`` (a fresh state) and ``replay``; return the loop variables."""
    if read_checkpoint_metadata(path).get("fingerprint") != fingerprint:
        raise ConfigError(
            f"{path}: checkpoint of a collection with other arguments; call collect "
            f"with the same arguments, pass --force, or delete the checkpoint"
        )
    (state, data, key), meta = load_checkpoint(path, (template, replay.data, jax.random.PRNGKey(0)))
    for k in replay.data:
        replay.data[k][...] = np.asarray(data[k])
    replay.ptr, replay.size = meta["ptr"], meta["size"]
    rng = np.random.default_rng()
    rng.bit_generator.state = meta["rng"]
    return state, meta["iteration"], meta["credit"], key, rng, meta["elapsed"]


# --- recording ---------------------------------------------------------------------------------


def episode_quotas(n_trajectories: int, copies: int) -> np.ndarray:
    """Episodes recorded by each copy of a task: ``n // E`` each, the first ``n % E`` copies one more
    (fixed quotas, so short episodes are not favoured)."""
    return np.array([n_trajectories // copies + (e < n_trajectories % copies) for e in range(copies)])


def _record(
    family,
    tasks,
    copies,
    params,
    key,
    n_trajectories: int,
    seeds: np.ndarray,
    asynchronous: bool = False,
    progress: bool = False,
) -> list[TaskData]:
    """``n_trajectories`` full episodes per task from the stochastic policies, in one vector env
    whose copy ``e`` of each task runs exactly ``episode_quotas(...)[e]`` episodes."""
    n_tasks = len(tasks)
    quota = np.tile(episode_quotas(n_trajectories, copies), n_tasks)
    venv = make_vector_env(family, tasks, copies, max_episodes=quota, asynchronous=asynchronous)
    bar = tqdm(
        total=int(quota.sum()),
        disable=not progress,
        unit="episode",
        desc=f"recording {family.id} ({n_tasks} tasks x {copies} envs)",
    )
    try:
        box = _Box.of(venv, family.id)
        n = venv.num_envs
        episodes: list[list[Any]] = [[] for _ in range(n)]
        current: list[list[Any]] = [[] for _ in range(n)]
        obs = _reset(venv, box, seeds)
        while True:
            active = np.flatnonzero([len(episodes[i]) < quota[i] for i in range(n)])
            if not active.size:
                break
            key, k_act = jax.random.split(key)
            actions = np.asarray(sac.act(params, obs.reshape(n_tasks, copies, -1), k_act, deterministic=False)).reshape(
                n, -1
            )
            next_start, next_obs, env_actions, reward, term, trunc = _step(venv, box, actions)
            for i in active:
                current[i].append(
                    (
                        obs[i],
                        env_actions[i],
                        float(reward[i]),
                        next_obs[i],
                        bool(term[i]),
                        bool(trunc[i] and not term[i]),
                    )
                )
                if term[i] or trunc[i]:
                    episodes[i].append(current[i])
                    current[i] = []
                    bar.update(1)
            obs = next_start
    finally:
        bar.close()
        venv.close()
    return [
        TaskData.from_episodes([ep for e in range(copies) for ep in episodes[t * copies + e]]) for t in range(n_tasks)
    ]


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
}


def family_fields(family):
    """The family's settings (its dataclass fields), JSON-ready."""
    fields = dataclasses.asdict(family) if dataclasses.is_dataclass(family) else repr(family)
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
    out_dir = Path(out_dir)
    tasks = tuple(int(k) for k in (family.all_tasks if tasks is None else tasks))
    budget = default_budget(family)
    env_steps = int(budget["env_steps"] if env_steps is None else env_steps)
    warmup_steps = int(budget["warmup_steps"] if warmup_steps is None else warmup_steps)
    config = budget["config"] if config is None else config
    if not tasks or len(set(tasks)) != len(tasks):
        raise ConfigError(f"collect: tasks must be distinct and non-empty, got {tasks}")
    if env_steps < 1 or n_trajectories < 1 or envs_per_task < 1 or warmup_steps < 0:
        raise ConfigError("collect: env_steps, n_trajectories and envs_per_task must be >= 1, warmup_steps >= 0")
    if not 0.0 < checkpoint_every <= 1.0:
        raise ConfigError(f"collect: checkpoint_every must be in (0, 1], got {checkpoint_every}")

    n_tasks, copies = len(tasks), envs_per_task
    n_iters = math.ceil(env_steps / copies)  # one iteration steps every env once
    n_steps = n_iters * copies  # env steps per task actually taken
    ckpt_every = max(1, round(checkpoint_every * n_iters))
    settings = {
        "family": family_fields(family),
        "tasks": tasks,
        "seed": seed,
        "env_steps": n_steps,
        "envs_per_task": copies,
        "warmup_steps": warmup_steps,
    }
    sac_config = dataclasses.asdict(config)
    # the checkpoint's identity (what training depends on), and what the finished dataset records
    fingerprint = json.dumps({**settings, "config": sac_config}, sort_keys=True, default=str)
    arguments = json_ready(
        {"expert": "sac", "env": family.id, **settings, "sac_config": sac_config, "trajectories": n_trajectories}
    )
    existing = finished_collection(out_dir, arguments, force)
    if existing is not None:
        log(f"{out_dir / DATASET_FILE} is already collected with these arguments (pass --force to collect again)")
        return existing, {**_stored_report(out_dir), "already_collected": True}
    behaviour = (
        f"SAC experts, stochastic policy (per-task SAC with automatic temperature, "
        f"{n_steps} env steps per task incl. {warmup_steps} random warm-up, "
        f"hidden {list(config.hidden)})"
    )

    venv = make_vector_env(family, tasks, copies, asynchronous=asynchronous)
    try:
        box = _Box.of(venv, family.id)
        key = jax.random.PRNGKey(seed)
        key, k_init = jax.random.split(key)
        state = sac.init(k_init, n_tasks, box.obs_dim, box.act_dim, config)
        replay = _Replay(n_tasks, min(config.buffer_size, n_steps), box.obs_dim, box.act_dim)
        rng = np.random.default_rng(seed)
        iteration, credit, elapsed_before, resumed_from = 0, 0.0, 0.0, None
        ckpt_path = out_dir / CHECKPOINT_FILE
        if force and ckpt_path.exists() and read_checkpoint_metadata(ckpt_path).get("fingerprint") != fingerprint:
            log(f"deleting {ckpt_path}: the checkpoint of a collection with other arguments (--force)")
            ckpt_path.unlink()
        if ckpt_path.exists():
            state, iteration, credit, key, rng, elapsed_before = _load_checkpoint(ckpt_path, fingerprint, state, replay)
            resumed_from = iteration * copies
        spread = _Spread.over_devices(n_tasks, config.hidden)
        state = spread.place(state)
        policy = spread.gather(state.params)
        what = f"{n_tasks} {family.id} tasks x {copies} envs, {n_steps} env steps per task"
        if resumed_from is None:
            log(f"training SAC experts: {what} ({warmup_steps} random warm-up steps)")
        else:
            log(f"training SAC experts: {what}, resuming from env step {resumed_from} ({ckpt_path})")
        first_iteration, grad_steps_before = iteration, int(np.asarray(state.step)[0])

        # --- training: alternate vector-env steps and SAC updates ---
        obs = _reset(venv, box, _reset_seeds(seed, 0, iteration, (n_tasks, copies)))
        ep_return = np.zeros(venv.num_envs)
        recent: list[deque[float]] = [deque(maxlen=10) for _ in range(n_tasks)]
        last_metrics = None
        timing = {"env_s": 0.0, "update_s": 0.0, "compile_s": 0.0}
        timed_updates = 0  # gradient steps per task inside timing["update_s"]
        compiled_act = compiled_update = False
        bar = tqdm(
            total=n_steps,
            initial=iteration * copies,
            disable=not progress,
            unit="step",
            desc=f"SAC {family.id} ({n_tasks} tasks x {copies} envs)",
        )
        train_start = time.perf_counter()
        while iteration < n_iters:
            t0 = time.perf_counter()
            if iteration * copies < warmup_steps:
                actions = rng.uniform(-1.0, 1.0, (venv.num_envs, box.act_dim))
                first_act = False
            else:
                key, k_act = jax.random.split(key)
                actions = np.asarray(
                    sac.act(policy, obs.reshape(n_tasks, copies, -1), k_act, deterministic=False)
                ).reshape(venv.num_envs, -1)
                first_act, compiled_act = not compiled_act, True
            t1 = time.perf_counter()
            next_start, next_obs, _, reward, term, trunc = _step(venv, box, actions)
            shaped = lambda x: x.reshape(n_tasks, copies, *x.shape[1:])
            replay.add(
                obs=shaped(obs),
                action=shaped(actions),
                reward=shaped(reward),
                next_obs=shaped(next_obs),
                done=shaped(term.astype(np.float32)),
            )
            ep_return += reward
            for i in np.flatnonzero(term | trunc):
                recent[i // copies].append(ep_return[i])
                ep_return[i] = 0.0
            obs = next_start
            iteration += 1
            t2 = time.perf_counter()
            timing["compile_s" if first_act else "env_s"] += t1 - t0
            timing["env_s"] += t2 - t1

            if iteration * copies >= warmup_steps and replay.size >= config.batch_size:
                credit += copies * config.updates_per_step
                while credit >= config.updates_per_call:
                    t0 = time.perf_counter()
                    batch = replay.sample(rng, config.updates_per_call, config.batch_size, spread.n_padded)
                    key, k_upd = jax.random.split(key)
                    state, metrics = jax.block_until_ready(sac.update(state, batch, k_upd))
                    policy, last_metrics = spread.gather(state.params), spread.real(metrics)
                    credit -= config.updates_per_call
                    if compiled_update:
                        timing["update_s"] += time.perf_counter() - t0
                        timed_updates += config.updates_per_call
                    else:
                        timing["compile_s"] += time.perf_counter() - t0
                        compiled_update = True

            if iteration % ckpt_every == 0 or iteration == n_iters:
                _save_checkpoint(
                    ckpt_path,
                    fingerprint,
                    spread.real(state),
                    replay,
                    iteration,
                    credit,
                    key,
                    rng,
                    elapsed_before + time.perf_counter() - start,
                )
            bar.update(copies)
            if iteration % 20 == 0 or iteration == n_iters:
                postfix = {}
                if all(recent):
                    postfix["return"] = f"{np.mean([np.mean(r) for r in recent]):.2f}"
                if last_metrics is not None:
                    postfix["alpha"] = f"{float(np.mean(last_metrics['alpha'])):.3f}"
                bar.set_postfix(postfix)
            if callback is not None:
                callback(iteration * copies)
        bar.close()
        train_time = time.perf_counter() - train_start
        state = spread.real(state)
    finally:
        venv.close()

    # --- recording: full episodes of the stochastic policies ---
    log(f"recording {n_trajectories} trajectories per task of the stochastic policies")
    t0 = time.perf_counter()
    key, k_rec = jax.random.split(key)
    records = _record(
        family,
        tasks,
        copies,
        state.params,
        k_rec,
        n_trajectories,
        _reset_seeds(seed, 1, 0, (n_tasks, copies)),
        asynchronous,
        progress,
    )
    record_time = time.perf_counter() - t0

    path = out_dir / DATASET_FILE
    extra = {
        "collector": "pbomac.data.collect",
        "env_steps_per_task": n_steps,
        "warmup_steps": warmup_steps,
        "envs_per_task": copies,
        "stochastic_policy": True,
        "sac_config": dataclasses.asdict(config),
        ARGUMENTS_KEY: arguments,
    }
    dataset = MultiTaskDataset(
        env=family.id,
        tasks=dict(zip(tasks, records, strict=True)),
        task_params={k: family.task_params(k) for k in tasks},
        behaviour=behaviour,
        seed=seed,
        source=str(path),
        extra=extra,
    )
    per_task = {}
    for k, data in dataset.tasks.items():
        returns = data.trajectory_returns()
        per_task[str(k)] = {
            "mean_return": float(returns.mean()),
            "std_return": float(returns.std()),
            "n_trajectories": int(len(returns)),
            "n_transitions": len(data),
        }
    grad_steps = int(np.asarray(state.step)[0])
    env_steps_run = (iteration - first_iteration) * copies  # per task, in this call
    wall = time.perf_counter() - start
    report = {
        "env": family.id,
        "behaviour": behaviour,
        "seed": seed,
        "tasks": list(tasks),
        "env_steps_per_task": n_steps,
        "warmup_steps": warmup_steps,
        "envs_per_task": copies,
        "asynchronous": asynchronous,
        "devices": spread.devices,  # the agents' updates were split over this many devices
        "gradient_steps_per_task": grad_steps,
        "n_trajectories": n_trajectories,
        "sac_config": dataclasses.asdict(config),
        "arguments": arguments,
        "mean_return": float(np.mean([v["mean_return"] for v in per_task.values()])),
        "per_task": per_task,
        "resumed_from_env_step": resumed_from,
        "throughput": throughput(
            n_tasks, env_steps_run, grad_steps - grad_steps_before, train_time, timing, timed_updates
        ),
        "train_time_s": train_time,
        "record_time_s": record_time,
        "wall_time_s": wall,
        "total_wall_time_s": elapsed_before + wall,
    }
    log(f"writing {path} and {out_dir / REPORT_FILE}")
    save_dataset(dataset, path)
    write_json(out_dir / REPORT_FILE, report)
    ckpt_path.unlink(missing_ok=True)
    return dataset, report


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
