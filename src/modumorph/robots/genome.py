"""A UNIMAL body plan (genome), its geometry, and its MuJoCo phenotype.

DERL keeps a robot as an lxml tree plus a pickled state dict and edits the tree in place.
Here the genome is a small immutable tree of :class:`LimbGene` (parent site, orientation,
length, joints) and everything in the MJCF is *derived* from it, so a mutation only has to
change the genome and every position, axis and motor stays consistent. The JSON form of the
genome is DERL's ``unimal_init`` state with explicit units, written into each
robot's metadata so that robots can be mutated after a round trip through files.

Geometry (docs/robots_generator.md, Geometry): bodies carry no rotation; a limb with direction u = sph(1, theta, phi)
grown from site S of a parent of radius p_r sits at ``S + sph(p_r)``, its capsule runs from
the body origin to ``sph(r + h)``, and its hinges are anchored at ``-sph(r)``. Every vector is
rounded to 2 decimals as DERL's ``sph2cart`` does; vectors with theta > 180 are computed as the
exact mirror image of 360 - theta so that mirrored limbs are bit-exact mirror images (see
docs/robots_generator.md, "deviations").
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import cached_property

import mujoco
import numpy as np

from modumorph.errors import ModumorphError
from modumorph.robots import design_space as D
from modumorph.robots.morphology import Morphology, morphology_from_xml
from modumorph.robots.template import set_filterparent, unimal_spec

TORSO = "torso/0"
STATE_FORMAT = "modumorph-unimal-genome/1"
Vec = tuple[float, float, float]


def _clean(v: float) -> float:
    v = round(float(v), 2)
    return 0.0 if v == 0 else v  # DERL writes 0.0, never -0.0


def sph(r: float, theta: int, phi: int) -> Vec:
    """DERL's ``sph2cart`` (degrees in, 2-decimal components out), mirror-exact in y."""
    if theta > 180:
        x, y, z = sph(r, 360 - theta, phi)
        return (x, _clean(-y), z)
    t, p = np.radians(np.float64(theta)), np.radians(np.float64(phi))
    return (
        _clean(r * np.sin(p) * np.cos(t)),
        _clean(r * np.sin(p) * np.sin(t)),
        _clean(r * np.cos(p)),
    )


def _add(a: Vec, b: Vec) -> Vec:
    return (_clean(a[0] + b[0]), _clean(a[1] + b[1]), _clean(a[2] + b[2]))


