"""The UNIMAL design space: its allowed values, and a checker for any loaded robot.

The constants are DERL's ``config.py`` defaults after its ``sample_from_range`` rule;
the generator and the mutation operators draw from them, and
:func:`check` tells whether a robot file - generated, real or hand-edited - lies inside the
space. Each check is explained in ``docs/robots_generator.md``.

Tolerances: real files write 2-decimal positions, so a 45-degree limb of nominal length 0.35
is stored as (0.25, 0, -0.25); directions and lengths are therefore compared with a tolerance
that covers that rounding (3 degrees, 0.015 m), while discrete values (gears, ranges,
densities) must match exactly up to float noise.
"""

from __future__ import annotations

import mujoco
import numpy as np

from modumorph.robots.morphology import Morphology

TORSO_RADIUS = 0.1
TORSO_CONDIM = 3
LIMB_RADIUS = 0.05
LIMB_HEIGHTS = (0.2, 0.3, 0.4)  # "h": the capsule segment is r + h long
DENSITIES = (500, 600, 700, 800, 900, 1000)  # torso, and one shared limb density
TORSO_MODES = ("horizontal_y", "vertical")
JOINT_AXES = ("x", "y", "xy")
JOINT_ANGLE_PAIRS = (
    (-30, 0),
    (0, 30),
    (-30, 30),
    (-45, 45),
    (-45, 0),
    (0, 45),
    (-60, 0),
    (0, 60),
    (-60, 60),
    (-90, 0),
    (0, 90),
    (-60, 30),
    (-30, 60),
)  # degrees
GEARS = (150, 200, 250, 300)
THETAS = (0, 45, 90, 135, 180, 225, 270, 315)  # azimuth from +x, degrees
PHIS = (90, 135, 180)  # polar angle from +z: horizontal, 45 deg down, straight down
MAX_LIMBS = 10
INIT_LIMB_COUNTS = (2, 3, 4, 5, 6, 7, 8)
FLOOR_OFFSET = 0.2  # spawn clearance of the lowest btm_pos site
GROW_ATTEMPTS = 50
MUTATION_OPS = ("grow_limb", "joint_angle", "limb_params", "dof", "density", "gear", "delete_limb")
# Class defaults of ``normal_joint`` (template): damping, stiffness, armature.
JOINT_DYNAMICS = (1.0, 1.0, 1.0)

_ANGLE_TOL = 3.0  # degrees
_LEN_TOL = 0.015  # m
STALE_HEIGHT_TOL = 0.1  # m: extra spawn height tolerated unless strict (see _check_height)
PENETRATION = 1e-9  # m: shallower contacts are "touching" (see genome.contacts)
_SYM_TOL = 0.011  # m: DERL's own rounding may differ by one unit of 0.01 between mirror images


def check(morph: Morphology, *, strict: bool = False) -> list[str]:
    """Human-readable ways in which ``morph`` leaves the UNIMAL design space ([] = inside).

    With ``strict`` the known quirks of DERL's own output are reported too (they are in real
    Unimal-100 files but a faithful generator would not produce them): ``btm_pos`` sites left
    at the far cap centre by DERL's ``limb_params`` bug, torso heights left stale by
    ``delete_limb``, and permanent contacts removed by ``<exclude>`` rather than avoided.
    """
    model = _compile(morph)
    if isinstance(model, str):
        return [model]
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    out: list[str] = []
    out += _check_counts(morph)
    out += _check_torso(model)
    out += _check_limbs(model, data, strict)
    out += _check_joints(morph, model)
    out += _check_density(model)
    out += _check_symmetry(model, data)
    out += _check_height(model, data, strict)
    out += _check_contacts(model, data, strict)
    return out


def _compile(morph: Morphology) -> mujoco.MjModel | str:
    """The robot as in training: filterparent enabled, its own excludes honoured."""
    try:
        spec = mujoco.MjSpec.from_string(morph.xml)
        spec.compiler.discardvisual = True  # skips texture generation; physics unchanged
        spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
        return spec.compile()
    except Exception as exc:  # the loader compiled it already; only odd inputs get here
        return f"robot does not compile ({str(exc).strip().splitlines()[0]})"


def _torso(model: mujoco.MjModel) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso/0")  # the loader ensured it


def _limb_bodies(model: mujoco.MjModel) -> list[int]:
    return [b for b in range(model.nbody) if model.body(b).name.startswith("limb/")]


