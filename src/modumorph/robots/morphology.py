"""The ``Morphology``: what a policy and an env need to know about one UNIMAL robot.

A morphology is read from a UNIMAL MJCF file (real Unimal-100 files and our generated ones share
one layout, see ``docs/robots.md``). Limbs are the bodies named ``torso*``/``limb*`` in MuJoCo
body order, which is the depth-first pre-order of the XML with the torso first. Each limb owns
up to two hinge joints placed in fixed slots by the axis letter of their name (``limbx/N`` ->
slot 0, ``limby/N`` -> slot 1), whatever order the file lists them in; the reference code instead
assumed x before y and silently broke otherwise.

The static per-limb values (proprioception and context, see :mod:`.features`) are computed here once from the compiled
robot, so that the env only has to fill the dynamic entries at every step.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from modumorph.errors import RobotFileError
from modumorph.robots import features as F

# The reference puts the floor's top face at z = 1 and raises the torso by it, so the
# torso's body_pos z in the features (and the context bound 2.04) includes this offset.
GROUND_OFFSET = 1.0
# Spawn clearance of the design space: the lowest point of the robot is 0.2 above the floor.
FLOOR_CLEARANCE = 0.2

_JOINT_NAME = re.compile(r"^limb([xy])/(.+)$")


@dataclass(frozen=True)
class Joint:
    """One actuated hinge of a limb."""

    name: str
    slot: int  # 0 = x joint, 1 = y joint
    actuator: int  # index of its motor in the model's actuator order
    gear: float
    range: tuple[float, float]  # radians
    axis: tuple[float, float, float]  # in the body frame
    pos: tuple[float, float, float]  # anchor in the body frame


@dataclass(frozen=True)
class Limb:
    """One token: the torso or a capsule limb, with its joints by slot."""

    name: str
    parent: int  # index into Morphology.limbs; -1 for the torso
    joints: tuple[Joint | None, Joint | None]


@dataclass(frozen=True, eq=False)
class Morphology:
    """A UNIMAL robot: its tree, joints, actuators and static per-limb features."""

    name: str
    xml: str  # the whole MJCF document, so an env can be built without the file
    limbs: tuple[Limb, ...]
    torso_z: float  # torso height in the robot file (before the ground offset)
    limb_static: np.ndarray  # (n, 17) raw static limb features (features.py)
    joint_static: np.ndarray  # (n, 2, 9) raw static joint features per slot, zeros if absent
    metadata: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def num_tokens(self) -> int:
        """Number of limb tokens, torso included."""
        return len(self.limbs)

    @property
    def num_limbs(self) -> int:
        """Limbs without the torso (the metadata's ``num_limbs``)."""
        return len(self.limbs) - 1

    @property
    def joints(self) -> list[Joint]:
        """All actuated joints in actuator order."""
        found = [j for limb in self.limbs for j in limb.joints if j is not None]
        return sorted(found, key=lambda j: j.actuator)

    @property
    def dof(self) -> int:
        """Number of actuated hinges (the metadata's ``dof``)."""
        return len(self.joints)

    @property
    def parents(self) -> np.ndarray:
        return np.asarray([limb.parent for limb in self.limbs], dtype=np.int64)

    @property
    def joint_mask(self) -> np.ndarray:
        """(n, 2) bool: which (limb, slot) pairs hold an actuated joint."""
        return np.asarray([[j is not None for j in limb.joints] for limb in self.limbs])

    @property
    def stand_height(self) -> float:
        """The reference's ``orig_height``: torso height above the floor at spawn minus 0.2."""
        return self.torso_z - FLOOR_CLEARANCE

    def context_raw(self) -> np.ndarray:
        """(n, 35) static context in reference order, before normalisation."""
        return np.concatenate(
            [self.limb_static, self.joint_static.reshape(self.num_tokens, -1)], axis=1
        )

    def context(self) -> np.ndarray:
        """(n, 35) context normalised by the published code's fixed bounds."""
        return F.normalise_context(self.context_raw())


def metadata_path_for(xml_path: Path) -> Path:
    """Where the Unimal-100 layout keeps a robot's metadata: ``<suite>/metadata/<name>.json``."""
    return xml_path.parent.parent / "metadata" / f"{xml_path.stem}.json"


def load_morphology(path: str | Path, *, require_metadata: bool | None = None) -> Morphology:
    """Read a UNIMAL robot file (and its metadata json when present) into a ``Morphology``.

    ``require_metadata`` defaults to True when the file sits in a suite layout (an ``xml/``
    folder beside a ``metadata/`` folder), where a missing json means a broken suite.
    Raises ``RobotFileError`` with a one-line message for every kind of bad input.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotFileError(path, "no such robot file")
    try:
        xml = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotFileError(path, f"cannot read file ({exc})") from None
    meta_path = metadata_path_for(path)
    in_suite = path.parent.name == "xml" and meta_path.parent.is_dir()
    if require_metadata is None:
        require_metadata = in_suite
    metadata: dict = {}
    if meta_path.is_file():
        metadata = _read_metadata(meta_path)
    elif require_metadata:
        raise RobotFileError(meta_path, "missing metadata file for robot " + path.stem)
    xml = expand_includes(xml, path)
    morph = morphology_from_xml(xml, name=path.stem, source=path, metadata=metadata)
    if metadata:
        _check_metadata(morph, metadata, meta_path)
    return morph


def expand_includes(xml: str, path: Path) -> str:
    """``xml`` (the text of the robot file ``path``) with every ``<include file=...>`` inlined.

    MuJoCo resolves include paths against the folder of the main model file; compiled from a
    string, it would resolve them against the working directory instead and fail with a
    misleading "malformed MJCF". Inlining here also keeps ``Morphology.xml`` self-contained,
    so envs built from it elsewhere do not need the included files. Text without an include
    is returned unchanged (byte for byte).
    """
    if "<include" not in xml:
        return xml
    import xml.etree.ElementTree as ET

    base = path.parent

    def parse(text: str, where: Path):
        try:
            return ET.fromstring(text)
        except ET.ParseError as exc:
            raise RobotFileError(where, f"malformed MJCF ({exc})") from None

    def inline(elem, seen: tuple[Path, ...]) -> None:
        children = []
        for child in elem:
            if child.tag != "include":
                inline(child, seen)
                children.append(child)
                continue
            name = child.get("file")
            if not name:
                raise RobotFileError(path, "<include> without a file attribute")
            target = (base / name).resolve()
            if target in seen:
                raise RobotFileError(path, f"<include file='{name}'> includes itself")
            try:
                text = target.read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                reason = "no such file" if isinstance(exc, FileNotFoundError) else exc
                raise RobotFileError(path, f"<include file='{name}'>: cannot read {target} "
                                     f"({reason}; paths are relative to the robot file's "
                                     "folder)") from None  # fmt: skip
            included = parse(text, target)
            if included.tag != "mujoco":
                raise RobotFileError(target, "an included file must have a <mujoco> root")
            inline(included, (*seen, target))
            children.extend(included)
        elem[:] = children

    root = parse(xml, path)
    inline(root, (path.resolve(),))
    return ET.tostring(root, encoding="unicode")


def morphology_from_xml(
    xml: str, *, name: str, source: str | Path | None = None, metadata: dict | None = None
) -> Morphology:
    """Build a ``Morphology`` from MJCF text (``source`` names it in error messages)."""
    where = source if source is not None else f"<robot {name}>"
    try:
        spec = mujoco.MjSpec.from_string(xml)
        drop_builtin_textures(spec)
        model = spec.compile()
    except Exception as exc:  # mujoco raises ValueError with a multi-line message
        first = " ".join(str(exc).split()) or type(exc).__name__  # all of it: line numbers
        raise RobotFileError(where, f"malformed MJCF ({first})") from None
    return _from_model(model, xml, name, where, metadata or {}, source)


def drop_builtin_textures(spec: mujoco.MjSpec) -> None:
    """Remove ``spec``'s procedural (builtin) textures and the materials' references to them.

    The UNIMAL template's checker and flat textures are generated pixel by pixel at compile
    time: about 60 % of a robot's compile, for images that no morphology value reads. Textures
    loaded from files stay, so a missing image is still an error when the robot is loaded.
    """
    builtin = [t for t in spec.textures if t.builtin != mujoco.mjtBuiltin.mjBUILTIN_NONE]
    names = {t.name for t in builtin}
    for material in spec.materials:
        roles = material.textures  # indexed: iterating an MjStringVec is 20x slower
        used = [roles[i] for i in range(len(roles))]
        if names.intersection(used):
            material.textures = ["" if n in names else n for n in used]
    for texture in builtin:
        spec.delete(texture)


def _read_metadata(meta_path: Path) -> dict:
    try:
        data = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RobotFileError(meta_path, f"malformed metadata json ({exc})") from None
    if not isinstance(data, dict):
        raise RobotFileError(meta_path, "metadata must be a json object")
    return data


def _check_metadata(morph: Morphology, metadata: dict, meta_path: Path) -> None:
    for key, actual in (("num_limbs", morph.num_limbs), ("dof", morph.dof)):
        if key in metadata and metadata[key] != actual:
            raise RobotFileError(
                meta_path, f"metadata says {key}={metadata[key]} but the MJCF has {actual}"
            )


def _from_model(
    model: mujoco.MjModel, xml: str, name: str, where, metadata: dict, source
) -> Morphology:
    names = [model.body(b).name for b in range(model.nbody)]
    token_bodies = [b for b in range(1, model.nbody) if names[b].startswith(("torso", "limb"))]
    if not token_bodies or names[token_bodies[0]] != "torso/0":
        raise RobotFileError(where, "not a UNIMAL robot: no body named 'torso/0' first")
    torso = token_bodies[0]
    if model.body_jntnum[torso] < 1 or model.jnt_type[model.body_jntadr[torso]] != 0:
        raise RobotFileError(where, "not a UNIMAL robot: body 'torso/0' has no free joint")
    index_of = {b: i for i, b in enumerate(token_bodies)}
    for b in token_bodies[1:]:
        if model.body_parentid[b] not in index_of:
            raise RobotFileError(where, f"limb '{names[b]}' is not attached to the torso tree")

    motor_of_joint = {}
    for a in range(model.nu):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            raise RobotFileError(where, f"actuator '{model.actuator(a).name}' is not a joint motor")
        motor_of_joint[int(model.actuator_trnid[a, 0])] = a

    limbs, limb_static, joint_static = [], [], []
    for i, b in enumerate(token_bodies):
        if model.body_geomnum[b] < 1:
            raise RobotFileError(where, f"limb '{names[b]}' has no geom")
        geom = model.body_geomadr[b]
        pos = model.body_pos[b].copy()
        if i == 0:
            pos[2] += GROUND_OFFSET
        limb_static.append(
            np.concatenate(
                [
                    pos,
                    model.body_ipos[b],
                    model.body_iquat[b],
                    model.geom_quat[geom],
                    [model.body_mass[b]],
                    model.geom_size[geom, :2],
                ]
            )
        )
        slots: list[Joint | None] = [None, None]
        statics = np.zeros((F.JOINT_SLOTS, F.JOINT_STATIC_DIM))
        first, count = model.body_jntadr[b], model.body_jntnum[b]
        for j in range(first, first + count) if count > 0 else ():
            if i == 0 and j == first:
                continue  # the free root joint is not a token joint
            joint = _read_joint(model, j, motor_of_joint, names[b], where)
            if slots[joint.slot] is not None:
                raise RobotFileError(
                    where, f"limb '{names[b]}' has two joints in slot '{'xy'[joint.slot]}'"
                )
            slots[joint.slot] = joint
            statics[joint.slot] = np.concatenate([joint.pos, joint.range, joint.axis, [joint.gear]])
        parent = -1 if i == 0 else index_of[int(model.body_parentid[b])]
        limbs.append(Limb(name=names[b], parent=parent, joints=(slots[0], slots[1])))
        joint_static.append(statics)

    owned = sum(j is not None for limb in limbs for j in limb.joints)
    if owned != model.nu:
        raise RobotFileError(where, f"{model.nu} motors but {owned} limb joints carry one")
    return Morphology(
        name=name,
        xml=xml,
        limbs=tuple(limbs),
        torso_z=float(model.body_pos[torso, 2]),
        limb_static=np.asarray(limb_static, dtype=np.float64),
        joint_static=np.asarray(joint_static, dtype=np.float64),
        metadata=dict(metadata),
        path=Path(source) if isinstance(source, (str, Path)) else None,
    )


def _read_joint(model, j: int, motor_of_joint: dict, body: str, where) -> Joint:
    jname = model.joint(j).name
    match = _JOINT_NAME.match(jname)
    if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE or match is None:
        raise RobotFileError(
            where, f"joint '{jname}' of '{body}': expected a hinge named limbx/<id> or limby/<id>"
        )
    if j not in motor_of_joint:
        raise RobotFileError(where, f"joint '{jname}' has no motor")
    act = motor_of_joint[j]
    return Joint(
        name=jname,
        slot=0 if match.group(1) == "x" else 1,
        actuator=act,
        gear=float(model.actuator_gear[act, 0]),
        range=(float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1])),
        axis=tuple(float(v) for v in model.jnt_axis[j]),
        pos=tuple(float(v) for v in model.jnt_pos[j]),
    )
