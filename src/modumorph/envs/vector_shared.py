"""What the vector env's parent and its workers agree on: buffer layout and pipe messages.

Why a module of its own: the parent (:mod:`modumorph.envs.vector`) creates the shared buffer
and the worker side (:mod:`modumorph.envs.vector_worker`) writes into it, so both need the
same byte layout (:class:`_Layout`, pickled to each worker) and the same message format (the
raw step bytes, the finished-step info scalars, one-line error text). Keeping these here,
free of either side's code, lets imports run one way: vector -> vector_worker ->
vector_shared.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from modumorph.errors import ModumorphError

EnvFactory = Callable[[int], gym.Env]
"""``make_env(robot_id) -> gymnasium.Env`` for one robot; must be picklable for workers."""

#: Info keys the vector env sets itself; an env's own info entries of these names are dropped.
RESERVED_INFO_KEYS = frozenset({"robot_id", "robot", "episode", "final_obs", "final_info"})

_ALIGN = 64

#: The two messages of every step, raw bytes instead of pickles (the replies of the other
#: commands are pickles, which never start with these bytes): parent -> worker "step
#: every slot", and worker -> parent "stepped, no episode ended". Every other step reply
#: is a pickled ``("ok", (finished, built))`` or ``("error", message)``.
_STEP = b"s"
_STEPPED = b"k"


# -- shared buffers ---------------------------------------------------------------------------


@dataclass(frozen=True)
class _Field:
    name: str
    shape: tuple[int, ...]
    dtype: str
    offset: int

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


class _Layout:
    """Byte layout of all per-step arrays inside one flat shared buffer (picklable)."""

    def __init__(self, specs: Sequence[tuple[str, tuple[int, ...], np.dtype]]):
        fields, offset = [], 0
        for name, shape, dtype in specs:
            field = _Field(name, tuple(int(s) for s in shape), np.dtype(dtype).str, offset)
            fields.append(field)
            offset += -(-field.nbytes // _ALIGN) * _ALIGN
        self.fields = tuple(fields)
        self.nbytes = max(offset, _ALIGN)

    def views(self, buffer: Any) -> dict[str, np.ndarray]:
        raw = np.frombuffer(buffer, dtype=np.uint8)
        return {
            f.name: raw[f.offset : f.offset + f.nbytes].view(f.dtype).reshape(f.shape)
            for f in self.fields
        }


def _obs_spec(space: gym.Space) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Key -> (shape, dtype) of a Dict observation space with fixed-shape entries."""
    if not isinstance(space, gym.spaces.Dict):
        raise ModumorphError(
            f"vector env: observation_space must be a gymnasium Dict space, got {type(space).__name__}"
        )
    spec = {}
    for key, sub in space.spaces.items():
        if sub.shape is None or sub.dtype is None:
            raise ModumorphError(
                f"vector env: observation key {key!r} has no fixed shape/dtype ({sub})"
            )
        spec[key] = (tuple(sub.shape), np.dtype(sub.dtype))
    return spec


# -- messages ---------------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _info_scalars(info: dict[str, Any]) -> dict[str, bool | int | float]:
    """The bool / int / float entries of a finished step's info (what crosses the pipe)."""
    out: dict[str, bool | int | float] = {}
    for key, value in info.items():
        if key in RESERVED_INFO_KEYS or key.startswith("_"):
            continue
        if isinstance(value, bool | np.bool_):
            out[key] = bool(value)
        elif isinstance(value, int | np.integer):
            out[key] = int(value)
        elif isinstance(value, float | np.floating):
            out[key] = float(value)
    return out
