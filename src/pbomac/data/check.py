"""Re-simulation check of an offline dataset against our environments (BENCHMARKS.md 6.6).

For every checked transition ``(s_t, a_t, r_t, s_{t+1})`` of task ``k`` the env of task ``k`` is
put in the state ``s_t`` describes and stepped with ``a_t``; then

* reward residual ``|r_env - r_t|`` (median and 90th percentile per task),
* next-observation error ``max_i |s'_env,i - s_{t+1,i}|`` over the dims that are not arbitrary
  global positions (the cheetah's lagged torso ``x``, dim 17); reported, never failed on, since
  the data came from an older MuJoCo whose dynamics differ slightly,
* the task parameter recovered from the logged rewards (and re-simulated velocities) against
  ``family.task_params(k)``:

  - cheetah-vel: ``e_t = -(r_t + 0.05 ||a_t||^2) = |v_t - v*|``;
    ``v* = argmin_g sum_t (|v_t - g| - e_t)^2`` (grid, then a bounded scalar refinement);
  - cheetah-dir: ``f_t = r_t + 0.05 ||a_t||^2 = d v_t``; ``d = sum_t f_t v_t / sum_t v_t^2``;
  - ant-dir: ``f_t = r_t - 1 + 0.5 ||a_t||^2 = (vx_t, vy_t) . u``; ``u`` by least squares,
    ``theta = atan2(u_y, u_x)`` (compared modulo ``2 pi``);
  - point-robot-wind: ``w = mean_t (s_{t+1} - s_t - c clip(a_t, -1, 1))`` with ``c`` the action scale.

The ant's reward uses the torso ``xpos``, which lags ``qpos`` by one physics sub-step after a step
(fresh after a reset). Re-simulating step ``t > 0`` therefore sets the "before" position to the
end state minus the last sub-step displacement of the re-simulated step ``t - 1``; whole
trajectories are checked from their first step so that this chain is right.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from pbomac.data.dataset import MultiTaskDataset, TaskData
from pbomac.envs import get_family
from pbomac.envs.ant_dir import CTRL_COST_WEIGHT as ANT_CTRL
from pbomac.envs.ant_dir import SURVIVE_REWARD as ANT_SURVIVE
from pbomac.envs.family import TaskFamily
from pbomac.envs.half_cheetah import CTRL_COST_WEIGHT as CHEETAH_CTRL
from pbomac.errors import ConfigError

SUPPORTED = ("point-robot-wind", "cheetah-vel", "cheetah-dir", "ant-dir")
DEFAULT_TRANSITIONS = 2000
# dims of the observation that are arbitrary global positions after setting the state
GLOBAL_DIMS = {"cheetah-vel": (17,), "cheetah-dir": (17,)}
PARAM_NAME = {
    "point-robot-wind": "wind",
    "cheetah-vel": "goal_velocity",
    "cheetah-dir": "direction",
    "ant-dir": "heading",
}


@dataclass(frozen=True)
class Tolerances:
    """A task passes when its median and p90 ``|reward residual|`` and its parameter error are at
    most these."""

    reward_median: float
    reward_p90: float
    param: float


DEFAULT_TOLERANCES = {
    # float32 storage of the data bounds the point robot's otherwise exact residuals
    "point-robot-wind": Tolerances(reward_median=1e-5, reward_p90=1e-5, param=1e-6),
    "cheetah-vel": Tolerances(reward_median=2e-2, reward_p90=0.1, param=0.02),
    "cheetah-dir": Tolerances(reward_median=2e-2, reward_p90=0.1, param=0.05),
    "ant-dir": Tolerances(reward_median=2e-2, reward_p90=0.1, param=0.05),
}


# --------------------------------------------------------------------------------------------
# inputs


def family_for_check(env_id: str, n_tasks: int | None = None) -> TaskFamily:
    """The family of ``env_id`` with ``n_tasks`` tasks. The split does not matter here: when
    ``n_tasks`` leaves no meta-test tasks, every task is made a training task."""
    if env_id not in SUPPORTED:
        get_family(env_id)  # unknown ids: the registry's message
        raise ConfigError(f"check-data supports {', '.join(SUPPORTED)}, not {env_id!r}")
    family = get_family(env_id)
    if n_tasks is None or n_tasks == family.n_tasks:
        return family
    family = family.with_n_tasks(n_tasks)
    try:
        family.task_params(n_tasks - 1)
    except ValueError as exc:
        raise ConfigError(f"{env_id}: {exc}") from None
    return family


def load_for_check(path, family: TaskFamily) -> MultiTaskDataset:
    """The tasks of ``family`` that the dataset at ``path`` holds (authors' layout, a ``.npz``
    file, or a folder holding ``dataset.npz``)."""
    from pbomac.data import load_any

    obs_dim, act_dim, _ = family.spaces()
    return load_any(path, family, obs_dim, act_dim, partial=True)


def trajectory_starts(task: TaskData) -> np.ndarray:
    """Row indices where a trajectory begins (``traj_id`` changes or ``step`` does not increase)."""
    n = len(task)
    new = np.ones(n, dtype=bool)
    new[1:] = (task.traj_id[1:] != task.traj_id[:-1]) | (task.step[1:] != task.step[:-1] + 1)
    return np.flatnonzero(new)


def select_transitions(task: TaskData, limit: int | None = DEFAULT_TRANSITIONS) -> np.ndarray:
    """Up to ``limit`` row indices: whole trajectories from their first step, evenly spread over the
    task's trajectories (all rows when ``limit`` is ``None``), in data order."""
    n = len(task)
    if limit is None or limit >= n:
        return np.arange(n)
    if limit < 1:
        raise ConfigError(f"--transitions must be >= 1, got {limit}")
    starts = trajectory_starts(task)
    ends = np.append(starts[1:], n)
    m = len(starts)
    want = min(m, int(np.ceil(limit * m / n)))
    spread = np.unique(np.linspace(0, m - 1, want).round().astype(int))
    rest = sorted(set(range(m)) - set(spread.tolist()))
    segments, total = [], 0
    for j in list(spread) + rest:
        if total >= limit:
            break
        take = min(ends[j] - starts[j], limit - total)  # a cut trajectory keeps its start
        segments.append((starts[j], starts[j] + take))
        total += take
    return np.concatenate([np.arange(a, b) for a, b in sorted(segments)])


