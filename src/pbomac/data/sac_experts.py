"""SAC experts for all tasks at once: per-task replay buffers, the agents spread over the devices,
one vector env over every (task, copy) pair, the training loop with its checkpoints (resumed when
one of the same fingerprint is there), and the recording of the trained stochastic policies.

:func:`pbomac.data.collect.collect` runs :func:`train_experts` then :func:`record_episodes`;
the loop is described in :mod:`pbomac.data.collect`.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, NamedTuple, cast

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from tqdm.auto import tqdm

from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.data import sac
from pbomac.data.dataset import TaskData
from pbomac.envs.vector import make_vector_env, step_observations
from pbomac.errors import ConfigError
from pbomac.sharding import on_one_device, shard_tasks, task_mesh, worth_splitting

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


# --- what to train -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExpertSetup:
    """The experts of one collection: ``copies`` envs per task, ``n_iters`` iterations (each steps
    every env once), uniformly random actions for the first ``warmup_steps`` env steps per task."""

    family: Any
    tasks: tuple[int, ...]
    copies: int
    seed: int
    n_iters: int
    warmup_steps: int
    config: sac.SACConfig
    asynchronous: bool = False  # the envs step in worker processes (same results)
    progress: bool = False

    @property
    def n_tasks(self) -> int:
        return len(self.tasks)

    @property
    def n_steps(self) -> int:
        """Env steps per task actually taken."""
        return self.n_iters * self.copies


class Checkpoints(NamedTuple):
    """The training's checkpoint file, the fingerprint it records (a checkpoint of another one is
    refused), and the iterations between two checkpoints."""

    path: Path
    fingerprint: str
    every: int


@dataclasses.dataclass(frozen=True)
class Trained:
    """The trained agents (the real ones, not the padding) and what the report says of this call."""

    state: sac.SACState
    key: jax.Array
    devices: int  # the agents' updates were split over this many devices
    resumed_from: int | None  # env step per task of the checkpoint resumed, None: a fresh start
    env_steps_run: int  # per task, in this call
    grad_steps_run: int  # per task, in this call
    elapsed_before: float  # wall time of the calls before the resumed checkpoint
    train_time: float
    timing: dict  # env_s, update_s, compile_s
    timed_updates: int  # gradient steps per task inside timing["update_s"]


# --- the loop's state and its checkpoints ------------------------------------------------------


@dataclasses.dataclass
class _Loop:
    """The training loop's state: what a checkpoint holds (agents, replay, key, RNG, iteration,
    update credit, wall time before), then what an iteration carries to the next."""

    state: sac.SACState
    replay: _Replay
    key: jax.Array
    rng: np.random.Generator
    iteration: int = 0
    credit: float = 0.0
    elapsed_before: float = 0.0
    policy: Any = None  # the agents' parameters on one device (the policy acts there)
    obs: np.ndarray = dataclasses.field(default_factory=lambda: np.empty(0, np.float32))
    ep_return: np.ndarray = dataclasses.field(default_factory=lambda: np.empty(0))
    recent: list[deque[float]] = dataclasses.field(default_factory=list)  # last returns per task
    last_metrics: Any = None
    timing: dict = dataclasses.field(default_factory=lambda: {"env_s": 0.0, "update_s": 0.0, "compile_s": 0.0})
    timed_updates: int = 0
    compiled_act: bool = False
    compiled_update: bool = False


def _save_checkpoint(checkpoints: Checkpoints, loop: _Loop, state: sac.SACState, elapsed: float) -> None:
    meta = {
        "fingerprint": checkpoints.fingerprint,
        "iteration": loop.iteration,
        "credit": loop.credit,
        "ptr": loop.replay.ptr,
        "size": loop.replay.size,
        "rng": loop.rng.bit_generator.state,
        "elapsed": elapsed,
    }
    save_checkpoint(checkpoints.path, (state, loop.replay.data, loop.key), meta)


def _load_checkpoint(path: Path, fingerprint: str, loop: _Loop) -> None:
    """Restore ``loop`` (fresh: its state is the template) from the checkpoint at ``path``."""
    if read_checkpoint_metadata(path).get("fingerprint") != fingerprint:
        raise ConfigError(
            f"{path}: checkpoint of a collection with other arguments; call collect "
            f"with the same arguments, pass --force, or delete the checkpoint"
        )
    replay = loop.replay
    (state, data, key), meta = load_checkpoint(path, (loop.state, replay.data, jax.random.PRNGKey(0)))
    for k in replay.data:
        replay.data[k][...] = np.asarray(data[k])
    replay.ptr, replay.size = meta["ptr"], meta["size"]
    rng = np.random.default_rng()
    rng.bit_generator.state = meta["rng"]
    loop.state, loop.iteration, loop.credit, loop.key, loop.rng = state, meta["iteration"], meta["credit"], key, rng
    loop.elapsed_before = meta["elapsed"]


def _fresh_or_resumed(
    setup: ExpertSetup, box: _Box, checkpoints: Checkpoints, force: bool, log: Callable[[str], None]
) -> tuple[_Loop, int | None]:
    """Fresh agents and replay, or those of the checkpoint (with ``force``, one of another
    fingerprint is deleted); and the env step per task resumed from (``None``: fresh)."""
    key = jax.random.PRNGKey(setup.seed)
    key, k_init = jax.random.split(key)
    state = sac.init(k_init, setup.n_tasks, box.obs_dim, box.act_dim, setup.config)
    replay = _Replay(setup.n_tasks, min(setup.config.buffer_size, setup.n_steps), box.obs_dim, box.act_dim)
    loop = _Loop(state, replay, key, np.random.default_rng(setup.seed))
    path = checkpoints.path
    if force and path.exists() and read_checkpoint_metadata(path).get("fingerprint") != checkpoints.fingerprint:
        log(f"deleting {path}: the checkpoint of a collection with other arguments (--force)")
        path.unlink()
    if not path.exists():
        return loop, None
    _load_checkpoint(path, checkpoints.fingerprint, loop)
    return loop, loop.iteration * setup.copies


# --- training ----------------------------------------------------------------------------------


def train_experts(
    setup: ExpertSetup,
    checkpoints: Checkpoints,
    *,
    start: float,
    force: bool = False,
    callback: Callable[[int], None] | None = None,
    log: Callable[[str], None] = lambda line: None,
) -> Trained:
    """Train the experts from scratch or from the checkpoint, alternating vector-env steps and SAC
    updates, with a checkpoint every ``checkpoints.every`` iterations and at the end
    (``start``: the collection's ``time.perf_counter()`` at its start, for the checkpoints' wall
    time); ``callback(env_steps_done)`` after every iteration."""
    n_tasks, copies = setup.n_tasks, setup.copies
    venv = make_vector_env(setup.family, setup.tasks, copies, asynchronous=setup.asynchronous)
    try:
        box = _Box.of(venv, setup.family.id)
        loop, resumed_from = _fresh_or_resumed(setup, box, checkpoints, force, log)
        spread = _Spread.over_devices(n_tasks, setup.config.hidden)
        loop.state = spread.place(loop.state)
        loop.policy = spread.gather(loop.state.params)
        what = f"{n_tasks} {setup.family.id} tasks x {copies} envs, {setup.n_steps} env steps per task"
        if resumed_from is None:
            log(f"training SAC experts: {what} ({setup.warmup_steps} random warm-up steps)")
        else:
            log(f"training SAC experts: {what}, resuming from env step {resumed_from} ({checkpoints.path})")
        first_iteration, grad_steps_before = loop.iteration, int(np.asarray(loop.state.step)[0])

        loop.obs = _reset(venv, box, _reset_seeds(setup.seed, 0, loop.iteration, (n_tasks, copies)))
        loop.ep_return = np.zeros(venv.num_envs)
        loop.recent = [deque(maxlen=10) for _ in range(n_tasks)]
        bar = tqdm(
            total=setup.n_steps,
            initial=loop.iteration * copies,
            disable=not setup.progress,
            unit="step",
            desc=f"SAC {setup.family.id} ({n_tasks} tasks x {copies} envs)",
        )
        train_start = time.perf_counter()
        while loop.iteration < setup.n_iters:
            _env_steps(venv, box, loop, setup)
            if loop.iteration * copies >= setup.warmup_steps and loop.replay.size >= setup.config.batch_size:
                _gradient_steps(loop, setup, spread)
            if loop.iteration % checkpoints.every == 0 or loop.iteration == setup.n_iters:
                elapsed = loop.elapsed_before + time.perf_counter() - start
                _save_checkpoint(checkpoints, loop, spread.real(loop.state), elapsed)
            bar.update(copies)
            if loop.iteration % 20 == 0 or loop.iteration == setup.n_iters:
                bar.set_postfix(_postfix(loop))
            if callback is not None:
                callback(loop.iteration * copies)
        bar.close()
        train_time = time.perf_counter() - train_start
        state = spread.real(loop.state)
    finally:
        venv.close()
    return Trained(
        state=state,
        key=loop.key,
        devices=spread.devices,
        resumed_from=resumed_from,
        env_steps_run=(loop.iteration - first_iteration) * copies,
        grad_steps_run=int(np.asarray(state.step)[0]) - grad_steps_before,
        elapsed_before=loop.elapsed_before,
        train_time=train_time,
        timing=loop.timing,
        timed_updates=loop.timed_updates,
    )


def _env_steps(venv, box: _Box, loop: _Loop, setup: ExpertSetup) -> None:
    """One iteration's env steps: every env acts once (uniformly at random during the warm-up,
    else by its task's stochastic policy) and the transitions go to the replay."""
    n_tasks, copies = setup.n_tasks, setup.copies
    t0 = time.perf_counter()
    if loop.iteration * copies < setup.warmup_steps:
        actions = loop.rng.uniform(-1.0, 1.0, (venv.num_envs, box.act_dim))
        first_act = False
    else:
        loop.key, k_act = jax.random.split(loop.key)
        actions = np.asarray(
            sac.act(loop.policy, loop.obs.reshape(n_tasks, copies, -1), k_act, deterministic=False)
        ).reshape(venv.num_envs, -1)
        first_act, loop.compiled_act = not loop.compiled_act, True
    t1 = time.perf_counter()
    next_start, next_obs, _, reward, term, trunc = _step(venv, box, actions)
    shaped = lambda x: x.reshape(n_tasks, copies, *x.shape[1:])
    loop.replay.add(
        obs=shaped(loop.obs),
        action=shaped(actions),
        reward=shaped(reward),
        next_obs=shaped(next_obs),
        done=shaped(term.astype(np.float32)),
    )
    loop.ep_return += reward
    for i in np.flatnonzero(term | trunc):
        loop.recent[i // copies].append(loop.ep_return[i])
        loop.ep_return[i] = 0.0
    loop.obs = next_start
    loop.iteration += 1
    t2 = time.perf_counter()
    loop.timing["compile_s" if first_act else "env_s"] += t1 - t0
    loop.timing["env_s"] += t2 - t1


def _gradient_steps(loop: _Loop, setup: ExpertSetup, spread: _Spread) -> None:
    """The SAC updates this iteration earned (``updates_per_step`` per env step, in calls of
    ``updates_per_call``), each task on batches of its own replay."""
    config = setup.config
    loop.credit += setup.copies * config.updates_per_step
    while loop.credit >= config.updates_per_call:
        t0 = time.perf_counter()
        batch = loop.replay.sample(loop.rng, config.updates_per_call, config.batch_size, spread.n_padded)
        loop.key, k_upd = jax.random.split(loop.key)
        loop.state, metrics = jax.block_until_ready(sac.update(loop.state, batch, k_upd))
        loop.policy, loop.last_metrics = spread.gather(loop.state.params), spread.real(metrics)
        loop.credit -= config.updates_per_call
        if loop.compiled_update:
            loop.timing["update_s"] += time.perf_counter() - t0
            loop.timed_updates += config.updates_per_call
        else:
            loop.timing["compile_s"] += time.perf_counter() - t0
            loop.compiled_update = True


def _postfix(loop: _Loop) -> dict:
    """The progress bar's postfix: the mean recent return (once every task finished an episode)
    and the mean temperature (once updated)."""
    postfix = {}
    if all(loop.recent):
        postfix["return"] = f"{np.mean([np.mean(r) for r in loop.recent]):.2f}"
    if loop.last_metrics is not None:
        postfix["alpha"] = f"{float(np.mean(loop.last_metrics['alpha'])):.3f}"
    return postfix


# --- recording ---------------------------------------------------------------------------------


def episode_quotas(n_trajectories: int, copies: int) -> np.ndarray:
    """Episodes recorded by each copy of a task: ``n // E`` each, the first ``n % E`` copies one more
    (fixed quotas, so short episodes are not favoured)."""
    return np.array([n_trajectories // copies + (e < n_trajectories % copies) for e in range(copies)])


def record_episodes(setup: ExpertSetup, params, key: jax.Array, n_trajectories: int) -> list[TaskData]:
    """``n_trajectories`` full episodes per task from the stochastic policies ``params`` (``key``:
    the training's last key), in one vector env whose copy ``e`` of each task runs exactly
    ``episode_quotas(...)[e]`` episodes."""
    family, tasks, copies, n_tasks = setup.family, setup.tasks, setup.copies, setup.n_tasks
    _, key = jax.random.split(key)  # the recording's key: the second half of the training's last split
    quota = np.tile(episode_quotas(n_trajectories, copies), n_tasks)
    venv = make_vector_env(family, tasks, copies, max_episodes=quota, asynchronous=setup.asynchronous)
    bar = tqdm(
        total=int(quota.sum()),
        disable=not setup.progress,
        unit="episode",
        desc=f"recording {family.id} ({n_tasks} tasks x {copies} envs)",
    )
    try:
        box = _Box.of(venv, family.id)
        n = venv.num_envs
        episodes: list[list[Any]] = [[] for _ in range(n)]
        current: list[list[Any]] = [[] for _ in range(n)]
        obs = _reset(venv, box, _reset_seeds(setup.seed, 1, 0, (n_tasks, copies)))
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
