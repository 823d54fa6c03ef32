"""Shared test fixtures: where the real Unimal-100 robots are, and skipping when absent."""

from __future__ import annotations

import os

# Headless rendering on CPU machines: Mesa EGL (Debian: libegl1 libegl-mesa0 libgl1). Must be
# set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
UNIMALS = SHARED / "unimals_100"
F1 = "floor-1409-1-6-01-07-43-16"  # 7 limbs, 10 dof (reference facts example robot)
F3 = "floor-5506-10-1-01-12-44-00"  # 10 limbs, 12 dof: 11 tokens, the maximum


def shared_robot(name: str, split: str = "train") -> Path:
    """Path of a real Unimal-100 robot, or skip the test when ../shared is absent."""
    path = UNIMALS / split / "xml" / f"{name}.xml"
    if not path.is_file():
        pytest.skip(f"real Unimal-100 robots not available ({path} is absent)")
    return path


def shared_suite(split: str) -> Path:
    root = UNIMALS / split
    if not (root / "xml").is_dir():
        pytest.skip(f"real Unimal-100 robots not available ({root} is absent)")
    return root


@pytest.fixture
def f1_path() -> Path:
    return shared_robot(F1)


@pytest.fixture
def f3_path() -> Path:
    return shared_robot(F3)
