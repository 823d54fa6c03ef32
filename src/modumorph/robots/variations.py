"""Kinematics and dynamics variants of UNIMAL robots, for the zero-shot generalisation tests.

The ModuMorph paper (Evaluation Setup) makes, for each of 6 context parameters, 4 variants of each
training robot "by randomly changing the value of the corresponding parameter on all the limbs".
No code for this was published (design space 5), so this module is our reconstruction; the ranges
and the reasons for them are in ``docs/variants.md``.

- One variant changes ONE parameter on EVERY element that carries it (each hinge for armature,
  damping and joint_angle; each motor for gear; each limb geom and the torso for density; each
  limb for limb_params), with an independent draw per element, except that the two limbs of a
  mirror pair (metadata ``symmetric_limbs``) share their kinematics draw, as DERL's pairs do.
  Each element's new value differs from its old one.
- Values are written per element (joint ``armature``/``damping``/``range``, geom ``density``,
  motor ``gear``), never in ``<default>``, because the model and the context read them per
  element.
- The file is edited as an XML element tree, so every byte that is not a varied attribute stays
  as in the original (degrees, ``fromto`` capsules, ``<motor>`` tags, comments). ``MjSpec.to_xml``
  was not used: it rewrites angles in radians with 6 significant digits (a 4e-6 rad drift on every
  joint range), capsules as pos/quat and motors as ``<general>``, so "nothing else changes" would
  not hold. MuJoCo compiles every variant to place the torso, to check self-contacts and to
  validate it as a ``Morphology``.
- A robot that has no valid variant of a parameter (every draw adds a self-contact, or no value
  differs from the old one) raises ``NoVariantError``; suites skip and record it
  (:mod:`modumorph.robots.variant_suites`).
- Variant k of a robot is a pure function of (seed, robot name, parameter, k): its generator is
  seeded by ``SeedSequence([seed, sha256(name), sha256(parameter), k])``. Variants 0..k-1 are
  computed first so that variant k can avoid repeating one of them (robots with few mirror groups
  have only 2^groups length combinations); a suite of 4 is therefore a prefix of a suite of 8.
"""

from __future__ import annotations

import hashlib
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from modumorph.errors import ConfigError, ModumorphError, RobotFileError
from modumorph.robots import geometry as G
from modumorph.robots.morphology import load_morphology, morphology_from_xml

PARAMETERS = ("armature", "density", "damping", "gear", "limb_params", "joint_angle")
KINEMATICS = ("limb_params", "joint_angle")
DYNAMICS = ("armature", "density", "damping", "gear")
GROUPS = {"kinematics": KINEMATICS, "dynamics": DYNAMICS}

# Armature and damping are 1 on every training hinge (class normal_joint): scale each by a
# log-uniform factor, so halving and doubling are equally likely.
SCALE_FACTOR_RANGE = (0.5, 2.0)
# Density and gear are resampled (uniform integers) over the design-space range (1.1).
DENSITY_RANGE = (500, 1000)
GEAR_RANGE = (150, 300)
# Limb "height" h and joint ranges are resampled from DERL's lists (LIMB.HEIGHT_RANGE and
# BODY.JOINT_ANGLE_LIST), so a variant is a robot DERL's own mutations could produce.
LIMB_H_VALUES = (0.2, 0.3, 0.4)
JOINT_ANGLE_PAIRS = (
    (-30, 0), (0, 30), (-30, 30), (-45, 45), (-45, 0), (0, 45), (-60, 0),
    (0, 60), (-60, 60), (-90, 0), (0, 90), (-60, 30), (-30, 60),
)  # fmt: skip
# Draws per variant before giving up on a new, contact-free one.
MAX_ATTEMPTS = 100
_H_TOL = 0.02  # a limb's h is "the grid value v" when within this (2-decimal rounding of 45° limbs)
_SIG_DIGITS = 4  # significant digits written for scaled armature/damping


class NoVariantError(ModumorphError):
    """A robot has no valid variant for a parameter: a property of the robot, not bad input."""


# The published Unimal-100 variant files name the density variants "perturb_density".
NAME_ALIASES = {"perturb_density": "density"}
_VARIANT_NAME = re.compile(
    r"^(?P<robot>.+?)_(?P<parameter>" + "|".join([*NAME_ALIASES, *PARAMETERS]) + r")_(?P<k>\d+)$"
)


