"""The straightforward observation and step code that the optimised env code replaced.

Kept as the specification the fast paths are checked against, bit for bit: the per-limb
observation formula of ``LimbObservation.proprioceptive`` and ``UnimalEnv.step`` as they
were before the writer and ``step_into`` (one numpy expression per feature, fresh arrays).
"""

from __future__ import annotations

import mujoco
import numpy as np

from modumorph.robots import features as F

_P1 = np.array([1, 2, 0])  # cross product a x b = a[P1] * b[P2] - a[P2] * b[P1]
_P2 = np.array([2, 0, 1])


def proprioceptive(obs, data) -> np.ndarray:
    """(S, 52) float32 of ``LimbObservation`` ``obs`` for ``data``: the plain formula.

    Like the writer, it first brings ``data.cvel`` to the current ``qvel`` (``mj_step``
    leaves it one substep old); ``test_observations.py`` checks the velocities against the
    body Jacobian independently."""
    mujoco.mj_comVel(obs.model, data)
    out = obs._template.copy()
    bodies = obs._bodies
    xpos = data.xpos[bodies]
    cvel = data.cvel[bodies]
    w = cvel[:, :3]
    r = xpos - data.subtree_com[obs.root_com]
    dyn = out[: obs.n]
    dyn[:, F.XPOS] = xpos
    dyn[:, 0] -= xpos[0, 0]
    dyn[:, F.XVELP] = cvel[:, 3:] + w[:, _P1] * r[:, _P2] - w[:, _P2] * r[:, _P1]
    dyn[:, F.XVELR] = w
    dyn[:, F.XQUAT] = data.xquat[bodies]
    flat = out.reshape(-1)
    flat[obs._qpos_flat] = (data.qpos[obs.qpos_adr] - obs.q_lo) * obs.q_scale
    flat[obs._qvel_flat] = data.qvel[obs.dof_adr]
    return out


def observation(env, safe: bool = False) -> dict[str, np.ndarray]:
    b = env.obs_builder
    obs = {"proprioceptive": proprioceptive(b, env.data)}
    for key, arr in env._static_obs.items():
        obs[key] = arr.copy()
    if env.task.uses_height_map:
        obs["height_map"] = env.task.height_map(env.data).astype(np.float32, copy=False)
    if safe:
        for key in ("proprioceptive", "height_map"):
            if key in obs:
                obs[key] = np.nan_to_num(obs[key], nan=0.0, posinf=0.0, neginf=0.0)
    return obs


def step(env, action):
    """``UnimalEnv.step`` as first written (it uses the env's episode counters)."""
    m, d = env.model, env.data
    b = env.obs_builder
    ctrl = np.asarray(action, dtype=np.float64).reshape(env.action_space.shape)[
        b.ctrl_token, b.ctrl_slot
    ]
    if not np.isfinite(ctrl.sum()):
        ctrl = np.nan_to_num(ctrl, nan=0.0, posinf=1.0, neginf=-1.0)
    d.ctrl[b.ctrl_ids] = ctrl
    before = d.xpos[env.torso_id].copy()
    mujoco.mj_step(m, d, nstep=env.config.frame_skip)
    env._steps += 1
    truncated = env._steps >= env.config.max_episode_steps
    warnings = env._warn_qpos.number + env._warn_qvel.number + env._warn_qacc.number
    if warnings != env._warnings_seen or not np.isfinite(d.qpos.sum()):
        env._warnings_seen = warnings
        info = env._info({"unstable": True, "termination": "unstable"})
        return observation(env, safe=True), 0.0, True, truncated, info
    reward, terminated, task_info = env.task.step(m, d, before, env.dt)
    if terminated and task_info["termination"] == "fall":
        terminated = env.config.terminate_on_fall
    return observation(env), reward, terminated, truncated, env._info(task_info)