def capsule_frame(end: Vec) -> np.ndarray:
    """Rotation MuJoCo gives a capsule ``fromto = 0 -> end``: +z points from ``end`` back to 0.

    It is the minimal rotation taking +z onto -end (``mju_quatZ2Vec``); DERL writes its x and
    y columns as the joint axes, with 4 decimals.
    """
    v = -np.asarray(end, dtype=np.float64)
    v /= np.linalg.norm(v)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, v)
    s, c = np.linalg.norm(axis), float(v @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


@dataclass(frozen=True)
class LimbGene:
    """One capsule limb: where it grows, which way it points, and its hinges."""

    idx: int  # creation index: name limb/<idx>; never reused after a deletion
    site: str  # attachment site: "torso/0", "limb/mid/<k>" or "limb/btm/<k>"
    h: float  # capsule segment length is r + h
    theta: int  # azimuth, degrees
    phi: int  # polar angle from +z, degrees
    joint_axis: str  # "x", "y" or "xy"
    joint_range: tuple[tuple[int, int], ...]  # degrees, one per letter of joint_axis
    gear: tuple[int, ...]  # one per letter of joint_axis
    mirrored: bool  # member of a symmetric pair: its sites are mirror_growth_site
    btm_pos_at_btm: bool = False  # DERL's limb_params bug, kept only for real files

    @property
    def name(self) -> str:
        return f"limb/{self.idx}"

    @property
    def parent(self) -> str:
        """Body name of the parent (DERL ``parent_name``)."""
        return TORSO if self.site == TORSO else f"limb/{self.site.rsplit('/', 1)[1]}"

    @property
    def parent_radius(self) -> float:
        return D.TORSO_RADIUS if self.site == TORSO else D.LIMB_RADIUS

    @property
    def site_class(self) -> str:
        return "mirror_growth_site" if self.mirrored else "growth_site"

    # Local geometry in the limb's own (unrotated) body frame; cached because every
    # candidate robot of a grow attempt rebuilds all limbs.
    @cached_property
    def end(self) -> Vec:
        """Far cap centre: the capsule is ``fromto = 0 -> end`` (also site ``limb/btm``)."""
        return sph(D.LIMB_RADIUS + self.h, self.theta, self.phi)

    @cached_property
    def mid(self) -> Vec:
        """Site ``limb/mid``: r + h/2 along the limb (not the segment midpoint)."""
        return sph(D.LIMB_RADIUS + self.h / 2, self.theta, self.phi)

    @cached_property
    def tip(self) -> Vec:
        """Site ``limb/btm_pos``: the outer tip, 2r + h along the limb."""
        if self.btm_pos_at_btm:
            return self.end
        return sph(2 * D.LIMB_RADIUS + self.h, self.theta, self.phi)

    @cached_property
    def joint_pos(self) -> Vec:
        """Hinge anchor: -r along the limb, i.e. on the parent's surface or site."""
        x, y, z = sph(D.LIMB_RADIUS, self.theta, self.phi)
        return (_clean(-x), _clean(-y), _clean(-z))

    @cached_property
    def axes(self) -> dict[str, Vec]:
        """Joint axes by letter: the x/y columns of the capsule frame, 4 decimals."""
        frame = capsule_frame(self.end)
        return {a: tuple(round(float(v), 4) for v in frame[:, i]) for i, a in enumerate("xy")}


@dataclass(frozen=True)
class Genome:
    """A whole robot: torso parameters, limbs in growth order, and DERL's bookkeeping."""

    torso_mode: str
    torso_density: int
    limb_density: int
    limbs: tuple[LimbGene, ...] = ()
    limb_list: tuple[tuple[int, ...], ...] = ()  # groups: (k,) or a mirrored pair (k, k+1)
    mirror_sites: tuple[tuple[str, str], ...] = ()  # site <-> mirror site, both directions
    contact_pairs: frozenset[tuple[str, str]] = frozenset()  # whitelisted overlaps
    limb_idx: int = 0  # next free index
    torso_z: float | None = None  # None: placed by the spawn rule; set only for real files

    @cached_property
    def by_idx(self) -> dict[int, LimbGene]:
        return {limb.idx: limb for limb in self.limbs}

    @property
    def num_limbs(self) -> int:
        return len(self.limbs)

    @property
    def dof(self) -> int:
        return sum(len(limb.joint_axis) for limb in self.limbs)

    @property
    def symmetric_limbs(self) -> list[list[int]]:
        return [list(g) for g in self.limb_list if len(g) == 2]

    @cached_property
    def mirror_of(self) -> dict[str, str]:
        return dict(self.mirror_sites)

    def children(self, parent: str) -> list[LimbGene]:
        """Child limbs of body ``parent`` in growth (= document) order."""
        return [limb for limb in self.limbs if limb.parent == parent]

    def site_pos(self, site: str) -> Vec:
        """Position of a growth site in its body's frame."""
        if site == TORSO:
            return (0.0, 0.0, 0.0)
        kind, k = site.split("/")[1:]
        limb = self.by_idx[int(k)]
        return limb.mid if kind == "mid" else limb.end

    def body_pos(self, limb: LimbGene) -> Vec:
        return _add(self.site_pos(limb.site), sph(limb.parent_radius, limb.theta, limb.phi))

    def document_order(self) -> list[LimbGene]:
        """Limbs in depth-first pre-order, i.e. MuJoCo body order after the torso."""
        out: list[LimbGene] = []

        def visit(parent: str) -> None:
            for child in self.children(parent):
                out.append(child)
                visit(child.name)

        visit(TORSO)
        return out

    def growth_sites(self) -> list[tuple[str, str]]:
        """(site, class) of every site limbs can grow from, as DERL lists them.

        DERL collects all ``growth_site`` sites in document order, then all
        ``mirror_growth_site`` ones; sites are never used up.
        """
        sites = [(TORSO, "growth_site")]
        for limb in self.document_order():
            for kind in ("mid", "btm"):
                sites.append((f"limb/{kind}/{limb.idx}", limb.site_class))
        return [s for s in sites if s[1] == "growth_site"] + [
            s for s in sites if s[1] == "mirror_growth_site"
        ]

    # ---------------------------------------------------------------- JSON state
    def to_state(self) -> dict:
        """DERL's ``unimal_init`` state as JSON (angles in degrees, keys as strings)."""
        return {
            "format": STATE_FORMAT,
            "num_torso": 1,
            "torso_list": [0],
            "growth_torso": [0],
            "body_params": {
                "torso_mode": self.torso_mode,
                "torso_density": self.torso_density,
                "limb_density": self.limb_density,
                "num_torso": 0,
            },
            "limb_idx": self.limb_idx,
            "limb_list": [list(g) for g in self.limb_list],
            "limb_metadata": {
                str(limb.idx): {
                    "joint_axis": limb.joint_axis,
                    "orient": {"h": limb.h, "theta_deg": limb.theta, "phi_deg": limb.phi},
                    "parent_name": limb.parent,
                    "site": limb.site,
                    "joint_range": {
                        a: list(r) for a, r in zip(limb.joint_axis, limb.joint_range, strict=True)
                    },
                    "gear": dict(zip(limb.joint_axis, limb.gear, strict=True)),
                    "btm_pos_at_btm": limb.btm_pos_at_btm,
                }
                for limb in self.limbs
            },
            "mirror_sites": dict(self.mirror_sites),
            "contact_pairs": sorted(list(p) for p in self.contact_pairs),
            "torso_z_override": self.torso_z,
        }

    @classmethod
    def from_state(cls, state: dict) -> Genome:
        """Inverse of :meth:`to_state`; raises ``ModumorphError`` on a malformed state."""
        if state.get("format") != STATE_FORMAT:
            raise ModumorphError(
                f"metadata has no genome state of format '{STATE_FORMAT}' "
                f"(found {state.get('format')!r})"
            )
        try:
            limbs = []
            for key, meta in state["limb_metadata"].items():
                axes = meta["joint_axis"]
                limbs.append(
                    LimbGene(
                        idx=int(key),
                        site=meta["site"],
                        h=float(meta["orient"]["h"]),
                        theta=int(meta["orient"]["theta_deg"]),
                        phi=int(meta["orient"]["phi_deg"]),
                        joint_axis=axes,
                        joint_range=tuple(
                            tuple(int(v) for v in meta["joint_range"][a]) for a in axes
                        ),
                        gear=tuple(int(meta["gear"][a]) for a in axes),
                        mirrored=False,
                        btm_pos_at_btm=bool(meta.get("btm_pos_at_btm", False)),
                    )
                )
            groups = tuple(tuple(int(i) for i in g) for g in state["limb_list"])
            paired = {i for g in groups if len(g) == 2 for i in g}
            limbs = [replace(limb, mirrored=limb.idx in paired) for limb in limbs]
            params = state["body_params"]
            override = state.get("torso_z_override")
            return cls(
                torso_mode=params["torso_mode"],
                torso_density=int(params["torso_density"]),
                limb_density=int(params["limb_density"]),
                limbs=tuple(sorted(limbs, key=lambda limb: limb.idx)),
                limb_list=groups,
                mirror_sites=tuple(state["mirror_sites"].items()),
                contact_pairs=frozenset(tuple(p) for p in state["contact_pairs"]),
                limb_idx=int(state["limb_idx"]),
                torso_z=None if override is None else float(override),
            )
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            raise ModumorphError(f"malformed genome state in metadata ({exc!r})") from None


# -------------------------------------------------------------------- phenotype
def build_spec(
    genome: Genome,
    *,
    visual: bool = True,
    collision_only: bool = False,
    torso_z: float = 0.0,
    excludes: tuple[tuple[str, str], ...] = (),
) -> mujoco.MjSpec:
    """The robot as an ``MjSpec``, element order as in DERL's files.

    ``collision_only`` keeps just bodies, joints and geoms (masses, CoM and contacts are
    unchanged) for the many validity checks of ``grow_limb``; it implies ``visual=False``.
    """
    spec = unimal_spec(visual=visual and not collision_only)
    cls = {
        name: spec.find_default(name)
        for name in (
            "free",
            "imu_vel",
            "growth_site",
            "mirror_growth_site",
            "btm_pos_site",
            "touch_site",
            "torso_growth_site",
            "normal_joint",
        )
    }
    torso = spec.worldbody.add_body(name=TORSO, pos=[0, 0, torso_z])
    torso.add_joint(cls["free"], name="root", type=mujoco.mjtJoint.mjJNT_FREE)
    if not collision_only:
        torso.add_site(cls["imu_vel"], name="root")
    torso.add_geom(
        name=TORSO,
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[D.TORSO_RADIUS, 0, 0],
        condim=D.TORSO_CONDIM,
        density=genome.torso_density,
    )
    if not collision_only:
        _add_torso_extras(spec, torso, genome, cls)

    bodies = {TORSO: torso}
    order = genome.document_order()
    for limb in order:
        _add_limb(bodies, genome, limb, cls, collision_only)
    if not collision_only:
        for limb in order:
            for letter, gear in zip(limb.joint_axis, limb.gear, strict=True):
                joint = f"limb{letter}/{limb.idx}"
                act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
                act.gear[0] = gear
        _add_sensors(spec, order)
    for a, b in excludes:
        spec.add_exclude(name=f"{a}:{b}", bodyname1=a, bodyname2=b)
    return spec


def _add_torso_extras(spec: mujoco.MjSpec, torso, genome: Genome, cls: dict) -> None:
    """Camera and sites of the torso, after its geom."""
    cam = torso.add_camera(name="side", pos=[0, -7, 2], mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = [1, 0, 0, 0, 1, 2]
    torso.add_site(cls["growth_site"], name=TORSO, pos=[0, 0, 0])
    torso.add_site(cls["btm_pos_site"], name="torso/btm_pos/0", pos=[0, 0, -D.TORSO_RADIUS])
    torso.add_site(cls["touch_site"], name="torso/touch/0").size[0] = D.TORSO_RADIUS + 0.01
    r = D.TORSO_RADIUS
    pos = [-r, 0, 0] if genome.torso_mode == "horizontal_y" else [0, 0, -r]
    torso.add_site(cls["torso_growth_site"], name=f"torso/{genome.torso_mode}/0", pos=pos)


def _add_limb(bodies: dict, genome: Genome, limb: LimbGene, cls: dict, collision_only: bool):
    r = D.LIMB_RADIUS
    body = bodies[limb.parent].add_body(name=limb.name, pos=list(genome.body_pos(limb)))
    for letter, range_ in zip(limb.joint_axis, limb.joint_range, strict=True):
        body.add_joint(
            cls["normal_joint"],
            name=f"limb{letter}/{limb.idx}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            range=list(range_),
            pos=list(limb.joint_pos),
            axis=list(limb.axes[letter]),
        )
    fromto = [0.0, 0.0, 0.0, *limb.end]
    geom = body.add_geom(
        name=limb.name,
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=[r, 0, 0],
        density=genome.limb_density,
    )
    geom.fromto = fromto
    bodies[limb.name] = body
    if collision_only:
        return
    site_cls = cls[limb.site_class]
    body.add_site(site_cls, name=f"limb/mid/{limb.idx}", pos=list(limb.mid))
    body.add_site(site_cls, name=f"limb/btm/{limb.idx}", pos=list(limb.end))
    body.add_site(cls["btm_pos_site"], name=f"limb/btm_pos/{limb.idx}", pos=list(limb.tip))
    touch = body.add_site(
        cls["touch_site"], name=f"limb/touch/{limb.idx}", type=mujoco.mjtGeom.mjGEOM_CAPSULE
    )
    touch.size[0] = r + 0.01  # the other entries keep MuJoCo's defaults, as in the XML
    touch.fromto = fromto


def _add_sensors(spec: mujoco.MjSpec, order: list[LimbGene]) -> None:
    """IMU, subtree angular momentum, then one touch sensor per body.

    The order fixes the ``sensordata`` layout the observation code slices.
    """
    sens, site, body = mujoco.mjtSensor, mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_BODY
    for type_, name in (
        (sens.mjSENS_ACCELEROMETER, "torso_accel"),
        (sens.mjSENS_GYRO, "torso_gyro"),
        (sens.mjSENS_VELOCIMETER, "torso_vel"),
    ):
        spec.add_sensor(name=name, type=type_, objtype=site, objname="root")
    spec.add_sensor(name="unimal_am", type=sens.mjSENS_SUBTREEANGMOM, objtype=body, objname=TORSO)
    spec.add_sensor(name=TORSO, type=sens.mjSENS_TOUCH, objtype=site, objname="torso/touch/0")
    for limb in order:
        spec.add_sensor(
            name=limb.name, type=sens.mjSENS_TOUCH, objtype=site, objname=f"limb/touch/{limb.idx}"
        )


def simulate(
    genome: Genome,
    *,
    filterparent: bool,
    torso_z: float = 0.0,
    excludes: tuple[tuple[str, str], ...] = (),
) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Compile the physics-only phenotype and run ``mj_forward`` at qpos0.

    The contacts and ``subtree_com`` this yields are those DERL reads after its single
    ``sim.step()``: ``mj_step`` detects contacts before it integrates.
    """
    spec = build_spec(genome, collision_only=True, torso_z=torso_z, excludes=excludes)
    set_filterparent(spec, filterparent)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def name_pair(a: str, b: str) -> tuple[str, str]:
    """A geom/body name pair in canonical order: torso first, then by limb index."""
    return tuple(sorted((a, b), key=_name_key))


def _name_key(name: str) -> tuple[int, int]:
    return (0, 0) if name == TORSO else (1, int(name.split("/")[1]))


def contacts(model: mujoco.MjModel, data: mujoco.MjData) -> set[tuple[str, str]]:
    """Penetrating contacts (deeper than ``design_space.PENETRATION``) as name pairs.

    Many UNIMAL limbs touch exactly at spawn (two capsules of radius 0.05 whose axes are 0.1
    apart, e.g. F3's limbs 4 and 6); whether MuJoCo reports such a contact depends on float
    noise (and differed in DERL's MuJoCo 2.0), so touching is not counted as contact.
    """
    names = [model.geom(g).name for g in range(model.ngeom)]
    n = data.ncon
    deep = data.contact.dist[:n] < -D.PENETRATION
    return {name_pair(names[a], names[b]) for (a, b) in data.contact.geom[:n][deep]}


def spawn_height(genome: Genome) -> float:
    """DERL ``set_head_pos``: torso z = round(0.2 - lowest btm_pos site z, 2).

    Computed from the genome: bodies carry no rotation, so MuJoCo's world positions are the
    same float sums of body positions (the tests check it against a compiled model).
    """
    if genome.torso_z is not None:
        return genome.torso_z
    lowest = -D.TORSO_RADIUS  # torso/btm_pos/0
    origin_z = {TORSO: 0.0}
    for limb in genome.document_order():
        z = origin_z[limb.parent] + genome.body_pos(limb)[2]
        origin_z[limb.name] = z
        lowest = min(lowest, z + limb.tip[2])
    return round(-lowest + D.FLOOR_OFFSET, 2)


# -------------------------------------------------------------------- robot
@dataclass(frozen=True)
class GeneratedRobot:
    """A robot ready to be written: its MJCF text, metadata json dict and genome."""

    name: str
    xml: str
    metadata: dict
    genome: Genome = field(repr=False)

    def metadata_json(self) -> str:
        """The metadata file's text (2-space indent, as the Unimal-100 files)."""
        return json.dumps(self.metadata, indent=2) + "\n"

    def morphology(self) -> Morphology:
        """The robot as the loader sees it (the same code path as for files)."""
        return morphology_from_xml(self.xml, name=self.name, metadata=self.metadata)


def robot_from_genome(
    genome: Genome, name: str, *, parent_id: str = "", mutation_op: str = ""
) -> GeneratedRobot:
    """Place the robot (spawn rule), exclude permanent contacts, and write MJCF + metadata.

    Like DERL's ``save``: contacts still active at qpos0 with filterparent enabled (only ever
    the two limbs of a pair grown on one site, which DERL allows to overlap) become
    ``<exclude>`` elements; for most robots ``<contact>`` stays empty. Only whitelisted pairs
    are excluded, so a hand-made genome that self-intersects stays visibly broken.
    """
    _check_name(name)
    z = spawn_height(genome)
    model, data = simulate(genome, filterparent=True, torso_z=z)
    permanent = contacts(model, data) & genome.contact_pairs
    excludes = tuple(sorted(permanent, key=lambda p: tuple(map(_name_key, p))))
    xml = build_spec(genome, visual=True, torso_z=z, excludes=excludes).to_xml()
    metadata = {
        "dof": genome.dof,
        "num_limbs": genome.num_limbs,
        "symmetric_limbs": genome.symmetric_limbs,
        **genome.to_state(),
        "torso_z": z,
        "parent_id": parent_id,
        "mutation_op": mutation_op,
    }
    return GeneratedRobot(name=name, xml=xml, metadata=metadata, genome=genome)


def _check_name(name: str) -> None:
    if not name or "." in name or "/" in name or any(c.isspace() for c in name):
        raise ModumorphError(
            f"robot name {name!r}: must be non-empty without '.', '/' or whitespace"
        )
