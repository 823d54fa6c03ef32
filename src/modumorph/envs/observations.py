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
        self.model = model  # the writers recompute body velocities with it (mj_comVel)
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
        """(S, 52) float32: the 52 features per real limb (layout in robots/features.py), zeros after."""
        out = np.empty_like(self._template)
        ProprioWriter(self, data).write(out)
        return out

    def writer(self, data: mujoco.MjData) -> ProprioWriter:
        """A :class:`ProprioWriter` bound to ``data`` (an env's one ``MjData``)."""
        return ProprioWriter(self, data)

    def ctrl(self, action: np.ndarray) -> np.ndarray:
        """Controls in actuator order from an (S, 2) action; padded/masked slots are ignored."""
        return action[self.ctrl_token, self.ctrl_slot]


class _Staging:
    """Column layout of the float64 staging rows the proprioceptive values are computed in.

    One row per env, the same columns for every robot (padded to S tokens and 2 S joints),
    so that the arithmetic for many envs is one numpy call per operation on a 2-D array.
    The first ``out`` columns are the output values: pos, vel (v, then v + w x r), w,
    quat (3, 3, 3, 4 per token) and q (qpos, then normalised), qvel (one per joint); then
    scratch: r (xpos, minus com: r[:, P2] then r[:, P1]), com, wr (w[:, P1] then w[:, P2],
    times r: the two cross-product terms), x0 (torso x).
    """

    def __init__(self, num_tokens: int):
        S, J = num_tokens, F.JOINT_SLOTS * num_tokens
        sizes = {"pos": 3 * S, "vel": 3 * S, "w": 3 * S, "quat": 4 * S, "q": J, "qvel": J}
        sizes |= {"r": 6 * S, "com": 6 * S, "wr": 6 * S, "x0": 1}
        self.columns, start = {}, 0
        for name, size in sizes.items():
            self.columns[name] = slice(start, start + size)
            start += size
        self.width = start
        self.out = self.columns["qvel"].stop
        self.num_tokens, self.num_joints = S, J

    def views(self, g: np.ndarray) -> dict[str, np.ndarray]:
        """Named column blocks of the staging array ``g`` (rows, width), made once."""
        S, c = self.num_tokens, self.columns
        v = {name: g[:, cols] for name, cols in c.items()}
        v["m1"], v["m2"] = v["wr"][:, : 3 * S], v["wr"][:, 3 * S :]
        v["x"] = v["pos"][:, ::3]  # the x of every token
        return v


def _compute(v: dict[str, np.ndarray], lo: np.ndarray, scale: np.ndarray, x32: np.ndarray):
    """The arithmetic on gathered staging rows (views from :meth:`_Staging.views`).

    Same operations, order and precision as the plain formula: r = xpos - com; v + w x r
    with w x r = w[:, P1] * r[:, P2] - w[:, P2] * r[:, P1]; (qpos - lo) * scale; and x
    relative to the torso from the float32 x, as the reference computed it in place:
    float64(float32(x)) - x0, cast to float32 by the final scatter.
    """
    np.subtract(v["r"], v["com"], out=v["r"])
    np.multiply(v["wr"], v["r"], out=v["wr"])
    np.add(v["vel"], v["m1"], out=v["vel"])
    np.subtract(v["vel"], v["m2"], out=v["vel"])
    np.subtract(v["q"], lo, out=v["q"])
    np.multiply(v["q"], scale, out=v["q"])
    np.copyto(x32, v["x"])
    np.subtract(x32, v["x0"], out=v["x"])


