"""The tasks on one open slab: flat terrain (ft), an incline and exploration.

The rules are the reference's (the published MetaMorph/ModuMorph code) with the deliberate
differences listed in ``docs/tasks.md``.
"""

from __future__ import annotations

import math

import numpy as np

from modumorph.envs import arenas
from modumorph.envs.tasks.base import Task
from modumorph.envs.tasks.settings import TaskConfig, bad_field

VISIT_CELL = 1.0  # exploration visit grid: 1 m cells
WALL_MARKER = 2 * arenas.WALL_HALF_HEIGHT  # walls read 4 in the height matrix (reference)


class FlatTask(Task):
    """ft: a 200 x 200 m floor box (top z = 1); reward = torso x velocity; fall rule only."""

    def _build(self, spec, rng) -> None:
        length, width, ground = self.config.size
        arenas.add_box(
            spec, "floor/0", (0, 0, 0), (length, width, ground), "grid", rgba=(0.2, 0.2, 0.2, 1)
        )
        arenas.place_torso(spec, dz=ground)

    def ground_height(self, x, y) -> float:
        return float(self.config.size[2])


class InclineTask(Task):
    """incline: one floor slab tilted by ``incline_angle`` (-10 deg: rising along +x).

    Start at the bottom: x = -cos(a) (L - 2), z lowered by sin|a| (L - 2), torso pitched with
    the slope. Reward = x velocity / cos(a), the speed along the slope. The fall rule measures
    the torso's vertical height above the slab's top surface z = H / cos(a) - tan(a) x.
    """

    edge_rule = True

    @classmethod
    def validate(cls, cfg: TaskConfig) -> None:
        if not -90 < cfg.incline_angle < 90:
            raise bad_field(cfg, "incline_angle", "degrees strictly between -90 and 90")
        if cfg.start_flat != cfg.size[0]:
            raise bad_field(
                cfg, "start_flat", f"size[0]={cfg.size[0]} (the course is one tilted slab)"
            )

    def __init__(self, config):
        super().__init__(config)
        length, _, ground = config.size
        a = math.radians(config.incline_angle)
        self._cos, self._tan = math.cos(a), math.tan(a)
        self.start_x = -math.cos(a) * (length - 2.0)
        self._surface0 = ground / math.cos(a)
        self._x_range = (
            -length * math.cos(a) + ground * math.sin(a),
            length * math.cos(a) + ground * math.sin(a),
        )

    def _build(self, spec, rng) -> None:
        length, width, ground = self.config.size
        a = self.config.incline_angle
        arenas.add_box(
            spec,
            "floor/0",
            (0, 0, 0),
            (self.config.start_flat, width, ground),
            "grid",
            quat=arenas.pitch_quat(a),
            rgba=(0.2, 0.2, 0.2, 1),
        )
        dz = ground + math.sin(math.radians(a)) * (length - 2.0)
        arenas.place_torso(spec, x=self.start_x, dz=dz, pitch_deg=a)

    def surface_height(self, x: float) -> float:
        return self._surface0 - self._tan * x

    def ground_height(self, x, y) -> float:
        lo, hi = self._x_range
        if lo <= x <= hi and abs(y) <= self.config.size[1]:
            return self.surface_height(x)
        return float(self.config.hfield_gap_depth)  # off the slab: no ground (no clamp at 0)

    def _reward(self, x, y, x_vel, y_vel):
        w = self.config.forward_reward_weight
        return w * x_vel / self._cos, x, (x - self.start_x) / self._cos


class ExplorationTask(Task):
    """exploration: a walled 100 x 100 m flat arena, robot at its centre.

    Reward = number of newly visited 1 m x 1 m cells this step (0 or 1) plus
    ``forward_reward_weight`` (0) x planar speed. The visit grid is cleared on reset.
    """

    def __init__(self, config):
        super().__init__(config)
        length, width, _ = config.size
        self.visits = np.zeros(
            (int(round(2 * width / VISIT_CELL)), int(round(2 * length / VISIT_CELL))), dtype=bool
        )
        self.visited = 0

    def _build(self, spec, rng) -> None:
        length, width, ground = self.config.size
        centre = length - self.config.start_flat
        arenas.add_box(
            spec,
            "floor/0",
            (centre, 0, 0),
            (length, width, ground),
            "grid",
            rgba=(0.2, 0.2, 0.2, 1),
        )
        if self.config.boundary_walls:
            arenas.add_boundary_walls(spec, length, width, self.config.start_flat, ground)
        arenas.place_torso(spec, x=length, dz=ground)

    def reset(self, model, data, rng, stand_height) -> None:
        super().reset(model, data, rng, stand_height)
        self.visits[:] = False
        self.visited = 0

    def visit_cell(self, x: float, y: float) -> tuple[int, int] | None:
        """(row, col) of the 1 m visit cell under (x, y), or None off the arena."""
        row = math.floor((y + self.config.size[1]) / VISIT_CELL)
        col = math.floor((x + self.config.start_flat) / VISIT_CELL)
        nr, nc = self.visits.shape
        return (row, col) if 0 <= row < nr and 0 <= col < nc else None

    def ground_height(self, x, y) -> float:
        length, width, ground = self.config.size
        x0 = -self.config.start_flat
        u, v = x - x0, abs(y)
        if 0 <= u < 2 * length and v < width:
            return float(ground)
        wall = 2 * arenas.WALL_HALF_THICKNESS if self.config.boundary_walls else 0.0
        if -wall <= u < 2 * length + wall and v < width + wall:
            return WALL_MARKER
        return 0.0  # max(0, gap depth), as the reference

    def _reward(self, x, y, x_vel, y_vel):
        new = 0
        cell = self.visit_cell(x, y)
        if cell is not None and not self.visits[cell]:
            self.visits[cell] = True
            self.visited += 1
            new = 1
        forward = self.config.forward_reward_weight * math.hypot(x_vel, y_vel)
        return forward + new, x - self.config.size[0], float(self.visited)
