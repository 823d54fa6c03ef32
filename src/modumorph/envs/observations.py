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
        # Index of each control's action entry in the flattened (S, 2) action.
        self.ctrl_flat = self.ctrl_token * F.JOINT_SLOTS + self.ctrl_slot
        # True when the joints drive actuators 0 .. nu-1 in order (then ctrl is data.ctrl).
        self.ctrl_is_all = np.array_equal(self.ctrl_ids, np.arange(model.nu))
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
        out = np.empty_like(self._template)
        ProprioWriter(self, data).write(out)
        return out

    def writer(self, data: mujoco.MjData) -> ProprioWriter:
        """A :class:`ProprioWriter` bound to ``data`` (an env's one ``MjData``)."""
        return ProprioWriter(self, data)

    def ctrl(self, action: np.ndarray) -> np.ndarray:
        """Controls in actuator order from an (S, 2) action; padded/masked slots are ignored."""
        return action[self.ctrl_token, self.ctrl_slot]


class ProprioWriter:
    """Writes the proprioceptive observation of one ``MjData`` into a given (S, 52) array.

    An env steps one ``MjData`` for its whole life, so everything but the values is laid
    out once here. The cost of this per-step code is the number of numpy calls (about a
    microsecond each, whatever the size of these small arrays), so a write is ten calls:

    1. one ``take`` gathers every MjData value needed, in the order used below, from a
       flat float64 view of MjData's buffer (``_arena``) into the staging vector ``g``;
    2. five whole-block ufuncs on ``g`` compute ``v + w x r`` and the joint normalisation;
    3. two calls make x relative to the torso, the template (static features and zero
       padding) is copied into ``out`` unless it already holds it, and one scatter writes
       every dynamic value (cast to float32).

    The arithmetic is the same, in the same order and precision, as the plain formula
    (``tests/envs/test_observations.py`` checks bitwise equality against it).
    """

    _SOURCES = ("xpos", "cvel", "xquat", "subtree_com", "qpos", "qvel")

    def __init__(self, obs: LimbObservation, data: mujoco.MjData, share_memory: bool = True):
        """``share_memory=False`` reads a private copy of the MjData arrays refreshed at
        each write (what happens anyway if MjData's layout does not allow a view)."""
        self._data = data
        self._template = obs._template
        self._n = n = obs.n
        self._arena, offset = _arena(data, self._SOURCES, share_memory)
        self._copied = self._arena.flags.owndata  # a private copy, refreshed per write
        b = np.asarray(obs.body_ids, dtype=np.int64)[:, None]
        xyz, p1, p2 = np.arange(3), np.array([1, 2, 0]), np.array([2, 0, 1])
        # w x r = w[:, P1] * r[:, P2] - w[:, P2] * r[:, P1]; r = xpos - subtree com.
        xpos = offset["xpos"] + 3 * b
        cvel = offset["cvel"] + 6 * b
        com = offset["subtree_com"] + 3 * obs.root_com + np.zeros_like(b)
        k = len(obs.qpos_adr)
        blocks = {  # staging block -> arena indices gathered into it
            "pos": xpos + xyz,
            "vel": cvel + 3 + xyz,  # v, then v + w x r in place
            "w": cvel + xyz,
            "quat": offset["xquat"] + 4 * b + np.arange(4),
            "q": offset["qpos"] + obs.qpos_adr,  # qpos, then normalised in place
            "qvel": offset["qvel"] + obs.dof_adr,
            "r": np.concatenate([xpos + p2, xpos + p1]),  # minus com: r[:, P2], r[:, P1]
            "com": np.concatenate([com + p2, com + p1]),
            "wr": np.concatenate([cvel + p1, cvel + p2]),  # times r: the two cross terms
            "x0": xpos[0, :1],  # torso x, what x is made relative to
        }
        self._src = np.concatenate([v.reshape(-1) for v in blocks.values()])
        self._g = np.empty(len(self._src))
        start, view = 0, {}
        for name, idx in blocks.items():
            view[name] = self._g[start : start + idx.size]
            start += idx.size
        self._v = view
        self._m1, self._m2 = view["wr"][: 3 * n], view["wr"][3 * n :]
        self._x = view["pos"][::3]  # the x of every body
        self._x32 = np.empty(n, dtype=np.float32)
        self._dyn = self._g[: 13 * n + 2 * k]  # pos, vel, w, quat, q, qvel: the output values
        tokens = np.arange(n)[:, None] * F.PROPRIO_DIM
        columns = (F.XPOS, F.XVELP, F.XVELR, F.XQUAT)  # the order of the blocks of g
        self._dst = np.concatenate(
            [(tokens + np.arange(c.start, c.stop)).reshape(-1) for c in columns]
            + [obs._qpos_flat, obs._qvel_flat]
        )
        self._q_lo, self._q_scale = obs.q_lo, obs.q_scale

    def write(self, out: np.ndarray, statics: bool = True) -> None:
        """Fill the (S, 52) float32 ``out``: every entry, or with ``statics=False`` only
        the dynamic ones (``out`` then already holds this robot's static columns and
        zero padding from an earlier write)."""
        if self._copied:
            _refresh(self._arena, self._data, self._SOURCES)
        v = self._v
        np.take(self._arena, self._src, out=self._g)
        np.subtract(v["r"], v["com"], out=v["r"])
        np.multiply(v["wr"], v["r"], out=v["wr"])
        np.add(v["vel"], self._m1, out=v["vel"])
        np.subtract(v["vel"], self._m2, out=v["vel"])
        np.subtract(v["q"], self._q_lo, out=v["q"])
        np.multiply(v["q"], self._q_scale, out=v["q"])
        # Only x is relative to the torso (reference behaviour), taken from the float32
        # value as the reference did: x - x0 in float64 from float32(x), then float32.
        np.copyto(self._x32, self._x)
        np.subtract(self._x32, v["x0"], out=self._x)
        if statics:
            np.copyto(out, self._template)
        np.put(out, self._dst, self._dyn)