def _check_counts(morph: Morphology) -> list[str]:
    out = []
    if morph.num_limbs > MAX_LIMBS:
        out.append(f"{morph.num_limbs} limbs: at most {MAX_LIMBS} allowed")
    if morph.num_limbs == 0:
        out.append("no limbs: a UNIMAL robot has at least one")
    return out


def _check_torso(model: mujoco.MjModel) -> list[str]:
    torso = _torso(model)
    geom = model.body_geomadr[torso]
    out = []
    if model.body_geomnum[torso] != 1 or model.geom_type[geom] != mujoco.mjtGeom.mjGEOM_SPHERE:
        out.append("torso/0: the torso must be a single sphere")
    elif not np.isclose(model.geom_size[geom, 0], TORSO_RADIUS):
        out.append(f"torso/0: radius {model.geom_size[geom, 0]:g}, expected {TORSO_RADIUS}")
    if np.any(np.abs(model.body_pos[torso, :2]) > 1e-9):
        out.append("torso/0: spawn position must be on the z axis (x = y = 0)")
    return out


def _direction_angles(u: np.ndarray) -> tuple[float, float]:
    """(theta, phi) in degrees of unit vector ``u`` (theta in [0, 360))."""
    phi = float(np.degrees(np.arctan2(np.hypot(u[0], u[1]), u[2])))
    theta = float(np.degrees(np.arctan2(u[1], u[0]))) % 360.0
    return theta, phi


def _nearest(value: float, allowed, tol: float) -> bool:
    return min(abs(value - a) for a in allowed) <= tol


def _check_limbs(model: mujoco.MjModel, data: mujoco.MjData, strict: bool) -> list[str]:
    out = []
    for b in _limb_bodies(model):
        name = model.body(b).name
        if model.body_geomnum[b] != 1:
            out.append(f"{name}: a limb carries exactly one geom, found {model.body_geomnum[b]}")
            continue
        g = model.body_geomadr[b]
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
            out.append(f"{name}: limb geom must be a capsule")
            continue
        r, half = model.geom_size[g, :2]
        if not np.isclose(r, LIMB_RADIUS):
            out.append(f"{name}: radius {r:g}, expected {LIMB_RADIUS}")
        h = 2 * half - LIMB_RADIUS
        if not _nearest(h, LIMB_HEIGHTS, _LEN_TOL):
            out.append(f"{name}: length h = {h:.3f}, expected one of {LIMB_HEIGHTS}")
        # Capsule frame: +z points from the far end back to the body origin.
        u = -data.geom_xmat[g].reshape(3, 3)[:, 2]
        theta, phi = _direction_angles(u)
        if not _nearest(phi, PHIS, _ANGLE_TOL):
            up = " (pointing up)" if phi < 90 - _ANGLE_TOL else ""
            out.append(f"{name}: polar angle {phi:.1f} deg{up}, expected one of {PHIS}")
        elif phi < 180 - _ANGLE_TOL and not _nearest(theta, (*THETAS, 360), _ANGLE_TOL):
            out.append(f"{name}: azimuth {theta:.1f} deg is not on the 45-degree grid")
        near = model.geom_pos[g] - half * u  # capsule near cap centre, in the body frame
        if np.linalg.norm(near) > _LEN_TOL:
            out.append(f"{name}: capsule does not start at the body origin")
        out += _check_attachment(model, b, u)
        out += _check_limb_sites(model, b, u, h, strict)
    return out


def _site_pos(model: mujoco.MjModel, name: str) -> np.ndarray | None:
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    return None if sid < 0 else model.site_pos[sid]


def _check_attachment(model: mujoco.MjModel, b: int, u: np.ndarray) -> list[str]:
    """The limb grows from the torso centre or a parent limb's mid/btm site."""
    parent = model.body_parentid[b]
    pname = model.body(parent).name
    if pname == "torso/0":
        p_r, sites = TORSO_RADIUS, ["torso/0"]
    elif pname.startswith("limb/"):
        k = pname.split("/", 1)[1]
        p_r, sites = LIMB_RADIUS, [f"limb/mid/{k}", f"limb/btm/{k}"]
    else:
        return [f"{model.body(b).name}: parent '{pname}' is not the torso or a limb"]
    anchor = model.body_pos[b] - p_r * u
    for site in sites:
        pos = np.zeros(3) if site == "torso/0" else _site_pos(model, site)
        if pos is not None and np.abs(anchor - pos).max() <= _LEN_TOL:
            return []
    return [f"{model.body(b).name}: not attached at a growth site of {pname} ({', '.join(sites)})"]


