"""Per-limb observations and the action-to-control map of one robot in one compiled model.

Everything that does not change during an episode (static features, context, masks, index
arrays) is laid out once at construction; each step only gathers the dynamic values with a few
vectorised numpy operations. The published code rebuilt dicts with ``hstack`` per step and sent
unused SWAT/edge arrays along; this is where most of its Python overhead went.
"""

from __future__ import annotations

import mujoco
import numpy as np

from modumorph.errors import RobotFileError
from modumorph.robots import features as F
from modumorph.robots.morphology import Morphology

_P1 = np.array([1, 2, 0])  # cross product a x b = a[P1] * b[P2] - a[P2] * b[P1]
_P2 = np.array([2, 0, 1])


class LimbObservation:
    """Builds the contract's per-limb observation for ``morph`` inside ``model``."""

    def __init__(self, morph: Morphology, model: mujoco.MjModel, num_tokens: int):
        n = morph.num_tokens
        if n > num_tokens:
            where = morph.path or morph.name
            raise RobotFileError(
                where, f"{n} limb tokens (torso included) but the token count S is {num_tokens}"
            )
        self.num_tokens = num_tokens
        self.n = n
        self.body_ids = np.asarray([model.body(limb.name).id for limb in morph.limbs])
        self.root_com = int(model.body_rootid[self.body_ids[0]])
        first = int(self.body_ids[0])
        consecutive = np.array_equal(self.body_ids, np.arange(first, first + n))
        # Slices give views; fancy indexing would copy at every step.
        self._bodies = slice(first, first + n) if consecutive else self.body_ids

        template = np.zeros((num_tokens, F.PROPRIO_DIM), dtype=np.float32)
        template[:n, F.LIMB_STATIC_SLICE] = morph.limb_static
        for slot in range(F.JOINT_SLOTS):
            start = F.joint_offset(slot) + F.JOINT_DYNAMIC_DIM
            template[:n, start : start + F.JOINT_STATIC_DIM] = morph.joint_static[:, slot]
        self._template = template
        self.context = np.zeros((num_tokens, F.CONTEXT_DIM), dtype=np.float32)
        self.context[:n] = morph.context()
        self.limb_mask = np.zeros(num_tokens, dtype=np.int8)
        self.limb_mask[:n] = 1
        self.action_mask = np.zeros((num_tokens, F.JOINT_SLOTS), dtype=np.int8)
        self.action_mask[:n] = morph.joint_mask

        joints = morph.joints  # actuator order
        token_of = {j.name: t for t, limb in enumerate(morph.limbs) for j in limb.joints if j}
        jids = np.asarray([model.joint(j.name).id for j in joints], dtype=np.int64)
        self.ctrl_token = np.asarray([token_of[j.name] for j in joints], dtype=np.int64)
        self.ctrl_slot = np.asarray([j.slot for j in joints], dtype=np.int64)
        self.ctrl_ids = np.asarray([model.actuator(j.name).id for j in joints], dtype=np.int64)
        self.qpos_adr = model.jnt_qposadr[jids]
        self.dof_adr = model.jnt_dofadr[jids]
        lo, hi = model.jnt_range[jids, 0], model.jnt_range[jids, 1]
        self.q_lo = lo
        self.q_scale = 1.0 / np.where(hi > lo, hi - lo, 1.0)
        self.q_col = F.joint_offset(0) + self.ctrl_slot * F.JOINT_DIM
        # Precomputed flat indices into the (S, 52) buffer for the joint values.
        self._qpos_flat = self.ctrl_token * F.PROPRIO_DIM + self.q_col
        self._qvel_flat = self._qpos_flat + 1

    def proprioceptive(self, data: mujoco.MjData) -> np.ndarray:
        """(S, 52) float32: the 52 features of reference facts 3.2 per real limb, zeros after."""
        out = self._template.copy()
        bodies = self._bodies  # a slice when the limbs are consecutive bodies (the usual case)
        xpos = data.xpos[bodies]
        cvel = data.cvel[bodies]
        w = cvel[:, :3]
        # World-frame velocity of each body-frame origin from MuJoCo's com-based cvel:
        # v + w x r with r from the subtree com (what mujoco_py's get_body_xvelp returned).
        r = xpos - data.subtree_com[self.root_com]
        dyn = out[: self.n]
        dyn[:, F.XPOS] = xpos
        dyn[:, 0] -= xpos[0, 0]  # only x is relative to the torso (reference behaviour)
        dyn[:, F.XVELP] = cvel[:, 3:] + w[:, _P1] * r[:, _P2] - w[:, _P2] * r[:, _P1]
        dyn[:, F.XVELR] = w
        dyn[:, F.XQUAT] = data.xquat[bodies]
        flat = out.reshape(-1)
        flat[self._qpos_flat] = (data.qpos[self.qpos_adr] - self.q_lo) * self.q_scale
        flat[self._qvel_flat] = data.qvel[self.dof_adr]
        return out

    def ctrl(self, action: np.ndarray) -> np.ndarray:
        """Controls in actuator order from an (S, 2) action; padded/masked slots are ignored."""
        return action[self.ctrl_token, self.ctrl_slot]
