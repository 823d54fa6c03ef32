"""``design_space.check``: empty on generated and real robots, and each hand-made violation is
named. Real-file quirks are reported only with ``strict=True``."""

from __future__ import annotations

import collections
import re
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from modumorph.robots import design_space as D
from modumorph.robots.generate import generate_robot
from modumorph.robots.genome import Genome, LimbGene, build_spec, robot_from_genome
from modumorph.robots.morphology import load_morphology, morphology_from_xml
from tests.conftest import shared_suite


def _limb(idx: int, site: str, **kw) -> LimbGene:
    values = dict(h=0.2, theta=0, phi=180, joint_axis="x", joint_range=((0, 30),), gear=(150,))
    values.update(kw)
    return LimbGene(idx=idx, site=site, mirrored=False, **values)


def _chain(n: int, **kw) -> Genome:
    """n limbs straight down, each from the previous one's btm site: valid for n <= 10."""
    limbs = [_limb(0, "torso/0", **kw)] + [_limb(i, f"limb/btm/{i - 1}") for i in range(1, n)]
    return Genome("vertical", 800, 700, tuple(limbs), tuple((i,) for i in range(n)), limb_idx=n)


def _check(genome: Genome, **spec_kw) -> list[str]:
    if spec_kw:
        xml = build_spec(genome, **spec_kw).to_xml()
    else:
        xml = robot_from_genome(genome, "hand").xml
    return D.check(morphology_from_xml(xml, name="hand"))


def test_generated_robots_are_inside():
    for seed in range(8):
        robot = generate_robot(np.random.default_rng(seed), f"g-{seed}")
        assert D.check(robot.morphology()) == []
        strict = D.check(robot.morphology(), strict=True)
        assert all("<exclude>" in v for v in strict)  # the only quirk we keep from DERL


def test_hand_made_robot_inside():
    assert _check(_chain(3)) == []


def test_too_many_limbs():
    assert _check(_chain(11)) == ["11 limbs: at most 10 allowed"]


@pytest.mark.parametrize(
    "change, expected",
    [
        (dict(gear=(400,)), r"limbx/0: gear 400, expected one of \(150, 200, 250, 300\)"),
        (dict(joint_range=((-20, 20),)), r"limbx/0: range \(-20, 20\) deg is not one of"),
        (dict(h=0.25), r"limb/0: length h = 0.250"),
        (dict(phi=0), r"limb/0: polar angle 0.0 deg \(pointing up\)"),
        (dict(phi=120), r"limb/0: polar angle 11[89]\.\d deg, expected one of"),
        (dict(phi=90, theta=30), r"limb/0: azimuth 2\d\.\d deg is not on the 45-degree grid"),
        (dict(phi=90, theta=90), r"asymmetric: centre of mass"),
    ],
)
def test_limb_violations_are_named(change, expected):
    genome = _chain(2, **change)
    issues = _check(genome)
    assert any(re.search(expected, v) for v in issues), issues


def test_density_and_dynamics_violations():
    assert any("density 450" in v for v in _check(replace(_chain(2), limb_density=450)))
    assert any("torso/0: density 1200" in v for v in _check(replace(_chain(2), torso_density=1200)))
    xml = robot_from_genome(_chain(2), "hand").xml
    spec = mujoco.MjSpec.from_string(xml)
    spec.joint("limbx/0").damping[0] = 3.0
    issues = D.check(morphology_from_xml(spec.to_xml(), name="hand"))
    assert issues == ["limbx/0: damping/stiffness/armature 3/1/1, expected 1/1/1 (normal_joint)"]


def test_spawn_height_and_self_contact():
    genome = _chain(2)
    low = D.check(morphology_from_xml(build_spec(genome, torso_z=0.5).to_xml(), name="low"))
    assert len(low) == 1 and low[0].startswith("spawn clearance")
    # Two singles from the torso centre, straight down and 45 deg down towards +x: both on the
    # symmetry plane, but their capsules overlap next to the torso.
    both = replace(
        genome, limbs=(genome.limbs[0], _limb(1, "torso/0", phi=135)), limb_list=((0,), (1,))
    )
    issues = _check(both)
    assert any(v.startswith("self-contact at spawn: limb/0 overlaps limb/1") for v in issues)


def test_real_robots_pass_and_quirks_are_reported(capsys):
    paths = sorted(shared_suite("train").glob("xml/*.xml")) + sorted(
        shared_suite("test").glob("xml/*.xml")
    )
    quirks = collections.Counter()
    for path in paths:
        # Outside strict mode the quirks are not reported, and nothing else may be found.
        issues = D.check(load_morphology(path), strict=True)
        assert all("quirk" in issue for issue in issues), (path.name, issues)
        for issue in issues:
            quirks[re.sub(r"\d+", "N", issue.split(": ", 1)[-1])] += 1
    with capsys.disabled():
        print(f"\n{len(paths)} real robots inside the design space; strict quirks:")
        for issue, n in quirks.most_common():
            print(f"  {n:4d} x {issue}")
