"""Expert data: train one SAC agent per task, all tasks as one vectorised computation, then record
trajectories of the stochastic policies.

:func:`collect` builds ``envs_per_task`` Gymnasium envs per task (``family.make(task)``), acts
uniformly at random for a warm-up, then alternates environment steps (one batched
:func:`pbomac.algos.sac.act` call for all envs) and SAC gradient steps (one
:func:`pbomac.algos.sac.update` call vmapped over tasks, each task sampling its own replay buffer).
Afterwards it records ``n_trajectories`` full episodes per task with sampled actions and writes
``dataset.npz`` and ``collect.json``. A checkpoint (``collect_checkpoint.npz``: agents, replay
buffers, step counter, RNG states) is written every ``checkpoint_every`` of the budget, so a killed
collection resumes when called again with the same arguments; it is deleted once the dataset is
written.

Episodes end when the env terminates or truncates, or after ``family.horizon`` steps. Only a true
termination stops bootstrapping: the SAC target uses ``d = terminated``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import deque
from pathlib import Path
from typing import Callable

import gymnasium as gym
import jax
import numpy as np
from tqdm.auto import tqdm

from pbomac.algos import sac
from pbomac.data import DATASET_FILE
from pbomac.data.dataset import MultiTaskDataset, TaskData, save_dataset
from pbomac.errors import ConfigError
from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.io import write_json

REPORT_FILE = "collect.json"
CHECKPOINT_FILE = "collect_checkpoint.npz"

# Per-family defaults: env steps per task, random warm-up steps per task, SAC hyper-parameters.
# Point-Robot-Wind (horizon 20): 250 episodes per task; small networks and α_0 = 0.1 (α moves
# by about lr per Adam step, so from 1.0 it would need ~10^4 steps to reach its working range)
# give experts near the authors' (stochastic return about -2.3) in about 2 minutes on 2 cores.
DEFAULT_BUDGETS: dict[str, dict] = {
    "point-robot-wind": {"env_steps": 5000, "warmup_steps": 400,
                         "config": sac.SACConfig(hidden=(64, 64), init_temperature=0.1)},
}


def default_budget(family) -> dict:
    """``{"env_steps", "warmup_steps", "config"}`` for ``family``; families without an entry in
    :data:`DEFAULT_BUDGETS` get ``500 * horizon`` steps (at least 10k) and a ``10 * horizon``
    warm-up (at least one batch)."""
    if family.id in DEFAULT_BUDGETS:
        return dict(DEFAULT_BUDGETS[family.id])
    config = sac.SACConfig()
    return {"env_steps": max(10_000, 500 * family.horizon),
            "warmup_steps": max(config.batch_size, 10 * family.horizon), "config": config}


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
        """Add one transition per task; each value has shape ``(T, ...)``."""
        for k in self.FIELDS:
            self.data[k][:, self.ptr] = batch[k]
        self.ptr = (self.ptr + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, rng: np.random.Generator, n_steps: int, batch_size: int) -> dict:
        """Independent uniform batches: each field ``(T, n_steps, batch_size, ...)``."""
        n_tasks = self.data["reward"].shape[0]
        idx = rng.integers(0, self.size, (n_tasks, n_steps, batch_size))
        rows = np.arange(n_tasks)[:, None, None]
        return {k: v[rows, idx] for k, v in self.data.items()}


# --- envs --------------------------------------------------------------------------------------

class _Envs:
    """``envs[t][e]``: copy ``e`` of task ``tasks[t]``, with flat observations and actions
    rescaled from ``[-1, 1]`` to the action box."""

    def __init__(self, family, tasks, copies):
        self.envs = [[family.make(k) for _ in range(copies)] for k in tasks]
        first = self.envs[0][0]
        for env in (e for row in self.envs for e in row):
            if not isinstance(env.action_space, gym.spaces.Box):
                raise ConfigError(f"{family.id}: SAC needs a Box action space, got {env.action_space}")
            if env.action_space.shape != first.action_space.shape \
                    or env.observation_space.shape != first.observation_space.shape:
                raise ConfigError(f"{family.id}: tasks have different observation or action spaces")
        self.obs_dim = int(np.prod(first.observation_space.shape))
        self.act_dim = int(np.prod(first.action_space.shape))
        self.act_shape = first.action_space.shape
        self.low = np.asarray(first.action_space.low, np.float64).reshape(-1)
        self.high = np.asarray(first.action_space.high, np.float64).reshape(-1)
        if not (np.all(np.isfinite(self.low)) and np.all(np.isfinite(self.high))):
            raise ConfigError(f"{family.id}: SAC needs a bounded action box")
        self.horizon = family.horizon
        self.shape = (len(tasks), copies)

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Reset every env with its seed; return observations ``(T, E, obs_dim)``."""
        obs = np.zeros((*self.shape, self.obs_dim), np.float32)
        for t, row in enumerate(self.envs):
            for e, env in enumerate(row):
                obs[t, e] = np.ravel(env.reset(seed=int(seeds[t, e]))[0])
        return obs

    def reset_one(self, t, e) -> np.ndarray:
        return np.ravel(self.envs[t][e].reset()[0]).astype(np.float32)

    def step(self, t, e, action: np.ndarray, length: int):
        """Step env ``(t, e)`` with ``action`` in ``[-1, 1]``; ``length`` counts the episode's steps
        after this one, and reaching ``horizon`` truncates."""
        env_action = self.low + 0.5 * (np.asarray(action, np.float64) + 1.0) * (self.high - self.low)
        env_action = env_action.reshape(self.act_shape).astype(self.envs[t][e].action_space.dtype)
        obs, reward, terminated, truncated, _ = self.envs[t][e].step(env_action)
        truncated = bool(truncated) or length >= self.horizon
        return np.ravel(obs).astype(np.float32), float(reward), bool(terminated), truncated, env_action

    def close(self):
        for env in (e for row in self.envs for e in row):
            env.close()


