"""The single-robot gymnasium env: spaces, episode semantics, rendering and bad input."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import modumorph
from modumorph.envs.contract import fast_steps
from modumorph.envs.unimal_env import UnimalEnv
from modumorph.errors import ConfigError, ModumorphError, RobotFileError
from modumorph.robots.morphology import load_morphology

from . import _reference as reference


@pytest.mark.parametrize("task", ["ft", "vt"])
def test_passes_gymnasium_env_checker(f1_path, task):
    env = gym.make(modumorph.ENV_ID, robot=str(f1_path), task=task)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert set(obs) == {"proprioceptive", "context", "limb_mask", "action_mask"} | (
        {"height_map"} if task == "vt" else set()
    )
    assert info["robot"] == f1_path.stem and info["robot_id"] == 0
    assert obs["limb_mask"].tolist() == [1] * 8 + [0] * 4
    assert obs["action_mask"].sum() == 10
    env.close()


def test_accepts_a_morphology_and_custom_token_count(f3_path):
    morph = load_morphology(f3_path)
    env = gym.make(modumorph.ENV_ID, robot=morph, task="ft", num_tokens=11)
    obs, _ = env.reset(seed=1)
    assert obs["proprioceptive"].shape == (11, 52)
    assert env.action_space.shape == (11, 2)


def test_reset_is_seeded_and_noisy(f1_path):
    env = UnimalEnv(f1_path, "ft")
    a, _ = env.reset(seed=3)
    b, _ = env.reset(seed=3)
    c, _ = env.reset(seed=4)
    np.testing.assert_array_equal(a["proprioceptive"], b["proprioceptive"])
    assert not np.array_equal(a["proprioceptive"], c["proprioceptive"])
    # reset noise is U(+-0.005) on every qpos entry around qpos0
    env.reset(seed=5)
    assert np.abs(env.data.qpos - env.model.qpos0).max() <= 0.005 + 1e-12


def test_episode_is_truncated_at_the_step_limit(f1_path):
    env = UnimalEnv(f1_path, "ft", max_episode_steps=25, terminate_on_fall=False)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, np.float32)
    for t in range(25):
        _, reward, terminated, truncated, info = env.step(zero)
        assert np.isfinite(reward)
        assert not terminated
        assert truncated == (t == 24)


def test_fall_terminates_and_can_be_disabled(f1_path):
    for flag in (True, False):
        env = UnimalEnv(f1_path, "ft", terminate_on_fall=flag)
        env.reset(seed=0)
        env.data.qpos[2] -= 0.6  # sink the torso to the ground: a fall
        mujoco.mj_forward(env.model, env.data)
        _, _, terminated, _, info = env.step(np.zeros(env.action_space.shape))
        assert info["termination"] == "fall"
        assert terminated is flag


def test_unstable_physics_ends_the_episode_cleanly(f1_path):
    env = UnimalEnv(f1_path, "ft")
    env.reset(seed=0)
    env.data.qvel[:] = 1e12  # MuJoCo flags this as a bad state and resets it
    obs, reward, terminated, _, info = env.step(np.zeros(env.action_space.shape))
    assert terminated and info["unstable"] and reward == 0.0
    assert all(np.isfinite(v).all() for v in obs.values())
    obs, _ = env.reset(seed=1)  # the env is usable again
    assert np.isfinite(obs["proprioceptive"]).all()
    # NaN actions are refused before anything is stepped, and do not poison the state
    qpos = env.data.qpos.copy()
    with pytest.raises(ModumorphError, match=r"action is not finite \(nan at token 1"):
        env.step(np.full(env.action_space.shape, np.nan))
    assert np.array_equal(env.data.qpos, qpos) and np.isfinite(env.data.ctrl).all()
    with pytest.raises(ModumorphError, match=r"action must have shape \(12, 2\).*got \(5,\)"):
        env.step(np.zeros(5))
    _, reward, *_ = env.step(np.zeros(env.action_space.shape))
    assert np.isfinite(reward) and np.isfinite(env.data.qpos).all()


def test_model_is_compiled_once_and_reused(f1_path):
    env = UnimalEnv(f1_path, "obstacles")
    model = env.model
    env.reset(seed=0)
    env.reset(seed=1)
    assert env.model is model


def test_renders_headless(f1_path):
    env = UnimalEnv(f1_path, "ft", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # not a blank image: floor and robot are drawn
    env.close()


def test_bad_input(f1_path, f3_path):
    with pytest.raises(ConfigError, match="unknown task 'fx'"):
        UnimalEnv(f1_path, "fx")
    with pytest.raises(RobotFileError, match="token count S is 8"):
        UnimalEnv(f3_path, "ft", num_tokens=8)
    with pytest.raises(ConfigError, match="unknown env option"):
        UnimalEnv(f1_path, "ft", framskip=2)


def test_renders_variable_terrain_after_reset(f1_path):
    env = UnimalEnv(f1_path, "vt", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    env.reset(seed=1)  # new course written in place, uploaded before drawing
    second = env.render()
    assert first.shape == second.shape == (240, 320, 3)
    env.close()


def _assert_same_step(got, want):
    obs, reward, terminated, truncated, info = got
    ref_obs, ref_reward, ref_terminated, ref_truncated, ref_info = want
    assert obs.keys() == ref_obs.keys()
    for key in obs:
        assert obs[key].dtype == ref_obs[key].dtype and obs[key].shape == ref_obs[key].shape
        assert obs[key].tobytes() == ref_obs[key].tobytes(), key
    assert (reward, terminated, truncated) == (ref_reward, ref_terminated, ref_truncated)
    assert type(terminated) is type(ref_terminated)
    assert info == ref_info


@pytest.mark.parametrize("task", ["ft", "vt"])
def test_step_is_bitwise_the_reference_step(f1_path, f3_path, task):
    """``step`` and the fast-step contract (``step_state`` then ``write_obs``, full and
    changing entries only) against the plain code:
    random, NaN and huge actions, falls, unstable physics and truncation included."""
    for path in (f1_path, f3_path):
        fast, ref = (UnimalEnv(path, task, max_episode_steps=120) for _ in range(2))
        assert fast_steps(fast)  # what the vector worker relies on
        rows = {k: np.full(s, 7, d) for k, s, d in fast._obs_layout}
        rng = np.random.default_rng(0)
        for episode in range(3):
            a, _ = fast.reset(seed=episode)
            b, _ = ref.reset(seed=episode)
            for key in a:
                assert a[key].tobytes() == reference.observation(ref)[key].tobytes()
            fast.write_obs(rows)  # rows now hold this env's full observation
            for t in range(120):
                action = rng.uniform(-1.5, 1.5, fast.action_space.shape).astype(np.float32)
                if t % 17 == 5:
                    action[rng.integers(12), rng.integers(2)] = np.nan
                if t % 23 == 7:
                    action[0, 0] = np.inf  # the torso token has no joint: ignored
                used = action.reshape(-1)[fast.obs_builder.ctrl_flat]
                if not np.isfinite(used).all():  # refused on a real joint, nothing stepped
                    with pytest.raises(ModumorphError, match="action is not finite"):
                        fast.step(action)
                    action = np.nan_to_num(action, nan=0.0, posinf=1.0, neginf=-1.0)
                if episode == 1 and t == 40:  # MuJoCo flags this state and resets it
                    fast.data.qvel[:] = ref.data.qvel[:] = 1e12
                if t % 2:
                    got = fast.step(action)
                else:  # full writes and, in between, only the entries that change
                    *state, unstable = fast.step_state(action)
                    fast.write_obs(rows, safe=unstable, statics=t % 4 == 0)
                    got = (rows, *state)
                want = reference.step(ref, action)
                _assert_same_step(got, want)
                if got[2] or got[3]:
                    break


# Torso context row (body_pos x, y, z after the fixed normalisation) of the reference robot
# floor-1409-1-6-01-07-43-16 (torso z 0.65 in its file) at each task's start pose, as the
# published code built it: it read the torso position after the task had placed the robot.
TORSO_ROW = {
    "ft": (0.0, 0.0, 0.692),
    "incline": (-143.78, 0.0, -9.329),  # x = -71.89, z lowered by sin(10 deg) * 73
    "exploration": (100.0, 0.0, 0.692),  # x = 50, the arena's centre
    "vt": (0.0, 0.0, 0.692),
    "obstacles": (0.0, 0.0, 0.692),
}


@pytest.mark.parametrize("task", list(TORSO_ROW))
def test_torso_context_row_follows_the_task_start_pose(f1_path, task):
    env = gym.make(modumorph.ENV_ID, robot=str(f1_path), task=task).unwrapped
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["context"][0, :3], TORSO_ROW[task], atol=0.01)
    torso = env.model.body("torso/0").id
    # the proprioceptive body_pos of the torso is the same start position, unnormalised
    np.testing.assert_allclose(obs["proprioceptive"][0, 13:16], env.model.body_pos[torso],
                               rtol=1e-6)  # fmt: skip
    # switched off: the file's pose raised by the ground offset, the same in every task
    off = UnimalEnv(f1_path, task, torso_start_pose=False)
    plain, _ = off.reset(seed=0)
    np.testing.assert_allclose(plain["context"][0, :3], TORSO_ROW["ft"], atol=0.01)
    morph = load_morphology(f1_path)
    np.testing.assert_allclose(plain["context"][: morph.num_tokens], morph.context(), atol=1e-6)
    # only the torso's position entries depend on the start pose
    np.testing.assert_array_equal(obs["context"][1:], plain["context"][1:])
    np.testing.assert_array_equal(obs["context"][0, 3:], plain["context"][0, 3:])
