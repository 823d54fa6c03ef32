"""The arenas as MuJoCo sees them: geometry, start poses, and that in-place edits are physical."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from modumorph.envs import arenas
from modumorph.envs.tasks import TASK_NAMES, make_task
from modumorph.errors import RobotFileError

TORSO_Z = 0.5


def tiny_robot() -> mujoco.MjSpec:
    """A UNIMAL-shaped robot: free-jointed sphere torso 'torso/0' with one hinged leg."""
    spec = mujoco.MjSpec()
    torso = spec.worldbody.add_body(name="torso/0", pos=[0, 0, TORSO_Z])
    torso.add_freejoint(name="root")
    torso.add_geom(name="torso/0", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.1])
    leg = torso.add_body(name="limb/0", pos=[0, 0, -0.1])
    leg.add_joint(name="limbx/0", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[1, 0, 0], range=[-1, 1])
    leg.add_geom(
        name="limb/0",
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        size=[0.05, 0],
        fromto=[0, 0, 0, 0, 0, -0.25],
    )
    spec.add_actuator(name="limbx/0", target="limbx/0", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    return spec


def built(name, spec=None, seed=0, **overrides):
    from modumorph.envs.tasks import task_config

    spec = spec or tiny_robot()
    task = make_task(task_config(name, **overrides))
    task.build(spec, np.random.default_rng(seed))
    model = spec.compile()
    task.on_compile(model)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return task, model, data


def ray_down(model, data, x, y, z0=40.0):
    """z of the first static surface below (x, y), or None if the ray hits nothing."""
    geom = np.zeros(1, np.int32)
    torso = model.body("torso/0").id
    dist = mujoco.mj_ray(
        model, data, np.array([x, y, z0]), np.array([0.0, 0, -1]), None, 1, torso, geom
    )
    return None if dist < 0 else z0 - dist


def test_ft_floor_and_start_pose():
    task, m, d = built("ft")
    g = m.geom("floor/0").id
    np.testing.assert_allclose(m.geom_size[g], [100, 100, 1])
    assert ray_down(m, d, 99.0, -99.0) == pytest.approx(1.0)
    assert ray_down(m, d, 101.0, 0.0) is None
    np.testing.assert_allclose(d.xpos[m.body("torso/0").id], [0, 0, TORSO_Z + 1])
    assert task.file_torso_z == TORSO_Z


def test_incline_slab_geometry_and_start_pose():
    task, m, d = built("incline")
    a = math.radians(10)
    for x in (-70.0, -10.0, 0.0, 33.3, 70.0):
        z = ray_down(m, d, x, 5.0)
        assert z == pytest.approx(math.tan(a) * x + 1 / math.cos(a), abs=1e-9)
        assert task.surface_height(x) == pytest.approx(z, abs=1e-9)
    t = m.body("torso/0").id
    x0 = -math.cos(a) * 73
    np.testing.assert_allclose(d.xpos[t], [x0, 0, TORSO_Z + 1 - math.sin(a) * 73], atol=1e-12)
    # The torso is pitched with the slope: its x axis points uphill.
    x_axis = d.xmat[t].reshape(3, 3)[:, 0]
    np.testing.assert_allclose(x_axis, [math.cos(a), 0, math.sin(a)], atol=1e-12)
    # Its height above the surface is the file's height less (1/cos10 - 1) = 0.0154 m.
    assert task.torso_height(d) == pytest.approx(TORSO_Z - (1 / math.cos(a) - 1), abs=1e-9)


def test_exploration_walls_and_centre_start():
    _, m, d = built("exploration")
    np.testing.assert_allclose(m.geom_pos[m.geom("floor/0").id], [50, 0, 0])
    expected = {"front": (100.5, 0), "back": (-0.5, 0), "right": (50, 50.5), "left": (50, -50.5)}
    for side, (x, y) in expected.items():
        g = m.geom(f"boundary/{side}").id
        np.testing.assert_allclose(m.geom_pos[g], [x, y, 1])
        assert m.geom_size[g][2] == 2.0
    assert ray_down(m, d, 100.5, 10.0) == pytest.approx(3.0)  # wall top 2 m above the ground
    assert ray_down(m, d, 99.9, 49.9) == pytest.approx(1.0)
    np.testing.assert_allclose(d.xpos[m.body("torso/0").id], [50, 0, TORSO_Z + 1])


def test_vt_physics_hfield_holds_the_observation_matrix():
    task, m, d = built("vt", seed=3)
    grid = task.grid
    hid = m.hfield("terrain").id
    assert (m.hfield_nrow[hid], m.hfield_ncol[hid]) == (400, 1100)
    elevation = m.hfield_size[hid, 2]
    assert elevation == pytest.approx(2.2)
    data = m.hfield_data[m.hfield_adr[hid] : m.hfield_adr[hid] + 400 * 1100].reshape(400, 1100)
    assert data.min() >= 0 and data.max() <= 1
    np.testing.assert_allclose(data * elevation, grid.interior_view, atol=1e-5)
    # MuJoCo's surface at each cell centre is the matrix value (rows towards +y).
    rng = np.random.default_rng(1)
    r0, c0 = grid.interior[0].start, grid.interior[1].start
    for r, c in zip(rng.integers(1, 399, 200), rng.integers(1, 1099, 200), strict=True):
        x, y = grid.x0 + (c0 + c + 0.5) / 10, grid.y0 + (r0 + r + 0.5) / 10
        assert ray_down(m, d, x, y) == pytest.approx(grid.data[r0 + r, c0 + c], abs=1e-4)
    # A new episode rewrites the same hfield in place; physics follows.
    before = data.copy()
    task.reset(m, d, np.random.default_rng(99), 0.3)
    mujoco.mj_forward(m, d)
    assert not np.array_equal(before, data)
    np.testing.assert_allclose(data * elevation, grid.interior_view, atol=1e-5)
    x, y = grid.x0 + (c0 + 700.5) / 10, grid.y0 + (r0 + 123.5) / 10
    assert ray_down(m, d, x, y) == pytest.approx(grid.data[r0 + 123, c0 + 700], abs=1e-4)


def test_vt_robot_stands_on_the_start_flat():
    task, m, d = built("vt")
    for _ in range(400):
        mujoco.mj_step(m, d)
    t = m.body("torso/0").id
    # Sphere torso r=0.1 over a 0.35 m leg: it rests on the hfield, not through it.
    assert 1.0 < d.xpos[t][2] < 1.0 + TORSO_Z + 0.01
    assert d.ncon > 0


def test_obstacles_are_where_the_layout_says_and_move_on_reset():
    task, m, d = built("obstacles", seed=5)
    o = task.obstacles
    assert o["placed"].all()
    for i in range(0, 50, 7):
        x, y, _ = o["pos"][i]
        assert ray_down(m, d, x, y) == pytest.approx(5.1)  # 4 m box lifted 0.1 m off z = 1
    old = o["pos"].copy()
    task.reset(m, d, np.random.default_rng(6), 0.45)
    mujoco.mj_forward(m, d)
    new = task.obstacles
    assert not np.allclose(old, new["pos"])
    for i in range(50):
        x, y, _ = new["pos"][i]
        assert ray_down(m, d, x, y) == pytest.approx(5.1)
    # An old centre no longer covered by any new box reads the floor.
    lo, hi = (
        new["pos"][:, :2] - new["half_size"][:, :2],
        new["pos"][:, :2] + new["half_size"][:, :2],
    )
    free = [p for p in old[:, :2] if not np.any(np.all((p >= lo) & (p <= hi), axis=1))]
    assert free and ray_down(m, d, *free[0]) == pytest.approx(1.0)


def test_moved_obstacle_collides_at_its_new_footprint():
    """Collision (not only ray casts) must see the resized box: drop a ball near a corner."""
    spec = tiny_robot()
    ball = spec.worldbody.add_body(name="ball", pos=[0, 0, 10])
    ball.add_freejoint(name="ball")
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.05])
    task, m, d = built("obstacles", spec=spec, seed=8)
    task.reset(m, d, np.random.default_rng(9), 0.45)
    i = int(np.argmax(task.obstacles["half_size"][:, 0] * task.obstacles["half_size"][:, 1]))
    x, y, _ = task.obstacles["pos"][i]
    hx, hy, _ = task.obstacles["half_size"][i]
    adr = m.jnt_qposadr[m.joint("ball").id]
    d.qpos[adr : adr + 3] = (x + hx - 0.1, y + hy - 0.1, 5.5)
    mujoco.mj_forward(m, d)
    for _ in range(300):
        mujoco.mj_step(m, d)
    assert d.qpos[adr + 2] == pytest.approx(5.1 + 0.05, abs=0.01)


def test_parked_obstacles_have_no_collisions():
    task, m, d = built("obstacles")
    bodies, geoms = task._obstacle_ids
    active = np.ones(50, bool)
    active[:10] = False
    arenas.set_obstacles(
        m, bodies, geoms, task.obstacles["pos"], task.obstacles["half_size"], active
    )
    assert np.all(m.geom_contype[geoms[:10]] == 0) and np.all(m.geom_conaffinity[geoms[:10]] == 0)
    assert np.all(m.body_pos[bodies[:10], 2] == arenas.PARKED_Z)
    g = geoms[12]
    np.testing.assert_allclose(m.geom_aabb[g, 3:], m.geom_size[g])
    np.testing.assert_allclose(m.bvh_aabb[m.body_bvhadr[bodies[12]], 3:], m.geom_size[g])
    assert m.geom_rbound[g] == pytest.approx(np.linalg.norm(m.geom_size[g]))


def test_obstacle_corridor_walls_and_floor():
    task, m, d = built("obstacles")
    g = m.geom("floor/0").id
    np.testing.assert_allclose(m.geom_pos[g], [47, 0, 0])
    np.testing.assert_allclose(m.geom_size[g], [50, 20, 1])
    positions = {"front": (97.5, 0), "back": (-3.5, 0), "right": (47, 20.5), "left": (47, -20.5)}
    for side, (x, y) in positions.items():
        np.testing.assert_allclose(m.geom_pos[m.geom(f"boundary/{side}").id], [x, y, 1])
    assert m.nbody == 1 + 2 + 50  # world, robot, obstacle bodies
    # The robot's bodies keep their order: the obstacles come after them.
    assert m.body("torso/0").id == 1 and m.body("obstacle/0").id == 3


@pytest.mark.parametrize("name", TASK_NAMES)
def test_real_robot_in_every_arena(name, f1_path):
    spec = mujoco.MjSpec.from_file(str(f1_path))
    spec.option.timestep = 0.005
    spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    task, m, d = built(name, spec=spec)
    rng = np.random.default_rng(0)
    task.reset(m, d, rng, task.stand_height)
    assert task.stand_height == pytest.approx(0.65 - 0.2)
    mujoco.mj_forward(m, d)
    t = m.body("torso/0").id
    for _ in range(25):
        before = d.xpos[t].copy()
        d.ctrl[:] = rng.uniform(-1, 1, m.nu)
        mujoco.mj_step(m, d, nstep=4)
        reward, terminated, info = task.step(m, d, before, 0.02)
        assert np.isfinite(reward) and info["termination"] in (None, "fall", "edge")
    hm = task.height_map(d)
    assert (hm is None) == (name not in ("vt", "obstacles"))
    if hm is not None:
        assert hm.shape == (1410,) and hm.dtype == np.float32
    # The robot's materials are used for the arena.
    assert m.geom_matid[m.geom(0).id] >= 0


def test_missing_torso_is_a_robot_file_error():
    spec = mujoco.MjSpec()
    spec.worldbody.add_body(name="base")
    with pytest.raises(RobotFileError, match="torso/0"):
        make_task("ft").build(spec, np.random.default_rng(0))
