"""Per-limb observation features against MuJoCo's own quantities."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from modumorph.envs.observations import LimbObservation, ProprioBatch, ProprioWriter
from modumorph.envs.unimal_env import UnimalEnv
from modumorph.errors import RobotFileError
from modumorph.robots import features as F
from modumorph.robots.morphology import load_morphology

from . import _reference as reference


def _scene(path):
    morph = load_morphology(path)
    spec = mujoco.MjSpec.from_string(morph.xml)
    spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[20, 20, 1])
    model = spec.compile()
    return morph, model, mujoco.MjData(model)


def _shake(model, data, steps=100, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        data.ctrl[:] = rng.uniform(-1, 1, model.nu)
        mujoco.mj_step(model, data, nstep=4)
    mujoco.mj_forward(model, data)


def test_dynamic_features_match_mujoco(f3_path):
    morph, model, data = _scene(f3_path)
    obs = LimbObservation(morph, model, 12)
    _shake(model, data)
    o = obs.proprioceptive(data)
    assert o.shape == (12, F.PROPRIO_DIM) and o.dtype == np.float32
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    torso_x = data.xpos[obs.body_ids[0], 0]
    for i, b in enumerate(obs.body_ids):
        # body_xvelp = Jacobian of the body-frame origin times qvel (mujoco_py's get_body_xvelp)
        mujoco.mj_jacBody(model, data, jacp, jacr, b)
        np.testing.assert_allclose(o[i, F.XVELP], jacp @ data.qvel, atol=1e-4)
        np.testing.assert_allclose(o[i, F.XVELR], jacr @ data.qvel, atol=1e-4)
        expected_pos = data.xpos[b] - [torso_x, 0, 0]
        np.testing.assert_allclose(o[i, F.XPOS], expected_pos, atol=1e-5)
        np.testing.assert_allclose(o[i, F.XQUAT], data.xquat[b], atol=1e-6)
    # joint values: qpos normalised by range, qvel raw, in the slot of the axis letter
    for joint in morph.joints:
        tok = next(t for t, limb in enumerate(morph.limbs) if joint in limb.joints)
        jid = model.joint(joint.name).id
        col = F.joint_offset(joint.slot)
        lo, hi = joint.range
        q = data.qpos[model.jnt_qposadr[jid]]
        assert o[tok, col] == pytest.approx((q - lo) / (hi - lo), abs=1e-5)
        assert o[tok, col + 1] == pytest.approx(data.qvel[model.jnt_dofadr[jid]], abs=1e-4)
    # static columns equal the (unnormalised) context; padded tokens are all zero
    n = morph.num_tokens
    np.testing.assert_allclose(o[:n, F.proprio_static_columns()], morph.context_raw(), atol=1e-5)
    assert not o[n:].any() and not obs.context[n:].any()
    assert obs.limb_mask.tolist() == [1] * n + [0] * (12 - n)


def _jacobian_velocities(model, data, body_ids):
    """(n, 3) linear and (n, 3) angular world velocities of the bodies' frame origins:
    ``mj_jacBody`` times ``qvel``, on ``data`` exactly as it is (no ``mj_forward``)."""
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    lin, ang = [], []
    for b in body_ids:
        mujoco.mj_jacBody(model, data, jacp, jacr, b)
        lin.append(jacp @ data.qvel)
        ang.append(jacr @ data.qvel)
    return np.array(lin), np.array(ang)


def _assert_jacobian_velocities(proprio, env):
    """Features 3-8 of ``env``'s real tokens against its own MjData after a step."""
    ids = env.obs_builder.body_ids
    lin, ang = _jacobian_velocities(env.model, env.data, ids)
    n = len(ids)
    # float32 features of float64 values: a relative float32 tolerance
    np.testing.assert_allclose(proprio[:n, F.XVELP], lin, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(proprio[:n, F.XVELR], ang, rtol=1e-6, atol=1e-6)
    return np.abs(lin).max(), np.abs(ang).max()


def test_body_velocities_are_the_jacobian_times_the_stepped_qvel(f1_path, f3_path):
    """The reference's ``body_xvelp`` / ``body_xvelr`` after a step: the body Jacobian at the
    positions of the last forward pass times the post-step ``qvel``. ``mj_step`` leaves
    ``cvel`` one substep older than that, so this fails if the writer reads it as it is.
    Both writers: ``env.step`` (one env's ``ProprioWriter``) and a vector env worker's
    ``ProprioBatch`` over two envs."""
    envs = [UnimalEnv(p, "ft", terminate_on_fall=False) for p in (f1_path, f3_path)]
    rows = np.zeros((2, 12, F.PROPRIO_DIM), np.float32)
    batch = ProprioBatch(2, 12)
    for i, env in enumerate(envs):
        rows[i] = env.reset(seed=i)[0]["proprioceptive"]
        _assert_jacobian_velocities(rows[i], env)  # after reset's mj_forward
        batch.bind(i, env.proprio_writer)
    rng = np.random.default_rng(0)
    speeds = []
    for t in range(30):
        actions = [rng.uniform(-1, 1, env.action_space.shape) for env in envs]
        if t % 2:
            for env, action in zip(envs, actions, strict=True):
                proprio = env.step(action)[0]["proprioceptive"]
                speeds.append(_assert_jacobian_velocities(proprio, env))
        else:
            for env, action in zip(envs, actions, strict=True):
                env.step_state(action)
            batch.write(rows)
            for row, env in zip(rows, envs, strict=True):
                speeds.append(_assert_jacobian_velocities(row, env))
    assert np.min(np.max(speeds, axis=0)) > 0.5  # the robots do move: a real check


def test_action_goes_to_the_right_motor(f1_path):
    morph, model, _ = _scene(f1_path)
    obs = LimbObservation(morph, model, 12)
    action = np.zeros((12, 2))
    action[2, 1] = 0.7  # limb/1 has only a y joint: limby/1
    action[11, 0] = 5.0  # padded slot: ignored
    ctrl = obs.ctrl(action)
    assert ctrl.shape == (model.nu,)
    assert ctrl[model.actuator("limby/1").id] == pytest.approx(0.7)
    assert np.count_nonzero(ctrl) == 1


def test_robot_with_more_limbs_than_tokens(f3_path):
    morph, model, _ = _scene(f3_path)
    with pytest.raises(RobotFileError, match="token count S is 8"):
        LimbObservation(morph, model, 8)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("share_memory", [True, False], ids=["mjdata-view", "private-copy"])
def test_writer_is_bitwise_the_reference_formula(f1_path, f3_path, share_memory):
    for path in (f1_path, f3_path):
        morph, model, data = _scene(path)
        obs = LimbObservation(morph, model, 12)
        writer = ProprioWriter(obs, data, share_memory=share_memory)
        assert writer.copied is not share_memory
        out = np.full((12, F.PROPRIO_DIM), np.nan, dtype=np.float32)  # stale values
        rng = np.random.default_rng(1)
        for _ in range(60):  # the writer reads the live MjData after every step
            data.ctrl[:] = rng.uniform(-1, 1, model.nu)
            mujoco.mj_step(model, data, nstep=4)
            writer.write(out)
            expected = reference.proprioceptive(obs, data)
            assert _same_bits(out, expected)
            assert _same_bits(obs.proprioceptive(data), expected)
