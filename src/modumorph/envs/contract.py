"""The fast-step contract: what the vector env's worker needs of an env to step it in place.

Any gymnasium env works in :class:`~modumorph.envs.vector.MultiRobotVectorEnv` through its
``step``, whose observation the worker copies into the shared rows. An env that also offers
the three members of :class:`FastStepEnv` (``UnimalEnv`` does) is stepped without that copy:
the worker steps its physics (``step_state``), writes the proprioceptive rows of all such
envs at once through their ``proprio_writer`` (a
:class:`~modumorph.envs.observations.ProprioBatch`), and lets each env write the rest
(``write_obs(..., statics=False, proprio=False)``). The members are looked up on the class
(:func:`fast_steps`), so a wrapper that does not offer them is stepped through ``step`` and
never bypassed.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from modumorph.envs.observations import ProprioWriter

# (reward, terminated, truncated, info, unstable): a gymnasium step without the observation,
# plus whether the physics went unstable (the observation must then be cleaned when written).
StepState = tuple[float, bool, bool, dict[str, Any], bool]
# One array per observation key, e.g. an env's rows of the vector env's shared buffers.
Rows = dict[str, np.ndarray]


class FastStepEnv(Protocol):
    """An env the worker steps in place (see the module docstring)."""

    @property
    def proprio_writer(self) -> ProprioWriter:
        """The writer of this env's proprioceptive observation, bound to its physics state."""
        ...

    def step_state(self, action: np.ndarray, finite: bool = False) -> StepState:
        """Apply ``action`` and step; ``finite=True``: the caller checked every entry."""
        ...

    def write_obs(self, out: Rows, safe: bool = ..., statics: bool = ..., proprio: bool = ...):
        """Write the current observation into ``out`` (defaults: ``safe=False``,
        ``statics=True``, ``proprio=True``); ``statics=False``: only the entries that change
        (``out`` holds this env's full observation already), ``safe``: replace non-finite
        values by 0, ``proprio=False``: the proprioceptive part is written already."""
        ...


def fast_steps(env: Any) -> bool:
    """Whether ``env``'s class offers :class:`FastStepEnv` (a wrapper must offer it itself)."""
    cls = type(env)
    return (
        callable(getattr(cls, "step_state", None))
        and callable(getattr(cls, "write_obs", None))
        and isinstance(getattr(cls, "proprio_writer", None), property)
    )
