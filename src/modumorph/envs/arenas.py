"""MjSpec building blocks for the arenas, and the in-place model edits that re-randomise them.

Why this exists: the reference rebuilt and recompiled the whole XML at every reset. Here an
arena is added to the robot's spec once, compiled once, and changed per episode by writing
into the compiled model (``hfield_data`` for the VT course, body/geom fields for the obstacle
boxes). The functions that write into a model also update every derived field MuJoCo caches
for collision (``geom_rbound``, ``geom_aabb`` and the body's bounding-volume node), so the
edits are physically real, not only visual.

Conventions (the reference's layout): the ground top is at z = 1 (floor boxes of half-height 1
centred at z = 0; the VT hfield's flat cells hold 1), and the robot's torso is raised by 1.
Geoms get explicit types and materials because the robot files' default geom class is a
capsule with the robot's material.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from modumorph.errors import RobotFileError

TORSO = "torso/0"
WALL_HALF_THICKNESS = 0.5  # reference WALL_LENGTH
WALL_HALF_HEIGHT = 2.0  # reference wall_height; walls span z in [-1, 3]
OBSTACLE_HALF_HEIGHT = 2.0  # boxes are 4 m tall
OBSTACLE_LIFT = 0.1  # reference place_object: z = half height + ground + 0.1
PARKED_Z = -100.0  # where an unplaced obstacle box waits, without collisions
HFIELD_BASE = 0.1  # thickness below the hfield's zero level, as the reference's segments


def _material(spec: mujoco.MjSpec, name: str) -> str:
    """``name`` if the spec defines that material (the UNIMAL template does), else ''."""
    return name if any(m.name == name for m in spec.materials) else ""


def torso_body(spec: mujoco.MjSpec):
    body = spec.body(TORSO)
    if body is None:
        raise RobotFileError(
            spec.modelname or "<spec>", f"no body named '{TORSO}'; not a UNIMAL robot"
        )
    return body


def add_box(spec, name, pos, size, material="grid", quat=None, rgba=None):
    geom = spec.worldbody.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=list(map(float, pos)),
        size=list(map(float, size)),
        material=_material(spec, material),
    )
    if quat is not None:
        geom.quat = list(map(float, quat))
    if rgba is not None and not geom.material:
        geom.rgba = list(rgba)
    return geom


def pitch_quat(angle_deg: float) -> np.ndarray:
    """Quaternion of euler (0, angle, 0): a rotation about the world y axis."""
    half = math.radians(angle_deg) / 2
    return np.array([math.cos(half), 0.0, math.sin(half), 0.0])


def add_boundary_walls(spec, length: float, width: float, start_flat: float, ground: float):
    """Reference ``create_boundary_walls``: four 1 m thick, 4 m tall boxes around the course
    ``x in [-start_flat, 2 length - start_flat]``, ``|y| <= width``; centre z = 2 - ground."""
    centre = length - start_flat
    z = WALL_HALF_HEIGHT - ground
    t = WALL_HALF_THICKNESS
    end_size = (t, width + 2 * t, WALL_HALF_HEIGHT)
    side_size = (length, t, WALL_HALF_HEIGHT)
    rgba = (0.3, 0.3, 0.3, 1)
    add_box(spec, "boundary/front", (centre + length + t, 0, z), end_size, "boundary", rgba=rgba)
    add_box(spec, "boundary/back", (-(start_flat + t), 0, z), end_size, "boundary", rgba=rgba)
    add_box(spec, "boundary/right", (centre, width + t, z), side_size, "boundary", rgba=rgba)
    add_box(spec, "boundary/left", (centre, -(width + t), z), side_size, "boundary", rgba=rgba)


def add_course_hfield(spec, name, nrow, ncol, x_start, y_start, divs, elevation):
    """One hfield whose vertex (r, c) sits at the centre of height-grid cell (r, c) of a course
    starting at (x_start, y_start). Its content is written after compile (``write_hfield``):
    MuJoCo normalises compile-time data to [0, 1], so a placeholder is given here."""
    placeholder = [0.0] * (nrow * ncol)  # one shared float, not a list made by tolist()
    placeholder[0] = 1.0
    half_x = (ncol - 1) / (2 * divs)
    half_y = (nrow - 1) / (2 * divs)
    spec.add_hfield(
        name=name,
        nrow=nrow,
        ncol=ncol,
        size=[half_x, half_y, float(elevation), HFIELD_BASE],
        userdata=placeholder,
    )
    cx = x_start + ncol / (2 * divs)
    cy = y_start + nrow / (2 * divs)
    geom = spec.worldbody.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_HFIELD,
        hfieldname=name,
        pos=[cx, cy, 0.0],
        material=_material(spec, "hfield"),
    )
    if not geom.material:
        geom.rgba = [0.35, 0.35, 0.4, 1]
    return geom


def write_hfield(model: mujoco.MjModel, hfield_id: int, heights: np.ndarray) -> None:
    """Write absolute heights (rows towards +y) into a compiled hfield whose geom is at z = 0."""
    adr = model.hfield_adr[hfield_id]
    nrow, ncol = model.hfield_nrow[hfield_id], model.hfield_ncol[hfield_id]
    elevation = model.hfield_size[hfield_id, 2]
    view = model.hfield_data[adr : adr + nrow * ncol].reshape(nrow, ncol)
    np.divide(heights, elevation, out=view)  # heights are within [0, elevation] by construction


def add_obstacle_bodies(spec, count: int) -> list[str]:
    """``count`` static bodies (no joint, so welded to the world) with one box each.

    One body per box, not world geoms: the world body's geoms share a bounding-volume tree
    computed at compile, which would go stale when a box moves; a single-geom body's bounding
    volume is one node that ``set_obstacles`` keeps up to date.
    """
    names = []
    material = _material(spec, "self")
    for i in range(count):
        name = f"obstacle/{i}"
        body = spec.worldbody.add_body(name=name, pos=[0.0, 0.0, PARKED_Z])
        body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.5, 0.5, OBSTACLE_HALF_HEIGHT],
            material=material,
        )
        names.append(name)
    return names


def set_obstacles(model, body_ids, geom_ids, pos, half_size, active) -> None:
    """Move/resize the obstacle boxes in a compiled model; inactive ones are parked below the
    world with collisions off."""
    active = np.asarray(active, dtype=bool)
    pos = np.where(active[:, None], pos, (0.0, 0.0, PARKED_Z))
    model.body_pos[body_ids] = pos
    model.geom_size[geom_ids] = half_size
    model.geom_contype[geom_ids] = active
    model.geom_conaffinity[geom_ids] = active
    model.geom_rbound[geom_ids] = np.linalg.norm(half_size, axis=1)
    aabb = np.concatenate([np.zeros_like(half_size), half_size], axis=1)
    model.geom_aabb[geom_ids] = aabb
    nodes = model.body_bvhadr[body_ids]
    model.bvh_aabb[nodes[nodes >= 0]] = aabb[nodes >= 0]


def place_torso(spec, dx=0.0, dz=0.0, x=None, pitch_deg=None) -> None:
    """Shift the torso start pose; ``x`` sets it absolutely; ``pitch_deg`` pre-rotates it."""
    body = torso_body(spec)
    pos = np.array(body.pos, dtype=float)
    if x is not None:
        pos[0] = x
    pos[0] += dx
    pos[2] += dz
    body.pos = pos.tolist()
    if pitch_deg:
        if body.alt.type != mujoco.mjtOrientation.mjORIENTATION_QUAT:
            quat = spec.resolve_orientation(spec.compiler.degree, spec.compiler.eulerseq, body.alt)
            body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
        else:
            quat = body.quat
        out = np.zeros(4)
        mujoco.mju_mulQuat(out, pitch_quat(pitch_deg), np.asarray(quat, dtype=float))
        body.quat = out.tolist()
