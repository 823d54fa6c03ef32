"""Grouping a batch by robot, and applying per-robot linear layers without per-sample copies.

HN-generated weights, node-wise weights and fixed-attention matrices depend on the robot alone.
A PPO minibatch of 5120 samples holds only ~100 robots, so these are computed for the U distinct
robots and each sample is mapped to its robot by ``inverse`` (B,). The reference instead
materialises (S, B, 52, 128) generated weights per sample (~1.6 GB per network, facts 2.7).

:func:`grouped_linear` applies per-(robot, limb slot) weights (U, S, i, o) to tokens (B, S, i).
Samples are sorted by robot and cut into equal chunks of ``c = ceil(B / U)`` samples, each chunk
belonging to one robot, so the whole layer is a single ``bmm`` over (chunks x S) small matrices.
With U robots present, at most ``U + B / c <= 2U`` weight blocks are gathered: one per
sample only when every sample is a different robot (and then B = U).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor


@dataclass
class GroupPlan:
    """Index arithmetic of the chunked ``bmm`` (shared by every per-robot layer of a batch)."""

    chunk_size: int
    chunk_robot: Tensor  # (K,) robot index of each chunk
    gather: Tensor  # (K * c,) sample index per chunk position, B = padding row
    position: Tensor  # (B,) chunk position of each sample

    @staticmethod
    def build(inverse: Tensor, num_robots: int, num_present: int | None = None) -> GroupPlan:
        """``num_robots`` indexable robots, of which ``num_present`` occur in ``inverse``."""
        b = inverse.numel()
        dev = inverse.device
        c = max(1, math.ceil(b / (num_present or num_robots)))
        counts = torch.bincount(inverse, minlength=num_robots)
        chunks = (counts + c - 1) // c
        chunk_robot = torch.repeat_interleave(torch.arange(num_robots, device=dev), chunks)
        order = torch.argsort(inverse, stable=True)
        sorted_robot = inverse[order]
        robot_start = torch.cumsum(counts, 0) - counts
        rank = torch.arange(b, device=dev) - robot_start[sorted_robot]
        chunk_start = torch.cumsum(chunks, 0) - chunks
        pos_sorted = (chunk_start[sorted_robot] + rank // c) * c + rank % c
        gather = torch.full((chunk_robot.numel() * c,), b, dtype=torch.long, device=dev)
        gather[pos_sorted] = order
        position = torch.empty(b, dtype=torch.long, device=dev)
        position[order] = pos_sorted
        return GroupPlan(c, chunk_robot, gather, position)


@dataclass
class RobotGroups:
    """Which robot each sample of a batch belongs to, and the per-robot inputs.

    ``identity`` groups (one "robot" per sample) are the uncached path: every per-robot quantity
    is then computed per sample, exactly like the reference.
    """

    inverse: Tensor  # (B,) index into the U robots
    context: Tensor | None  # (U, S, C), zero on padded tokens
    limb_mask: Tensor  # (U, S) bool
    robot_ids: Tensor | None  # (U,) ids given by the caller, if any
    identity: bool
    present: int | None = None  # robots that occur in the batch, when fewer than U
    _plan: GroupPlan | None = field(default=None, repr=False)

    @property
    def num_robots(self) -> int:
        return self.limb_mask.shape[0]

    @property
    def num_present(self) -> int:
        return self.num_robots if self.present is None else self.present

    @property
    def plan(self) -> GroupPlan:
        if self._plan is None:
            self._plan = GroupPlan.build(self.inverse, self.num_robots, self.num_present)
        return self._plan

    @staticmethod
    def build(
        limb_mask: Tensor, context: Tensor | None, robot_ids: Tensor | None, cache: bool
    ) -> RobotGroups:
        """Deduplicate by ``robot_ids`` when given, otherwise by (context, mask) rows."""
        b = limb_mask.shape[0]
        if context is not None:
            context = context * limb_mask.unsqueeze(-1).to(context.dtype)
        if not cache:
            return RobotGroups(
                torch.arange(b, device=limb_mask.device),
                context,
                limb_mask,
                robot_ids,
                identity=True,
            )
        if robot_ids is not None:
            uniq, inverse = torch.unique(robot_ids, return_inverse=True)
            first = torch.full((uniq.numel(),), b, dtype=torch.long, device=inverse.device)
            first.scatter_reduce_(0, inverse, torch.arange(b, device=inverse.device), "amin")
            ctx = None if context is None else context[first]
            return RobotGroups(inverse, ctx, limb_mask[first], uniq, identity=False)
        if context is None:
            raise ValueError("grouping by robot needs robot_ids or a context")
        s = limb_mask.shape[1]
        key = torch.cat([context.reshape(b, -1), limb_mask.to(context.dtype)], dim=1)
        uniq, inverse = torch.unique(key, dim=0, return_inverse=True)
        ctx = uniq[:, :-s].reshape(uniq.shape[0], s, -1)
        return RobotGroups(inverse, ctx, uniq[:, -s:] > 0.5, None, identity=False)


def gather_robots(t: Tensor, groups: RobotGroups) -> Tensor:
    """Per-robot tensor (U, ...) -> per-sample (B, ...); differentiable (index_select)."""
    if groups.identity:
        return t
    return t.index_select(0, groups.inverse)


def grouped_linear(x: Tensor, weight: Tensor, bias: Tensor, groups: RobotGroups) -> Tensor:
    """``y[b, s] = x[b, s] @ weight[r(b), s] + bias[r(b), s]``.

    ``x`` (B, S, i); ``weight`` (U, S, i, o) in (in, out) layout; ``bias`` (U, S, o).
    """
    b, s, i = x.shape
    o = weight.shape[-1]
    if groups.identity:  # plain per-sample path (reference behaviour), one fused op
        return _per_sample(x, weight, bias)
    if b <= groups.num_present:  # one sample per robot: a plain gather is no larger
        w = weight.index_select(0, groups.inverse)
        return _per_sample(x, w, bias.index_select(0, groups.inverse))
    plan = groups.plan
    c, k = plan.chunk_size, plan.chunk_robot.numel()
    x_pad = torch.cat([x, x.new_zeros(1, s, i)], dim=0).index_select(0, plan.gather)
    x_chunks = x_pad.view(k, c, s, i).transpose(1, 2).reshape(k * s, c, i)
    w = weight.index_select(0, plan.chunk_robot).reshape(k * s, i, o)
    bb = bias.index_select(0, plan.chunk_robot).reshape(k * s, 1, o)
    y = torch.baddbmm(bb, x_chunks, w)
    y = y.view(k, s, c, o).transpose(1, 2).reshape(k * c, s, o)
    return y.index_select(0, plan.position)


def _per_sample(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """``x`` (B, S, i) through its own ``weight`` (B, S, i, o) and ``bias`` (B, S, o): one
    ``baddbmm`` over B*S (1 x i) rows (an einsum plus an add cost two ops and a parse)."""
    b, s, i = x.shape
    o = weight.shape[-1]
    y = torch.baddbmm(
        bias.reshape(b * s, 1, o), x.reshape(b * s, 1, i), weight.reshape(b * s, i, o)
    )
    return y.view(b, s, o)