# --------------------------------------------------------------------------------------------
# re-simulation


def resimulate(family: TaskFamily, task: int, data: TaskData, rows: np.ndarray) -> dict:
    """Step task ``task``'s env from each logged state ``data.obs[rows]`` with the logged action.

    Returns ``reward`` (n,), ``next_obs`` (n, obs_dim) and, for the MuJoCo envs, ``velocity``:
    the re-simulated forward velocity ``(n,)`` (cheetah) or torso xy velocity ``(n, 2)`` (ant).
    """
    env: Any = family.make(task).unwrapped  # the family's own env class: set_state, set_state_from_observation
    env.reset(seed=0)
    n = len(rows)
    reward = np.empty(n)
    next_obs = np.empty((n, data.obs.shape[1]))
    velocity = np.empty((n, 2)) if family.id == "ant-dir" else np.empty(n)
    prev_row: int | None = None
    prev_lag: np.ndarray | None = None
    try:
        for j, i in enumerate(rows):
            obs, action = data.obs[i].astype(np.float64), data.action[i].astype(np.float64)
            if family.id == "point-robot-wind":
                env.set_state(obs, t=int(data.step[i]))
                o, r, *_ = env.step(action)
            elif family.id == "ant-dir":
                env.set_state_from_observation(obs)
                follows = prev_row is not None and i == prev_row + 1 and data.step[i] == data.step[prev_row] + 1
                if data.step[i] > 0 and follows:
                    assert prev_lag is not None  # set with prev_row on every ant-dir step
                    # logged 'before' = previous step's lagged xpos = its end state - last sub-step move
                    env.data.xpos[env._torso, :2] = -prev_lag
                o, r, _, _, info = env.step(action)
                prev_lag = env.data.qpos[:2] - env.data.xpos[env._torso, :2]
                velocity[j] = info["x_velocity"], info["y_velocity"]
            else:
                env.set_state_from_observation(obs)
                o, r, _, _, info = env.step(action)
                velocity[j] = info["x_velocity"]
            reward[j], next_obs[j] = r, o
            prev_row = i
    finally:
        env.close()
    out = {"reward": reward, "next_obs": next_obs}
    if family.id != "point-robot-wind":
        out["velocity"] = velocity
    return out


# --------------------------------------------------------------------------------------------
# task parameters from the logged rewards


