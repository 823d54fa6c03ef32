"""Procedural content of the corridor tasks: VT courses and obstacle layouts.

Pure numpy, no MuJoCo: everything here returns height matrices (absolute z; the ground top is
at z = 1) or integer cell layouts at ``divs`` cells per metre, so it can be tested and timed on
its own and written into an already compiled model by :mod:`modumorph.envs.tasks`.

The random draws follow the reference generator (``metamorph/envs/modules/terrain.py``,
``objects.py``, ``utils/placement.py``) draw for draw in distribution: per loop iteration a
segment type, a flat length, then the segment's length and shape parameters; per obstacle a
length, a width, then up to 10 positions. The streams differ (numpy ``Generator`` instead of
``RandomState``), the distributions do not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

HFIELD_TYPES = ("curve_slope", "steps", "rugged_square")
SEGMENT_TYPES = ("flat", *HFIELD_TYPES)
RUGGED_BAND_ROWS = tuple(range(10, 20))  # reference: bands of 10..19 rows
RUGGED_FREQUENCIES = (10, 15)  # reference: triangle wave over linspace(0, f*pi)
PLACEMENT_TRIES = 10


def range_values(spec) -> tuple[float, ...]:
    """The value set of a reference range ``[a, b, s]`` (``utils/sample.py::sample_from_range``):
    ``arange(a, b, s)`` rounded to 2 decimals, plus the end point b. ``[v]`` is just v."""
    return _range_values(tuple(float(v) for v in spec))


@lru_cache(maxsize=64)
def _range_values(spec: tuple[float, ...]) -> tuple[float, ...]:
    if len(spec) == 1:
        return (spec[0],)
    a, b, s = spec
    return (*(round(float(v), 2) for v in np.arange(a, b, s)), b)


def sample_range(spec, rng: np.random.Generator) -> float:
    values = range_values(spec)
    return values[int(rng.integers(len(values)))]


def triangle_wave(t: np.ndarray) -> np.ndarray:
    """``scipy.signal.sawtooth(t, width=0.5)``: -1 at 0, +1 at pi, period 2 pi."""
    phase = np.mod(t, 2 * np.pi) / (2 * np.pi)
    return np.where(phase < 0.5, -1.0 + 4.0 * phase, 3.0 - 4.0 * phase)


# The segment generators write ``base + bump`` (rounded to 3 decimals, as the reference rounds
# its height matrix) into ``out`` (nrow, ncol). Rounding the 1-D profiles keeps reset cheap.


def curve_slope(out: np.ndarray, base: float, rng, curve_height_range) -> dict:
    """One sine hump over the segment, the same in every row."""
    c = sample_range(curve_height_range, rng)
    out[...] = np.round(np.sin(np.linspace(0.0, np.pi, out.shape[1])) * c + base, 3)
    return {"height": c}


def steps(out: np.ndarray, base: float, num_steps: int, step_height: float) -> dict:
    """Up then down: heights 0, h, .., (n/2-1) h, .., h, 0; the top step is twice as long."""
    half = num_steps // 2
    levels = list(range(half)) + list(range(half - 2, -1, -1))
    heights = [round(k * step_height, 2) for k in levels]
    unit = out.shape[1] // num_steps
    repeats = [unit] * len(heights)
    repeats[half - 1] *= 2
    out[...] = np.round(np.repeat(heights, repeats) + base, 3)
    return {"step_cols": unit, "levels": heights}


def rugged_square(out: np.ndarray, base: float, rng, clip_range) -> dict:
    """Bands of 10..19 rows, each a clipped triangle wave along x with its own f and clip."""
    nrow, ncol = out.shape
    waves = {f: triangle_wave(np.linspace(0.0, f * np.pi, ncol)) + 1.0 for f in RUGGED_FREQUENCIES}
    clipped: dict[tuple[int, float], np.ndarray] = {}
    bands = []
    idx = 0
    while idx < nrow:
        width = RUGGED_BAND_ROWS[int(rng.integers(len(RUGGED_BAND_ROWS)))]
        f = RUGGED_FREQUENCIES[int(rng.integers(len(RUGGED_FREQUENCIES)))]
        clip = sample_range(clip_range, rng)
        if (f, clip) not in clipped:
            clipped[f, clip] = np.round(np.minimum(waves[f], clip) + base, 3)
        out[idx : idx + width] = clipped[f, clip]
        bands.append((idx, min(idx + width, nrow), f, clip))
        idx += width
    return {"bands": bands}


@dataclass
class Segment:
    """One piece of a course, in interior columns ``[start, end)``."""

    kind: str
    start: int
    end: int
    params: dict = field(default_factory=dict)


@dataclass
class Course:
    heights: np.ndarray  # (nrow, ncol) absolute heights of the interior, rounded to 3 decimals
    segments: list[Segment]


def generate_corridor(cfg, rng: np.random.Generator, out: np.ndarray | None = None) -> Course:
    """Reference ``create_corridor``: start flat, then (flat, random segment) pairs to the end.

    A flat that would overrun the course is truncated to fit; a non-flat segment that would
    overrun is skipped (its draws are still consumed), exactly as in the reference.
    ``out`` (nrow, ncol), if given, receives the heights (e.g. a height grid's interior).
    """
    divs = cfg.hfield_num_divs
    length, width, base = cfg.size
    nrow, ncol = int(round(2 * width * divs)), int(round(2 * length * divs))
    heights = np.empty((nrow, ncol)) if out is None else out
    if heights.shape != (nrow, ncol):
        raise ValueError(f"out has shape {heights.shape}, expected {(nrow, ncol)}")
    start_cols = int(round(2 * cfg.start_flat * divs))
    heights[:, :start_cols] = base
    segments = [Segment("flat", 0, start_cols, {"start": True})]
    end_x = round(2 * cfg.start_flat, 2)  # metres from the course start (x = -start_flat)
    course_len = 2 * length

    def add_flat() -> None:
        nonlocal end_x
        flat_len = sample_range(cfg.flat_length_range, rng)
        if (end_x + 2 * flat_len) * divs > ncol:
            flat_len = (ncol / divs - end_x) / 2
            if not flat_len:
                return
        c0, c1 = int(end_x * divs), int((end_x + 2 * flat_len) * divs)
        heights[:, c0:c1] = base
        segments.append(Segment("flat", c0, c1))
        end_x = round(end_x + 2 * flat_len, 2)

    def add_hfield(kind: str) -> None:
        nonlocal end_x
        len_range = cfg.step_length_range if kind == "steps" else cfg.hfield_length_range
        half_len = sample_range(len_range, rng)
        c0, c1 = int(end_x * divs), int((end_x + 2 * half_len) * divs)
        if c1 > ncol:
            return
        seg = heights[:, c0:c1]
        if kind == "curve_slope":
            params = curve_slope(seg, base, rng, cfg.curve_height_range)
        elif kind == "steps":
            params = steps(seg, base, cfg.num_steps, cfg.step_height)
        else:
            params = rugged_square(seg, base, rng, cfg.rugged_square_clip_range)
        segments.append(Segment(kind, c0, c1, params))
        end_x = round(end_x + 2 * half_len, 2)

    while end_x < course_len:
        kind = cfg.types[int(rng.integers(len(cfg.types)))]
        add_flat()
        if kind == "flat":
            add_flat()
        else:
            add_hfield(kind)
    return Course(heights, segments)


def max_bump(cfg) -> float:
    """Largest height above the base any configured segment type can reach."""
    tops = [0.0]
    if "curve_slope" in cfg.types:
        tops.append(max(range_values(cfg.curve_height_range)))
    if "steps" in cfg.types:
        tops.append(round((cfg.num_steps // 2 - 1) * cfg.step_height, 2))
    if "rugged_square" in cfg.types:
        tops.append(max(range_values(cfg.rugged_square_clip_range)))
    return max(tops)


@dataclass
class ObstacleLayout:
    """Boxes on the interior grid, in cells: centre (row, col), half-extent (rows, cols).

    ``placed[i]`` is False when box i found no free spot in 10 tries (the reference skips it).
    """

    centre: np.ndarray  # (n, 2) int
    half: np.ndarray  # (n, 2) int
    placed: np.ndarray  # (n,) bool


def place_obstacles(cfg, rng: np.random.Generator, nrow: int, ncol: int) -> ObstacleLayout:
    """Reference ``add_obstacles`` + ``place_on_grid`` + ``uniform_placement``.

    Half-length and half-width from their ranges (footprints 1-2 m per side); the centre is
    uniform on the cell grid with ``row in [hw + bw, nrow - hw - bw)`` and
    ``col in [hl + bl, ncol - hl - bl)``, where the buffers are ``PLACEMENT_BUFFER_* * divs * 2``
    cells (6 m at each end along x by default, none along y); a spot whose footprint
    ``[row - hw, row + hw) x [col - hl, col + hl)`` touches an occupied cell is redrawn, up to
    10 times. Footprints may touch but never overlap.
    """
    divs = cfg.hfield_num_divs
    n = cfg.num_obstacles
    buf_l = int(round(cfg.placement_buffer_len * divs * 2))
    buf_w = int(round(cfg.placement_buffer_width * divs * 2))
    grid = np.zeros((nrow, ncol), dtype=bool)
    centre = np.zeros((n, 2), dtype=np.int64)
    placed = np.zeros(n, dtype=bool)
    # All draws at once (same distributions as the reference's one-by-one draws; a position
    # uniform on [lo, hi) is lo + floor(u (hi - lo)) with u uniform on [0, 1)).
    lens = np.asarray(range_values(cfg.obstacle_len_range))
    widths = np.asarray(range_values(cfg.obstacle_width_range))
    half = np.stack(
        [
            np.rint(widths[rng.integers(len(widths), size=n)] * divs),
            np.rint(lens[rng.integers(len(lens), size=n)] * divs),
        ],
        axis=1,
    ).astype(np.int64)
    u = rng.random((n, PLACEMENT_TRIES, 2))
    for i in range(n):
        hw, hl = int(half[i, 0]), int(half[i, 1])
        r_lo, r_hi = hw + buf_w, nrow - hw - buf_w
        c_lo, c_hi = hl + buf_l, ncol - hl - buf_l
        if r_hi <= r_lo or c_hi <= c_lo:
            continue
        rows = r_lo + (u[i, :, 0] * (r_hi - r_lo)).astype(np.int64)
        cols = c_lo + (u[i, :, 1] * (c_hi - c_lo)).astype(np.int64)
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            foot = grid[r - hw : r + hw, c - hl : c + hl]
            if foot.any():
                continue
            foot[...] = True
            centre[i] = r, c
            placed[i] = True
            break
    return ObstacleLayout(centre, half, placed)
