"""What every task's rules share: the fall and edge terminations, the forward reward and
the step bookkeeping.

A :class:`Task` adds its arena to a robot's ``MjSpec`` once (``build``), caches ids after the
single compile (``on_compile``), re-randomises the compiled model in place per episode
(``reset``), and scores every control step (``step``). The env does everything else. Layout
convention: the ground top is at z = 1 and the torso is raised by 1, as in the reference, so
heights, thresholds and the height-map values are the reference's numbers.
"""

from __future__ import annotations

import mujoco
import numpy as np

from modumorph.envs import arenas
from modumorph.envs.tasks.settings import TaskConfig

EDGE_MARGIN = 1.0  # reference TerminateOnTerrainEdge: done when SIZE[1] - |y| <= 1


class Task:
    """Base class: fall and edge terminations, forward reward, the step bookkeeping."""

    uses_height_map = False
    edge_rule = False

    @classmethod
    def validate(cls, cfg: TaskConfig) -> None:
        """Checks of the settings these rules read beyond every task's (none here)."""

    def __init__(self, config: TaskConfig):
        self.config = config
        self._bid = -1
        self.file_torso_z: float | None = None
        self.stand_height: float | None = None

    # -- build ------------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
        """Add the arena to ``spec`` and move the robot's start pose. Once per robot model."""
        self.file_torso_z = float(arenas.torso_body(spec).pos[2])
        self.stand_height = self.file_torso_z - self.config.floor_offset
        self._build(spec, rng)

    def _build(self, spec, rng) -> None:
        raise NotImplementedError

    def on_compile(self, model: mujoco.MjModel) -> None:
        self._bid = model.body(arenas.TORSO).id

    # -- episode ----------------------------------------------------------------------------
    def reset(self, model, data, rng: np.random.Generator, stand_height: float) -> None:
        """Per episode, before the env's reset noise and ``mj_forward``."""
        self.stand_height = float(stand_height)

    @property
    def fall_threshold(self) -> float:
        """``orig_height * STAND_HEIGHT_RATIO``; orig_height = torso z in the file - 0.2."""
        return self.stand_height * self.config.stand_height_ratio

    def ground_height(self, x: float, y: float) -> float:
        """The ground z the fall rule measures from at (x, y)."""
        raise NotImplementedError

    def torso_height(self, data) -> float:
        x, y, z = data.xpos[self._bid]
        return float(z) - self.ground_height(float(x), float(y))

    def _reward(self, x, y, x_vel, y_vel) -> tuple[float, float, float]:
        """(reward, info x_pos, info metric) for the torso now at (x, y)."""
        return self.config.forward_reward_weight * x_vel, x, x

    def step(
        self, model, data, torso_xyz_before: np.ndarray, dt: float
    ) -> tuple[float, bool, dict]:
        """Score one control step; the torso moved from ``torso_xyz_before`` (a sequence of
        x, y, z) to ``data.xpos``."""
        x, y, z = data.xpos[self._bid].tolist()
        x_vel = (x - float(torso_xyz_before[0])) / dt
        y_vel = (y - float(torso_xyz_before[1])) / dt
        reward, x_pos, metric = self._reward(x, y, x_vel, y_vel)
        height = z - self.ground_height(x, y)
        fell = height <= self.fall_threshold
        at_edge = self.edge_rule and self.config.size[1] - abs(y) <= EDGE_MARGIN
        # 'edge' wins when both hold, so a caller that waives fall terminations still ends
        # the episode at the edge.
        termination = None
        if at_edge:
            termination = "edge"
        elif fell:
            termination = "fall"
        info = {
            "x_pos": x_pos,
            "x_vel": x_vel,
            "metric": metric,
            "termination": termination,
            "torso_height": height,
            "fell": bool(fell),
        }
        return float(reward), termination is not None, info

    def height_map(self, data) -> np.ndarray | None:
        return None
