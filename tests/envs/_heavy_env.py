"""A test env whose every build leaves holes in the C heap, as a compiled robot's does, and
a factory that, unpickled in a worker process, lowers that worker's trim slack to 1 MB (the
parent process is left as it is)."""

from __future__ import annotations

import numpy as np

from .test_vector import DummyEnv


class HeavyEnv(DummyEnv):
    built = 0

    def __init__(self, robot_id: int):
        super().__init__(robot_id)
        HeavyEnv.built += 1  # larger blocks each build: they do not fit the last build's holes
        blocks = [np.ones((60_000 + 1_000 * HeavyEnv.built) // 8) for _ in range(800)]
        self.kept = blocks[::8]  # about 6 MB live, the rest freed between them
        del blocks


def _in_worker() -> type[HeavyEnv]:
    from modumorph import allocator

    allocator.SLACK_MB = 1.0
    return HeavyEnv


class HeavyFactory:
    """``HeavyEnv`` as the factory; a worker that unpickles it trims at 1 MB of slack."""

    def __call__(self, robot_id: int) -> HeavyEnv:
        return HeavyEnv(robot_id)

    def __reduce__(self):
        return (_in_worker, ())
