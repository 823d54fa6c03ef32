"""Kinematics/dynamics variants: each changes exactly one quantity on every element, keeps the
limb tree consistent, and is reproducible. Compared on compiled models, since that is what the
env and the context read."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from modumorph.errors import ConfigError, ModumorphError, RobotFileError
from modumorph.robots import geometry as G
from modumorph.robots import variations as V
from modumorph.robots.morphology import morphology_from_xml
from tests.conftest import F1, F3, shared_robot

F2 = "floor-1409-9-9-01-14-34-07"
# Diagonal limbs, pairs hanging on one site, children 0.1 apart on a limb: the hardest file for
# limb_params (touching limbs, contact rejection).
TRICKY = "vt-1409-10-1-02-22-33-21"
# A robot where about half of the length draws make limbs intersect (and must be redrawn).
CROWDED = "vt-5506-3-17-02-18-33-45"

# A hand-made UNIMAL robot, numbers worked out with DERL's rules (design space 1.2, r = 0.05):
# limb/0 down from the torso (h 0.2); limb/3 on mid/0 pointing back-down (θ 180, φ 135, h 0.3);
# the pair limb/1, limb/2 on the torso along ±y (h 0.3); the pair limb/4, limb/5 on btm/1, btm/2
# along +x (h 0.2). Lowest btm_pos: limb/3's tip at z = -0.57, so the torso sits at 0.77.
TINY_BODY = """
    <body name="torso/0" pos="0 0 0.77">
      <joint name="root" type="free" class="free"/>
      <site name="root" class="imu_vel"/>
      <geom name="torso/0" type="sphere" size="0.1" density="800"/>
      <site name="torso/0" class="growth_site" pos="0 0 0"/>
      <site name="torso/btm_pos/0" class="btm_pos_site" pos="0 0 -0.1"/>
      <site name="torso/touch/0" class="touch_site" size="0.11"/>
      <body name="limb/0" pos="0.0 0.0 -0.1">
        <joint name="limbx/0" type="hinge" class="normal_joint" range="-45 45" pos="0.0 0.0 0.05" axis="1.0 0.0 0.0"/>
        <joint name="limby/0" type="hinge" class="normal_joint" range="-30 30" pos="0.0 0.0 0.05" axis="0.0 1.0 0.0"/>
        <geom name="limb/0" type="capsule" fromto="0.0 0.0 0.0 0.0 0.0 -0.25" size="0.05" density="600"/>
        <site name="limb/mid/0" class="growth_site" pos="0.0 0.0 -0.15"/>
        <site name="limb/btm/0" class="growth_site" pos="0.0 0.0 -0.25"/>
        <site name="limb/btm_pos/0" class="btm_pos_site" pos="0.0 0.0 -0.3"/>
        <site name="limb/touch/0" class="touch_site" size="0.060000000000000005" fromto="0.0 0.0 0.0 0.0 0.0 -0.25" type="capsule"/>
        <body name="limb/3" pos="-0.04 0.0 -0.19">
          <joint name="limbx/3" type="hinge" class="normal_joint" range="-30 0" pos="0.04 0.0 0.04" axis="0.7071 0.0 -0.7071"/>
          <geom name="limb/3" type="capsule" fromto="0.0 0.0 0.0 -0.25 0.0 -0.25" size="0.05" density="600"/>
          <site name="limb/mid/3" class="growth_site" pos="-0.14 0.0 -0.14"/>
          <site name="limb/btm/3" class="growth_site" pos="-0.25 0.0 -0.25"/>
          <site name="limb/btm_pos/3" class="btm_pos_site" pos="-0.28 0.0 -0.28"/>
          <site name="limb/touch/3" class="touch_site" size="0.060000000000000005" fromto="0.0 0.0 0.0 -0.25 0.0 -0.25" type="capsule"/>
        </body>
      </body>
      <body name="limb/1" pos="0.0 0.1 0.0">
        <joint name="limbx/1" type="hinge" class="normal_joint" range="0 60" pos="0.0 -0.05 0.0" axis="1.0 0.0 0.0"/>
        <geom name="limb/1" type="capsule" fromto="0.0 0.0 0.0 0.0 0.35 0.0" size="0.05" density="600"/>
        <site name="limb/mid/1" class="mirror_growth_site" pos="0.0 0.2 0.0"/>
        <site name="limb/btm/1" class="mirror_growth_site" pos="0.0 0.35 0.0"/>
        <site name="limb/btm_pos/1" class="btm_pos_site" pos="0.0 0.4 0.0"/>
        <site name="limb/touch/1" class="touch_site" size="0.060000000000000005" fromto="0.0 0.0 0.0 0.0 0.35 0.0" type="capsule"/>
        <body name="limb/4" pos="0.05 0.35 0.0">
          <joint name="limby/4" type="hinge" class="normal_joint" range="-30 30" pos="-0.05 0.0 0.0" axis="0.0 1.0 0.0"/>
          <geom name="limb/4" type="capsule" fromto="0.0 0.0 0.0 0.25 0.0 0.0" size="0.05" density="600"/>
          <site name="limb/mid/4" class="mirror_growth_site" pos="0.15 0.0 0.0"/>
          <site name="limb/btm/4" class="mirror_growth_site" pos="0.25 0.0 0.0"/>
          <site name="limb/btm_pos/4" class="btm_pos_site" pos="0.3 0.0 0.0"/>
          <site name="limb/touch/4" class="touch_site" size="0.060000000000000005" fromto="0.0 0.0 0.0 0.25 0.0 0.0" type="capsule"/>
        </body>
      </body>
      <body name="limb/2" pos="0.0 -0.1 0.0">
        <joint name="limbx/2" type="hinge" class="normal_joint" range="0 60" pos="0.0 0.05 0.0" axis="1.0 0.0 0.0"/>
        <geom name="limb/2" type="capsule" fromto="0.0 0.0 0.0 0.0 -0.35 0.0" size="0.05" density="600"/>
        <site name="limb/mid/2" class="mirror_growth_site" pos="0.0 -0.2 0.0"/>
        <site name="limb/btm/2" class="mirror_growth_site" pos="0.0 -0.35 0.0"/>
        <site name="limb/btm_pos/2" class="btm_pos_site" pos="0.0 -0.4 0.0"/>
        <site name="limb/touch/2" class="touch_site" size="0.060000000000000005" fromto="0.0 0.0 0.0 0.0 -0.35 0.0" type="capsule"/>
        <body name="limb/5" pos="0.05 -0.35 0.0">
          <joint name="limby/5" type="hinge" class="normal_joint" range="-30 30" pos="-0.05 0.0 0.0" axis="0.0 1.0 0.0"/>
          <geom name="limb/5" type="capsule" fromto="0.0 0.0 0.0 0.25 0.0 0.0" size="0.05" density="600"/>
          <site name="limb/mid/5" class="mirror_growth_site" pos="0.15 0.0 0.0"/>
          <site name="limb/btm/5" class="mirror_growth_site" pos="0.25 0.0 0.0"/>
          <site name="limb/btm_pos/5" class="btm_pos_site" pos="0.3 0.0 0.0"/>
          <site name="limb/touch/5" class="touch_site" size="0.060000000000000005" fromto="0.0 0.0 0.0 0.25 0.0 0.0" type="capsule"/>
        </body>
      </body>
    </body>"""
TINY_GEARS = {
    "limbx/0": 150, "limby/0": 200, "limbx/3": 250, "limbx/1": 300,
    "limby/4": 150, "limbx/2": 300, "limby/5": 150,
}  # fmt: skip
TINY_BODIES = ["torso/0", "limb/0", "limb/3", "limb/1", "limb/4", "limb/2", "limb/5"]
TINY_MOTORS = "".join(
    f'    <motor joint="{j}" gear="{g}" name="{j}"/>\n' for j, g in TINY_GEARS.items()
)
TINY_TOUCH = "".join(
    '    <touch name="{}" site="{}/touch/{}"/>\n'.format(b, *b.split("/")) for b in TINY_BODIES
)
TINY_XML = (
    """<?xml version='1.0' encoding='UTF-8'?>