def _arena(
    data: mujoco.MjData, names: tuple[str, ...], share_memory: bool = True
) -> tuple[np.ndarray, dict[str, int]]:
    """A flat float64 array covering the MjData arrays ``names`` and each one's offset in it.

    MuJoCo allocates these arrays in one buffer, so the arena is a read-only view of that
    buffer's span (the first array is its base, which keeps ``data`` alive). If the layout
    ever differs (not float64, not 8-byte spaced), it is a private copy instead, which
    :func:`_refresh` updates before each use.
    """
    arrays = [getattr(data, name) for name in names]
    addr = [a.__array_interface__["data"][0] for a in arrays]
    base = min(range(len(arrays)), key=addr.__getitem__)
    view_ok = share_memory and all(
        a.dtype == np.float64 and a.flags.c_contiguous and (p - addr[base]) % 8 == 0
        for a, p in zip(arrays, addr, strict=True)
    )
    if view_ok:
        offsets = {n: (p - addr[base]) // 8 for n, p in zip(names, addr, strict=True)}
        size = max(offsets[n] + a.size for n, a in zip(names, arrays, strict=True))
        arena = np.lib.stride_tricks.as_strided(
            arrays[base].reshape(-1), shape=(size,), strides=(8,), writeable=False
        )
        return arena, offsets
    offsets, start = {}, 0
    for name, a in zip(names, arrays, strict=True):
        offsets[name] = start
        start += a.size
    arena = np.empty(start)
    _refresh(arena, data, names)
    return arena, offsets


def _refresh(arena: np.ndarray, data: mujoco.MjData, names: tuple[str, ...]) -> None:
    start = 0
    for name in names:
        a = getattr(data, name).reshape(-1)
        arena[start : start + a.size] = a
        start += a.size
