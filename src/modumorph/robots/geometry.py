"""Limb geometry of UNIMAL robots: read a limb's (r, h, θ, φ) and rebuild it with a new length h.

DERL's ``limb_params`` mutation (design space 1.2, 2.5) keeps a limb's direction and rewrites
everything that depends on its length: the capsule, the mid/btm/btm_pos/touch sites and the
positions of the children that hang on those sites, then re-places the torso so that the lowest
``btm_pos`` point is 0.2 above the floor (2.4). This module does the same on an MJCF element tree,
so that a length variant is a robot DERL could have produced:

- the current geometry is read from the *compiled* model (``geom_pos``/``geom_quat``/``geom_size``),
  which works whether the file writes capsules as ``fromto`` (UNIMAL) or as pos/quat/size;
- every written coordinate is rounded to 2 decimals with -0.0 written as 0.0, as DERL's
  ``sph2cart`` does, so the files keep the design-space number format;
- ``btm_pos`` is written at the true tip 2r + h. DERL's mutation put it at r + h (a name-test bug
  that real files carry); the tip is what the spawn clearance is meant to measure.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from modumorph.errors import ModumorphError

# Spawn clearance of the design space (BODY.FLOOR_OFFSET): lowest btm_pos point 0.2 above z = 0.
FLOOR_OFFSET = 0.2
# Directions in the design space lie on a 45° grid; 2-decimal rounding moves them by < 2°.
_GRID_DEG = 45.0
_SNAP_TOL_DEG = 3.0
# Limbs touching at qpos0 are normal in the design space (a pair on one site, two children 0.1
# apart on a short limb); 2-decimal rounding turns some into overlaps of up to ~0.007 m. Only a
# deeper overlap counts as a limb intersecting another.
CONTACT_DEPTH_TOL = 0.01
# A child's body origin must lie within this distance of "parent site + p_r·u".
_ATTACH_TOL = 0.02
_LIMB_NAME = re.compile(r"^limb/(.+)$")


@dataclass(frozen=True)
class LimbGeometry:
    """One capsule limb as DERL parametrises it (lengths in m, angles in degrees)."""

    name: str  # body (and geom) name, "limb/N"
    index: str  # the N of the name, shared by the limb's sites and joints
    body: int  # compiled body id
    parent: int  # compiled body id of the parent
    radius: float  # r, the capsule radius
    length: float  # r + h, the capsule segment length (body origin to far cap centre)
    theta: float
    phi: float
    attach_site: str  # the parent's site this limb hangs on (body pos = site + p_r·u)

    @property
    def h(self) -> float:
        """DERL's limb "height": the segment length minus r (0.2, 0.3 or 0.4 in the design space)."""
        return self.length - self.radius

    @property
    def direction(self) -> np.ndarray:
        return sph_exact(1.0, self.theta, self.phi)


def sph_exact(r: float, theta: float, phi: float) -> np.ndarray:
    """Spherical to Cartesian: θ azimuth from +x, φ polar from +z (degrees)."""
    t, p = math.radians(theta), math.radians(phi)
    return np.array([r * math.sin(p) * math.cos(t), r * math.sin(p) * math.sin(t), r * math.cos(p)])


def sph(r: float, theta: float, phi: float) -> np.ndarray:
    """``sph_exact`` rounded like DERL's ``sph2cart``: 2 decimals, no -0.0."""
    return round2(sph_exact(r, theta, phi))


def round2(v) -> np.ndarray:
    """Round to 2 decimals the way DERL does (``np.round``) and turn -0.0 into 0.0."""
    return np.round(np.asarray(v, dtype=np.float64), 2) + 0.0


def fmt_vec(v) -> str:
    """DERL's number format for positions: Python float strings, e.g. ``0.0 0.0 -0.35``."""
    return " ".join(str(float(x) + 0.0) for x in v)


