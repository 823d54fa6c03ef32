"""The five tasks of the paper: their configuration, arena, reward and termination rules.

A :class:`Task` adds its arena to a robot's ``MjSpec`` once (``build``), caches ids after the
single compile (``on_compile``), re-randomises the compiled model in place per episode
(``reset``), and scores every control step (``step``). The env does everything else.

The rules are the reference's (the published MetaMorph/ModuMorph code) with the
deliberate differences listed in ``docs/tasks.md``. Layout convention: the ground top is at
z = 1 and the torso is raised by 1, as in the reference, so heights, thresholds and the
height-map values are the reference's numbers.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass

import mujoco
import numpy as np
from gymnasium import spaces

from modumorph.envs import arenas
from modumorph.envs.heightmap import HeightGrid, HeightMapSampler, height_map_offsets, torso_yaw
from modumorph.envs.terrain import (
    SEGMENT_TYPES,
    Course,
    generate_corridor,
    max_bump,
    place_obstacles,
    range_values,
)
from modumorph.errors import ConfigError
from modumorph.robots import features as F

# The one list of task names and of the other names they go by; everything that takes a task
# (the env, the policy presets, the training config, the commands) resolves it here.
TASK_NAMES = ("ft", "incline", "exploration", "vt", "obstacles")
TASK_ALIASES = {
    "csr": "vt",  # the published code's config file name
    "variable_terrain": "vt",
    "flat": "ft",
    "flat_terrain": "ft",
    "locomotion": "ft",
    "obstacle": "obstacles",  # the published code's config file name
}
EDGE_MARGIN = 1.0  # reference TerminateOnTerrainEdge: done when SIZE[1] - |y| <= 1
VISIT_CELL = 1.0  # exploration visit grid: 1 m cells
WALL_MARKER = 2 * arenas.WALL_HALF_HEIGHT  # walls read 4 in the height matrix (reference)


@dataclass(frozen=True)
class TaskConfig:
    """The keys of the published per-task settings that the tasks read, with the published
    TERRAIN/HFIELD/OBJECT defaults.

    Field defaults are the published code's global defaults; :func:`task_config` applies the
    per-task values on top. Lengths are metres, angles degrees. Whether a fall ends the episode
    is the env's choice (``EnvConfig.terminate_on_fall``): the task always reports it.
    """

    name: str
    stand_height_ratio: float = 0.5
    forward_reward_weight: float = 1.0
    # TERRAIN
    size: tuple[float, float, float] = (25, 20, 1)  # half length (x), half width (y), ground top
    start_flat: float = 2
    flat_length_range: tuple[float, ...] = (9, 15, 2)
    hfield_length_range: tuple[float, ...] = (4, 8, 4)
    types: tuple[str, ...] = ("gap", "jump")
    boundary_walls: bool = True
    incline_angle: float = 0.0
    floor_offset: float = 0.2
    curve_height_range: tuple[float, ...] = (0.6, 1.2, 0.1)
    step_height: float = 0.2
    step_length_range: tuple[float, ...] = (12, 16, 4)
    num_steps: int = 8
    rugged_square_clip_range: tuple[float, ...] = (0.2, 0.3, 0.1)
    # HFIELD
    hfield_obs_size: tuple[float, float, float, float] = (1, 4, 4, 4)  # behind, front, right, left
    hfield_padding: float = 10
    hfield_gap_depth: float = -10.0
    hfield_num_divs: int = 10
    # OBJECT
    num_obstacles: int = 50
    obstacle_len_range: tuple[float, ...] = (0.5, 1, 0.1)
    obstacle_width_range: tuple[float, ...] = (0.5, 1, 0.1)
    placement_buffer_len: float = 3
    placement_buffer_width: float = 0


_TASK_DEFAULTS: dict[str, dict] = {
    "ft": dict(
        size=(100, 100, 1),
    ),
    "vt": dict(
        stand_height_ratio=0.3,
        size=(55, 20, 1),
        start_flat=3,
        flat_length_range=(1, 3, 1),
        types=("curve_slope", "steps", "rugged_square"),
        boundary_walls=False,
    ),
    "incline": dict(
        stand_height_ratio=0.2,
        size=(75, 20, 1),
        start_flat=75,
        types=("curve_slope",),
        boundary_walls=False,
        incline_angle=-10.0,
    ),
    "exploration": dict(
        forward_reward_weight=0.0,
        size=(50, 50, 1),
        start_flat=0,
        flat_length_range=(50, 50, 1),
        hfield_length_range=(50, 50, 1),
        types=("curve_slope",),
        boundary_walls=True,
    ),
    "obstacles": dict(
        size=(50, 20, 1),
        start_flat=3,
        flat_length_range=(50, 20, 1),
        types=("flat",),
        boundary_walls=True,
    ),
}

_FIELDS = tuple(f.name for f in dataclasses.fields(TaskConfig))


def _height_map_dim() -> int:
    x_offsets, y_offsets = height_map_offsets(
        TaskConfig.hfield_obs_size, TaskConfig.hfield_num_divs
    )
    return len(x_offsets) * len(y_offsets)


HEIGHT_MAP_DIM = _height_map_dim()
"""Length of the height-map observation of ``vt`` and ``obstacles``: 47 rows x 30 columns of
terrain heights around the torso (:mod:`modumorph.envs.heightmap`); the policy's height-map
branch takes this many inputs."""


def observation_space(num_tokens: int, height_map: bool = False) -> spaces.Dict:
    """The observation contract (``docs/contracts.md``) for ``num_tokens`` padded tokens;
    ``height_map``: the task has one (:attr:`Task.uses_height_map`)."""
    S = num_tokens
    obs_spaces = {
        "proprioceptive": spaces.Box(-np.inf, np.inf, (S, F.PROPRIO_DIM), np.float32),
        "context": spaces.Box(-np.inf, np.inf, (S, F.CONTEXT_DIM), np.float32),
        "limb_mask": spaces.MultiBinary(S),
        "action_mask": spaces.MultiBinary((S, F.JOINT_SLOTS)),
    }
    if height_map:
        obs_spaces["height_map"] = spaces.Box(-np.inf, np.inf, (HEIGHT_MAP_DIM,), np.float32)
    return spaces.Dict(obs_spaces)


def action_space(num_tokens: int) -> spaces.Box:
    """One (per-joint-slot) torque command in [-1, 1] for each of ``num_tokens`` tokens."""
    return spaces.Box(-1.0, 1.0, (num_tokens, F.JOINT_SLOTS), np.float32)


def _did_you_mean(word: str, options) -> str:
    if word in TASK_ALIASES and TASK_ALIASES[word] in options:
        return f" (did you mean '{TASK_ALIASES[word]}'?)"
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _freeze(value):
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    return value


def resolve_task(task: str | None) -> str:
    """Canonical task name of a name or alias, any case (``None`` means flat terrain); a
    :class:`ConfigError` names the closest valid one."""
    if task is None:
        return "ft"
    key = str(task).strip().lower()
    key = TASK_ALIASES.get(key, key)
    if key not in TASK_NAMES:
        match = difflib.get_close_matches(key, list(TASK_NAMES), n=1, cutoff=0.0)
        hint = f"; did you mean {match[0]!r}?" if match else ""
        raise ConfigError(f"unknown task {str(task)!r}{hint} (valid: {', '.join(TASK_NAMES)})")
    return key


def task_config(name: str, **overrides) -> TaskConfig:
    """The reference configuration of task ``name`` with ``overrides`` (field=value) applied."""
    if name not in TASK_NAMES:
        raise ConfigError(
            f"unknown task {name!r}; expected one of {', '.join(TASK_NAMES)}"
            f"{_did_you_mean(str(name), TASK_NAMES)}"
        )
    settable = [f for f in _FIELDS if f != "name"]
    for key in overrides:
        if key not in settable:
            raise ConfigError(
                f"unknown task config field {key!r} for task '{name}'"
                f"{_did_you_mean(key, settable)}; fields are {', '.join(settable)}"
            )
    values = {**_TASK_DEFAULTS[name], **{k: _freeze(v) for k, v in overrides.items()}}
    cfg = TaskConfig(name=name, **values)
    _validate(cfg)
    return cfg


def _bad(cfg: TaskConfig, field: str, expected: str) -> ConfigError:
    return ConfigError(f"task '{cfg.name}': {field}={getattr(cfg, field)!r}; expected {expected}")


def _is_cells(value: float, divs: int) -> bool:
    return abs(value * divs - round(value * divs)) < 1e-9


def _check_range(cfg: TaskConfig, field: str, positive: bool = True) -> None:
    spec = getattr(cfg, field)
    try:
        ok = len(spec) in (1, 3) and all(isinstance(v, int | float) for v in spec)
        values = range_values(spec) if ok else []
    except (TypeError, ValueError, ZeroDivisionError):
        ok, values = False, []
    if not ok or not values or (positive and min(values) <= 0):
        raise _bad(cfg, field, "[value] or [start, end, step] with positive values")


def _validate(cfg: TaskConfig) -> None:
    divs = cfg.hfield_num_divs
    if not isinstance(divs, int) or divs < 1:
        raise _bad(cfg, "hfield_num_divs", "a positive integer (cells per metre)")
    if len(cfg.size) != 3 or min(cfg.size) <= 0:
        raise _bad(cfg, "size", "three positive numbers (half length, half width, ground top)")
    if not all(_is_cells(v, divs) for v in cfg.size[:2]):
        raise _bad(cfg, "size", f"half length and width that are whole multiples of 1/{divs} m")
    if cfg.stand_height_ratio < 0:
        raise _bad(cfg, "stand_height_ratio", "a number >= 0")
    if (
        len(cfg.hfield_obs_size) != 4
        or min(cfg.hfield_obs_size) < 0
        or min(cfg.hfield_obs_size[1], cfg.hfield_obs_size[2]) * divs < 1
    ):
        raise _bad(cfg, "hfield_obs_size", "[behind, front, right, left] >= 0, front and right > 0")
    if cfg.name == "incline":
        if not -90 < cfg.incline_angle < 90:
            raise _bad(cfg, "incline_angle", "degrees strictly between -90 and 90")
        if cfg.start_flat != cfg.size[0]:
            raise _bad(cfg, "start_flat", f"size[0]={cfg.size[0]} (the course is one tilted slab)")
    if cfg.name in ("vt", "obstacles"):
        if not 0 <= cfg.start_flat < cfg.size[0] * 2 or not _is_cells(cfg.start_flat, divs):
            raise _bad(cfg, "start_flat", f"a multiple of 1/{divs} m in [0, 2*size[0])")
        bad = [t for t in cfg.types if t not in SEGMENT_TYPES]
        if not cfg.types or bad:
            raise _bad(cfg, "types", f"a non-empty subset of {', '.join(SEGMENT_TYPES)}")
        _check_range(cfg, "flat_length_range")
        for kind, field in (
            ("curve_slope", "hfield_length_range"),
            ("rugged_square", "hfield_length_range"),
            ("curve_slope", "curve_height_range"),
            ("rugged_square", "rugged_square_clip_range"),
            ("steps", "step_length_range"),
        ):
            if kind in cfg.types:
                _check_range(cfg, field)
        if "steps" in cfg.types:
            if cfg.num_steps < 2 or cfg.num_steps % 2:
                raise _bad(cfg, "num_steps", "an even number >= 2")
            for half_len in range_values(cfg.step_length_range):
                if round(2 * half_len * divs) % cfg.num_steps:
                    raise _bad(
                        cfg,
                        "step_length_range",
                        f"lengths whose cell count is a multiple of num_steps={cfg.num_steps}",
                    )
    if cfg.name == "obstacles":
        if not isinstance(cfg.num_obstacles, int) or cfg.num_obstacles < 0:
            raise _bad(cfg, "num_obstacles", "an integer >= 0")
        _check_range(cfg, "obstacle_len_range")
        _check_range(cfg, "obstacle_width_range")


# --------------------------------------------------------------------------------------------
# Tasks
# --------------------------------------------------------------------------------------------


class Task:
    """Base class: fall and edge terminations, forward reward, the step bookkeeping."""

    uses_height_map = False
    edge_rule = False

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


_TASK_CLASSES = {
    "ft": FlatTask,
    "incline": InclineTask,
    "exploration": ExplorationTask,
    "vt": CorridorTask,
    "obstacles": CorridorTask,
}


def make_task(config: TaskConfig | str) -> Task:
    """A fresh task object (one per env: it holds per-episode state)."""
    if isinstance(config, str):
        config = task_config(config)
    if not isinstance(config, TaskConfig):
        raise ConfigError(
            f"make_task: expected a TaskConfig or a task name, got {type(config).__name__}"
        )
    if config.name not in _TASK_CLASSES:
        raise ConfigError(
            f"unknown task {config.name!r}; expected one of {', '.join(TASK_NAMES)}"
            f"{_did_you_mean(config.name, TASK_NAMES)}"
        )
    return _TASK_CLASSES[config.name](config)
