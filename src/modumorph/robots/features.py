"""Layout of the per-limb feature vectors shared by robots, envs and policies.

The proprioceptive vector of one limb token has 52 values, in the published code's order: 30 limb values
followed by two joint slots of 11 values (slot 0 = the limb's x joint, slot 1 = its y joint).
The context vector is the static subset: 17 limb values and 9 per joint slot.
Keeping the offsets here, in one place, lets the env fill only the dynamic entries each step and
lets tests check the layout against the reference order.
"""

from __future__ import annotations

import numpy as np

# Proprioceptive limb block (30): dynamic first, then static.
LIMB_DYNAMIC = (("body_xpos", 3), ("body_xvelp", 3), ("body_xvelr", 3), ("body_xquat", 4))
LIMB_STATIC = (
    ("body_pos", 3),
    ("body_ipos", 3),
    ("body_iquat", 4),
    ("geom_quat", 4),
    ("body_mass", 1),
    ("body_shape", 2),
)
# One joint slot (11): qpos, qvel (dynamic), then static.
JOINT_DYNAMIC = (("qpos", 1), ("qvel", 1))
JOINT_STATIC = (("jnt_pos", 3), ("joint_range", 2), ("joint_axis", 3), ("gear", 1))

LIMB_DYNAMIC_DIM = sum(n for _, n in LIMB_DYNAMIC)  # 13
LIMB_STATIC_DIM = sum(n for _, n in LIMB_STATIC)  # 17
JOINT_DYNAMIC_DIM = sum(n for _, n in JOINT_DYNAMIC)  # 2
JOINT_STATIC_DIM = sum(n for _, n in JOINT_STATIC)  # 9
LIMB_DIM = LIMB_DYNAMIC_DIM + LIMB_STATIC_DIM  # 30
JOINT_DIM = JOINT_DYNAMIC_DIM + JOINT_STATIC_DIM  # 11
PROPRIO_DIM = LIMB_DIM + 2 * JOINT_DIM  # 52
CONTEXT_DIM = LIMB_STATIC_DIM + 2 * JOINT_STATIC_DIM  # 35
JOINT_SLOTS = 2
DEFAULT_NUM_TOKENS = 12

# Offsets inside the 52-vector.
XPOS = slice(0, 3)
XVELP = slice(3, 6)
XVELR = slice(6, 9)
XQUAT = slice(9, 13)
LIMB_STATIC_SLICE = slice(LIMB_DYNAMIC_DIM, LIMB_DIM)


def joint_offset(slot: int) -> int:
    """Index of the first value (qpos) of joint slot ``slot`` in the 52-vector."""
    return LIMB_DIM + slot * JOINT_DIM


def proprio_static_columns() -> np.ndarray:
    """Columns of the 52-vector that hold static (context) values, in context order."""
    cols = list(range(LIMB_DYNAMIC_DIM, LIMB_DIM))
    for slot in range(JOINT_SLOTS):
        start = joint_offset(slot) + JOINT_DYNAMIC_DIM
        cols.extend(range(start, start + JOINT_STATIC_DIM))
    return np.asarray(cols, dtype=np.int64)


# Fixed context bounds of the published code, per feature, in context order.
_Q_LO = (0.70710678, -0.70710678, -0.70710678, 0.0)
_Q_HI = (1.0, 0.70710678, 0.70710678, 0.0)
_LIMB_LO = (-0.5, -0.45, -0.49) + (-0.225,) * 3 + _Q_LO + _Q_LO + (1.17809725,) + (0.05, 0.0)
_LIMB_HI = (
    (0.5, 0.45, 2.04) + (0.225, 0.225, 0.0) + _Q_HI + _Q_HI + (4.1887902,) + (0.1, 0.22627417)
)
_JOINT_LO = (-0.05, -0.05, 0.0) + (-1.57079633, 0.0) + (-0.5000024, -0.5000024, -1.0) + (0.0,)
_JOINT_HI = (0.05, 0.05, 0.05) + (0.0, 1.57079633) + (1.0, 1.0, 1.0) + (300.0,)
CONTEXT_LO = np.asarray(_LIMB_LO + _JOINT_LO * 2, dtype=np.float64)
CONTEXT_HI = np.asarray(_LIMB_HI + _JOINT_HI * 2, dtype=np.float64)


def normalise_context(raw: np.ndarray) -> np.ndarray:
    """Map the fixed [lo, hi] bounds onto [-1, 1] exactly as the reference does.

    ``x' = -1 * [lo != hi] + 2 (x - lo) / (hi - lo + 1e-8)``; where lo == hi (the 4th quaternion
    component) the value stays near 0. Values outside the bounds are not clipped (test robots
    and variants may exceed them, as in the reference).
    """
    lo, hi = CONTEXT_LO, CONTEXT_HI
    return -1.0 * (lo != hi) + 2.0 * (raw - lo) / (hi - lo + 1e-8)
