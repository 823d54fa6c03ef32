"""The height matrix and the 1410-value height-map observation (as the published code builds it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modumorph.envs.heightmap import (
    HeightGrid,
    HeightMapSampler,
    height_map_offsets,
    non_uniform_offsets,
    torso_yaw,
)

# The published code's values, verbatim.
X_OFFSETS = [-10, -6, -5, -3, -2, -1, 0, *range(1, 14), 15, 16, 17, 18, 20, 22, 24, 28, 32, 40]
POSITIVE = [*range(0, 14), 15, 16, 17, 18, 20, 22, 24, 28, 32, 40]
Y_OFFSETS = sorted({-v for v in POSITIVE} | set(POSITIVE))


def flat_grid(height=1.0, gap=-10.0):
    """A 40 x 110 m course of constant height starting at x=-3, y=-20, padded by 10 m."""
    return HeightGrid.padded(np.full((400, 1100), height), -3.0, -20.0, 10, 0, 4.0, 100, gap)


def test_offsets_are_exactly_the_reference_lists():
    x, y = height_map_offsets((1, 4, 4, 4), 10)
    assert x.tolist() == X_OFFSETS and len(x) == 30
    assert y.tolist() == Y_OFFSETS and len(y) == 47
    assert non_uniform_offsets(10).tolist() == [0, 1, 2, 3, 5, 6, 10]
    sampler = HeightMapSampler()
    assert sampler.size == 1410 and sampler.shape == (47, 30)


def test_flat_ground_reads_zero_everywhere_and_any_yaw():
    grid, sampler = flat_grid(), HeightMapSampler()
    for yaw in (0.0, 0.7, -2.0, math.pi):
        out = sampler.sample(grid, 12.34, -3.21, yaw)
        assert out.shape == (1410,) and out.dtype == np.float32
        assert np.all(out == 0.0)


def _index(fwd: int, right: int) -> int:
    """Flat index of the sample (forward offset, right offset) in cells: row-major, y-major."""
    return Y_OFFSETS.index(right) * 30 + X_OFFSETS.index(fwd)


def test_known_step_shows_up_at_its_cell():
    grid, sampler = flat_grid(), HeightMapSampler()
    x, y = 5.03, 1.07  # torso cell: col floor((5.03+13)*10) = 180, row floor((1.07+30)*10) = 310
    row, col = grid.cell(x, y)
    assert (row, col) == (310, 180)
    grid.data[row, col + 5] = 1.3  # 0.5 m ahead
    grid.data[row - 3, col] = 0.8  # 0.3 m towards -y: to the right when facing +x
    out = sampler.sample(grid, x, y, 0.0)
    expected = np.zeros(1410, np.float32)
    expected[_index(5, 0)] = np.float32(1.3) - 1
    expected[_index(0, 3)] = np.float32(0.8) - 1
    np.testing.assert_array_equal(out, expected)
    # Relative to the torso cell: raising the torso's own cell shifts every other value.
    grid.data[row, col] = 1.5
    out = sampler.sample(grid, x, y, 0.0)
    assert out[_index(0, 0)] == 0 and out[_index(1, 0)] == pytest.approx(-0.5)


def test_rotation_by_90_degrees_maps_the_front_to_the_side():
    grid, sampler = flat_grid(), HeightMapSampler()
    x, y = 5.03, 1.07
    row, col = grid.cell(x, y)
    grid.data[row, col + 5] = 2.0  # 0.5 m along world +x
    front, right, left = _index(5, 0), _index(0, 5), _index(0, -5)
    at0 = sampler.sample(grid, x, y, 0.0)
    assert at0[front] == 1.0 and np.count_nonzero(at0) == 1
    # Facing +y, world +x is on the torso's right; facing -y, on its left.
    at90 = sampler.sample(grid, x, y, math.pi / 2)
    assert at90[right] == 1.0 and np.count_nonzero(at90) == 1
    at_minus90 = sampler.sample(grid, x, y, -math.pi / 2)
    assert at_minus90[left] == 1.0 and np.count_nonzero(at_minus90) == 1


def test_rotation_and_rounding_match_the_reference_formula():
    """The reference rotates its mesh (col=x offsets, row=y offsets, rows towards -y) with
    col' = around(c x + s y), row' = around(-s x + c y); our rows run towards +y."""
    sampler = HeightMapSampler()
    col, row = np.meshgrid(np.array(X_OFFSETS), np.array(Y_OFFSETS))
    for yaw in np.random.default_rng(0).uniform(-math.pi, math.pi, 50):
        c, s = math.cos(yaw), math.sin(yaw)
        ref_col = np.around(c * col + s * row).astype(int).ravel()
        ref_row = np.around(-s * col + c * row).astype(int).ravel()
        drow, dcol = sampler.cell_offsets(yaw)
        np.testing.assert_array_equal(dcol, ref_col)
        np.testing.assert_array_equal(drow, -ref_row)


def test_off_map_reads_gap_depth_and_far_away_never_raises():
    grid, sampler = flat_grid(), HeightMapSampler()
    # Torso 2 m before the course end: the far front samples are beyond it, in the padding.
    out = sampler.sample(grid, 105.0, 0.0, 0.0)
    assert out[_index(40, 0)] == -11.0 and out[_index(10, 0)] == 0.0
    # Far outside the padded matrix: nearest border cells (all padding), no IndexError.
    out = sampler.sample(grid, 1e4, -1e4, 1.0)
    assert np.all(out == 0.0)
    assert grid.value(1e4, 0.0) == -10.0 and grid.value(0.0, 0.0) == 1.0


def test_walls_read_their_marker_height():
    grid = HeightGrid.padded(np.ones((400, 1000)), -3.0, -20.0, 10, 10, 4.0, 100, -10.0)
    assert grid.data.shape == (620, 1220)
    assert grid.value(-3.5, 0.0) == 4.0 and grid.value(97.5, 0.0) == 4.0
    assert grid.value(10.0, 20.5) == 4.0 and grid.value(10.0, -20.5) == 4.0
    assert grid.value(10.0, 19.95) == 1.0 and grid.value(10.0, 21.5) == -10.0
    out = HeightMapSampler().sample(grid, 10.0, 19.5, 0.0)
    assert out[_index(0, -10)] == 3.0  # 1 m to the left (+y) is the wall: 4 - 1


def test_torso_yaw_from_body_rotation():
    for yaw in (0.0, 0.4, -1.2, 3.0):
        c, s = math.cos(yaw), math.sin(yaw)
        xmat = np.array([c, -s, 0, s, c, 0, 0, 0, 1.0])
        assert torso_yaw(xmat) == pytest.approx(yaw)
    # Pitch does not change the heading.
    a = 0.3
    pitched = np.array([math.cos(a), 0, math.sin(a), 0, 1, 0, -math.sin(a), 0, math.cos(a)])
    assert torso_yaw(pitched) == pytest.approx(0.0)
