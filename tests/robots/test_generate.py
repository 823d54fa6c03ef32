"""Generated robots: reproducible files, one loader with real robots, and the design-space rules
checked on compiled models (what envs and policies read), not on our own bookkeeping."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from modumorph.errors import ConfigError, ModumorphError
from modumorph.robots import design_space as D
from modumorph.robots.generate import (
    compare_models,
    generate_robot,
    generate_suite,
    load_robot,
    write_robot,
)
from modumorph.robots.genome import build_spec, robot_from_genome, spawn_height
from modumorph.robots.morphology import load_morphology
from tests.conftest import F1, F3, UNIMALS, shared_robot


def _compiled(xml: str, *, filterparent: bool = False):
    spec = mujoco.MjSpec.from_string(xml)
    spec.compiler.discardvisual = True
    if filterparent:
        spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="module")
def robots():
    seeds = np.random.SeedSequence(11).spawn(30)
    return [generate_robot(np.random.default_rng(s), f"t-{i}") for i, s in enumerate(seeds)]


def _files(suite: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(suite)): p.read_bytes() for p in sorted(suite.rglob("*")) if p.is_file()
    }


def test_same_seed_gives_identical_files(tmp_path):
    a = generate_suite(tmp_path / "a", 3, seed=5)
    generate_suite(tmp_path / "b", 3, seed=5)
    generate_suite(tmp_path / "c", 3, seed=6)
    generate_suite(tmp_path / "d", 2, seed=5)
    assert [p.name for p in a] == ["gen-5-0.xml", "gen-5-1.xml", "gen-5-2.xml"]
    files_a = _files(tmp_path / "a")
    assert len(files_a) == 6
    assert files_a == _files(tmp_path / "b")
    assert files_a["xml/gen-5-0.xml"] != _files(tmp_path / "c")["xml/gen-6-0.xml"]
    # Robot i depends on (seed, i) only, not on how many robots were asked for.
    files_d = _files(tmp_path / "d")
    assert all(files_a[k] == v for k, v in files_d.items())


def test_names_and_arguments_are_checked(tmp_path):
    with pytest.raises(ConfigError, match="prefix"):
        generate_suite(tmp_path, 1, seed=0, prefix="a.b")
    with pytest.raises(ConfigError, match="count"):
        generate_suite(tmp_path, -1, seed=0)
    with pytest.raises(ModumorphError, match="robot name"):
        generate_robot(np.random.default_rng(0), "bad.name")


def test_write_is_atomic_and_in_suite_layout(tmp_path, robots):
    path = write_robot(robots[0], tmp_path)
    assert path == tmp_path / "xml" / "t-0.xml"
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == ["t-0.json", "t-0.xml"]
    assert json.loads((tmp_path / "metadata" / "t-0.json").read_text()) == robots[0].metadata


def test_generated_files_load_like_real_ones(tmp_path, robots):
    for robot in robots:
        morph = load_morphology(write_robot(robot, tmp_path))  # suite layout: metadata required
        meta = robot.metadata
        assert (morph.num_limbs, morph.dof) == (meta["num_limbs"], meta["dof"])
        assert morph.limbs[0].name == "torso/0"
        assert {limb.name for limb in morph.limbs[1:]} == {
            f"limb/{k}" for k in meta["limb_metadata"]
        }
        assert meta["symmetric_limbs"] == [g for g in meta["limb_list"] if len(g) == 2]
        model, _ = _compiled(robot.xml)
        sensors = [model.sensor(i).name for i in range(model.nsensor)]
        bodies = [model.body(b).name for b in range(1, model.nbody)]
        assert sensors == ["torso_accel", "torso_gyro", "torso_vel", "unimal_am", *bodies]
        joints = [model.joint(j).name for j in range(1, model.njnt)]
        assert [model.actuator(a).name for a in range(model.nu)] == joints
        assert model.opt.timestep == 0.005 and model.opt.disableflags & 1024  # filterparent off


def test_design_space_rules_hold_on_compiled_robots(robots):
    pairs = {tuple(p) for p in D.JOINT_ANGLE_PAIRS}
    for robot in robots:
        g = robot.genome
        assert 2 <= g.num_limbs <= D.MAX_LIMBS
        assert g.torso_density in D.DENSITIES and g.limb_density in D.DENSITIES
        for limb in g.limbs:
            assert limb.h in D.LIMB_HEIGHTS and limb.theta in D.THETAS and limb.phi in D.PHIS
            assert limb.joint_axis in D.JOINT_AXES
            assert set(limb.joint_range) <= pairs and set(limb.gear) <= set(D.GEARS)
        model, data = _compiled(robot.xml)
        assert data.subtree_com[1, 1] == 0.0  # exact, as DERL requires
        assert np.allclose(
            np.degrees(model.jnt_range[1:]),
            [r for limb in g.document_order() for r in limb.joint_range],
            atol=1e-9,
        )
        tips = [s for s in range(model.nsite) if "/btm_pos/" in model.site(s).name]
        assert abs(data.site_xpos[tips, 2].min() - D.FLOOR_OFFSET) < 0.005 + 1e-9
        limbs = [g_ for g_ in range(model.ngeom) if model.geom(g_).name.startswith("limb/")]
        ends = [
            data.geom_xpos[i] + s * data.geom_xmat[i].reshape(3, 3)[:, 2] * model.geom_size[i, 1]
            for i in limbs
            for s in (-1, 1)
        ]
        lowest_surface = min(e[2] for e in ends) - D.LIMB_RADIUS  # a horizontal limb's underside
        assert lowest_surface >= D.FLOOR_OFFSET - D.LIMB_RADIUS - 0.005 - 1e-9
        # No overlap at spawn in the training setting (filterparent on, the file's excludes).
        model, data = _compiled(robot.xml, filterparent=True)
        assert not np.any(data.contact.dist[: data.ncon] < -D.PENETRATION)
        # The analytic spawn rule agrees with MuJoCo's site positions (torso at the origin).
        at_origin = build_spec(g, visual=False).compile()
        d0 = mujoco.MjData(at_origin)
        mujoco.mj_forward(at_origin, d0)
        lowest = d0.site_xpos[tips, 2].min()
        assert spawn_height(g) == round(-lowest + D.FLOOR_OFFSET, 2) == model.body_pos[1, 2]


def test_mirrored_pairs_follow_derl(robots):
    seen_same_site = seen_paired_sites = False
    for robot in robots:
        g = robot.genome
        for group in g.limb_list:
            if len(group) == 1:
                limb = g.by_idx[group[0]]
                assert limb.theta in (0, 180) or limb.phi == 180  # on the symmetry plane
                assert limb.site_class == "growth_site"
                continue
            a, b = (g.by_idx[i] for i in group)
            assert b.idx == a.idx + 1 and a.mirrored and b.mirrored and a.h == b.h
            assert (a.joint_axis, a.joint_range, a.gear) == (b.joint_axis, b.joint_range, b.gear)
            if a.site == b.site:  # a pair on one growth site: reflected azimuth
                seen_same_site = True
                assert a.theta in (45, 90, 135) and b.theta == 360 - a.theta and a.phi != 180
            else:  # on paired sites: the same orientation, never reflected
                seen_paired_sites = True
                assert g.mirror_of[a.site] == b.site and (a.theta, a.phi) == (b.theta, b.phi)
    assert seen_same_site and seen_paired_sites


def test_joint_axes_are_the_capsule_frame(robots):
    for robot in robots[:10]:
        model, data = _compiled(robot.xml)
        for j in range(1, model.njnt):
            g = model.body_geomadr[model.jnt_bodyid[j]]
            col = data.geom_xmat[g].reshape(3, 3)[:, "xy".index(model.joint(j).name[4])]
            assert np.abs(model.jnt_axis[j] - col).max() < 1e-4


def test_xml_keeps_full_precision(robots):
    # MuJoCo's default writer rounds to 6 digits (60 deg -> 1.0472 rad); ours must not.
    robot = robots[0]
    model, _ = _compiled(robot.xml)
    again = build_spec(robot.genome, torso_z=model.body_pos[1, 2]).compile()
    assert compare_models(model, again, tol=0.0) == []


def test_round_trip_through_files(tmp_path, robots):
    for robot in robots[:5]:
        back = load_robot(write_robot(robot, tmp_path))
        assert back.genome == robot.genome
        assert robot_from_genome(back.genome, robot.name).xml == robot.xml


@pytest.mark.parametrize("name", [F1, F3])
def test_reconstructed_real_robot_rebuilds_the_same_model(name):
    path = shared_robot(name)
    robot = load_robot(path)  # raises unless the rebuilt MJCF compiles to the same model
    g = robot.genome
    if name == F1:
        assert [limb.idx for limb in g.limbs] == [0, 1, 4, 5, 6, 7, 8]
        assert g.symmetric_limbs == [[5, 6], [7, 8]]
        assert (g.by_idx[7].site, g.by_idx[7].theta, g.by_idx[8].theta) == ("limb/btm/5", 180, 180)
        assert g.by_idx[0].btm_pos_at_btm and not g.by_idx[4].btm_pos_at_btm
    real = mujoco.MjModel.from_xml_path(str(path))
    ours = build_spec(g, torso_z=g.torso_z).compile()
    assert compare_models(real, ours) == []
    assert (real.dof_damping[6:] == 1).all() and (real.dof_armature[6:] == 1).all()


def test_every_tenth_real_robot_reconstructs():
    paths = sorted((UNIMALS / "train" / "xml").glob("*.xml"))[::10]
    paths += sorted((UNIMALS / "test" / "xml").glob("*.xml"))[::10]
    if not paths:
        pytest.skip(f"real Unimal-100 robots not available ({UNIMALS} is absent)")
    for path in paths:
        robot = load_robot(path)
        assert robot.genome.num_limbs == robot.metadata["num_limbs"]
        assert robot.genome.dof == robot.metadata["dof"]
