"""What the networks take: one observation batch, checked, converted and grouped by robot.

:class:`PolicyInput` is built once per call (by :meth:`ActorCritic.prepare` for the plain
forward, by :class:`~modumorph.policies.rollout.RolloutStepper` for rollouts) and read by both
networks, so that the actor and the critic never check, convert or group the batch twice.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from .grouping import RobotGroups, Tokens
from .modulation import Modulation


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
