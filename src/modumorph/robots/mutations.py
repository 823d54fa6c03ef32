"""DERL's mutation operators (docs/robots_generator.md, Mutation operators) on genomes and on generated robots.

Each ``*_genome`` operator is a pure function ``(genome, rng) -> genome``: it draws from the
explicit ``np.random.Generator`` only and returns a new genome, leaving the input untouched.
``mutate``/``random_mutation`` wrap them for :class:`GeneratedRobot` and rebuild the files.

Validity is DERL's (compile, look at qpos0 with filterparent disabled): the torso CoM must lie
exactly on the xz plane, and every contact must be a whitelisted pair (a limb with its parent,
the two limbs of a pair grown on one site, or a pair already whitelisted). DERL checks this
only in ``grow_limb``; ``limb_params`` here is checked too (see docs, deviations).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from modumorph.errors import ConfigError
from modumorph.robots import design_space as D
from modumorph.robots.genome import (
    TORSO,
    GeneratedRobot,
    Genome,
    LimbGene,
    contacts,
    name_pair,
    robot_from_genome,
    simulate,
)


def pick(rng: np.random.Generator, seq: Sequence):
    """A uniform choice that returns the element itself (``rng.choice`` makes numpy scalars)."""
    return seq[int(rng.integers(len(seq)))]


def _joint_params(rng: np.random.Generator, axes: str | None = None):
    """DERL ``_choose_joint_params``: axes, then one range and one gear per axis."""
    axes = pick(rng, D.JOINT_AXES) if axes is None else axes
    ranges, gears = [], []
    for _ in axes:
        ranges.append(tuple(pick(rng, D.JOINT_ANGLE_PAIRS)))
        gears.append(int(pick(rng, D.GEARS)))
    return axes, tuple(ranges), tuple(gears)


def new_genome(rng: np.random.Generator) -> Genome:
    """A torso without limbs (DERL ``_init_new_unimal``)."""
    return Genome(
        torso_mode=pick(rng, D.TORSO_MODES),
        torso_density=int(pick(rng, D.DENSITIES)),
        limb_density=int(pick(rng, D.DENSITIES)),
    )


def is_valid(genome: Genome, allowed: frozenset[tuple[str, str]] | None = None) -> bool:
    """DERL's grow-time test: exact CoM symmetry and no contact outside the whitelist."""
    allowed = genome.contact_pairs if allowed is None else allowed
    model, data = simulate(genome, filterparent=False)
    if data.subtree_com[1, 1] != 0.0:
        return False
    return contacts(model, data) <= allowed


# ------------------------------------------------------------------ grow_limb
def _choose_site(genome: Genome, rng: np.random.Generator) -> tuple[str, str, int] | None:
    site, site_class = pick(rng, genome.growth_sites())
    if site_class == "growth_site":
        n_add = int(rng.integers(1, 3))
    else:
        mirror = genome.mirror_of[site]
        if mirror < site and "torso" not in mirror:  # string order, as DERL
            site = mirror
        n_add = 2
    if n_add + genome.num_limbs > D.MAX_LIMBS:
        return None
    return site, site_class, n_add


def _same_orient(a: LimbGene, theta: int, phi: int) -> bool:
    """DERL ``is_same_orient``: equal angles, or both pointing straight up/down."""
    return (a.theta == theta and a.phi == phi) or (a.phi == phi and phi in (0, 180))


def _new_limbs(
    genome: Genome, site: str, site_class: str, n_add: int, rng: np.random.Generator
) -> list[LimbGene] | None:
    h = float(pick(rng, D.LIMB_HEIGHTS))
    axes, ranges, gears = _joint_params(rng)
    theta, phi = int(pick(rng, D.THETAS)), int(pick(rng, D.PHIS))
    if n_add == 2 and theta > 180:
        theta = 360 - theta  # a pair is the same whichever limb was drawn first
    if site != TORSO and "/mid/" in site:
        parent = genome.by_idx[int(site.rsplit("/", 1)[1])]
        if _same_orient(parent, theta, phi):
            return None
    k = genome.limb_idx

    def limb(idx: int, at: str, t: int) -> LimbGene:
        return LimbGene(
            idx=idx,
            site=at,
            h=h,
            theta=t,
            phi=phi,
            joint_axis=axes,
            joint_range=ranges,
            gear=gears,
            mirrored=n_add == 2,
        )

    if n_add == 1:
        return [limb(k, site, theta)]
    if site_class == "growth_site":
        if theta in (0, 180) or phi == 180:
            return None  # the reflected limb would coincide with the limb itself
        return [limb(k, site, theta), limb(k + 1, site, 360 - theta)]
    # On paired sites both limbs get the same (theta, phi): DERL does not reflect theta.
    return [limb(k, site, theta), limb(k + 1, genome.mirror_of[site], theta)]