class ProprioWriter:
    """Writes the proprioceptive observation of one ``MjData`` into a given (S, 52) array.

    An env steps one ``MjData`` for its whole life, so everything but the values is laid
    out once here. The cost of this per-step code is the number of numpy calls (about a
    microsecond each, whatever the size of these small arrays, more when the caches are
    cold after other envs' physics), so a write is:

    0. ``mj_comVel`` brings ``data.cvel`` to the current ``qvel`` (see :meth:`gather`);
    1. one ``take`` gathers every MjData value needed from a flat float64 view of MjData's
       buffer (``arena``) into a staging row (layout: :class:`_Staging`); tokens and joints
       beyond the robot's repeat the torso's and the first joint's values, so padding
       computes nothing the real rows do not;
    2. eight ufuncs on the row (:func:`_compute`);
    3. the template (static features and zero padding) is copied into ``out`` unless it
       already holds it, and one scatter writes every real dynamic value as float32.

    :class:`ProprioBatch` does 2 and 3 once for the rows of many envs. The result is
    bitwise the plain formula's (``tests/envs/test_observations.py``).
    """

    _SOURCES = ("xpos", "cvel", "xquat", "subtree_com", "qpos", "qvel")

    def __init__(self, obs: LimbObservation, data: mujoco.MjData, share_memory: bool = True):
        """``share_memory=False`` reads a private copy of the MjData arrays refreshed at
        each write (what happens anyway if MjData's layout does not allow a view)."""
        self.data = data
        self.model = obs.model
        self.template = obs._template
        self.staging = staging = _staging(obs.num_tokens)
        self.arena, offset = _arena(data, self._SOURCES, share_memory)
        self.copied = self.arena.flags.owndata  # a private copy, refreshed per write
        S, J, n, k = staging.num_tokens, staging.num_joints, obs.n, len(obs.qpos_adr)
        bodies = np.full(S, obs.body_ids[0], dtype=np.int64)
        bodies[:n] = obs.body_ids
        b = bodies[:, None]
        xyz, p1, p2 = np.arange(3), np.array([1, 2, 0]), np.array([2, 0, 1])
        xpos, cvel = offset["xpos"] + 3 * b, offset["cvel"] + 6 * b
        com = offset["subtree_com"] + 3 * obs.root_com + np.zeros_like(b)
        qpos_adr, dof_adr = _pad(obs.qpos_adr, J, 0), _pad(obs.dof_adr, J, 0)
        src = {
            "pos": xpos + xyz,
            "vel": cvel + 3 + xyz,
            "w": cvel + xyz,
            "quat": offset["xquat"] + 4 * b + np.arange(4),
            "q": offset["qpos"] + qpos_adr,
            "qvel": offset["qvel"] + dof_adr,
            "r": np.concatenate([xpos + p2, xpos + p1], axis=1),
            "com": np.concatenate([com + p2, com + p1], axis=1),
            "wr": np.concatenate([cvel + p1, cvel + p2], axis=1),
            "x0": xpos[0, :1],
        }
        self.src = np.empty(staging.width, dtype=np.intp)
        for name, cols in staging.columns.items():
            # Row-major per token within each block, except r, com, wr: [P2 | P1] halves.
            idx = src[name]
            if name in ("r", "com", "wr"):
                idx = np.concatenate([idx[:, :3].reshape(-1), idx[:, 3:].reshape(-1)])
            self.src[cols] = idx.reshape(-1)
        self.lo = _pad(obs.q_lo, J, obs.q_lo[0] if k else 0.0)
        self.scale = _pad(obs.q_scale, J, obs.q_scale[0] if k else 1.0)
        # Which staging columns are real output values, and where they go in (S, 52).
        tokens = np.arange(n)[:, None] * F.PROPRIO_DIM
        c = staging.columns
        self.valid = np.concatenate(
            [c[name].start + np.arange(n * width) for name, width in _TOKEN_BLOCKS]
            + [c["q"].start + np.arange(k), c["qvel"].start + np.arange(k)]
        )
        self.dst = np.concatenate(
            [(tokens + np.arange(col.start, col.stop)).reshape(-1) for col in _TOKEN_COLUMNS]
            + [obs._qpos_flat, obs._qvel_flat]
        )
        self._g = np.empty((1, staging.width))
        self._views = staging.views(self._g)
        self._x32 = np.empty((1, S), dtype=np.float32)

    def gather(self, row: np.ndarray) -> None:
        """Read the current MjData values into one staging row.

        ``mj_step`` integrates ``qvel`` after its forward pass, so the ``cvel`` it leaves
        behind belongs to the velocities before the last substep. The observation's body
        velocities are the body Jacobian (at the positions of that forward pass, which
        ``xpos`` and ``xquat`` also show) times the current ``qvel``; ``mj_comVel`` computes
        exactly that from ``cdof`` and ``qvel`` (one C call, well under a microsecond on
        these robots). It changes only ``cvel`` and ``cdof_dot``, which the next
        ``mj_step`` recomputes before using them, so the physics is unchanged; after a
        ``mj_forward`` (a reset) it recomputes the same values."""
        mujoco.mj_comVel(self.model, self.data)
        if self.copied:
            _refresh(self.arena, self.data, self._SOURCES)
        self.arena.take(self.src, out=row)

    def write(self, out: np.ndarray, statics: bool = True) -> None:
        """Fill the (S, 52) float32 ``out``: every entry, or with ``statics=False`` only
        the dynamic ones (``out`` then already holds this robot's static columns and
        zero padding from an earlier write)."""
        self.gather(self._g[0])
        _compute(self._views, self.lo, self.scale, self._x32)
        if statics:
            np.copyto(out, self.template)
        np.put(out, self.dst, self._g[0, self.valid])