def _check_limb_sites(model, b: int, u: np.ndarray, h: float, strict: bool) -> list[str]:
    """mid at r + h/2, btm at r + h (far cap centre), btm_pos at the tip 2r + h."""
    name = model.body(b).name
    k = name.split("/", 1)[1]
    r = LIMB_RADIUS
    out = []
    for site, dist in ((f"limb/mid/{k}", r + h / 2), (f"limb/btm/{k}", r + h)):
        pos = _site_pos(model, site)
        if pos is None:
            out.append(f"{name}: site {site} missing")
        elif np.abs(pos - dist * u).max() > _LEN_TOL:
            out.append(f"{name}: site {site} is not on the limb axis at {dist:.2f}")
    tip = _site_pos(model, f"limb/btm_pos/{k}")
    if tip is None:
        out.append(f"{name}: site limb/btm_pos/{k} missing")
    elif np.abs(tip - (2 * r + h) * u).max() > _LEN_TOL:
        if np.abs(tip - (r + h) * u).max() > _LEN_TOL:
            out.append(f"{name}: site limb/btm_pos/{k} is not at the limb tip")
        elif strict:
            out.append(
                f"{name}: quirk: limb/btm_pos/{k} sits at the far cap centre, not the tip "
                "(DERL limb_params bug)"
            )
    return out


def _check_joints(morph: Morphology, model: mujoco.MjModel) -> list[str]:
    out = []
    pairs = np.radians(np.asarray(JOINT_ANGLE_PAIRS, dtype=np.float64))
    for limb in morph.limbs[1:]:
        joints = [j for j in limb.joints if j is not None]
        if not joints:
            out.append(f"{limb.name}: no actuated joint (each limb has an x, a y or both)")
        for joint in joints:
            rng = np.asarray(joint.range)
            if not np.any(np.all(np.abs(pairs - rng) < 1e-6, axis=1)):
                lo, hi = np.degrees(rng)
                out.append(f"{joint.name}: range ({lo:g}, {hi:g}) deg is not one of the 13 pairs")
            if not any(abs(joint.gear - g) < 1e-9 for g in GEARS):
                out.append(f"{joint.name}: gear {joint.gear:g}, expected one of {GEARS}")
    for j in range(model.njnt):
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            continue
        dof = model.jnt_dofadr[j]
        actual = (model.dof_damping[dof], model.jnt_stiffness[j], model.dof_armature[dof])
        if not np.allclose(actual, JOINT_DYNAMICS):
            out.append(
                f"{model.joint(j).name}: damping/stiffness/armature "
                f"{'/'.join(f'{v:g}' for v in actual)}, expected 1/1/1 (normal_joint)"
            )
        out += _check_axis(model, j)
    return out


def _check_axis(model: mujoco.MjModel, j: int) -> list[str]:
    """x/y joint axes are the x/y columns of the capsule frame."""
    name = model.joint(j).name
    b = model.jnt_bodyid[j]
    g = model.body_geomadr[b]
    if model.body_geomnum[b] != 1 or not name.startswith(("limbx/", "limby/")):
        return []
    frame = np.zeros(9)
    mujoco.mju_quat2Mat(frame, model.geom_quat[g])
    col = frame.reshape(3, 3)[:, 0 if name[4] == "x" else 1]
    if np.abs(model.jnt_axis[j] - col).max() > 1e-3:
        return [f"{name}: axis is not the capsule frame's {name[4]} axis"]
    u = -frame.reshape(3, 3)[:, 2]
    if np.abs(model.jnt_pos[j] + LIMB_RADIUS * u).max() > _LEN_TOL:
        return [f"{name}: hinge anchor is not at the limb's parent end (-r along the limb)"]
    return []


def _density(model: mujoco.MjModel, b: int) -> float:
    g = model.body_geomadr[b]
    r, half = model.geom_size[g, :2]
    volume = 4.0 / 3.0 * np.pi * r**3
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
        volume += np.pi * r**2 * 2 * half
    return float(model.body_mass[b] / volume)


