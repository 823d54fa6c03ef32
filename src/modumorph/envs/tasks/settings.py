"""A task's settings: the published per-task keys the rules read, and the observation spec.

:class:`TaskConfig` holds the published TERRAIN/HFIELD/OBJECT keys with the published global
defaults; each task's own values are its terms in :mod:`.registry`. The observation and
action spaces are the env's contract (``docs/contracts.md``); a task with a height map adds
one entry of :data:`HEIGHT_MAP_DIM` values.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from modumorph.envs.heightmap import height_map_offsets
from modumorph.envs.terrain import range_values
from modumorph.errors import ConfigError
from modumorph.robots import features as F


@dataclass(frozen=True)
class TaskConfig:
    """The keys of the published per-task settings that the tasks read, with the published
    TERRAIN/HFIELD/OBJECT defaults.

    Field defaults are the published code's global defaults; :func:`~.registry.task_config`
    applies the task's terms on top. Lengths are metres, angles degrees. Whether a fall ends the episode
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


FIELDS = tuple(f.name for f in dataclasses.fields(TaskConfig))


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
    ``height_map``: the task has one (:attr:`~.base.Task.uses_height_map`)."""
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


def freeze(value):
    """Lists as tuples (the settings are frozen)."""
    if isinstance(value, list | tuple):
        return tuple(freeze(v) for v in value)
    return value


def bad_field(cfg: TaskConfig, field: str, expected: str) -> ConfigError:
    """The one-line error of a task setting ``field`` that is not ``expected``."""
    return ConfigError(f"task '{cfg.name}': {field}={getattr(cfg, field)!r}; expected {expected}")


def is_cells(value: float, divs: int) -> bool:
    """Whether ``value`` metres is a whole number of height-field cells."""
    return abs(value * divs - round(value * divs)) < 1e-9


def check_range(cfg: TaskConfig, field: str, positive: bool = True) -> None:
    """``field`` is a range spec: ``[value]`` or ``[start, end, step]``."""
    spec = getattr(cfg, field)
    try:
        ok = len(spec) in (1, 3) and all(isinstance(v, int | float) for v in spec)
        values = range_values(spec) if ok else []
    except (TypeError, ValueError, ZeroDivisionError):
        ok, values = False, []
    if not ok or not values or (positive and min(values) <= 0):
        raise bad_field(cfg, field, "[value] or [start, end, step] with positive values")


def validate(cfg: TaskConfig, rules) -> None:
    """The checks every task's settings pass, then those of its rules (``rules.validate``)."""
    divs = cfg.hfield_num_divs
    if not isinstance(divs, int) or divs < 1:
        raise bad_field(cfg, "hfield_num_divs", "a positive integer (cells per metre)")
    if len(cfg.size) != 3 or min(cfg.size) <= 0:
        raise bad_field(cfg, "size", "three positive numbers (half length, half width, ground top)")
    if not all(is_cells(v, divs) for v in cfg.size[:2]):
        raise bad_field(
            cfg, "size", f"half length and width that are whole multiples of 1/{divs} m"
        )
    if cfg.stand_height_ratio < 0:
        raise bad_field(cfg, "stand_height_ratio", "a number >= 0")
    if (
        len(cfg.hfield_obs_size) != 4
        or min(cfg.hfield_obs_size) < 0
        or min(cfg.hfield_obs_size[1], cfg.hfield_obs_size[2]) * divs < 1
    ):
        raise bad_field(
            cfg, "hfield_obs_size", "[behind, front, right, left] >= 0, front and right > 0"
        )
    rules.validate(cfg)
