"""Synthetic robots and observations in the contract format, for tests and benchmarks.

Real robots need MuJoCo and files; the controllers only need tensors of the right shapes and a
plausible padding pattern, so these generate 3-11-limb robots with a torso first, per-limb joint
slot patterns like UNIMAL's ([x], [y] or [x, y]) and context in [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .policy_config import HEIGHT_MAP_DIM


@dataclass(frozen=True)
class SyntheticRobots:
    """``num_robots`` robots: context (R, S, 35), limb_mask (R, S), action_mask (R, S, 2)."""

    context: Tensor
    limb_mask: Tensor
    action_mask: Tensor

    @property
    def num_robots(self) -> int:
        return self.limb_mask.shape[0]

    def observe(
        self, robot_ids: Tensor, generator: torch.Generator | None = None, height_map: bool = False
    ) -> dict[str, Tensor]:
        """A batch of observations (random proprioception) of the robots ``robot_ids`` (B,)."""
        ids = torch.as_tensor(robot_ids).long()
        lm = self.limb_mask[ids]
        b, s = lm.shape
        proprio = torch.randn(b, s, 52, generator=generator) * lm.unsqueeze(-1)
        obs = {
            "proprioceptive": proprio,
            "context": self.context[ids].clone(),
            "limb_mask": lm.to(torch.int8),
            "action_mask": self.action_mask[ids].to(torch.int8),
        }
        if height_map:
            obs["height_map"] = torch.randn(b, HEIGHT_MAP_DIM, generator=generator)
        return obs


def random_robots(
    num_robots: int,
    num_tokens: int = 12,
    min_limbs: int = 3,
    max_limbs: int = 11,
    context_dim: int = 35,
    generator: torch.Generator | None = None,
) -> SyntheticRobots:
    """Random robots with ``min_limbs``..``max_limbs`` tokens (torso included), padded."""
    n = torch.randint(min_limbs, max_limbs + 1, (num_robots,), generator=generator)
    tok = torch.arange(num_tokens)
    limb_mask = tok[None, :] < n[:, None]
    pattern = torch.tensor([[1, 0], [0, 1], [1, 1]], dtype=torch.bool)
    slots = pattern[torch.randint(0, 3, (num_robots, num_tokens), generator=generator)]
    slots[:, 0] = False  # the torso has no joints
    action_mask = slots & limb_mask.unsqueeze(-1)
    context = torch.rand(num_robots, num_tokens, context_dim, generator=generator) * 2 - 1
    context = context * limb_mask.unsqueeze(-1)
    return SyntheticRobots(context, limb_mask, action_mask)
