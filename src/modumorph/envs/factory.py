"""Picklable env factories for vector envs: robot id -> ``UnimalEnv`` of a suite."""

from __future__ import annotations

import functools

from modumorph.envs.unimal_env import EnvConfig, UnimalEnv
from modumorph.robots.suites import Suite


def make_unimal_env(
    robot_id: int, paths: tuple[str, ...], task: str, config: EnvConfig | None = None
) -> UnimalEnv:
    """One ``UnimalEnv`` for robot ``robot_id`` of ``paths`` (picklable via ``partial``)."""
    return UnimalEnv(paths[robot_id], task, robot_id=robot_id, config=config)


def suite_env_factory(
    suite: Suite, task: str, config: EnvConfig | None = None, limit: int | None = None
) -> tuple[functools.partial, int]:
    """``(make_env, num_robots)`` for the robots of ``suite`` in sorted order."""
    paths = tuple(str(p) for p in suite.paths[:limit])
    return functools.partial(make_unimal_env, paths=paths, task=task, config=config), len(paths)
