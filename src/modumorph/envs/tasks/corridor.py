"""The corridor tasks: variable terrain (vt) and obstacles, with a height map.

The rules are the reference's (the published MetaMorph/ModuMorph code) with the deliberate
differences listed in ``docs/tasks.md``.
"""

from __future__ import annotations

import numpy as np

from modumorph.envs import arenas
from modumorph.envs.heightmap import HeightGrid, HeightMapSampler, torso_yaw
from modumorph.envs.tasks.base import Task
from modumorph.envs.tasks.locomotion import WALL_MARKER
from modumorph.envs.tasks.settings import TaskConfig, bad_field, check_range, is_cells
from modumorph.envs.terrain import (
    SEGMENT_TYPES,
    Course,
    generate_corridor,
    max_bump,
    place_obstacles,
    range_values,
)


class CorridorTask(Task):
    """vt and obstacles: a 40 m wide corridor along +x with a height-map observation.

    One height matrix (:class:`HeightGrid`, 0.1 m cells, absolute z) holds the course; the
    physics reads the same numbers: for a random course one hfield geom covering the whole
    course (start flat included) whose ``hfield_data`` is rewritten on reset, for an all-flat
    course a single floor box. ``obstacles`` adds ``num_obstacles`` static boxes moved on reset.
    """

    uses_height_map = True
    edge_rule = True
    HFIELD_NAME = "terrain"

    @classmethod
    def validate(cls, cfg: TaskConfig) -> None:
        divs = cfg.hfield_num_divs
        if not 0 <= cfg.start_flat < cfg.size[0] * 2 or not is_cells(cfg.start_flat, divs):
            raise bad_field(cfg, "start_flat", f"a multiple of 1/{divs} m in [0, 2*size[0])")
        bad = [t for t in cfg.types if t not in SEGMENT_TYPES]
        if not cfg.types or bad:
            raise bad_field(cfg, "types", f"a non-empty subset of {', '.join(SEGMENT_TYPES)}")
        check_range(cfg, "flat_length_range")
        for kind, field in (
            ("curve_slope", "hfield_length_range"),
            ("rugged_square", "hfield_length_range"),
            ("curve_slope", "curve_height_range"),
            ("rugged_square", "rugged_square_clip_range"),
            ("steps", "step_length_range"),
        ):
            if kind in cfg.types:
                check_range(cfg, field)
        if "steps" in cfg.types:
            if cfg.num_steps < 2 or cfg.num_steps % 2:
                raise bad_field(cfg, "num_steps", "an even number >= 2")
            for half_len in range_values(cfg.step_length_range):
                if round(2 * half_len * divs) % cfg.num_steps:
                    raise bad_field(
                        cfg,
                        "step_length_range",
                        f"lengths whose cell count is a multiple of num_steps={cfg.num_steps}",
                    )
        if cfg.name == "obstacles":
            if not isinstance(cfg.num_obstacles, int) or cfg.num_obstacles < 0:
                raise bad_field(cfg, "num_obstacles", "an integer >= 0")
            check_range(cfg, "obstacle_len_range")
            check_range(cfg, "obstacle_width_range")

    def __init__(self, config):
        super().__init__(config)
        self.with_obstacles = config.name == "obstacles"
        self.random_course = any(t != "flat" for t in config.types)
        self.sampler = HeightMapSampler(config.hfield_obs_size, config.hfield_num_divs)
        length, width, _ = config.size
        divs = config.hfield_num_divs
        self.nrow, self.ncol = int(round(2 * width * divs)), int(round(2 * length * divs))
        self.x_start, self.y_start = -float(config.start_flat), -float(width)
        self.grid: HeightGrid | None = None
        self.course: Course | None = None
        self._physics_heights: np.ndarray | None = None
        self.obstacles: dict | None = None
        self._hfield_id = -1
        self._obstacle_ids: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def hfield_id(self) -> int:
        """Id of the course hfield (-1 if none); a renderer must re-upload it after reset."""
        return self._hfield_id

    def _build(self, spec, rng) -> None:
        cfg = self.config
        length, width, ground = cfg.size
        divs = cfg.hfield_num_divs
        wall_cells = int(round(2 * arenas.WALL_HALF_THICKNESS * divs)) if cfg.boundary_walls else 0
        self.grid = HeightGrid.padded(
            np.zeros((self.nrow, self.ncol)),
            self.x_start,
            self.y_start,
            divs,
            wall_cells,
            WALL_MARKER,
            int(round(cfg.hfield_padding * divs)),
            cfg.hfield_gap_depth,
        )
        self.course = generate_corridor(cfg, rng, out=self.grid.interior_view)
        self._physics_heights = self.course.heights.copy()  # written into the hfield on compile
        if self.random_course:
            arenas.add_course_hfield(
                spec,
                self.HFIELD_NAME,
                self.nrow,
                self.ncol,
                self.x_start,
                self.y_start,
                divs,
                ground + max_bump(cfg),
            )
        else:
            arenas.add_box(
                spec,
                "floor/0",
                (length - cfg.start_flat, 0, 0),
                (length, width, ground),
                "grid",
                rgba=(0.2, 0.2, 0.2, 1),
            )
        if cfg.boundary_walls:
            arenas.add_boundary_walls(spec, length, width, cfg.start_flat, ground)
        if self.with_obstacles:
            arenas.add_obstacle_bodies(spec, cfg.num_obstacles)
            self._layout_obstacles(rng)
        arenas.place_torso(spec, dz=ground)

    def on_compile(self, model) -> None:
        super().on_compile(model)
        if self.random_course:
            self._hfield_id = model.hfield(self.HFIELD_NAME).id
            arenas.write_hfield(model, self._hfield_id, self._physics_heights)
        if self.with_obstacles:
            n = self.config.num_obstacles
            bodies = np.array([model.body(f"obstacle/{i}").id for i in range(n)], dtype=int)
            geoms = np.array([model.geom(f"obstacle/{i}").id for i in range(n)], dtype=int)
            self._obstacle_ids = (bodies, geoms)
            self._apply_obstacles(model)
        if self.random_course or not self.with_obstacles:
            self._physics_heights = None  # the flat course keeps it to clear old boxes

    def reset(self, model, data, rng, stand_height) -> None:
        super().reset(model, data, rng, stand_height)
        if self.random_course:  # new course straight into the grid, then into the hfield
            self.course = generate_corridor(self.config, rng, out=self.grid.interior_view)
            arenas.write_hfield(model, self._hfield_id, self.course.heights)
        elif self.with_obstacles:  # constant course: clear the previous episode's boxes
            self.grid.set_interior(self._physics_heights)
        if self.with_obstacles:
            self._layout_obstacles(rng)
            self._apply_obstacles(model)

    def _layout_obstacles(self, rng) -> None:
        """Draw new box placements and mark them in the height matrix (cells read
        half-height + ground, i.e. 3 on the flat corridor, as in the reference). The grid
        interior must hold the bare course: footprints never overlap, so each box reads the
        course under it before marking it."""
        cfg = self.config
        divs = cfg.hfield_num_divs
        layout = place_obstacles(cfg, rng, self.nrow, self.ncol)
        interior = self.grid.interior_view
        n = cfg.num_obstacles
        pos = np.zeros((n, 3))
        half = np.zeros((n, 3))
        half[:] = (0.5, 0.5, arenas.OBSTACLE_HALF_HEIGHT)  # parked boxes keep a valid size
        for i in np.flatnonzero(layout.placed):
            (r, c), (hw, hl) = layout.centre[i], layout.half[i]
            foot = (slice(r - hw, r + hw), slice(c - hl, c + hl))
            ground = float(interior[foot].max())
            pos[i] = (
                self.x_start + c / divs,
                self.y_start + r / divs,
                arenas.OBSTACLE_HALF_HEIGHT + ground + arenas.OBSTACLE_LIFT,
            )
            half[i] = (hl / divs, hw / divs, arenas.OBSTACLE_HALF_HEIGHT)
            interior[foot] = arenas.OBSTACLE_HALF_HEIGHT + ground
        self.obstacles = {
            "pos": pos,
            "half_size": half,
            "placed": layout.placed.copy(),
            "layout": layout,
        }

    def _apply_obstacles(self, model) -> None:
        bodies, geoms = self._obstacle_ids
        o = self.obstacles
        arenas.set_obstacles(model, bodies, geoms, o["pos"], o["half_size"], o["placed"])

    def ground_height(self, x, y) -> float:
        return max(0.0, self.grid.value(x, y))

    def height_map(self, data) -> np.ndarray:
        """(HEIGHT_MAP_DIM,) float32: the height map, read from the matrix the physics uses."""
        x, y = data.xpos[self._bid][:2]
        return self.sampler.sample(self.grid, float(x), float(y), torso_yaw(data.xmat[self._bid]))