def _obviously_asymmetric(new: list[LimbGene], site_class: str) -> bool:
    """Skip compiling candidates the CoM test must reject: only same-site pairs reflect."""
    if len(new) == 2 and site_class == "growth_site":
        return False
    limb = new[0]
    return not (limb.theta in (0, 180) or limb.phi == 180)


def grow_limb_genome(genome: Genome, rng: np.random.Generator) -> Genome:
    """Add one limb or a mirrored pair; up to 50 attempts, else the genome is unchanged."""
    for _ in range(D.GROW_ATTEMPTS):
        choice = _choose_site(genome, rng)
        if choice is None:
            continue
        site, site_class, n_add = choice
        new = _new_limbs(genome, site, site_class, n_add, rng)
        if new is None or _obviously_asymmetric(new, site_class):
            continue
        allowed = {name_pair(limb.parent, limb.name) for limb in new}
        if n_add == 2 and site_class == "growth_site":
            allowed.add(name_pair(new[0].name, new[1].name))
        mirror = genome.mirror_sites
        if n_add == 2:
            a, b = new[0].idx, new[1].idx
            for kind in ("mid", "btm"):
                sa, sb = f"limb/{kind}/{a}", f"limb/{kind}/{b}"
                mirror += ((sa, sb), (sb, sa))
        candidate = replace(
            genome,
            limbs=genome.limbs + tuple(new),
            limb_list=genome.limb_list + (tuple(limb.idx for limb in new),),
            mirror_sites=mirror,
            contact_pairs=genome.contact_pairs | allowed,
            limb_idx=genome.limb_idx + n_add,
            torso_z=None,
        )
        if is_valid(candidate):
            return candidate
    return replace(genome, torso_z=None)


# ------------------------------------------------------------------ other ops
def delete_limb_genome(genome: Genome, rng: np.random.Generator) -> Genome:
    """Remove a random group whose first limb has no children (indices are not reused)."""
    leaves = [g for g in genome.limb_list if not genome.children(f"limb/{g[0]}")]
    if not leaves:
        return genome
    group = pick(rng, leaves)
    gone = {f"limb/{i}" for i in group}
    gone_sites = {f"limb/{kind}/{i}" for i in group for kind in ("mid", "btm")}
    return replace(
        genome,
        limbs=tuple(limb for limb in genome.limbs if limb.name not in gone),
        limb_list=tuple(g for g in genome.limb_list if g != group),
        mirror_sites=tuple(p for p in genome.mirror_sites if p[0] not in gone_sites),
        contact_pairs=frozenset(p for p in genome.contact_pairs if not gone & set(p)),
        torso_z=None,
    )


def limb_params_genome(genome: Genome, rng: np.random.Generator) -> Genome:
    """New h for a random group (theta, phi kept); children move with their sites.

    Unlike DERL, the result must pass the grow-time validity test (no new self-contact);
    up to 50 draws, else the genome is unchanged. Corrects DERL's btm_pos bug.
    """
    if not genome.limbs:
        return genome
    for _ in range(D.GROW_ATTEMPTS):
        group = set(pick(rng, genome.limb_list))
        h = float(pick(rng, D.LIMB_HEIGHTS))
        limbs = tuple(
            replace(limb, h=h, btm_pos_at_btm=False) if limb.idx in group else limb
            for limb in genome.limbs
        )
        candidate = replace(genome, limbs=limbs, torso_z=None)
        if is_valid(candidate):
            return candidate
    return replace(genome, torso_z=None)


def density_genome(genome: Genome, rng: np.random.Generator) -> Genome:
    """Redraw the limb density (shared by all limbs) and the torso density."""
    limb_density = int(pick(rng, D.DENSITIES))
    torso_density = int(pick(rng, D.DENSITIES))
    return replace(genome, limb_density=limb_density, torso_density=torso_density, torso_z=None)