def _check_density(model: mujoco.MjModel) -> list[str]:
    out = []
    torso = _density(model, _torso(model))
    if not _nearest(torso, DENSITIES, 1e-6 * torso):
        out.append(f"torso/0: density {torso:.6g}, expected one of {DENSITIES}")
    limbs = {
        model.body(b).name: _density(model, b)
        for b in _limb_bodies(model)
        if model.body_geomnum[b] == 1
    }
    for name, rho in limbs.items():
        if not _nearest(rho, DENSITIES, 1e-6 * rho):
            out.append(f"{name}: density {rho:.6g}, expected one of {DENSITIES}")
    if limbs and max(limbs.values()) - min(limbs.values()) > 1e-6 * max(limbs.values()):
        out.append("limbs have different densities: one limb density is shared by all")
    return out


def _check_symmetry(model: mujoco.MjModel, data: mujoco.MjData) -> list[str]:
    """Mirror symmetry about the xz plane: the CoM rule DERL enforces plus a body-by-body match.

    DERL only checks ``subtree_com[torso].y == 0``; the body match catches asymmetric robots
    whose CoM happens to lie on the plane. Images may differ by one 0.01 rounding step.
    """
    out = []
    torso = _torso(model)
    com_y = data.subtree_com[torso, 1] - data.xpos[torso, 1]
    if abs(com_y) > 1e-9:
        out.append(f"asymmetric: centre of mass is {com_y:.3g} m off the xz plane")
    bodies = _limb_bodies(model)
    if not bodies:
        return out
    feats = np.asarray([_body_feature(model, data, b) for b in bodies])
    mirrored = feats * np.asarray([1, -1, 1, 1, -1, 1, 1])
    for i, b in enumerate(bodies):
        if np.abs(feats - mirrored[i]).max(axis=1).min() > _SYM_TOL:
            out.append(f"asymmetric: {model.body(b).name} has no mirror image about the xz plane")
    return out


def _body_feature(model: mujoco.MjModel, data: mujoco.MjData, b: int) -> np.ndarray:
    g = model.body_geomadr[b]
    far = data.geom_xpos[g] - data.geom_xmat[g].reshape(3, 3)[:, 2] * model.geom_size[g, 1]
    return np.concatenate([data.xpos[b], far, [model.body_mass[b]]])


def _check_height(model: mujoco.MjModel, data: mujoco.MjData, strict: bool) -> list[str]:
    """Spawn clearance: torso z = round(0.2 - lowest btm_pos site, 2) (DERL ``set_head_pos``).

    DERL's ``delete_limb`` does not re-place the torso, so 5 real files spawn up to 0.1 higher
    than the rule says; that is accepted unless ``strict``. Lower is always a violation.
    """
    ids = [s for s in range(model.nsite) if "/btm_pos/" in model.site(s).name]
    if not ids:
        return ["no btm_pos sites: cannot place the robot above the floor"]
    clearance = float(data.site_xpos[ids, 2].min())  # the floor is z = 0 in the robot file
    torso_z = float(model.body_pos[_torso(model), 2])
    expected = round(torso_z - clearance + FLOOR_OFFSET, 2)
    if abs(torso_z - expected) < 1e-6:
        return []
    stale = FLOOR_OFFSET < clearance <= FLOOR_OFFSET + STALE_HEIGHT_TOL + 1e-6
    if stale and not strict:
        return []
    note = " (quirk: stale height after DERL's delete_limb)" if stale else ""
    return [
        f"spawn clearance: lowest btm_pos site is {clearance:.3f} above the floor, expected "
        f"{FLOOR_OFFSET} (torso z {torso_z:g}, expected {expected:g}){note}"
    ]


def _check_contacts(model: mujoco.MjModel, data: mujoco.MjData, strict: bool) -> list[str]:
    """No self-overlap at qpos0 with filterparent enabled (the training setting).

    Capsules that merely touch (distance 0 up to float noise, common in UNIMALs) do not
    count; see ``genome.contacts``.
    """
    out = []
    for c in range(data.ncon):
        if data.contact.dist[c] < -PENETRATION:
            g1, g2 = data.contact.geom[c]
            out.append(
                f"self-contact at spawn: {model.geom(g1).name} overlaps "
                f"{model.geom(g2).name} by {-data.contact.dist[c]:.3f}"
            )
    if strict and model.nexclude:
        out.append(
            f"quirk: {model.nexclude} <exclude> pair(s) hide permanent self-contacts, "
            "which the reference env drops when it merges the robot into its template"
        )
    return out
