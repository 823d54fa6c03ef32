"""The terrain height matrix and the 1410-value height-map observation.

Why a module of its own: the same matrix answers three questions (what the physics hfield
holds, how high the ground is under the torso for the fall rule, what the robot sees), so it
lives in one object, :class:`HeightGrid`, with one world <-> cell mapping. The reference kept
two mappings that disagree (its observation rows run towards -y while MuJoCo's hfield rows run
towards +y); here there is only one, MuJoCo's.

The observation sampler is on the hot path (every env step), so the non-uniform offset grid is
computed once and each call is a rotate + round + clip + gather over 1410 points in numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def non_uniform_offsets(end: int) -> np.ndarray:
    """Integer offsets 0..end, dense near 0 (reference ``_sample_non_uniform``).

    ``p_j = -ln(1 - j/end)`` for j = 0..end-1, rescaled so the last point is ``end``,
    truncated to int and deduplicated.
    """
    if end < 1:
        raise ValueError(f"offset bound must be >= 1, got {end}")
    p = np.arange(end, dtype=np.float64) / end
    p = -np.log(1.0 - p)
    if end == 1:  # a single point at 0; the reference would divide 0 by 0 here
        return np.zeros(1, dtype=np.int64)
    p = p / p[-1] * end
    return np.unique(p.astype(np.int64))


def offset_range(low: int, high: int) -> np.ndarray:
    """Offsets from -low to +high (reference ``_sample_non_uniform_range``), sorted."""
    hi = non_uniform_offsets(high)
    if low > 0:
        return np.unique(np.concatenate((-non_uniform_offsets(low)[::-1], hi)))
    return hi


def height_map_offsets(
    obs_size: tuple[float, float, float, float] = (1, 4, 4, 4), divs: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """(x_offsets, y_offsets) in cells for ``obs_size = (behind, front, right, left)`` metres.

    x: forward is positive (30 values for the defaults). y: the torso's *right* is positive,
    as in the reference, where a positive row offset points to world -y when facing +x
    (47 values). The observation is the (len(y), len(x)) mesh flattened row-major.
    """
    behind, front, right, left = (int(round(v * divs)) for v in obs_size)
    return offset_range(behind, front), offset_range(left, right)


@dataclass
class HeightGrid:
    """A height matrix over the world's xy-plane, in absolute z (the ground top is z = 1).

    ``data[row, col]`` is the height of the cell ``x in [x0 + col/divs, x0 + (col+1)/divs)``,
    ``y in [y0 + row/divs, y0 + (row+1)/divs)``: rows run towards +y, like MuJoCo's hfield.
    ``interior`` is the (row, col) slice of the part the physics hfield (if any) covers.
    Lookups outside the matrix read the nearest border cell, which is always padding
    (``gap_depth``), i.e. the padding behaves as if it were infinite.
    """

    data: np.ndarray
    x0: float
    y0: float
    divs: int
    interior: tuple[slice, slice]

    @classmethod
    def padded(
        cls,
        interior: np.ndarray,
        x_start: float,
        y_start: float,
        divs: int,
        wall_cells: int,
        wall_value: float,
        pad_cells: int,
        gap_value: float,
    ) -> HeightGrid:
        """Surround ``interior`` (whose cell (0, 0) starts at (x_start, y_start)) by
        ``wall_cells`` of ``wall_value`` and then ``pad_cells`` of ``gap_value``."""
        nr, nc = interior.shape
        border = wall_cells + pad_cells
        data = np.full((nr + 2 * border, nc + 2 * border), gap_value, dtype=np.float32)
        if wall_cells:
            w0 = pad_cells
            data[w0 : w0 + nr + 2 * wall_cells, w0 : w0 + nc + 2 * wall_cells] = wall_value
        sl = (slice(border, border + nr), slice(border, border + nc))
        data[sl] = interior
        return cls(data, x_start - border / divs, y_start - border / divs, divs, sl)

    def cell(self, x: float, y: float) -> tuple[int, int]:
        """(row, col) of the cell containing (x, y); may lie outside the matrix."""
        return math.floor((y - self.y0) * self.divs), math.floor((x - self.x0) * self.divs)

    def value(self, x: float, y: float) -> float:
        row, col = self.cell(x, y)
        nr, nc = self.data.shape
        return float(self.data[min(max(row, 0), nr - 1), min(max(col, 0), nc - 1)])

    def set_interior(self, heights: np.ndarray) -> None:
        self.data[self.interior] = heights

    @property
    def interior_view(self) -> np.ndarray:
        return self.data[self.interior]


class HeightMapSampler:
    """Samples the reference's 47 x 30 non-uniform, yaw-rotated height map from a grid."""

    def __init__(self, obs_size=(1, 4, 4, 4), divs: int = 10):
        self.x_offsets, self.y_offsets = height_map_offsets(obs_size, divs)
        fwd, right = np.meshgrid(self.x_offsets, self.y_offsets)  # (ny, nx), y-major
        self.shape = fwd.shape
        self.size = fwd.size
        self._offsets = np.stack([fwd.ravel(), right.ravel()]).astype(np.float64)  # (2, size)
        # No rotated, rounded offset leaves this many cells from the torso cell.
        self.reach = int(math.ceil(float(np.hypot(*self._offsets).max()))) + 1

    def cell_offsets(self, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """World (d_row, d_col) cell offsets of the sample points for heading ``yaw``.

        Same rotation and rounding (half to even) as the reference: with c, s = cos, sin(yaw),
        d_col = rint(c*fwd + s*right) and, in the reference's -y rows, rint(-s*fwd + c*right);
        our rows run towards +y, so d_row is the negative of that.
        """
        c, s = math.cos(yaw), math.sin(yaw)
        d = np.array(((s, -c), (c, s))) @ self._offsets
        np.rint(d, out=d)
        d = d.astype(np.intp)
        return d[0], d[1]

    def sample(self, grid: HeightGrid, x: float, y: float, yaw: float) -> np.ndarray:
        """(size,) float32: heights at the sample points minus the height of the torso cell."""
        data = grid.data
        nr, nc = data.shape
        row, col = grid.cell(x, y)
        drow, dcol = self.cell_offsets(yaw)
        m = self.reach
        if m <= row < nr - m and m <= col < nc - m:  # the usual case: no clipping needed
            idx = drow * nc
            idx += dcol
            idx += row * nc + col
            centre = data[row, col]
        else:  # off the padded matrix: read the nearest border cell (always padding)
            idx = np.clip(drow + row, 0, nr - 1) * nc + np.clip(dcol + col, 0, nc - 1)
            centre = data[min(max(row, 0), nr - 1), min(max(col, 0), nc - 1)]
        out = data.ravel()[idx]
        out -= centre
        return out


def torso_yaw(xmat: np.ndarray) -> float:
    """Heading of a body: angle from world x to its x-axis projected on the plane.

    ``xmat`` is the body's row-major 3x3 rotation (``data.xmat[i]``); its first column is the
    body x-axis in world coordinates.
    """
    return math.atan2(float(xmat[3]), float(xmat[0]))