<!-- hand-made UNIMAL-style test robot -->
<mujoco model="unimal">
  <compiler angle="degree"/>
  <option timestep=".005">
    <flag filterparent="disable"/>
  </option>
  <default>
    <motor ctrlrange="-1 1" ctrllimited="true"/>
    <default class="normal_joint">
      <joint type="hinge" damping="1" stiffness="1" armature="1" limited="true" range="-120 120" solimplimit="0 0.99 0.01"/>
    </default>
    <default class="free">
      <joint limited="false" damping="0" armature="0" stiffness="0"/>
    </default>
    <default class="growth_site"><site size="1e-6 1e-6 1e-6"/></default>
    <default class="mirror_growth_site"><site size="1e-6 1e-6 1e-6"/></default>
    <default class="btm_pos_site"><site size="1e-6 1e-6 1e-6"/></default>
    <default class="imu_vel"><site type="box" size="0.05" rgba="1 0 0 1"/></default>
    <default class="touch_site"><site group="3" rgba="0 0 1 .3"/></default>
    <geom type="capsule" condim="3" friction="0.7 0.1 0.1"/>
  </default>
  <worldbody>"""
    + TINY_BODY
    + """
  </worldbody>
  <actuator>
"""
    + TINY_MOTORS
    + """  </actuator>
  <sensor>
    <accelerometer name="torso_accel" site="root"/>
    <gyro name="torso_gyro" site="root"/>
    <velocimeter name="torso_vel" site="root"/>
    <subtreeangmom name="unimal_am" body="torso/0"/>
