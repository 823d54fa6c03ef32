"""``modumorph/Unimal-v0``: one UNIMAL robot in one task arena, as a ``gymnasium.Env``.

The MuJoCo model is compiled once per (robot, task) and reused across resets; tasks whose arena
is random per episode (vt, obstacles) rewrite their terrain in place on reset. The published
code instead recompiled the XML at every reset.

Semantics (those of the published code): timestep 0.005 s, frame skip 4, 1000-step episodes reported as
``truncated``, falls and the terrain edge as ``terminated``, uniform reset noise of 0.005 on
every qpos and qvel entry. A step whose physics goes unstable (non-finite state, or a MuJoCo
bad-qacc warning) ends the episode with ``info["unstable"] = True`` and zero reward instead of
raising or returning NaNs. An action that is NaN or infinite on a real joint, or of the wrong
size, is refused with a one-line error (``ModumorphError``) and nothing is stepped. The torso's
static position features (its context row and proprioceptive ``body_pos``) are taken at the
task's start pose, as the published code did (:func:`start_pose_morphology`;
``EnvConfig.torso_start_pose=False`` turns that off).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from modumorph.envs.contract import StepState
from modumorph.envs.observations import LimbObservation, ProprioWriter
from modumorph.envs.tasks import (  # the spaces are re-exported: the env's contract
    Task,
    TaskConfig,
    action_space,
    make_task,
    observation_space,
)
from modumorph.errors import ModumorphError
from modumorph.robots import features as F
from modumorph.robots.morphology import Morphology, load_morphology
from modumorph.robots.suites import resolve_robot


@dataclass(frozen=True)
class EnvConfig:
    """Options of one env; defaults are the published code's."""

    num_tokens: int = F.DEFAULT_NUM_TOKENS
    timestep: float = 0.005
    frame_skip: int = 4
    max_episode_steps: int = 1000
    reset_noise: float = 0.005
    # Whether a fall ends the episode; the one switch (the task reports falls, this decides).
    terminate_on_fall: bool = True
    # The torso's static body position (its context row and proprioceptive body_pos) is
    # where the task starts it, as in the published code; False: the file's pose in every
    # task. See start_pose_morphology.
    torso_start_pose: bool = True
    render_width: int = 320
    render_height: int = 240


def build_model(
    morph: Morphology, task: Task, timestep: float, textures: bool = True
) -> mujoco.MjModel:
    """Compile ``morph`` inside ``task``'s arena (once per robot and task).

    ``textures=False`` drops the template's builtin textures, which are 13.5 MB of the ~14 MB
    of a compiled model and most of its build time; an env that never renders does not need
    them (a worker caching 100 robots saves over a gigabyte).
    """
    spec = mujoco.MjSpec.from_string(morph.xml)
    if not textures:
        for material in spec.materials:
            material.textures = [""] * len(material.textures)
        for texture in list(spec.textures):
            spec.delete(texture)
    spec.option.timestep = timestep
    # Parent-child capsules overlap by design; the reference trains with filterparent enabled.
    spec.option.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    task.build(spec, np.random.default_rng(0))
    model = spec.compile()
    task.on_compile(model)
    return model


def start_pose_morphology(morph: Morphology, model: mujoco.MjModel) -> Morphology:
    """``morph`` whose torso static position is the task's start pose in ``model``.

    The published code read the torso's ``body_pos`` from the model after the task had placed
    the robot, so on incline (torso at x = -71.89, about 12.7 m lower) and exploration (x = 50)
    the torso's context row and proprioceptive ``body_pos`` carried that start position: after
    the fixed context normalisation about (-143.8, 0, -9.3) and (100, 0, 0.7) instead of the
    (0, 0, 0.7) of the other tasks. FA, HN and ModuMorph read the context directly, so matching
    their inputs needs the same numbers. This is the one place that computes them, for the gym
    env, training and evaluation alike (all build a ``UnimalEnv``).
    """
    limb_static = morph.limb_static.copy()
    limb_static[0, :3] = model.body_pos[model.body(morph.limbs[0].name).id]
    return dataclasses.replace(morph, limb_static=limb_static)