def recover_goal_velocity(velocity: np.ndarray, speed_error: np.ndarray) -> float:
    """``argmin_g sum_t (|v_t - g| - e_t)^2``: a grid of step 1e-3, then a bounded refinement."""
    from scipy.optimize import minimize_scalar

    v, e = np.asarray(velocity, np.float64), np.asarray(speed_error, np.float64)

    def loss(g):
        return np.sum((np.abs(v[:, None] - np.atleast_1d(g)[None, :]) - e[:, None]) ** 2, axis=0)

    lo, hi = min(v.min(), 0.0) - 1.0, max(v.max(), 3.0) + 1.0
    grid = np.arange(lo, hi, 1e-3)
    losses = np.concatenate([loss(grid[s : s + 512]) for s in range(0, len(grid), 512)])
    g0 = grid[int(np.argmin(losses))]
    res = minimize_scalar(
        lambda g: float(loss(g)[0]), bounds=(g0 - 2e-3, g0 + 2e-3), method="bounded", options={"xatol": 1e-7}
    )
    return float(res.x if res.fun <= losses.min() else g0)


def recover_direction(velocity: np.ndarray, forward: np.ndarray) -> float:
    """``d = sum_t f_t v_t / sum_t v_t^2`` (least squares for ``f = d v``)."""
    v, f = np.asarray(velocity, np.float64), np.asarray(forward, np.float64)
    return float(f @ v / (v @ v))


def recover_heading(xy_velocity: np.ndarray, forward: np.ndarray) -> float:
    """``theta = atan2(u_y, u_x)`` with ``u`` the least-squares solution of ``f = V u``."""
    u, *_ = np.linalg.lstsq(np.asarray(xy_velocity, np.float64), np.asarray(forward, np.float64), rcond=None)
    return float(np.arctan2(u[1], u[0]))


def recover_wind(obs, action, next_obs, action_scale: float = 1.0) -> np.ndarray:
    """``w = mean_t (s_{t+1} - s_t - c clip(a_t, -1, 1))``."""
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    return np.mean(np.asarray(next_obs, np.float64) - np.asarray(obs, np.float64) - action_scale * a, axis=0)


def angle_difference(a: float, b: float) -> float:
    """``|a - b|`` modulo ``2 pi``, in ``[0, pi]``."""
    return float(abs((a - b + np.pi) % (2 * np.pi) - np.pi))


def recover_parameter(family: TaskFamily, data: TaskData, rows: np.ndarray, sim: dict):
    """The task parameter estimated from the logged rewards (see the module docstring)."""
    r = data.reward[rows].astype(np.float64)
    a2 = np.sum(data.action[rows].astype(np.float64) ** 2, axis=1)
    if family.id == "cheetah-vel":
        return recover_goal_velocity(sim["velocity"], -(r + CHEETAH_CTRL * a2))
    if family.id == "cheetah-dir":
        return recover_direction(sim["velocity"], r + CHEETAH_CTRL * a2)
    if family.id == "ant-dir":
        return recover_heading(sim["velocity"], r - ANT_SURVIVE + ANT_CTRL * a2)
    return recover_wind(
        data.obs[rows], data.action[rows], data.next_obs[rows], getattr(family, "action_scale", 1.0)
    ).tolist()


def parameter_error(env_id: str, recovered, expected) -> float:
    if env_id == "ant-dir":
        return angle_difference(recovered, expected)
    return float(np.max(np.abs(np.asarray(recovered, np.float64) - np.asarray(expected, np.float64))))


# --------------------------------------------------------------------------------------------
# the check