def read_limbs(model: mujoco.MjModel) -> dict[str, LimbGeometry]:
    """The geometry of every ``limb/*`` body of a compiled UNIMAL robot, in body order.

    Raises ``ModumorphError`` when a limb is not a capsule starting at its body origin or does
    not hang on one of its parent's sites, because such a limb has no DERL length to change.
    """
    limbs: dict[str, LimbGeometry] = {}
    for b in range(1, model.nbody):
        name = model.body(b).name
        match = _LIMB_NAME.match(name)
        if match is None:
            continue
        radius, length, direction = _capsule(model, b, name)
        theta, phi = _angles(direction)
        parent = int(model.body_parentid[b])
        parent_radius = float(model.geom_size[model.body_geomadr[parent], 0])
        estimate = model.body_pos[b] - parent_radius * sph_exact(1.0, theta, phi)
        limbs[name] = LimbGeometry(
            name=name,
            index=match.group(1),
            body=b,
            parent=parent,
            radius=radius,
            length=length,
            theta=theta,
            phi=phi,
            attach_site=_nearest_site(model, parent, estimate, name),
        )
    return limbs


def set_limb_lengths(
    root: ET.Element, model: mujoco.MjModel, limbs: dict[str, LimbGeometry], h: dict[str, float]
) -> None:
    """Rewrite, in the element tree ``root``, each limb of ``h`` with its new length ``h[name]``.

    ``model``/``limbs`` describe the tree before the edit. Directions, radii and joint anchors
    (-r·u, independent of h) are kept; the torso height is not touched (see ``spawn_height``).
    """
    index = index_elements(root)
    new_sites: dict[str, np.ndarray] = {}
    for name, new_h in h.items():
        limb = limbs[name]
        r, t, p = limb.radius, limb.theta, limb.phi
        far = sph(r + new_h, t, p)
        _set_capsule(element(index, "geom", name), far)
        touch = index.get(("site", f"limb/touch/{limb.index}"))
        if touch is not None:
            _set_capsule(touch, far)
        for kind, dist in (("mid", r + new_h / 2), ("btm", r + new_h), ("btm_pos", 2 * r + new_h)):
            site_name = f"limb/{kind}/{limb.index}"
            site = index.get(("site", site_name))
            if site is not None:
                new_sites[site_name] = sph(dist, t, p)
                site.set("pos", fmt_vec(new_sites[site_name]))
    for child in limbs.values():
        parent_name = model.body(child.parent).name
        if parent_name in h and child.attach_site in new_sites:
            parent_r = limbs[parent_name].radius
            pos = round2(new_sites[child.attach_site] + sph(parent_r, child.theta, child.phi))
            element(index, "body", child.name).set("pos", fmt_vec(pos))


def spawn_height(model: mujoco.MjModel, torso: str = "torso/0") -> float:
    """DERL's ``set_head_pos``: the torso z that puts the lowest btm_pos site 0.2 above z = 0.

    Computed with forward kinematics at qpos0 (DERL takes one ``mj_step``, which moves the
    bodies by ~2e-4 m, below the 2-decimal rounding).
    """
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    sites = [s for s in range(model.nsite) if "btm_pos" in model.site(s).name]
    if not sites:
        raise ModumorphError("robot has no btm_pos sites; cannot place the torso")
    torso_z = data.xpos[model.body(torso).id, 2]
    lowest = float(np.min(data.site_xpos[sites, 2]) - torso_z)
    return float(round2(-lowest + FLOOR_OFFSET))


def set_torso_height(root: ET.Element, z: float, torso: str = "torso/0") -> None:
    """Write the torso's spawn height ``z`` into its body ``pos`` (x and y kept as written)."""
    body = element(index_elements(root), "body", torso)
    tokens = (body.get("pos") or "0 0 0").split()
    tokens[2] = str(float(z) + 0.0)
    body.set("pos", " ".join(tokens))