def parse_variant_name(name: str) -> tuple[str, str, int] | None:
    """``<robot>_<parameter>_<k>`` -> (robot, parameter, k), the official ``perturb_density``
    read as ``density``; None when the name does not follow the rule."""
    match = _VARIANT_NAME.match(name)
    if match is None:
        return None
    parameter = match["parameter"]
    return match["robot"], NAME_ALIASES.get(parameter, parameter), int(match["k"])


@dataclass(frozen=True)
class Variant:
    """One variant robot: ``name`` = ``<robot>_<parameter>_<k>``, its MJCF and its metadata."""

    name: str
    xml: str
    metadata: dict

    @property
    def parameter(self) -> str:
        return self.metadata["parameter"]

    @property
    def group(self) -> str:
        """``"kinematics"`` or ``"dynamics"``: the suite folder the variant belongs in."""
        return group_of(self.parameter)


def group_of(parameter: str) -> str:
    """The suite (``kinematics``/``dynamics``) of a parameter; ConfigError for unknown names."""
    for group, members in GROUPS.items():
        if parameter in members:
            return group
    raise ConfigError(
        f"unknown variation parameter {parameter!r}; expected one of {', '.join(PARAMETERS)}"
    )


def variant_rng(seed: int, robot: str, parameter: str, k: int) -> np.random.Generator:
    """The generator of variant ``k``: independent of Python's salted ``hash`` and of call order."""
    entropy = [seed, _stable_hash(robot), _stable_hash(parameter), k]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def make_variant(robot_xml_path: Path, parameter: str, k: int, seed: int) -> Variant:
    """Variant ``k`` of the robot file for ``parameter`` (see the module docstring)."""
    k = check_index("k", k)
    return make_variants(robot_xml_path, parameter, k + 1, seed)[k]


def make_variants(robot_xml_path: Path, parameter: str, count: int, seed: int) -> list[Variant]:
    """Variants 0..count-1 of one robot for one parameter (cheaper than ``count`` single calls)."""
    group_of(parameter)
    count = check_index("count", count)
    seed = check_index("seed", seed)
    return _variants(_load_robot(Path(robot_xml_path)), parameter, count, seed)


def vary_robot(
    robot_xml_path: Path, parameters: Iterable[str], count: int, seed: int
) -> dict[str, list[Variant] | NoVariantError]:
    """Variants 0..count-1 of one robot for each parameter, the file loaded once; a parameter
    the robot has no valid variant of maps to its ``NoVariantError`` instead of raising."""
    params = check_parameters(parameters)
    count, seed = check_index("count", count), check_index("seed", seed)
    robot = _load_robot(Path(robot_xml_path))
    out: dict[str, list[Variant] | NoVariantError] = {}
    for parameter in params:
        try:
            out[parameter] = _variants(robot, parameter, count, seed)
        except NoVariantError as exc:
            out[parameter] = exc
    return out


# --- the source robot --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Robot:
    """What the draws need to know about the original robot, computed once per robot."""

    name: str
    xml: str
    metadata: dict  # original metadata with dof, num_limbs and symmetric_limbs filled in
    model: mujoco.MjModel  # compiled without textures (see _physics_only)
    degrees: bool  # joint ranges in the file are in degrees
    groups: tuple[tuple[str, ...], ...]  # limb body names; a mirror pair shares kinematics draws
    densities: dict[str, float]  # torso and limb geom densities
    contacts: frozenset  # self-contacts at qpos0 of the original (normally none)

    @property
    def hinges(self) -> list[int]:
        """Ids of the limb hinges (every joint but the torso's free joint)."""
        return [
            j
            for j in range(self.model.njnt)
            if self.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE
        ]


def _load_robot(path: Path) -> _Robot:
    morph = load_morphology(path)
    xml = morph.xml
    physics = _physics_only(xml)
    model = _compile(physics, path)
    spec = mujoco.MjSpec.from_string(physics)
    densities = {}
    for limb in morph.limbs:
        body = model.body(limb.name).id
        for g in range(
            model.body_geomadr[body], model.body_geomadr[body] + model.body_geomnum[body]
        ):
            densities[model.geom(g).name] = float(spec.geom(model.geom(g).name).density)
    metadata = dict(morph.metadata)
    groups = _groups(model, metadata.get("symmetric_limbs"), path)
    metadata.setdefault("symmetric_limbs", [list(g) for g in _pairs_as_indices(groups)])
    metadata.setdefault("dof", morph.dof)
    metadata.setdefault("num_limbs", morph.num_limbs)
    return _Robot(
        name=path.stem,
        xml=xml,
        metadata=metadata,
        model=model,
        degrees=_angle_unit(_parse(xml)) == "degree",
        groups=groups,
        densities=densities,
        contacts=frozenset(G.self_contacts(model, G.CONTACT_DEPTH_TOL)),
    )


