"""What the policy takes: the env's numpy observations as tensors, and one batch checked,
converted and grouped by robot.

:func:`torch_observation` is the one adapter from the env's observation dict (numpy, with a
leading batch axis) to the policy's tensors, normalised by the policy's own normaliser: the
trainer (which also updates the statistics), the evaluator and the analysis all go through it.
:class:`PolicyInput` is built once per call (by :meth:`ActorCritic.prepare` for the plain
forward, by :class:`~modumorph.policies.stepper.RolloutStepper` for rollouts) and read by both
networks, so that the actor and the critic never check, convert or group the batch twice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .grouping import RobotGroups, Tokens
from .modulation import Modulation
from .normalize import ObsNormalizer

# Observation parts passed on as they are (proprioception is normalised).
OBS_KEYS = ("context", "limb_mask", "action_mask", "height_map")


def torch_observation(
    obs: dict[str, np.ndarray], normalizer: ObsNormalizer, update: bool = False
) -> dict[str, Tensor]:
    """The policy's input tensors (CPU) of a batch of env observations: ``proprioceptive``
    normalised (padded tokens exactly 0), the other parts as they are. ``update`` first adds
    the batch to the normaliser's statistics (training)."""
    proprio, mask = obs["proprioceptive"], obs["limb_mask"]
    if update:
        normalizer.update(proprio, mask)
    out = {"proprioceptive": torch.from_numpy(normalizer.normalize(proprio, mask))}
    for key in OBS_KEYS:
        if key in obs:
            out[key] = torch.from_numpy(np.ascontiguousarray(obs[key]))
    return out


@dataclass
class PolicyInput:
    """An observation batch checked, converted and grouped by robot once for both networks."""

    proprio: Tensor  # (B, S, 52) float
    limb_mask: Tensor  # (B, S) bool, True = real
    action_mask: Tensor  # (B, S, 2) bool, True = real slot
    height_map: Tensor | None
    groups: RobotGroups | None
    dropout_seeds: Tensor | None = None  # (B,) per-sample dropout masks (seeded_dropout)
    # Per-network (actor, critic) modulation already indexed like ``groups`` (RolloutStepper).
    modulation: tuple[Modulation, Modulation] | None = None
    tokens: Tokens | None = None  # compute the real tokens alone (RolloutStepper)