def self_contacts(model: mujoco.MjModel, min_depth: float = 0.0) -> set[tuple[str, str]]:
    """Geom pairs overlapping by more than ``min_depth`` at qpos0, with parent filtering on as at
    training time (design space 1.6). ``model`` is left as it was."""
    flags = model.opt.disableflags
    model.opt.disableflags = flags & ~int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    try:
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
    finally:
        model.opt.disableflags = flags
    pairs = set()
    for c in data.contact[: data.ncon]:
        if c.dist < -min_depth:
            a, b = model.geom(c.geom1).name, model.geom(c.geom2).name
            pairs.add((a, b) if a <= b else (b, a))
    return pairs


# --- helpers -----------------------------------------------------------------------------------


def _capsule(model: mujoco.MjModel, b: int, name: str) -> tuple[float, float, np.ndarray]:
    """(r, segment length, unit direction) of the capsule of body ``b`` in its body frame."""
    if (
        model.body_geomnum[b] < 1
        or model.geom_type[model.body_geomadr[b]] != mujoco.mjtGeom.mjGEOM_CAPSULE
    ):
        raise ModumorphError(f"limb '{name}' has no capsule geom; cannot change its length")
    g = model.body_geomadr[b]
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, model.geom_quat[g])
    axis = mat.reshape(3, 3)[:, 2]
    half = float(model.geom_size[g, 1])
    ends = (model.geom_pos[g] + half * axis, model.geom_pos[g] - half * axis)
    near, far = sorted(ends, key=np.linalg.norm)
    if np.linalg.norm(near) > 1e-3:
        raise ModumorphError(f"limb '{name}': the capsule does not start at the body origin")
    return float(model.geom_size[g, 0]), 2 * half, (far - near) / (2 * half)


def _angles(u: np.ndarray) -> tuple[float, float]:
    """(θ, φ) of a unit vector, snapped to the 45° design grid when it is within rounding of it."""
    phi = math.degrees(math.acos(max(-1.0, min(1.0, float(u[2])))))
    theta = math.degrees(math.atan2(float(u[1]), float(u[0]))) % 360.0
    snapped_t = (_GRID_DEG * round(theta / _GRID_DEG)) % 360.0
    snapped_p = _GRID_DEG * round(phi / _GRID_DEG)
    cos = float(np.dot(u, sph_exact(1.0, snapped_t, snapped_p)))
    if math.degrees(math.acos(max(-1.0, min(1.0, cos)))) < _SNAP_TOL_DEG:
        return snapped_t, snapped_p
    return theta, phi


def _nearest_site(model: mujoco.MjModel, parent: int, estimate: np.ndarray, child: str) -> str:
    best, best_d = None, math.inf
    for s in range(model.nsite):
        name = model.site(s).name
        if model.site_bodyid[s] != parent or name == "root" or "btm_pos" in name or "touch" in name:
            continue
        d = float(np.linalg.norm(model.site_pos[s] - estimate))
        if d < best_d:
            best, best_d = name, d
    if best is None or best_d > _ATTACH_TOL:
        raise ModumorphError(
            f"limb '{child}' does not hang on a site of '{model.body(parent).name}'; "
            "cannot keep it attached when the parent's length changes"
        )
    return best


def _set_capsule(element: ET.Element, far: np.ndarray) -> None:
    """Point a capsule geom/site from its body origin to ``far``, in the form the file uses."""
    fromto = element.get("fromto")
    if fromto is not None:
        start = fromto.split()[:3]
        element.set("fromto", " ".join(start) + " " + fmt_vec(far))
        return
    size = (element.get("size") or "").split()
    if len(size) < 1:
        raise ModumorphError(f"capsule '{element.get('name')}' has neither fromto nor size")
    half = float(np.linalg.norm(far)) / 2
    element.set("pos", " ".join(repr(float(x) + 0.0) for x in far / 2))
    element.set("size", f"{size[0]} {half!r}")


def index_elements(root: ET.Element) -> dict[tuple[str, str], ET.Element]:
    return {(e.tag, e.get("name")): e for e in root.iter() if e.get("name") is not None}


def element(index: dict, tag: str, name: str) -> ET.Element:
    try:
        return index[(tag, name)]
    except KeyError:
        raise ModumorphError(f"no <{tag} name='{name}'> in the robot file") from None
