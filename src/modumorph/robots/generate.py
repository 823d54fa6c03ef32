"""Generate new UNIMAL robots, write them as a Unimal-100 style suite, and read them back.

A new robot is made as DERL's ``limb_count_pop_init`` makes its initial population (spec
2.2): draw a target limb count T from {2..8}, grow once, then apply random mutations (any
operator) until the robot has at least T limbs. All randomness comes from one explicit
``np.random.Generator``; suite robot ``i`` uses child ``i`` of ``SeedSequence(seed)``, so it
does not depend on how many robots are generated.

``load_robot`` turns a robot file back into a :class:`GeneratedRobot` so it can be mutated:
from the genome state in our metadata, or - for real Unimal-100 files, whose metadata holds
only dof/num_limbs/symmetric_limbs - by reconstructing the genome from the MJCF and checking
that the rebuilt robot compiles to the same model.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from modumorph.errors import ConfigError, ModumorphError, RobotFileError
from modumorph.fileio import write_text_atomic
from modumorph.robots import design_space as D
from modumorph.robots import mutations as M
from modumorph.robots.genome import (
    STATE_FORMAT,
    TORSO,
    GeneratedRobot,
    Genome,
    LimbGene,
    build_spec,
    name_pair,
    robot_from_genome,
    sph,
)
from modumorph.robots.morphology import expand_includes, metadata_path_for

_MAX_INIT_MUTATIONS = 500  # DERL loops forever; a robot this unlucky is redrawn


def generate_genome(
    rng: np.random.Generator, limb_counts: tuple[int, ...] = D.INIT_LIMB_COUNTS
) -> Genome:
    """A new random genome with at least T limbs, T drawn uniformly from ``limb_counts``.

    The default is DERL's {2..8}; a tuple with repeated entries weights the draw
    (the default suite uses Unimal-100's limb-count histogram, see ``selection``).
    """
    while True:
        genome = M.new_genome(rng)
        target = int(M.pick(rng, limb_counts))
        genome = M.grow_limb_genome(genome, rng)
        for _ in range(_MAX_INIT_MUTATIONS):
            if genome.num_limbs >= target:
                return genome
            genome = M.mutate_genome(genome, M.choose_op(genome, rng), rng)


def generate_robot(rng: np.random.Generator, name: str) -> GeneratedRobot:
    """One new robot named ``name`` (no '.', '/' or whitespace), drawn from ``rng``."""
    return robot_from_genome(generate_genome(rng), name)


def generate_suite(
    out_dir: Path,
    count: int,
    seed: int,
    prefix: str = "gen",
    *,
    indices: Sequence[int] | None = None,
    limb_counts: tuple[int, ...] = D.INIT_LIMB_COUNTS,
) -> list[Path]:
    """Write ``count`` robots to ``out_dir/{xml,metadata}``; returns the xml paths.

    Robot ``i`` is named ``<prefix>-<seed>-<i>`` and drawn from the ``i``-th child of
    ``np.random.SeedSequence(seed)`` with target limb counts ``limb_counts``. ``indices``
    writes those robots instead of ``0..count-1`` (``count`` must then be their number): the
    default suite keeps only the candidates its selection kept.
    """
    if count < 0:
        raise ConfigError(f"count must be >= 0, got {count}")
    if seed < 0:
        raise ConfigError(f"seed must be >= 0 (names carry it), got {seed}")
    if not prefix or "." in prefix or "/" in prefix:
        raise ConfigError(f"prefix {prefix!r}: must be non-empty without '.' or '/'")
    wanted = list(range(count)) if indices is None else [int(i) for i in indices]
    if len(wanted) != count or any(i < 0 for i in wanted) or len(set(wanted)) != count:
        raise ConfigError(f"indices: expected {count} distinct indices >= 0")
    children = np.random.SeedSequence(seed).spawn(max(wanted, default=-1) + 1)
    paths = []
    for i in wanted:
        rng = np.random.default_rng(children[i])
        robot = robot_from_genome(generate_genome(rng, limb_counts), f"{prefix}-{seed}-{i}")
        paths.append(write_robot(robot, Path(out_dir)))
    return paths


def write_robot(robot: GeneratedRobot, suite_dir: Path) -> Path:
    """Write ``xml/<name>.xml`` and ``metadata/<name>.json`` atomically; returns the xml path."""
    suite_dir = Path(suite_dir)
    xml_path = suite_dir / "xml" / f"{robot.name}.xml"
    write_text_atomic(suite_dir / "metadata" / f"{robot.name}.json", robot.metadata_json())
    write_text_atomic(xml_path, robot.xml)
    return xml_path


# ------------------------------------------------------------------ reading back
def load_robot(xml_path: str | Path) -> GeneratedRobot:
    """A robot file (ours or a real Unimal-100 one) as a mutable :class:`GeneratedRobot`."""
    xml_path = Path(xml_path)
    try:
        xml = xml_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotFileError(xml_path, f"cannot read robot file ({exc})") from None
    xml = expand_includes(xml, xml_path)
    meta_path = metadata_path_for(xml_path)
    metadata: dict = {}
    if meta_path.is_file():
        try:
            metadata = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RobotFileError(meta_path, f"malformed metadata json ({exc})") from None
    if metadata.get("format") == STATE_FORMAT:
        try:
            genome = Genome.from_state(metadata)
        except ModumorphError as exc:
            raise RobotFileError(meta_path, str(exc)) from None
        return GeneratedRobot(name=xml_path.stem, xml=xml, metadata=metadata, genome=genome)
    genome = genome_from_unimal(xml, metadata, source=xml_path)
    return GeneratedRobot(name=xml_path.stem, xml=xml, metadata=metadata, genome=genome)


def _floats(text: str | None) -> tuple[float, ...]:
    return tuple(float(v) for v in (text or "").split())


def _nearest(value: float, allowed) -> float:
    return min(allowed, key=lambda a: abs(a - value))


def genome_from_unimal(xml: str, metadata: dict, *, source: str | Path = "<robot>") -> Genome:
    """Reconstruct the genome of a DERL-made robot from its MJCF (and ``symmetric_limbs``).

    Unknowable parts get neutral values: theta of a limb pointing straight down is 0 (it does
    not matter), ``limb_idx`` is the largest index + 1, and the torso height is kept as
    written. Raises ``RobotFileError`` if the rebuilt robot does not compile to the same model.
    """

    def fail(problem: str):
        raise RobotFileError(source, f"cannot reconstruct the genome: {problem}")

    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        fail(f"malformed XML ({exc})")
    torso = root.find(f"./worldbody/body[@name='{TORSO}']")
    if torso is None:
        fail("no body 'torso/0'")
    gears = {m.get("joint"): int(float(m.get("gear"))) for m in root.findall("./actuator/motor")}
    pairs = [tuple(int(i) for i in p) for p in metadata.get("symmetric_limbs", [])]
    paired = {i for p in pairs for i in p}
    torso_geom = torso.find("./geom")
    vertical = torso.find("./site[@name='torso/vertical/0']") is not None
    mode = "vertical" if vertical else "horizontal_y"

    limbs: list[LimbGene] = []
    positions: dict[str, tuple] = {TORSO: (0.0, 0.0, 0.0)}  # site name -> pos in its body

    def visit(body_elem, parent: str) -> None:
        for child in body_elem.findall("./body"):
            limbs.append(_limb_from_elem(child, parent, positions, gears, paired, fail))
            visit(child, child.get("name"))

    visit(torso, TORSO)
    limbs.sort(key=lambda limb: limb.idx)
    by_idx = {limb.idx: limb for limb in limbs}
    groups = [(i,) for i in by_idx if i not in paired] + pairs
    groups.sort(key=lambda g: g[0])
    mirror, allowed = [], set()
    for limb in limbs:
        allowed.add(name_pair(limb.parent, limb.name))
    for a, b in pairs:
        if a not in by_idx or b not in by_idx:
            fail(f"symmetric pair {[a, b]} names a missing limb")
        if by_idx[a].site == by_idx[b].site:
            allowed.add(name_pair(by_idx[a].name, by_idx[b].name))
        for kind in ("mid", "btm"):
            sa, sb = f"limb/{kind}/{a}", f"limb/{kind}/{b}"
            mirror += [(sa, sb), (sb, sa)]
    genome = Genome(
        torso_mode=mode,
        torso_density=int(float(torso_geom.get("density", "1000"))),
        limb_density=_limb_density(torso, fail),
        limbs=tuple(limbs),
        limb_list=tuple(groups),
        mirror_sites=tuple(mirror),
        contact_pairs=frozenset(allowed),
        limb_idx=max(by_idx, default=-1) + 1,
        torso_z=_floats(torso.get("pos"))[2],
    )
    _verify_reconstruction(genome, xml, fail)
    return genome


def _limb_density(torso, fail) -> int:
    values = {float(g.get("density", "1000")) for g in torso.iter("geom") if g.get("name") != TORSO}
    if not values:
        return 1000
    if len(values) != 1:
        fail(f"limbs have {len(values)} different densities; one shared density expected")
    return int(values.pop())


def _limb_from_elem(elem, parent: str, positions: dict, gears: dict, paired: set, fail):
    name = elem.get("name", "")
    try:
        idx = int(name.split("/")[1])
    except (IndexError, ValueError):
        fail(f"body '{name}' is not named limb/<index>")
    geom = elem.find("./geom")
    end = np.asarray(_floats(geom.get("fromto") if geom is not None else None)[3:])
    if end.shape != (3,):
        fail(f"{name}: capsule without fromto")
    length = float(np.linalg.norm(end))
    h = _nearest(length - D.LIMB_RADIUS, D.LIMB_HEIGHTS)
    phi = int(_nearest(np.degrees(np.arctan2(np.hypot(end[0], end[1]), end[2])), D.PHIS))
    theta = (
        0
        if phi == 180
        else int(_nearest(np.degrees(np.arctan2(end[1], end[0])) % 360, (*D.THETAS, 360)) % 360)
    )
    p_r = D.TORSO_RADIUS if parent == TORSO else D.LIMB_RADIUS
    anchor = np.asarray(_floats(elem.get("pos"))) - np.asarray(sph(p_r, theta, phi))
    k = parent.split("/")[1]
    candidates = [TORSO] if parent == TORSO else [f"limb/mid/{k}", f"limb/btm/{k}"]
    site = min(candidates, key=lambda s: float(np.abs(anchor - positions[s]).max()))
    if np.abs(anchor - positions[site]).max() > 0.015:
        fail(f"{name}: not attached at a growth site of {parent}")
    axes, ranges, limb_gears = "", [], []
    for joint in elem.findall("./joint"):
        jname = joint.get("name", "")
        if len(jname) < 5 or jname[4] not in "xy" or jname not in gears:
            fail(f"{name}: joint '{jname}' is not a motorised limbx/limby hinge")
        axes += jname[4]
        ranges.append(tuple(int(round(v)) for v in _floats(joint.get("range"))))
        limb_gears.append(gears[jname])
    if axes not in D.JOINT_AXES:
        fail(f"{name}: joints '{axes}' are not one of x, y, xy in that order")
    sites = {s.get("name"): np.asarray(_floats(s.get("pos"))) for s in elem.findall("./site")}
    limb = LimbGene(
        idx=idx,
        site=site,
        h=h,
        theta=theta,
        phi=phi,
        joint_axis=axes,
        joint_range=tuple(ranges),
        gear=tuple(limb_gears),
        mirrored=idx in paired,
    )
    tip = sites.get(f"limb/btm_pos/{idx}")
    if tip is not None and np.abs(tip - np.asarray(limb.end)).max() < 1e-9:
        limb = replace(limb, btm_pos_at_btm=True)
    positions[f"limb/mid/{idx}"] = np.asarray(limb.mid)
    positions[f"limb/btm/{idx}"] = np.asarray(limb.end)
    return limb


def _verify_reconstruction(genome: Genome, xml: str, fail) -> None:
    """The rebuilt robot must compile to the same model as the file (tolerance 1e-6)."""
    try:
        real = mujoco.MjSpec.from_string(xml).compile()
    except Exception as exc:
        fail(f"file does not compile ({str(exc).strip().splitlines()[0]})")
    spec = build_spec(genome, visual=True, torso_z=genome.torso_z)
    if mujoco.mj_name2id(real, mujoco.mjtObj.mjOBJ_SENSOR, "unimal_am") < 0:
        # DERL's mvt robots predate the subtreeangmom sensor; a rebuilt robot gets it back.
        spec.delete(spec.sensor("unimal_am"))
    for problem in compare_models(real, spec.compile()):
        fail(problem)


_COMPARED = (
    "body_parentid",
    "body_pos",
    "body_mass",
    "body_inertia",
    "body_ipos",
    "geom_type",
    "geom_size",
    "geom_pos",
    "geom_quat",
    "jnt_type",
    "jnt_pos",
    "jnt_axis",
    "jnt_range",
    "dof_damping",
    "dof_armature",
    "jnt_stiffness",
    "actuator_gear",
    "actuator_trnid",
    "actuator_ctrlrange",
    "site_pos",
    "site_size",
    "site_type",
    "sensor_type",
    "sensor_objid",
)


def compare_models(a: mujoco.MjModel, b: mujoco.MjModel, tol: float = 1e-6) -> list[str]:
    """Differences between two robot models in names and the fields the policies read."""
    out = []
    for kind, n in (
        ("body", "nbody"),
        ("joint", "njnt"),
        ("geom", "ngeom"),
        ("site", "nsite"),
        ("actuator", "nu"),
        ("sensor", "nsensor"),
    ):
        names_a = [getattr(a, kind)(i).name for i in range(getattr(a, n))]
        names_b = [getattr(b, kind)(i).name for i in range(getattr(b, n))]
        if names_a != names_b:
            out.append(f"{kind} names differ: {names_a} vs {names_b}")
    if out:
        return out
    for attr in _COMPARED:
        x, y = getattr(a, attr), getattr(b, attr)
        if x.shape != y.shape or not np.allclose(x, y, atol=tol, rtol=0):
            out.append(f"{attr} differs")
    return out