_TOKEN_BLOCKS = (("pos", 3), ("vel", 3), ("w", 3), ("quat", 4))
_TOKEN_COLUMNS = (F.XPOS, F.XVELP, F.XVELR, F.XQUAT)  # where those blocks go in the 52


class ProprioBatch:
    """The proprioceptive observations of several envs written with one set of numpy calls.

    Slot ``i`` of the batch is row ``i`` of the (E, S, 52) array given to :meth:`write`;
    :meth:`bind` attaches an env's :class:`ProprioWriter` to a slot (at each reset). A
    write is one ``take`` per env (:meth:`gather`, right after that env's physics step) and
    then as many calls for all envs as one env's write (:meth:`finish`): in a vector env
    worker the per-env numpy calls were most of what the observation cost, each of them
    running with caches cold from the physics of the other envs. The rows must already
    hold their envs' static entries (a full write at reset).
    """

    def __init__(self, num_slots: int, num_tokens: int):
        self.staging = staging = _staging(num_tokens)
        self.writers: list[ProprioWriter | None] = [None] * num_slots
        self._g = np.zeros((num_slots, staging.width))
        self._views = staging.views(self._g)
        self._lo = np.zeros((num_slots, staging.num_joints))
        self._scale = np.ones((num_slots, staging.num_joints))
        self._x32 = np.empty((num_slots, num_tokens), dtype=np.float32)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None  # (staging, out) indices

    def bind(self, slot: int, writer: ProprioWriter) -> None:
        if writer.staging is not self.staging:
            raise ValueError("ProprioBatch.bind: the writer has a different token count")
        self.writers[slot] = writer
        self._lo[slot], self._scale[slot] = writer.lo, writer.scale
        self._maps = None

    def gather(self, slot: int) -> None:
        """Read slot ``slot``'s current MjData values; best right after its physics step,
        while they are still in cache (a vector env worker steps 16 envs in between)."""
        self.writers[slot].gather(self._g[slot])

    def write(self, out: np.ndarray) -> None:
        """Gather every bound slot, then :meth:`finish`."""
        for slot, writer in enumerate(self.writers):
            if writer is not None:
                self.gather(slot)
        self.finish(out)

    def finish(self, out: np.ndarray) -> None:
        """Write the dynamic entries of every bound slot, from the values gathered last,
        into the C-contiguous (E, S, 52) ``out``."""
        g, maps = self._g, self._maps
        _compute(self._views, self._lo, self._scale, self._x32)
        if maps is None:
            maps = self._maps = self._build_maps(out.shape)
        np.put(out, maps[1], g.reshape(-1)[maps[0]])

    def _build_maps(self, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        width, row = self.staging.width, int(np.prod(shape[1:]))
        src, dst = [], []
        for slot, writer in enumerate(self.writers):
            if writer is not None:
                src.append(slot * width + writer.valid)
                dst.append(slot * row + writer.dst)
        if not src:
            return np.zeros(0, np.intp), np.zeros(0, np.intp)
        return np.concatenate(src), np.concatenate(dst)


_STAGINGS: dict[int, _Staging] = {}


def _staging(num_tokens: int) -> _Staging:
    """One shared layout per token count (a batch needs its writers' to be the same)."""
    if num_tokens not in _STAGINGS:
        _STAGINGS[num_tokens] = _Staging(num_tokens)
    return _STAGINGS[num_tokens]


def _pad(values: np.ndarray, size: int, fill) -> np.ndarray:
    out = np.full(size, fill, dtype=np.asarray(values).dtype if len(values) else type(fill))
    out[: len(values)] = values
    return out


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
