"""Scripted-expert data for the MetaWorld benchmarks: MetaWorld's own hand-written policies
(``metaworld.policies``) with Gaussian action noise.

The scripted policies read the goal from the last three observation entries, which the ML1-style
observation hides; they are given the observation with the task's goal filled in
(:meth:`MetaWorldTaskEnv.expert_obs`), while the dataset stores the observation the agent sees.
Each action is ``clip(pi(o) + action_noise * N(0, I), -1, 1)``. Episodes run for the family's
horizon (MetaWorld never terminates), so each trajectory's last row has ``timeout = True``.
A trajectory counts as a success if MetaWorld's ``info["success"]`` is set at any step (as
MetaWorld's evaluation, which stops at the first success); ``final_success_rate`` counts the last
step only.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from pbomac.data import DATASET_FILE
from pbomac.data.dataset import MultiTaskDataset, TaskData, save_dataset
from pbomac.errors import ConfigError

SCRIPTED_POLICIES = {
    "metaworld-reach": "SawyerReachV3Policy",
    "metaworld-door-close": "SawyerDoorCloseV3Policy",
    "metaworld-drawer-open": "SawyerDrawerOpenV3Policy",
}


def scripted_policy(family):
    """MetaWorld's scripted policy for ``family`` (a MetaWorld task family)."""
    if family.id not in SCRIPTED_POLICIES:
        raise ConfigError(
            f"no scripted expert for env {family.id!r}; available: {', '.join(sorted(SCRIPTED_POLICIES))}"
        )
    import metaworld.policies

    return getattr(metaworld.policies, SCRIPTED_POLICIES[family.id])()


def _rollout(env, policy, rng: np.random.Generator, action_noise: float, reset_seed: int):
    obs, _ = env.reset(seed=reset_seed)
    rows, success, info = [], False, {"success": 0.0}
    while True:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips anyway
            action = np.asarray(policy.get_action(env.unwrapped.expert_obs(obs)), dtype=np.float64)
        action = np.clip(action + action_noise * rng.standard_normal(action.shape), -1.0, 1.0)
        next_obs, reward, terminated, truncated, info = env.step(action)
        success = success or bool(info["success"])
        rows.append((obs, action, reward, next_obs, terminated, truncated and not terminated))
        obs = next_obs
        if terminated or truncated:
            return rows, success, bool(info["success"])


def collect_scripted(
    family, out_dir, n_trajectories: int = 50, action_noise: float = 0.1, seed: int = 0, tasks=None
) -> MultiTaskDataset:
    """Roll out MetaWorld's scripted expert ``n_trajectories`` times per task (all of the family's
    tasks by default) and write ``out_dir/dataset.npz``; returns the dataset.

    Task ``k`` draws its noise from ``np.random.default_rng([seed, k])``, so a task's data do not
    depend on which other tasks are collected.
    """
    policy_name = SCRIPTED_POLICIES.get(family.id)
    policy = scripted_policy(family)  # also validates the family (stateless: one serves every task)
    if not isinstance(n_trajectories, (int, np.integer)) or n_trajectories < 1:
        raise ConfigError(f"n_trajectories must be a positive integer, got {n_trajectories!r}")
    try:
        noise = float(action_noise)
    except (TypeError, ValueError):
        noise = float("nan")
    if not np.isfinite(noise) or noise < 0:
        raise ConfigError(f"action_noise must be a finite number >= 0, got {action_noise!r}")
    tasks = list(family.all_tasks if tasks is None else tasks)
    bad = [k for k in tasks if not isinstance(k, (int, np.integer)) or not 0 <= k < family.n_tasks]
    if bad or not tasks:
        raise ConfigError(f"{family.id}: tasks must be indices in [0, {family.n_tasks}), got {tasks}")

    records, success_rate, final_success_rate = {}, {}, {}
    for k in tasks:
        k = int(k)
        rng = np.random.default_rng([seed, k])
        env = family.make(k)
        episodes, successes, finals = [], [], []
        for i in range(n_trajectories):
            rows, success, final = _rollout(env, policy, rng, noise, reset_seed=seed + i)
            episodes.append(rows)
            successes.append(success)
            finals.append(final)
        env.close()
        records[k] = TaskData.from_episodes(episodes)
        success_rate[str(k)] = float(np.mean(successes))
        final_success_rate[str(k)] = float(np.mean(finals))

    behaviour = (
        f"MetaWorld scripted expert metaworld.policies.{policy_name}, Gaussian action noise "
        f"std {noise} (clipped to [-1, 1])"
    )
    extra = {
        "behaviour_policy": f"metaworld.policies.{policy_name}",
        "scripted_expert": True,
        "action_noise": noise,
        "n_trajectories": int(n_trajectories),
        "horizon": family.horizon,
        "family_seed": family.seed,
        "goal_observable": family.goal_observable,
        "success_rate": success_rate,
        "final_success_rate": final_success_rate,
        "mean_success_rate": float(np.mean(list(success_rate.values()))),
    }
    return write_expert_dataset(family, out_dir, records, behaviour, seed, extra)


def write_expert_dataset(family, out_dir, records: dict, behaviour: str, seed: int, extra: dict) -> MultiTaskDataset:
    """``records`` (task -> :class:`TaskData`) with the family's task parameters, written
    atomically to ``out_dir/dataset.npz``; returns the dataset."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / DATASET_FILE
    dataset = MultiTaskDataset(
        env=family.id,
        tasks=records,
        task_params={k: family.task_params(k) for k in records},
        behaviour=behaviour,
        seed=seed,
        source=str(path),
        extra=extra,
    )
    save_dataset(dataset, path)
    return dataset