def check_task(
    family: TaskFamily,
    task: int,
    data: TaskData,
    limit: int | None = DEFAULT_TRANSITIONS,
    tol: Tolerances | None = None,
) -> dict:
    """One row of the report: residuals, next-obs error, recovered vs expected parameter, verdict."""
    tol = tol or DEFAULT_TOLERANCES[family.id]
    rows = select_transitions(data, limit)
    sim = resimulate(family, task, data, rows)
    residual = np.abs(sim["reward"] - data.reward[rows].astype(np.float64))
    dims = [i for i in range(data.obs.shape[1]) if i not in GLOBAL_DIMS.get(family.id, ())]
    obs_err = np.max(np.abs(sim["next_obs"][:, dims] - data.next_obs[rows][:, dims].astype(np.float64)), axis=1)
    name = PARAM_NAME[family.id]
    expected = family.task_params(task)[name]
    recovered = recover_parameter(family, data, rows, sim)
    perr = parameter_error(family.id, recovered, expected)
    row = {
        "task": int(task),
        "transitions": int(len(rows)),
        "trajectories": int(len(np.unique(data.traj_id[rows]))),
        "reward_residual_median": float(np.median(residual)),
        "reward_residual_p90": float(np.percentile(residual, 90)),
        "reward_residual_max": float(residual.max()),
        "next_obs_error_median": float(np.median(obs_err)),
        "next_obs_error_p90": float(np.percentile(obs_err, 90)),
        "parameter": name,
        "recovered": recovered,
        "expected": expected,
        "parameter_error": perr,
    }
    failures = []
    if not row["reward_residual_median"] <= tol.reward_median:
        failures.append(f"median reward residual {row['reward_residual_median']:.3g} > {tol.reward_median:g}")
    if not row["reward_residual_p90"] <= tol.reward_p90:
        failures.append(f"p90 reward residual {row['reward_residual_p90']:.3g} > {tol.reward_p90:g}")
    if not perr <= tol.param:
        failures.append(f"{name} {_fmt(recovered)} vs expected {_fmt(expected)} (error {perr:.3g} > {tol.param:g})")
    row["passed"] = not failures
    row["failures"] = failures
    return row


def check_dataset(
    family: TaskFamily,
    dataset: MultiTaskDataset,
    limit: int | None = DEFAULT_TRANSITIONS,
    tol: Tolerances | None = None,
) -> dict:
    """Check every task of ``dataset``; the report (JSON-ready) with ``passed`` and a one-line ``reason``."""
    tol = tol or DEFAULT_TOLERANCES[family.id]
    rows = [check_task(family, k, dataset.tasks[k], limit, tol) for k in sorted(dataset.tasks)]
    failed = [r for r in rows if not r["passed"]]
    reason = ""
    if failed:
        first = failed[0]
        reason = f"{len(failed)} of {len(rows)} tasks above tolerance; task {first['task']}: " + "; ".join(
            first["failures"]
        )
    return {
        "env": family.id,
        "data": dataset.source,
        "n_tasks": family.n_tasks,
        "tasks_checked": [r["task"] for r in rows],
        "transitions_per_task": limit,
        "tolerances": asdict(tol),
        "tasks": rows,
        "passed": not failed,
        "reason": reason,
    }


def _fmt(value) -> str:
    if isinstance(value, (list, tuple)):
        return "(" + ", ".join(f"{v:+.6f}" for v in value) + ")"
    return f"{value:+.4f}"


def format_table(report: dict) -> str:
    """The per-task table printed by ``pbomac check-data``."""
    name = report["tasks"][0]["parameter"] if report["tasks"] else "parameter"
    value = 22 if name == "wind" else 8
    w_rec, w_exp = max(value, len(name) + 10), max(value, 8)
    head = (
        f"{'task':>4} {'checked':>7} {'rew|res| med':>12} {'p90':>9} {'next-obs err':>12} "
        f"{name + ' recovered':>{w_rec}} {'expected':>{w_exp}} {'error':>9}  result"
    )
    lines = [
        f"re-simulation check of {report['data']} against {report['env']} "
        f"({len(report['tasks'])} of its {report['n_tasks']} tasks are in the data; next-obs error: "
        f"median max-abs over non-global dims, not failed on)",
        head,
    ]
    for r in report["tasks"]:
        lines.append(
            f"{r['task']:>4} {r['transitions']:>7} {r['reward_residual_median']:>12.2e} "
            f"{r['reward_residual_p90']:>9.2e} {r['next_obs_error_median']:>12.2e} "
            f"{_fmt(r['recovered']):>{w_rec}} {_fmt(r['expected']):>{w_exp}} "
            f"{r['parameter_error']:>9.2e}  {'pass' if r['passed'] else 'FAIL'}"
        )
    t = report["tolerances"]
    lines.append(
        f"tolerances: median |res| <= {t['reward_median']:g}, p90 |res| <= {t['reward_p90']:g}, "
        f"{name} error <= {t['param']:g}; " + ("all tasks pass" if report["passed"] else report["reason"])
    )
    return "\n".join(lines)