def _reset_seeds(seed: int, phase: int, offset: int, shape) -> np.ndarray:
    """Deterministic env-reset seeds for a phase (0 training, 1 recording) and a resume offset."""
    return np.random.default_rng([seed, phase, offset]).integers(0, 2 ** 31 - 1, size=shape)


# --- checkpoints -------------------------------------------------------------------------------

def _save_checkpoint(path, fingerprint, state, replay, iteration, credit, key, rng, elapsed):
    meta = {"fingerprint": fingerprint, "iteration": iteration, "credit": credit, "ptr": replay.ptr,
            "size": replay.size, "rng": rng.bit_generator.state, "elapsed": elapsed}
    save_checkpoint(path, (state, replay.data, key), meta)


def _load_checkpoint(path, fingerprint, template, replay):
    """Restore onto ``template`` (a fresh state) and ``replay``; return the loop variables."""
    if read_checkpoint_metadata(path)["fingerprint"] != fingerprint:
        raise ConfigError(f"{path}: checkpoint of a collection with other arguments; call collect "
                          f"with the same arguments or delete the checkpoint")
    (state, data, key), meta = load_checkpoint(path, (template, replay.data, jax.random.PRNGKey(0)))
    for k in replay.data:
        replay.data[k][...] = np.asarray(data[k])
    replay.ptr, replay.size = meta["ptr"], meta["size"]
    rng = np.random.default_rng()
    rng.bit_generator.state = meta["rng"]
    return state, meta["iteration"], meta["credit"], key, rng, meta["elapsed"]


# --- recording ---------------------------------------------------------------------------------