def _mutate_joints(
    genome: Genome,
    rng: np.random.Generator,
    change: Callable[[LimbGene, tuple], LimbGene],
    new_axes: bool,
) -> Genome:
    """DERL ``mutate_joint``: all groups with probability 1/2, else one random group."""
    if not genome.limbs:
        return genome
    mutate_all = bool(rng.integers(2))
    groups = genome.limb_list if mutate_all else (pick(rng, genome.limb_list),)
    updates: dict[int, LimbGene] = {}
    for group in groups:
        first = genome.by_idx[group[0]]
        params = _joint_params(rng, None if new_axes else first.joint_axis)
        for i in group:
            updates[i] = change(genome.by_idx[i], params)
    limbs = tuple(updates.get(limb.idx, limb) for limb in genome.limbs)
    return replace(genome, limbs=limbs, torso_z=None)


def gear_genome(genome: Genome, rng: np.random.Generator) -> Genome:
    """New gears, same axes and ranges."""
    return _mutate_joints(genome, rng, lambda limb, p: replace(limb, gear=p[2]), False)


def joint_angle_genome(genome: Genome, rng: np.random.Generator) -> Genome:
    """New joint ranges, same axes and gears."""
    return _mutate_joints(genome, rng, lambda limb, p: replace(limb, joint_range=p[1]), False)


def dof_genome(genome: Genome, rng: np.random.Generator) -> Genome:
    """New axis set with new ranges and gears (the hinge anchor is unchanged)."""
    return _mutate_joints(
        genome,
        rng,
        lambda limb, p: replace(limb, joint_axis=p[0], joint_range=p[1], gear=p[2]),
        True,
    )


GENOME_OPS: dict[str, Callable[[Genome, np.random.Generator], Genome]] = {
    "grow_limb": grow_limb_genome,
    "joint_angle": joint_angle_genome,
    "limb_params": limb_params_genome,
    "dof": dof_genome,
    "density": density_genome,
    "gear": gear_genome,
    "delete_limb": delete_limb_genome,
}
assert tuple(GENOME_OPS) == D.MUTATION_OPS


def choose_op(genome: Genome, rng: np.random.Generator) -> str:
    """DERL ``choose_mutation``: uniform over the ops that make sense for this robot."""
    ops = list(D.MUTATION_OPS)
    if genome.num_limbs >= D.MAX_LIMBS:
        ops.remove("grow_limb")
    if genome.num_limbs <= 2:
        ops.remove("delete_limb")
    if genome.num_limbs == 0:
        ops = ["grow_limb"]
    return pick(rng, ops)


def mutate_genome(genome: Genome, op: str, rng: np.random.Generator) -> Genome:
    try:
        fn = GENOME_OPS[op]
    except KeyError:
        raise ConfigError(
            f"unknown mutation op {op!r}; valid ops: {', '.join(D.MUTATION_OPS)}"
        ) from None
    return fn(genome, rng)


# ------------------------------------------------------------------ robots
def mutate(
    robot: GeneratedRobot, op: str, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Apply one named operator; the child keeps the parent's name unless ``name`` is given."""
    genome = mutate_genome(robot.genome, op, rng)
    return robot_from_genome(genome, name or robot.name, parent_id=robot.name, mutation_op=op)


def random_mutation(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Apply one operator chosen as DERL's evolution does."""
    return mutate(robot, choose_op(robot.genome, rng), rng, name=name)


def grow_limb(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Add a limb or a mirrored pair (unchanged if 50 attempts fail)."""
    return mutate(robot, "grow_limb", rng, name=name)


def delete_limb(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Remove a random leaf group (a single limb or a pair)."""
    return mutate(robot, "delete_limb", rng, name=name)


def limb_params(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Redraw h of one random group."""
    return mutate(robot, "limb_params", rng, name=name)


def density(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Redraw the torso density and the shared limb density."""
    return mutate(robot, "density", rng, name=name)


def gear(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Redraw the gears of one group, or of all groups (probability 1/2)."""
    return mutate(robot, "gear", rng, name=name)


def joint_angle(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Redraw the joint ranges of one group, or of all groups (probability 1/2)."""
    return mutate(robot, "joint_angle", rng, name=name)


def dof(
    robot: GeneratedRobot, rng: np.random.Generator, *, name: str | None = None
) -> GeneratedRobot:
    """Redraw the joint axes (with ranges and gears) of one group, or of all groups."""
    return mutate(robot, "dof", rng, name=name)