def _groups(model: mujoco.MjModel, pairs, path: Path) -> tuple[tuple[str, ...], ...]:
    """Limb groups in body order: the metadata's mirror pairs, else pairs found geometrically."""
    limbs = [
        model.body(b).name for b in range(model.nbody) if model.body(b).name.startswith("limb/")
    ]
    if pairs is None:
        found = _mirror_pairs(model, limbs)
    else:
        found = []
        for pair in pairs:
            names = tuple(f"limb/{i}" for i in pair)
            missing = [n for n in names if n not in limbs]
            if missing:
                raise RobotFileError(
                    path, f"symmetric_limbs names {missing[0]}, which is not a limb"
                )
            found.append(names)
    grouped = {n for g in found for n in g}
    if len(grouped) != sum(len(g) for g in found):
        raise RobotFileError(path, "symmetric_limbs lists a limb in two pairs")
    groups = list(found) + [(n,) for n in limbs if n not in grouped]
    return tuple(sorted(groups, key=lambda g: min(limbs.index(n) for n in g)))


def _mirror_pairs(model: mujoco.MjModel, limbs: list[str]) -> list[tuple[str, str]]:
    """Limbs whose origin and capsule tip are mirror images in the xz plane (y -> -y) at qpos0."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    points = {}
    for name in limbs:
        b = model.body(name).id
        g = model.body_geomadr[b]
        points[name] = np.concatenate([data.xpos[b], data.geom_xpos[g]])
    mirror = np.array([1, -1, 1, 1, -1, 1])
    pairs, used = [], set()
    for a in limbs:
        if a in used or (abs(points[a][1]) < 1e-6 and abs(points[a][4]) < 1e-6):
            continue
        for b in limbs:
            if b != a and b not in used and np.allclose(points[b], points[a] * mirror, atol=1e-6):
                pairs.append((a, b))
                used.update((a, b))
                break
    return pairs


def _pairs_as_indices(groups) -> list[list]:
    def index(name: str):
        n = name.split("/", 1)[1]
        return int(n) if n.isdigit() else n

    return [[index(n) for n in g] for g in groups if len(g) > 1]


# --- draws: parameter -> {element name: new value} --------------------------------------------


def _draw_changed(draw: Callable[[], float], old: float, what: str) -> float:
    for _ in range(MAX_ATTEMPTS):
        value = draw()
        if value != old:
            return value
    raise NoVariantError(f"{what}: could not draw a value different from {old}")


def _scaled(attr: str):
    def draw(robot: _Robot, rng: np.random.Generator) -> dict:
        lo, hi = (math.log(v) for v in SCALE_FACTOR_RANGE)
        out = {}
        for j in robot.hinges:
            old = float(getattr(robot.model, f"dof_{attr}")[robot.model.jnt_dofadr[j]])
            name = robot.model.joint(j).name
            out[name] = _draw_changed(
                lambda old=old: _significant(old * math.exp(rng.uniform(lo, hi))), old, name
            )
        return out

    return draw


def _draw_density(robot: _Robot, rng: np.random.Generator) -> dict:
    lo, hi = DENSITY_RANGE
    return {
        name: _draw_changed(lambda: int(rng.integers(lo, hi + 1)), old, name)
        for name, old in robot.densities.items()
    }


def _draw_gear(robot: _Robot, rng: np.random.Generator) -> dict:
    lo, hi = GEAR_RANGE
    out = {}
    for a in range(robot.model.nu):
        name = robot.model.actuator(a).name
        if not name:
            raise ModumorphError(f"robot {robot.name}: actuator {a} has no name")
        old = float(robot.model.actuator_gear[a, 0])
        out[name] = _draw_changed(lambda: int(rng.integers(lo, hi + 1)), old, name)
    return out


def _draw_limb_params(robot: _Robot, rng: np.random.Generator) -> dict:
    limbs = G.read_limbs(robot.model)
    out = {}
    for group in robot.groups:
        olds = [limbs[n].h for n in group]
        choices = [v for v in LIMB_H_VALUES if all(abs(v - o) > _H_TOL for o in olds)]
        if not choices:
            raise NoVariantError(f"robot {robot.name}: no new length for limbs {', '.join(group)}")
        value = choices[int(rng.integers(len(choices)))]
        out.update({n: value for n in group})
    return out


def _draw_joint_angle(robot: _Robot, rng: np.random.Generator) -> dict:
    out = {}
    for group in robot.groups:
        for axis in "xy":
            joints = [_joint_of(n, axis) for n in group]
            joints = [
                j
                for j in joints
                if mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_JOINT, j) >= 0
            ]
            if not joints:
                continue
            olds = {_range_deg(robot.model, j) for j in joints}
            choices = [p for p in JOINT_ANGLE_PAIRS if p not in olds]
            value = choices[int(rng.integers(len(choices)))]
            out.update({j: value for j in joints})
    return out


_DRAW = {
    "armature": _scaled("armature"),
    "damping": _scaled("damping"),
    "density": _draw_density,
    "gear": _draw_gear,
    "limb_params": _draw_limb_params,
    "joint_angle": _draw_joint_angle,
}


# --- building a variant ------------------------------------------------------------------------


def _variants(robot: _Robot, parameter: str, count: int, seed: int) -> list[Variant]:
    seen: set = set()
    out = []
    for k in range(count):
        changes, xml, torso_z = _choose(robot, parameter, k, seed, seen)
        seen.add(_key(changes))
        out.append(_finish(robot, parameter, k, seed, changes, xml, torso_z))
    return out


def _choose(robot: _Robot, parameter: str, k: int, seed: int, seen: set):
    """Draw until the variant is new among 0..k-1 and (limb_params) adds no self-contact.

    A repeat is accepted only when no new one turns up in MAX_ATTEMPTS draws (a robot with few
    groups can have fewer than k+1 distinct variants); a variant with a new contact never is.
    """
    rng = variant_rng(seed, robot.name, parameter, k)
    repeat = None
    for _ in range(MAX_ATTEMPTS):
        changes = _DRAW[parameter](robot, rng)
        is_repeat = _key(changes) in seen
        if is_repeat and repeat is not None:
            continue
        xml, torso_z = _build(robot, parameter, changes)
        if parameter == "limb_params":
            contacts = G.self_contacts(
                _compile(_physics_only(xml), robot.name), G.CONTACT_DEPTH_TOL
            )
            if contacts - robot.contacts:
                continue
        if not is_repeat:
            return changes, xml, torso_z
        repeat = (changes, xml, torso_z)
    if repeat is not None:
        return repeat
    raise NoVariantError(
        f"robot {robot.name}: no {parameter} variant without new self-contacts in "
        f"{MAX_ATTEMPTS} draws"
    )


def _build(robot: _Robot, parameter: str, changes: dict) -> tuple[str, float | None]:
    root = _parse(robot.xml)
    if parameter == "limb_params":
        G.set_limb_lengths(root, robot.model, G.read_limbs(robot.model), changes)
        z = G.spawn_height(_compile(_physics_only(_serialise(robot.xml, root)), robot.name))
        G.set_torso_height(root, z)
        return _serialise(robot.xml, root), z
    index = G.index_elements(root)
    for name, value in changes.items():
        if parameter in ("armature", "damping"):
            G.element(index, "joint", name).set(parameter, repr(value))
        elif parameter == "density":
            G.element(index, "geom", name).set("density", str(value))
        elif parameter == "gear":
            _actuator(root, name).set("gear", str(value))
        else:  # joint_angle
            G.element(index, "joint", name).set("range", _fmt_range(value, robot.degrees))
    return _serialise(robot.xml, root), None


def _finish(robot, parameter, k, seed, changes, xml, torso_z) -> Variant:
    name = f"{robot.name}_{parameter}_{k}"
    morph = morphology_from_xml(_physics_only(xml), name=name)
    for key, value in (("dof", morph.dof), ("num_limbs", morph.num_limbs)):
        if robot.metadata[key] != value:
            raise ModumorphError(f"variant {name}: {key} changed to {value} (bug)")
    metadata = dict(robot.metadata)
    metadata.update(
        variant_of=robot.name,
        parameter=parameter,
        k=k,
        seed=seed,
        changes={n: [_old_value(robot, parameter, n), _json(v)] for n, v in changes.items()},
    )
    if torso_z is not None:
        metadata["torso_z"] = [float(robot.model.body("torso/0").pos[2]), torso_z]
    return Variant(name=name, xml=xml, metadata=metadata)


def _old_value(robot: _Robot, parameter: str, name: str):
    model = robot.model
    if parameter in ("armature", "damping"):
        return float(getattr(model, f"dof_{parameter}")[model.joint(name).dofadr[0]])
    if parameter == "density":
        return _integral(robot.densities[name])
    if parameter == "gear":
        return _integral(float(model.actuator(name).gear[0]))
    if parameter == "limb_params":
        return round(G.read_limbs(model)[name].h, 3)
    return list(_range_deg(model, name))


# --- small helpers -----------------------------------------------------------------------------


def _stable_hash(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "little")


def _key(changes: dict) -> tuple:
    return tuple(sorted(changes.items()))


def _json(value):
    return list(value) if isinstance(value, tuple) else value


def _integral(x: float) -> float | int:
    return int(x) if float(x).is_integer() else x


def _significant(x: float) -> float:
    return float(f"{x:.{_SIG_DIGITS}g}")


def _joint_of(limb: str, axis: str) -> str:
    return f"limb{axis}/{limb.split('/', 1)[1]}"


def _range_deg(model: mujoco.MjModel, joint: str) -> tuple[int, int]:
    lo, hi = model.joint(joint).range
    return round(math.degrees(lo)), round(math.degrees(hi))


def _fmt_range(pair: tuple[int, int], degrees: bool) -> str:
    if degrees:
        return f"{pair[0]} {pair[1]}"
    return " ".join(repr(math.radians(v)) for v in pair)


def _angle_unit(root: ET.Element) -> str:
    unit = "degree"  # the MJCF default
    for compiler in root.iter("compiler"):
        unit = compiler.get("angle", unit)
    return unit


def _actuator(root: ET.Element, name: str) -> ET.Element:
    for section in root.iter("actuator"):
        for element in section:
            if element.get("name") == name:
                return element
    raise ModumorphError(f"no actuator named '{name}' in the robot file")


def _parse(xml: str) -> ET.Element:
    parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
    return ET.fromstring(xml, parser=parser)


_ROOT_OPEN = re.compile(r"<mujoco\b")
_ROOT_CLOSE = "</mujoco>"


def _serialise(original: str, root: ET.Element) -> str:
    """The tree as text, with the original prolog/epilogue and ``/>`` style: an unedited tree
    gives the original file back byte for byte."""
    start = _ROOT_OPEN.search(original)
    end = original.rfind(_ROOT_CLOSE)
    prolog = original[: start.start()] if start else ""
    epilogue = original[end + len(_ROOT_CLOSE) :] if end >= 0 else "\n"
    return prolog + ET.tostring(root, encoding="unicode").replace(" />", "/>") + epilogue


_TEXTURE_ELEMENT = re.compile(r"<texture\b[^>]*/>")
_TEXTURE_ATTR = re.compile(r'\stexture="[^"]*"')


def _physics_only(xml: str) -> str:
    """The MJCF without textures: building the builtin skybox/checker textures is ~90% of the
    compile time of a UNIMAL file, and none of them affects physics or the robot's structure."""
    return _TEXTURE_ATTR.sub("", _TEXTURE_ELEMENT.sub("", xml))


def _compile(xml: str, where) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except Exception as exc:  # mujoco raises ValueError with a multi-line message
        first = " ".join(str(exc).split()) or type(exc).__name__  # all of it: line numbers
        raise RobotFileError(where, f"malformed MJCF ({first})") from None


def check_parameters(parameters: Iterable[str]) -> tuple[str, ...]:
    if isinstance(parameters, str):
        parameters = (parameters,)
    params = tuple(dict.fromkeys(parameters))
    for p in params:
        group_of(p)
    if not params:
        raise ConfigError(
            f"no variation parameters given; expected some of {', '.join(PARAMETERS)}"
        )
    return params


def check_index(what: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ConfigError(f"{what} must be a non-negative integer, got {value!r}")
    return int(value)  # a plain int, so that it can go into the json metadata
