"""Dropout whose mask is a pure function of a per-sample seed, for consistent PPO ratios.

MetaMorph's embedding dropout was sampled afresh in every forward pass, in the rollout and
again in each update minibatch, so PPO compared log-probabilities of two different
sub-networks and the probability ratio was noisy even before any update (the paper's
``fig:dropout``). With a seed stored per rollout sample, the update
regenerates exactly the mask the action was sampled with, wherever the sample lands in a
minibatch. The mask comes from a counter-based integer hash, so it needs no RNG state.
"""

from __future__ import annotations

import torch
from torch import Tensor

_M31 = (1 << 31) - 1


def _mix(x: Tensor) -> Tensor:
    """A 31-bit integer hash (products stay below 2**62, so int64 never overflows)."""
    for mult in (0x2C1B3C6D, 0x297A2D39, 0x1B873593):
        x = ((x ^ (x >> 15)) * mult) & _M31
    return x ^ (x >> 13)


def seeded_keep_mask(seeds: Tensor, shape: tuple[int, int], p: float, salt: int) -> Tensor:
    """(B, *shape) float mask of kept units scaled by 1/(1-p), determined by ``seeds`` (B,)."""
    n = shape[0] * shape[1]
    counter = torch.arange(n, device=seeds.device, dtype=torch.int64).view(1, *shape)
    x = ((seeds.long().view(-1, 1, 1) & _M31) * 0x3C6EF372 + salt) & _M31
    x = _mix((x + counter * 0x5BD1E995) & _M31)
    uniform = (x & 0xFFFFFF).float() / float(1 << 24)
    return (uniform >= p).float() / (1.0 - p)