"""
    + TINY_TOUCH
    + """  </sensor>
  <contact/>
</mujoco>
"""
)
TINY_META = {"symmetric_limbs": [[1, 2], [4, 5]], "dof": 7, "num_limbs": 6}


def _suite(root, robots: dict[str, str], metadata: dict = TINY_META):
    for name, xml in robots.items():
        _suite_add(root, name, xml, metadata)
    return root


@pytest.fixture
def tiny(tmp_path):
    return _suite(tmp_path / "suite", {"tiny": TINY_XML}) / "xml" / "tiny.xml"


@pytest.fixture(params=["tiny", F1, F3])
def robot(request, tiny):
    return tiny if request.param == "tiny" else shared_robot(request.param)


def _model(xml: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(xml)


# Compiled quantities and the parameter allowed to change them.
FIELDS = {
    "dof_armature": "armature",
    "dof_damping": "damping",
    "body_mass": "density",
    "body_inertia": "density",
    "actuator_gear": "gear",
    "jnt_range": "joint_angle",
    "body_pos": "limb_params",
    "body_ipos": "limb_params",
    "geom_size": "limb_params",
    "geom_pos": "limb_params",
    "site_pos": "limb_params",
    "geom_quat": None,
    "jnt_axis": None,
    "jnt_pos": None,
    "jnt_stiffness": None,
    "geom_friction": None,
}


def _assert_only(parameter: str, old: mujoco.MjModel, new: mujoco.MjModel) -> None:
    for field, owner in FIELDS.items():
        if owner != parameter and not (parameter == "limb_params" and field.startswith("body_")):
            assert np.array_equal(getattr(old, field), getattr(new, field)), field


def test_parameter_names():
    assert V.PARAMETERS == ("armature", "density", "damping", "gear", "limb_params", "joint_angle")
    assert set(V.KINEMATICS) | set(V.DYNAMICS) == set(V.PARAMETERS)
    assert {V.group_of(p) for p in V.KINEMATICS} == {"kinematics"}
    assert {V.group_of(p) for p in V.DYNAMICS} == {"dynamics"}


@pytest.mark.parametrize("parameter", V.DYNAMICS)
def test_dynamics_change_that_quantity_everywhere_and_nothing_else(robot, parameter):
    original = robot.read_text()
    variant = V.make_variant(robot, parameter, 0, seed=0)
    old, new = _model(original), _model(variant.xml)
    _assert_only(parameter, old, new)
    changes = variant.metadata["changes"]
    if parameter in ("armature", "damping"):
        values = getattr(old, f"dof_{parameter}"), getattr(new, f"dof_{parameter}")
        assert np.array_equal(values[0][:6], values[1][:6])  # the torso's free joint is kept
        ratio = values[1][6:] / values[0][6:]
        assert np.all(ratio != 1) and np.all((ratio >= 0.4999) & (ratio <= 2.0001))
        assert len(changes) == old.njnt - 1
    elif parameter == "density":
        ratio = new.body_mass[1:] / old.body_mass[1:]  # every token body, the torso included
        assert np.all(ratio != 1)
        assert len(changes) == old.nbody - 1
        for name, (before, after) in changes.items():
            assert 500 <= after <= 1000 and after != before
            body = old.body(name).id
            assert ratio[body - 1] == pytest.approx(after / before)
    else:
        assert np.all(new.actuator_gear[:, 0] != old.actuator_gear[:, 0])
        assert np.all((new.actuator_gear[:, 0] >= 150) & (new.actuator_gear[:, 0] <= 300))
        assert len(changes) == old.nu
    # The file is edited in place: exactly one line per changed element differs.
    diff = [
        a for a, b in zip(original.splitlines(), variant.xml.splitlines(), strict=True) if a != b
    ]
    assert len(diff) == len(changes)


def test_joint_angle_resamples_every_hinge_from_derl_pairs(robot):
    old = _model(robot.read_text())
    variant = V.make_variant(robot, "joint_angle", 1, seed=3)
    new = _model(variant.xml)
    _assert_only("joint_angle", old, new)
    degrees = np.round(np.degrees(new.jnt_range[1:])).astype(int)
    assert np.allclose(np.radians(degrees), new.jnt_range[1:])
    assert {tuple(r) for r in degrees} <= set(V.JOINT_ANGLE_PAIRS)
    assert degrees.min() >= -90 and degrees.max() <= 90
    assert np.all(np.any(new.jnt_range[1:] != old.jnt_range[1:], axis=1))
    for a, b in variant.metadata["symmetric_limbs"]:
        for axis in "xy":
            ja, jb = f"limb{axis}/{a}", f"limb{axis}/{b}"
            if mujoco.mj_name2id(new, mujoco.mjtObj.mjOBJ_JOINT, ja) >= 0:
                assert np.array_equal(new.joint(ja).range, new.joint(jb).range)


def _limb_h(model, name) -> float:
    return 2 * model.geom(name).size[1] - model.geom(name).size[0]


@pytest.mark.parametrize("k", [0, 3])
def test_limb_params_keeps_the_tree_consistent(robot, k):
    old = _model(robot.read_text())
    variant = V.make_variant(robot, "limb_params", k, seed=0)
    new = _model(variant.xml)
    _assert_only("limb_params", old, new)
    before, after = G.read_limbs(old), G.read_limbs(new)
    assert list(before) == list(after)
    for name, limb in after.items():
        ref = before[name]
        assert (limb.theta, limb.phi, limb.radius) == (ref.theta, ref.phi, ref.radius)
        assert limb.attach_site == ref.attach_site
        assert min(abs(limb.h - v) for v in V.LIMB_H_VALUES) < 0.01
        assert abs(limb.h - ref.h) > 0.05  # every limb changed its length
        u, r, h = limb.direction, limb.radius, limb.h
        for kind, dist in (("mid", r + h / 2), ("btm", r + h), ("btm_pos", 2 * r + h)):
            site = new.site(f"limb/{kind}/{limb.index}").pos
            assert np.allclose(site, dist * u, atol=0.0075), (name, kind)
        # The child sits on its parent's site, at the parent's radius along its own direction.
        parent_r = new.geom_size[new.body_geomadr[limb.parent], 0]
        expected = new.site(limb.attach_site).pos + parent_r * u
        assert np.allclose(new.body(name).pos, expected, atol=0.0075), name
    for a, b in variant.metadata["symmetric_limbs"]:
        assert _limb_h(new, f"limb/{a}") == _limb_h(new, f"limb/{b}")
    data = mujoco.MjData(new)
    mujoco.mj_forward(new, data)
    tips = [s for s in range(new.nsite) if "btm_pos" in new.site(s).name]
    assert data.site_xpos[tips, 2].min() == pytest.approx(0.2, abs=0.0051)  # spawn clearance
    assert variant.metadata["torso_z"][1] == pytest.approx(new.body("torso/0").pos[2])
    assert abs(data.subtree_com[1, 1]) < 1e-12  # still mirror-symmetric, as DERL requires
    assert not G.self_contacts(new, G.CONTACT_DEPTH_TOL)


@pytest.mark.parametrize("name", [TRICKY, CROWDED])
def test_limb_params_on_tight_robots_avoids_intersections(name):
    variants = V.make_variants(shared_robot(name), "limb_params", 4, seed=0)
    assert len({v.xml for v in variants}) == 4
    for variant in variants:
        assert not G.self_contacts(_model(variant.xml), G.CONTACT_DEPTH_TOL)


@pytest.mark.parametrize("name, z", [(F1, 0.65), (F2, 0.55), (F3, 0.6)])
def test_spawn_height_reproduces_the_real_files(name, z):
    assert G.spawn_height(_model(shared_robot(name).read_text())) == z


def test_spawn_height_of_the_hand_made_robot():
    assert G.spawn_height(_model(TINY_XML)) == 0.77
    assert G.self_contacts(_model(TINY_XML)) == set()


@pytest.mark.parametrize("parameter", V.PARAMETERS)
def test_reproducible_and_different_across_k_and_seed(tiny, parameter):
    first = V.make_variants(tiny, parameter, 4, seed=5)
    again = V.make_variant(tiny, parameter, 2, seed=5)
    assert again == first[2]  # byte-identical xml and equal metadata, whatever the call order
    assert len({v.xml for v in first}) == 4
    assert V.make_variant(tiny, parameter, 0, seed=6).xml != first[0].xml
    assert [v.name for v in first] == [f"tiny_{parameter}_{k}" for k in range(4)]
    for k, v in enumerate(first):
        morph = morphology_from_xml(v.xml, name=v.name, metadata=v.metadata)
        assert (morph.dof, morph.num_limbs) == (7, 6)
        assert v.metadata["variant_of"] == "tiny" and v.metadata["k"] == k
        assert v.metadata["seed"] == 5 and v.metadata["parameter"] == parameter
        assert v.metadata["symmetric_limbs"] == TINY_META["symmetric_limbs"]


def test_rng_is_stable_across_processes():
    """The stream is fixed by (seed, name, parameter, k) only: a hard-coded first draw."""
    draw = V.variant_rng(0, "floor-1409-1-6-01-07-43-16", "gear", 0).integers(1 << 30)
    assert draw == V.variant_rng(0, "floor-1409-1-6-01-07-43-16", "gear", 0).integers(1 << 30)
    assert draw != V.variant_rng(0, "floor-1409-1-6-01-07-43-16", "gear", 1).integers(1 << 30)
    assert draw == 215742217  # measured once; a change here re-draws every published variant


def test_mirror_pairs_are_found_without_metadata(tmp_path):
    (tmp_path / "tiny.xml").write_text(TINY_XML)
    variant = V.make_variant(tmp_path / "tiny.xml", "limb_params", 0, seed=0)
    assert variant.metadata["symmetric_limbs"] == TINY_META["symmetric_limbs"]
    assert (variant.metadata["dof"], variant.metadata["num_limbs"]) == (7, 6)


def test_mirror_pairs_of_a_real_robot_match_its_metadata(tmp_path):
    f3 = shared_robot(F3)
    (tmp_path / "f3.xml").write_text(f3.read_text())
    meta = json.loads((f3.parents[1] / "metadata" / f"{F3}.json").read_text())
    found = V.make_variant(tmp_path / "f3.xml", "joint_angle", 0, seed=0).metadata
    assert sorted(map(sorted, found["symmetric_limbs"])) == sorted(
        map(sorted, meta["symmetric_limbs"])
    )


def test_files_written_by_mjspec_vary_the_same_way(tmp_path):
    """pos/quat capsules, radians and <general> actuators (MjSpec.to_xml) give the same robot."""
    f3 = shared_robot(F3)
    other = tmp_path / f"{F3}.xml"
    other.write_text(mujoco.MjSpec.from_file(str(f3)).to_xml())
    for parameter in ("limb_params", "joint_angle", "gear"):
        a, b = V.make_variant(f3, parameter, 1, 2), V.make_variant(other, parameter, 1, 2)
        assert a.metadata["changes"] == b.metadata["changes"]
        ma, mb = _model(a.xml), _model(b.xml)
        for field in (
            "body_pos",
            "geom_size",
            "geom_pos",
            "site_pos",
            "jnt_range",
            "actuator_gear",
        ):
            assert np.allclose(getattr(ma, field), getattr(mb, field), atol=1e-5), field


def _suite_add(root, name, xml, meta):
    (root / "xml").mkdir(parents=True, exist_ok=True)
    (root / "metadata").mkdir(exist_ok=True)
    (root / "xml" / f"{name}.xml").write_text(xml)
    (root / "metadata" / f"{name}.json").write_text(json.dumps(meta))


def test_bad_inputs(tmp_path, tiny):
    with pytest.raises(
        ConfigError, match="armature, density, damping, gear, limb_params, joint_angle"
    ):
        V.make_variant(tiny, "stiffness", 0, seed=0)
    with pytest.raises(ConfigError, match="unknown variation parameter 'mass'"):
        V.vary_robot(tiny, ("gear", "mass"), 1, seed=0)
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="non-negative integer"):
            V.make_variant(tiny, "gear", bad, seed=0)
    with pytest.raises(ConfigError, match="seed"):
        V.make_variant(tiny, "gear", 0, seed=-3)
    with pytest.raises(RobotFileError, match="no such robot file"):
        V.make_variant(tmp_path / "missing.xml", "gear", 0, seed=0)
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><body")
    with pytest.raises(RobotFileError):
        V.make_variant(tmp_path / "broken.xml", "gear", 0, seed=0)
    bent = TINY_XML.replace(
        '<body name="limb/3" pos="-0.04 0.0 -0.19">', '<body name="limb/3" pos="-0.2 0.0 -0.19">'
    )
    (tmp_path / "bent.xml").write_text(bent)
    with pytest.raises(ModumorphError, match="does not hang on a site"):
        V.make_variant(tmp_path / "bent.xml", "limb_params", 0, seed=0)
    assert not (tmp_path / "out").exists()