class UnimalEnv(gym.Env):
    """A UNIMAL robot in a task arena with the padded per-limb observation of the contract."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        robot: str | Path | Morphology,
        task: str | TaskConfig = "ft",
        *,
        robot_id: int = 0,
        render_mode: str | None = None,
        config: EnvConfig | None = None,
        **overrides: Any,
    ):
        cfg = config or EnvConfig()
        if overrides:
            from dataclasses import replace

            from modumorph.errors import ConfigError

            unknown = sorted(set(overrides) - set(EnvConfig.__dataclass_fields__))
            if unknown:
                raise ConfigError(f"unknown env option '{unknown[0]}'")
            cfg = replace(cfg, **overrides)
        if render_mode not in (None, "rgb_array"):
            from modumorph.errors import ConfigError

            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = cfg
        self.render_mode = render_mode
        # A path, or a robot of a named suite such as "unimal-100/train/<name>".
        self.morphology = (
            robot if isinstance(robot, Morphology) else load_morphology(resolve_robot(robot))
        )
        self.robot_id = int(robot_id)
        self.task = make_task(task)
        self.model = build_model(
            self.morphology, self.task, cfg.timestep, textures=render_mode is not None
        )
        self.data = mujoco.MjData(self.model)
        observed = self.morphology
        if cfg.torso_start_pose:
            observed = start_pose_morphology(self.morphology, self.model)
        self.obs_builder = LimbObservation(observed, self.model, cfg.num_tokens)
        self.torso_id = int(self.obs_builder.body_ids[0])
        # Static parts of the observation, built once (read-only) and copied per step.
        self._static_obs = {
            "context": self.obs_builder.context,
            "limb_mask": self.obs_builder.limb_mask,
            "action_mask": self.obs_builder.action_mask,
        }
        for arr in self._static_obs.values():
            arr.flags.writeable = False
        self.dt = cfg.timestep * cfg.frame_skip
        # Live views of MuJoCo's bad-state warning counters (read after every step).
        self._warn_qpos = self.data.warning[mujoco.mjtWarning.mjWARN_BADQPOS]
        self._warn_qvel = self.data.warning[mujoco.mjtWarning.mjWARN_BADQVEL]
        self._warn_qacc = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC]
        self._warnings_seen = 0
        # Views into self.data read or written at every step (MjData never reallocates).
        self._proprio = self.obs_builder.writer(self.data)
        self._qpos = self.data.qpos
        self._torso_xpos = self.data.xpos[self.torso_id]
        self._ctrl_view = self.data.ctrl
        self._ctrl = (
            self._ctrl_view
            if self.obs_builder.ctrl_is_all
            else np.zeros(len(self.obs_builder.ctrl_ids))
        )

        self.observation_space = observation_space(cfg.num_tokens, self.task.uses_height_map)
        self.action_space = action_space(cfg.num_tokens)
        self._action_shape = self.action_space.shape
        self._action_size = int(np.prod(self._action_shape))
        self._obs_layout = tuple(
            (key, sub.shape, sub.dtype) for key, sub in self.observation_space.spaces.items()
        )
        self._steps = 0
        self._terrain_dirty = True
        self._renderer: mujoco.Renderer | None = None
        self._camera: mujoco.MjvCamera | None = None

    # -- gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.task.reset(m, d, self.np_random, self.morphology.stand_height)
        noise = self.config.reset_noise
        d.qpos[:] = d.qpos + self.np_random.uniform(-noise, noise, m.nq)
        d.qvel[:] = d.qvel + self.np_random.uniform(-noise, noise, m.nv)
        mujoco.mj_forward(m, d)
        self._warnings_seen = self._warning_count()
        self._steps = 0
        self._terrain_dirty = True
        obs = self._new_obs()
        self.write_obs(obs)
        return obs, self._info({})

    def step(self, action):
        obs = self._new_obs()  # gymnasium: fresh arrays per call (users may keep them)
        reward, terminated, truncated, info, unstable = self.step_state(action)
        self.write_obs(obs, safe=unstable)
        return obs, reward, terminated, truncated, info

    # -- the fast-step contract (modumorph.envs.contract.FastStepEnv) --------------------------
    def step_state(self, action, finite: bool = False) -> StepState:
        """:meth:`step` without the observation: ``(reward, terminated, truncated, info,
        unstable)``. The caller then writes the observation with :meth:`write_obs`
        (``safe=unstable``), or the proprioceptive part of many envs at once with a
        :class:`~modumorph.envs.observations.ProprioBatch` of their
        :attr:`proprio_writer` followed by ``write_obs(..., proprio=False)``.
        ``finite=True`` says the caller checked that every action entry is finite (one
        check for many envs), which skips the env's own check."""
        m, d = self.model, self.data
        self._apply_action(action, finite)
        before = self._torso_xpos.tolist()
        mujoco.mj_step(m, d, nstep=self.config.frame_skip)
        self._steps += 1
        truncated = self._steps >= self.config.max_episode_steps
        # MuJoCo resets the state itself when it detects a bad qpos, qvel or qacc and only
        # counts a warning, so the warning counters tell that the physics blew up.
        warnings = self._warning_count()
        if warnings != self._warnings_seen or not math.isfinite(np.add.reduce(self._qpos)):
            self._warnings_seen = warnings
            info = self._info({"unstable": True, "termination": "unstable"})
            return 0.0, True, truncated, info, True
        reward, terminated, task_info = self.task.step(m, d, before, self.dt)
        if terminated and task_info["termination"] == "fall":
            terminated = self.config.terminate_on_fall
        return reward, terminated, truncated, self._info(task_info), False

    @property
    def proprio_writer(self) -> ProprioWriter:
        """The writer of this env's proprioceptive observation (bound to :attr:`data`)."""
        return self._proprio

    def write_obs(
        self,
        out: dict[str, np.ndarray],
        safe: bool = False,
        statics: bool = True,
        proprio: bool = True,
    ) -> None:
        """Write the current observation into ``out`` (one C-contiguous array per key, e.g. a
        vector env's shared-memory rows): every entry, or with ``statics=False`` only those
        that change, leaving the static proprioceptive columns, padded tokens, context and
        masks as an earlier full write left them (fewer numpy calls per step); ``safe``
        replaces non-finite values (after unstable physics) by 0; ``proprio=False``
        skips the proprioceptive values (written already, e.g. by a ``ProprioBatch``)."""
        if proprio:
            self._proprio.write(out["proprioceptive"], statics)
        if statics:
            for key, arr in self._static_obs.items():
                np.copyto(out[key], arr)
        if self.task.uses_height_map:
            out["height_map"][...] = self.task.height_map(self.data)
        if safe:
            for key in ("proprioceptive", "height_map"):
                if key in out:
                    np.nan_to_num(out[key], copy=False, nan=0.0, posinf=0.0, neginf=0.0)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(
                self.model, self.config.render_height, self.config.render_width
            )
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            cam.trackbodyid = self.torso_id
            cam.distance, cam.elevation, cam.azimuth = 4.0, -20.0, 120.0
            self._camera = cam
        hfield = getattr(self.task, "hfield_id", -1)
        if self._terrain_dirty and hfield >= 0:
            # vt rewrites its height field in place on reset; the GPU copy must follow.
            ctx = getattr(self._renderer, "_mjr_context", None)
            gl = getattr(self._renderer, "_gl_context", None)
            if ctx is not None:
                if gl is not None:
                    gl.make_current()
                mujoco.mjr_uploadHField(self.model, ctx, hfield)
        self._terrain_dirty = False
        self._renderer.update_scene(self.data, camera=self._camera)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- helpers -------------------------------------------------------------------------------
    def _new_obs(self) -> dict[str, np.ndarray]:
        return {key: np.empty(shape, dtype) for key, shape, dtype in self._obs_layout}

    def _apply_action(self, action, finite: bool = False) -> None:
        """Controls from the (S, 2) action: real joint slots only (padded slots are ignored,
        whatever they hold). A NaN or infinite command on a real joint is refused: the
        physics would otherwise run on a silently replaced value (a diverged policy outputs
        NaN everywhere, and its returns would look real). ``finite`` says the caller checked
        every entry already."""
        b = self.obs_builder
        action = np.asarray(action)
        if action.shape != self._action_shape:
            if action.size != self._action_size:
                raise ModumorphError(
                    f"{self.morphology.name}: action must have shape {self._action_shape} "
                    f"(tokens x joint slots; padded slots are ignored), got {action.shape}"
                )
            action = action.reshape(self._action_shape)
        ctrl = self._ctrl
        ctrl[:] = action.reshape(-1)[b.ctrl_flat]  # float64, as data.ctrl
        if not finite and not math.isfinite(np.add.reduce(ctrl)):
            bad = int(b.ctrl_flat[np.flatnonzero(~np.isfinite(ctrl))[0]])
            value = action.reshape(-1)[bad]
            ctrl[:] = 0.0  # no NaN left in the model's controls
            if ctrl is not self._ctrl_view:
                self._ctrl_view[b.ctrl_ids] = ctrl
            raise ModumorphError(
                f"{self.morphology.name}: action is not finite ({value} at token "
                f"{bad // F.JOINT_SLOTS}, joint slot {bad % F.JOINT_SLOTS}); a policy whose "
                "weights diverged outputs NaN"
            )
        if ctrl is not self._ctrl_view:
            self._ctrl_view[b.ctrl_ids] = ctrl

    def _warning_count(self) -> int:
        return self._warn_qpos.number + self._warn_qvel.number + self._warn_qacc.number

    def _info(self, extra: dict) -> dict:
        extra["robot_id"] = self.robot_id
        extra["robot"] = self.morphology.name
        return extra
