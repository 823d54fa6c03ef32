"""Mutation operators: each changes what DERL's operator changes and nothing else, keeps the
design-space rules, and works on real Unimal-100 robots as well as on generated ones."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from modumorph.errors import ConfigError
from modumorph.robots import design_space as D
from modumorph.robots import mutations as M
from modumorph.robots.generate import generate_robot, load_robot
from modumorph.robots.genome import Genome, LimbGene
from tests.conftest import F1, shared_robot

JOINT_FIELDS = ("joint_axis", "joint_range", "gear")


@pytest.fixture(scope="module")
def base():
    """A generated robot with at least 5 limbs, a single limb and a pair."""
    for seed in range(100):
        robot = generate_robot(np.random.default_rng(seed), "base")
        groups = robot.genome.limb_list
        if robot.genome.num_limbs >= 5 and {1, 2} <= {len(g) for g in groups}:
            return robot
    raise AssertionError("no suitable base robot in 100 seeds")


def _limbs(genome: Genome) -> dict[int, LimbGene]:
    return dict(genome.by_idx)


def _without(limb: LimbGene, *fields: str) -> LimbGene:
    """The limb with ``fields`` reset, to compare what must not change."""
    neutral = {"h": 0.0, "joint_axis": "", "joint_range": (), "gear": (), "btm_pos_at_btm": False}
    return replace(limb, **{f: neutral[f] for f in fields})


def _children(base, op: str, n: int = 4):
    return [M.mutate(base, op, np.random.default_rng(k)) for k in range(n)]


def _assert_inside(robot):
    assert D.check(robot.morphology()) == [], robot.name


def test_grow_limb_adds_one_group(base):
    for child in _children(base, "grow_limb"):
        old, new = base.genome, child.genome
        added = new.num_limbs - old.num_limbs
        assert added in (1, 2)
        assert new.limbs[: old.num_limbs] == old.limbs  # existing limbs untouched
        assert new.limb_list[:-1] == old.limb_list and len(new.limb_list[-1]) == added
        assert [limb.idx for limb in new.limbs[old.num_limbs :]] == list(
            range(old.limb_idx, old.limb_idx + added)
        )
        assert (new.torso_density, new.limb_density) == (old.torso_density, old.limb_density)
        assert (
            child.metadata["mutation_op"] == "grow_limb" and child.metadata["parent_id"] == "base"
        )
        _assert_inside(child)


def test_delete_limb_removes_a_leaf_group_and_keeps_indices(base):
    for child in _children(base, "delete_limb"):
        old, new = _limbs(base.genome), _limbs(child.genome)
        gone = set(old) - set(new)
        assert tuple(sorted(gone)) in base.genome.limb_list and set(new) < set(old)
        assert all(new[i] == old[i] for i in new)
        assert not any(old[i].parent == f"limb/{k}" for i in new for k in gone)
        assert child.genome.limb_idx == base.genome.limb_idx  # indices are never reused
        assert not any(
            p for p in child.genome.contact_pairs if {f"limb/{k}" for k in gone} & set(p)
        )
        _assert_inside(child)


def test_limb_params_changes_h_of_one_group(base):
    for child in _children(base, "limb_params"):
        old, new = _limbs(base.genome), _limbs(child.genome)
        assert set(old) == set(new)
        changed = {i for i in old if old[i].h != new[i].h}
        groups = [g for g in base.genome.limb_list if set(g) & changed]
        assert len(groups) <= 1 and (not groups or set(groups[0]) == changed)
        assert all(_without(old[i], "h") == _without(new[i], "h") for i in old)
        assert len({new[i].h for i in groups[0]}) == 1 if groups else True
        _assert_inside(child)  # positions, children and spawn height follow


def test_density_changes_only_densities(base):
    for child in _children(base, "density"):
        new = child.genome
        assert new.limbs == base.genome.limbs
        assert new.torso_density in D.DENSITIES and new.limb_density in D.DENSITIES
        _assert_inside(child)


@pytest.mark.parametrize(
    "op, fields",
    [("gear", ("gear",)), ("joint_angle", ("joint_range",)), ("dof", JOINT_FIELDS)],
)
def test_joint_ops_change_only_their_fields(base, op, fields):
    for child in _children(base, op):
        old, new = _limbs(base.genome), _limbs(child.genome)
        assert all(_without(old[i], *fields) == _without(new[i], *fields) for i in old)
        for group in base.genome.limb_list:  # both limbs of a pair share one draw
            assert len({tuple(getattr(new[i], f) for f in JOINT_FIELDS) for i in group}) == 1
        if op != "dof":
            assert all(old[i].joint_axis == new[i].joint_axis for i in old)
        assert child.genome.dof == child.morphology().dof
        _assert_inside(child)


def test_unknown_op_names_the_valid_ones(base):
    with pytest.raises(ConfigError, match="grow_limb, joint_angle, limb_params"):
        M.mutate(base, "shrink", np.random.default_rng(0))


def test_mutations_are_pure_and_deterministic(base):
    snapshot = base.genome
    a = M.random_mutation(base, np.random.default_rng(3), name="child")
    b = M.random_mutation(base, np.random.default_rng(3), name="child")
    assert base.genome == snapshot
    assert (a.xml, a.metadata) == (b.xml, b.metadata) and a.name == "child"
    assert a.metadata["mutation_op"] in D.MUTATION_OPS


def test_choose_op_follows_derl():
    rng = np.random.default_rng(0)
    limb = LimbGene(0, "torso/0", 0.2, 0, 180, "x", ((0, 30),), (150,), False)
    genome = M.new_genome(rng)

    def ops(n: int) -> set[str]:
        g = replace(genome, limbs=tuple(replace(limb, idx=i) for i in range(n)))
        return {M.choose_op(g, rng) for _ in range(300)}

    assert ops(0) == {"grow_limb"}
    assert "delete_limb" not in ops(2) and "grow_limb" in ops(2)
    assert "grow_limb" not in ops(10) and "delete_limb" in ops(10)


def test_growth_stops_at_ten_limbs():
    rng = np.random.default_rng(1)
    genome = M.new_genome(rng)
    for _ in range(200):
        genome = M.grow_limb_genome(genome, rng)
        assert genome.num_limbs <= D.MAX_LIMBS
    assert genome.num_limbs >= 9
    if genome.num_limbs == D.MAX_LIMBS:
        assert M.grow_limb_genome(genome, rng).limbs == genome.limbs


def test_real_robot_can_be_mutated():
    robot = load_robot(shared_robot(F1))
    assert D.check(robot.morphology()) == []
    for op in D.MUTATION_OPS:
        child = M.mutate(robot, op, np.random.default_rng(0))
        _assert_inside(child)
        changed = [
            limb.idx
            for limb in child.genome.limbs
            if robot.genome.by_idx.get(limb.idx, limb).h != limb.h
        ]
        # DERL's btm_pos bug is repaired on limbs that limb_params rebuilds, kept elsewhere.
        assert not any(child.genome.by_idx[i].btm_pos_at_btm for i in changed)
        assert child.genome.torso_z is None  # every mutation re-places the torso