def _record(envs: _Envs, params, key, n_trajectories: int, seeds: np.ndarray) -> list[TaskData]:
    """``n_trajectories`` full episodes per task from the stochastic policies. Copy ``e`` of a task
    records episodes ``e, e + E, ...`` (fixed quotas, so short episodes are not favoured)."""
    n_tasks, copies = envs.shape
    quota = np.array([n_trajectories // copies + (e < n_trajectories % copies) for e in range(copies)])
    episodes = [[[] for _ in range(copies)] for _ in range(n_tasks)]
    current = [[[] for _ in range(copies)] for _ in range(n_tasks)]
    obs = envs.reset(seeds)
    while any(len(episodes[t][e]) < quota[e] for t in range(n_tasks) for e in range(copies)):
        key, k_act = jax.random.split(key)
        actions = np.asarray(sac.act(params, obs, k_act, deterministic=False))
        for t in range(n_tasks):
            for e in range(copies):
                if len(episodes[t][e]) >= quota[e]:
                    continue
                length = len(current[t][e]) + 1
                next_obs, reward, term, trunc, env_action = envs.step(t, e, actions[t, e], length)
                current[t][e].append((obs[t, e].copy(), np.ravel(env_action), reward, next_obs, term,
                                      trunc and not term))
                obs[t, e] = next_obs
                if term or trunc:
                    episodes[t][e].append(current[t][e])
                    current[t][e] = []
                    if len(episodes[t][e]) < quota[e]:
                        obs[t, e] = envs.reset_one(t, e)
    return [TaskData.from_episodes([ep for e in range(copies) for ep in episodes[t][e]]) for t in range(n_tasks)]


# --- collect -----------------------------------------------------------------------------------

def collect(family, out_dir, *, seed: int = 0, env_steps: int | None = None, n_trajectories: int = 50,
            envs_per_task: int = 1, progress: bool = True, tasks=None,
            config: sac.SACConfig | None = None, warmup_steps: int | None = None,
            checkpoint_every: float = 0.1,
            callback: Callable[[int], None] | None = None) -> tuple[MultiTaskDataset, dict]:
    """Train per-task SAC experts on ``family``'s ``tasks`` (default ``family.all_tasks``) and record
    ``n_trajectories`` episodes per task of their stochastic policies.

    ``env_steps`` (per task, over its ``envs_per_task`` copies), ``warmup_steps`` and ``config``
    default to :func:`default_budget`. ``checkpoint_every`` is the fraction of the budget between
    checkpoints; ``callback(env_steps_done)`` runs after every training iteration (after any
    checkpoint). Writes ``out_dir/dataset.npz`` and ``out_dir/collect.json``; returns the dataset and
    the report (per-task mean and std of the recorded returns, env steps, wall time).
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
        raise ConfigError("collect: env_steps, n_trajectories and envs_per_task must be >= 1, "
                          "warmup_steps >= 0")
    if not 0.0 < checkpoint_every <= 1.0:
        raise ConfigError(f"collect: checkpoint_every must be in (0, 1], got {checkpoint_every}")

    n_iters = math.ceil(env_steps / envs_per_task)  # one iteration steps every env once
    n_steps = n_iters * envs_per_task               # env steps per task actually taken
    ckpt_every = max(1, round(checkpoint_every * n_iters))
    family_fields = dataclasses.asdict(family) if dataclasses.is_dataclass(family) else repr(family)
    fingerprint = json.dumps({"family": family_fields, "tasks": tasks, "seed": seed,
                              "env_steps": n_steps, "envs_per_task": envs_per_task,
                              "warmup_steps": warmup_steps, "config": dataclasses.asdict(config)},
                             sort_keys=True, default=str)
    behaviour = (f"SAC experts, stochastic policy (per-task SAC with automatic temperature, "
                 f"{n_steps} env steps per task incl. {warmup_steps} random warm-up, "
                 f"hidden {list(config.hidden)})")

    envs = _Envs(family, tasks, envs_per_task)
    try:
        n_tasks = len(tasks)
        key = jax.random.PRNGKey(seed)
        key, k_init = jax.random.split(key)
        state = sac.init(k_init, n_tasks, envs.obs_dim, envs.act_dim, config)
        replay = _Replay(n_tasks, min(config.buffer_size, n_steps), envs.obs_dim, envs.act_dim)
        rng = np.random.default_rng(seed)
        iteration, credit, elapsed_before, resumed_from = 0, 0.0, 0.0, None
        ckpt_path = out_dir / CHECKPOINT_FILE
        if ckpt_path.exists():
            state, iteration, credit, key, rng, elapsed_before = _load_checkpoint(
                ckpt_path, fingerprint, state, replay)
            resumed_from = iteration * envs_per_task

        # --- training: alternate env steps and SAC updates ---
        obs = envs.reset(_reset_seeds(seed, 0, iteration, envs.shape))
        ep_return = np.zeros(envs.shape)
        ep_length = np.zeros(envs.shape, dtype=int)
        recent = [deque(maxlen=10) for _ in range(n_tasks)]
        last_metrics = None
        bar = tqdm(total=n_steps, initial=iteration * envs_per_task, disable=not progress, unit="step",
                   desc=f"SAC {family.id} ({n_tasks} tasks)")
        while iteration < n_iters:
            if iteration * envs_per_task < warmup_steps:
                actions = rng.uniform(-1.0, 1.0, (*envs.shape, envs.act_dim))
            else:
                key, k_act = jax.random.split(key)
                actions = np.asarray(sac.act(state.params, obs, k_act, deterministic=False))
            for e in range(envs_per_task):
                step = {k: np.zeros(replay.data[k].shape[:1] + replay.data[k].shape[2:], np.float32)
                        for k in _Replay.FIELDS}
                for t in range(n_tasks):
                    ep_length[t, e] += 1
                    next_obs, reward, term, trunc, _ = envs.step(t, e, actions[t, e], ep_length[t, e])
                    step["obs"][t], step["action"][t], step["reward"][t] = obs[t, e], actions[t, e], reward
                    step["next_obs"][t], step["done"][t] = next_obs, float(term)
                    ep_return[t, e] += reward
                    obs[t, e] = next_obs
                    if term or trunc:
                        recent[t].append(ep_return[t, e])
                        ep_return[t, e], ep_length[t, e] = 0.0, 0
                        obs[t, e] = envs.reset_one(t, e)
                replay.add(**step)
            iteration += 1

            if iteration * envs_per_task >= warmup_steps and replay.size >= config.batch_size:
                credit += envs_per_task * config.updates_per_step
                while credit >= config.updates_per_call:
                    batch = replay.sample(rng, config.updates_per_call, config.batch_size)
                    key, k_upd = jax.random.split(key)
                    state, last_metrics = sac.update(state, batch, k_upd)
                    credit -= config.updates_per_call

            if iteration % ckpt_every == 0 or iteration == n_iters:
                _save_checkpoint(ckpt_path, fingerprint, state, replay, iteration, credit, key, rng,
                                 elapsed_before + time.perf_counter() - start)
            bar.update(envs_per_task)
            if iteration % 20 == 0 or iteration == n_iters:
                postfix = {}
                if all(recent):
                    postfix["return"] = f"{np.mean([np.mean(r) for r in recent]):.2f}"
                if last_metrics is not None:
                    postfix["alpha"] = f"{float(np.mean(last_metrics['alpha'])):.3f}"
                bar.set_postfix(postfix)
            if callback is not None:
                callback(iteration * envs_per_task)
        bar.close()
        train_time = time.perf_counter() - start

        # --- recording: full episodes of the stochastic policies ---
        key, k_rec = jax.random.split(key)
        records = _record(envs, state.params, k_rec, n_trajectories, _reset_seeds(seed, 1, 0, envs.shape))
    finally:
        envs.close()
    path = out_dir / DATASET_FILE
    extra = {"collector": "pbomac.data.collect", "env_steps_per_task": n_steps,
             "warmup_steps": warmup_steps, "envs_per_task": envs_per_task, "stochastic_policy": True,
             "sac_config": dataclasses.asdict(config)}
    dataset = MultiTaskDataset(env=family.id, tasks=dict(zip(tasks, records)),
                               task_params={k: family.task_params(k) for k in tasks},
                               behaviour=behaviour, seed=seed, source=str(path), extra=extra)
    per_task = {}
    for k, data in dataset.tasks.items():
        returns = data.trajectory_returns()
        per_task[str(k)] = {"mean_return": float(returns.mean()), "std_return": float(returns.std()),
                            "n_trajectories": int(len(returns)), "n_transitions": len(data)}
    wall = time.perf_counter() - start
    report = {"env": family.id, "behaviour": behaviour, "seed": seed, "tasks": list(tasks),
              "env_steps_per_task": n_steps, "warmup_steps": warmup_steps,
              "envs_per_task": envs_per_task, "gradient_steps_per_task": int(np.asarray(state.step)[0]),
              "n_trajectories": n_trajectories, "sac_config": dataclasses.asdict(config),
              "mean_return": float(np.mean([v["mean_return"] for v in per_task.values()])),
              "per_task": per_task, "resumed_from_env_step": resumed_from,
              "train_time_s": train_time, "wall_time_s": wall,
              "total_wall_time_s": elapsed_before + wall}
    save_dataset(dataset, path)
    write_json(out_dir / REPORT_FILE, report)
    ckpt_path.unlink(missing_ok=True)
    return dataset, report
