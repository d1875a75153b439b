"""Benchmarks as Gymnasium task families, registered as ``pbomac/<id>-v0`` on import."""

from __future__ import annotations

import gymnasium as gym

from pbomac.envs.ant_dir import AntDirEnv, AntDirFamily
from pbomac.envs.family import TaskFamily
from pbomac.envs.half_cheetah import CheetahDirEnv, CheetahDirFamily, CheetahVelEnv, CheetahVelFamily
from pbomac.envs.metaworld_tasks import MetaWorldDoorCloseFamily, MetaWorldDrawerOpenFamily, MetaWorldReachFamily
from pbomac.envs.point_robot_wind import PointRobotWindEnv, PointRobotWindFamily
from pbomac.envs.probe import ProbeEnv, ProbeFamily
from pbomac.errors import ConfigError

FAMILIES: dict[str, type[TaskFamily]] = {
    "point-robot-wind": PointRobotWindFamily,
    "cheetah-vel": CheetahVelFamily,
    "cheetah-dir": CheetahDirFamily,
    "ant-dir": AntDirFamily,
    "metaworld-reach": MetaWorldReachFamily,
    "metaworld-door-close": MetaWorldDoorCloseFamily,
    "metaworld-drawer-open": MetaWorldDrawerOpenFamily,
    "probe": ProbeFamily,
}

_ENTRY_POINTS = {
    "point-robot-wind": "pbomac.envs.point_robot_wind:PointRobotWindEnv",
    "cheetah-vel": "pbomac.envs.half_cheetah:CheetahVelEnv",
    "cheetah-dir": "pbomac.envs.half_cheetah:CheetahDirEnv",
    "ant-dir": "pbomac.envs.ant_dir:AntDirEnv",
    "metaworld-reach": "pbomac.envs.metaworld_tasks:MetaWorldReachEnv",
    "metaworld-door-close": "pbomac.envs.metaworld_tasks:MetaWorldDoorCloseEnv",
    "metaworld-drawer-open": "pbomac.envs.metaworld_tasks:MetaWorldDrawerOpenEnv",
    "probe": "pbomac.envs.probe:ProbeEnv",
}

DESCRIPTIONS = {
    "point-robot-wind": "2-D point robot, fixed goal (1, 0), per-task wind; 20 steps; tasks 0-9 train, 10-14 test",
    "cheetah-vel": "Half-Cheetah, per-task target velocity (seed-1337 U(0, 3)); 200 steps; tasks 0-9 train, 10-14 test",
    "cheetah-dir": "Half-Cheetah, task 0 backward, task 1 forward; 200 steps; meta-tests on the training tasks",
    "ant-dir": "Ant, task 0 +x, task 1 -x, health termination; 200 steps; meta-tests on the training tasks",
    "metaworld-reach": "MetaWorld reach-v3, seed-1234 goals (goal hidden); 500 steps; tasks 0-9 train, 10-14 test",
    "metaworld-door-close": "MetaWorld door-close-v3, seed-1234 door positions; 500 steps; tasks 0-9 train, 10-14 test",
    "metaworld-drawer-open": (
        "MetaWorld drawer-open-v3, seed-1234 drawer positions; 500 steps; tasks 0-9 train, 10-14 test"
    ),
    "probe": "test probe: one step, hidden per-task target g_k, best action g_k - s; tasks 0-7 train, 8-11 test",
}


def register_all() -> None:
    """Register every benchmark with Gymnasium (idempotent)."""
    for env_id, entry_point in _ENTRY_POINTS.items():
        gym_id = f"pbomac/{env_id}-v0"
        if gym_id not in gym.registry:
            gym.register(
                id=gym_id,
                entry_point=entry_point,
                disable_env_checker=True,
                max_episode_steps=FAMILIES[env_id]().horizon,
            )


def get_family(env_id: str, **options) -> TaskFamily:
    """The task family of benchmark ``env_id`` with ``options`` overriding its defaults."""
    if env_id not in FAMILIES:
        raise ConfigError(f"unknown env {env_id!r}; registered: {', '.join(sorted(FAMILIES))}")
    return FAMILIES[env_id]().with_options(**options)


register_all()

__all__ = [
    "FAMILIES",
    "DESCRIPTIONS",
    "TaskFamily",
    "PointRobotWindEnv",
    "PointRobotWindFamily",
    "CheetahVelEnv",
    "CheetahVelFamily",
    "CheetahDirEnv",
    "CheetahDirFamily",
    "AntDirEnv",
    "AntDirFamily",
    "ProbeEnv",
    "ProbeFamily",
    "get_family",
    "register_all",
]
