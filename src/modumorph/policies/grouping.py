"""Grouping a batch by robot, and applying per-robot linear layers without per-sample copies.

HN-generated weights, node-wise weights and fixed-attention matrices depend on the robot alone.
A PPO minibatch of 5120 samples holds only ~100 robots, so these are computed for the U distinct
robots and each sample is mapped to its robot by ``inverse`` (B,). The reference instead
materialises (S, B, 52, 128) generated weights per sample (~1.6 GB per network at a 5120
minibatch).

:func:`grouped_linear` applies per-(robot, limb slot) weights (U, S, i, o) to tokens (B, S, i).
Samples are sorted by robot and cut into equal chunks of ``c = ceil(B / U)`` samples, each chunk
belonging to one robot, so the whole layer is a single ``bmm`` over (chunk, real token slot)
small matrices: padded slots (a quarter of Unimal-100's, more of the generated robots') are
not computed and come out 0. With U robots present, at most ``U + B / c <= 2U`` chunks are
formed: one per sample only when every sample is a different robot (and then B = U).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


def coarse_shapes(t: Tensor) -> bool:
    """Whether data-dependent sizes (rows, chunks, entries) should be rounded up here: under
    bf16 autocast on CPU, where oneDNN builds and caches a kernel per matrix shape and a
    shape it has not seen costs about a millisecond more per layer and pass
    (:meth:`Tokens.padded_rows`). fp32 (MKL) and accelerators keep the exact sizes."""
    return t.device.type == "cpu" and torch.is_autocast_enabled("cpu")


@dataclass
class GroupPlan:
    """Index arithmetic of the chunked ``bmm`` (shared by every per-robot layer of a batch)."""

    chunk_size: int
    chunk_robot: Tensor  # (K,) robot index of each chunk
    gather: Tensor  # (K * c,) sample index per chunk position, B = padding row
    position: Tensor  # (B,) chunk position of each sample

    @staticmethod
    def build(
        inverse: Tensor, num_robots: int, num_present: int | None = None, coarse: bool = False
    ) -> GroupPlan:
        """``num_robots`` indexable robots, of which ``num_present`` occur in ``inverse``.
        ``coarse``: a chunk size above 32 rounded up to a multiple of 8 (see
        :func:`coarse_shapes`; at most 22 % more chunk rows, smaller sizes stay exact)."""
        b = inverse.numel()
        dev = inverse.device
        c = max(1, math.ceil(b / (num_present or num_robots)))
        if coarse and c > 32:
            c = _round_up(c, 8)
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
class SlotPlan:
    """The chunked ``bmm`` on real token slots alone: one entry per (chunk, real slot of the
    chunk's robot), so a layer reads and writes its rows with one gather each way.

    Why: the (chunk, every slot) layout computed the padded slots too and needed two
    transposing copies around the ``bmm``; this one does the same per-row arithmetic on the
    real rows only, with the same numbers.
    """

    entries: int  # E
    chunk_size: int  # c
    rows: Tensor  # (E * c,) row b * S + s of the flat input per entry position; B * S: zeros
    weights: Tensor  # (E,) flat index robot * S + slot of each entry's weight
    outputs: Tensor  # (B * S,) row of the flat output per token slot; E * c: zeros (padding)

    @staticmethod
    def build(plan: GroupPlan, limb_mask: Tensor, coarse: bool = False) -> SlotPlan:
        """``limb_mask`` (U, S): the real slots of each robot. ``coarse``: the entry count
        rounded up to a multiple of 16 with entries that read the zero row and whose outputs
        nothing reads (see :func:`coarse_shapes`)."""
        k, c = plan.chunk_robot.numel(), plan.chunk_size
        s = limb_mask.shape[1]
        b = plan.position.numel()
        dev = limb_mask.device
        entry_chunk, entry_slot = torch.nonzero(
            limb_mask.index_select(0, plan.chunk_robot), as_tuple=True
        )
        e = entry_chunk.numel()
        entry_of = torch.full((k, s), -1, dtype=torch.long, device=dev)
        entry_of[entry_chunk, entry_slot] = torch.arange(e, device=dev)
        samples = plan.gather.view(k, c).index_select(0, entry_chunk)  # (E, c); b: padding
        rows = torch.where(samples == b, b * s, samples * s + entry_slot[:, None])
        weights = plan.chunk_robot.index_select(0, entry_chunk) * s + entry_slot
        padded = _round_up(e, 16) if coarse else e
        if padded > e:
            rows = torch.cat([rows, rows.new_full((padded - e, c), b * s)])
            weights = torch.cat([weights, weights[:1].expand(padded - e)])
        chunk, place = plan.position // c, plan.position % c  # of each sample
        entry = entry_of.index_select(0, chunk)  # (B, S): -1 on padded slots
        outputs = torch.where(entry >= 0, entry * c + place[:, None], padded * c)
        return SlotPlan(padded, c, rows.reshape(-1), weights, outputs.reshape(-1))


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
    _slot_plan: SlotPlan | None = field(default=None, repr=False)

    @property
    def num_robots(self) -> int:
        return self.limb_mask.shape[0]

    @property
    def num_present(self) -> int:
        return self.num_robots if self.present is None else self.present

    @property
    def plan(self) -> GroupPlan:
        if self._plan is None:
            coarse = coarse_shapes(self.inverse)
            self._plan = GroupPlan.build(self.inverse, self.num_robots, self.num_present, coarse)
        return self._plan

    @property
    def slot_plan(self) -> SlotPlan:
        if self._slot_plan is None:
            coarse = coarse_shapes(self.inverse)
            self._slot_plan = SlotPlan.build(self.plan, self.limb_mask, coarse)
        return self._slot_plan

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
    """``y[b, s] = x[b, s] @ weight[r(b), s] + bias[r(b), s]`` at the real slots of robot
    r(b) (``groups.limb_mask``); 0 at its padded slots, or computed there too on the plain
    per-sample paths (every consumer masks them).

    ``x`` (B, S, i); ``weight`` (U, S, i, o) in (in, out) layout; ``bias`` (U, S, o).
    """
    b, s, i = x.shape
    o = weight.shape[-1]
    if groups.identity:  # plain per-sample path (reference behaviour), one fused op
        return _per_sample(x, weight, bias)
    if b <= groups.num_present:  # one sample per robot: a plain gather is no larger
        w = weight.index_select(0, groups.inverse)
        return _per_sample(x, w, bias.index_select(0, groups.inverse))
    plan = groups.slot_plan
    e, c = plan.entries, plan.chunk_size
    rows = torch.cat([x.reshape(b * s, i), x.new_zeros(1, i)]).index_select(0, plan.rows)
    w = weight.reshape(-1, i, o).index_select(0, plan.weights)
    bb = bias.reshape(-1, 1, o).index_select(0, plan.weights)
    y = torch.baddbmm(bb, rows.view(e, c, i), w).reshape(e * c, o)
    return torch.cat([y, y.new_zeros(1, o)]).index_select(0, plan.outputs).view(b, s, o)


def _per_sample(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """``x`` (B, S, i) through its own ``weight`` (B, S, i, o) and ``bias`` (B, S, o): one
    ``baddbmm`` over B*S (1 x i) rows (an einsum plus an add cost two ops and a parse)."""
    b, s, i = x.shape
    o = weight.shape[-1]
    y = torch.baddbmm(
        bias.reshape(b * s, 1, o), x.reshape(b * s, 1, i), weight.reshape(b * s, i, o)
    )
    return y.view(b, s, o)


@dataclass
class Tokens:
    """The real (unpadded) tokens of a (B, S) batch, in row-major order.

    Why: robots fill on average ~7 of the 12 token slots, and every per-token layer (embedding,
    projections, feed-forward, decoder, LayerNorm) is row-wise, so a rollout computes them on
    the R real tokens alone, (R, ...) instead of (B, S, ...). Only attention mixes tokens; it
    runs on the padded layout with zeros in the padding, whose keys it masks out anyway.
    """

    index: Tensor  # (R,) flat position b * S + s of each real token
    sample: Tensor  # (R,) its sample b
    slot: Tensor  # (R,) its token slot s
    batch: int
    slots: int
    # (P,) the rows ``pack`` gathers when P > R: ``index``, then copies of its first entry
    # (see :meth:`padded_rows`); None: ``index`` itself.
    rows: Tensor | None = None

    @staticmethod
    def of(limb_mask: Tensor) -> Tokens:
        b, s = limb_mask.shape
        return Tokens.at(torch.nonzero(limb_mask.reshape(-1)).flatten(), b, s)

    @staticmethod
    def at(index: Tensor, batch: int, slots: int) -> Tokens:
        """Real tokens at the flat positions ``index``, in that (any) order."""
        sample = torch.div(index, slots, rounding_mode="floor")
        return Tokens(index, sample, index % slots, batch, slots)

    def padded_rows(self) -> Tokens:
        """These tokens with ``pack`` giving a row count rounded up to a coarse multiple:
        the R real rows, then copies of the first one (a multiple of 64 rows, or of 1/32 to
        1/64 of R above 2,048 rows: at most ~3 % more there).

        Why: bf16 matrix products on CPU go through oneDNN, which builds (JIT-compiles) a
        kernel for every new shape and caches it, and a new shape costs about as much again
        as the product itself. The real-token count of a PPO minibatch changes every time,
        so with exact sizes each minibatch would pay for new kernels in every layer. The extra rows are the first real token's values all
        the way through (every layer is row-wise, and attention reads only the real rows),
        :meth:`unpack` drops them, and they get zero gradient."""
        r = int(self.index.numel())
        p = _round_up(r, max(64, 1 << max(0, r.bit_length() - 6)))
        if p == r:
            return self
        rows = torch.cat([self.index, self.index[:1].expand(p - r)])
        return Tokens(self.index, self.sample, self.slot, self.batch, self.slots, rows)

    def pack(self, t: Tensor) -> Tensor:
        """(B, S, ...) -> (R, ...) (or (P, ...), see :meth:`padded_rows`)."""
        index = self.index if self.rows is None else self.rows
        return t.reshape(self.batch * self.slots, *t.shape[2:]).index_select(0, index)

    def unpack(self, t: Tensor) -> Tensor:
        """(R, ...) -> (B, S, ...) with zeros on the padded tokens.

        In place into the zeros (``index_copy_``): the out-of-place form first clones the
        zeros, one more pass over the padded tensor (9 MB for MetaMorph*'s query, key and
        value of a 1,024-sample minibatch). The zeros need no gradient, so autograd keeps
        only the source's (``index_select`` of the gradient). Rows past the R
        real ones (:meth:`padded_rows`) are left out."""
        if self.rows is not None:
            t = t[: self.index.shape[0]]
        out = t.new_zeros(self.batch * self.slots, *t.shape[1:])
        return out.index_copy_(0, self.index, t).view(self.batch, self.slots, *t.shape[1:])


def token_linear(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """``x`` (R, i) of real tokens through their own ``weight`` (R, i, o) and ``bias`` (R, o)."""
    return torch.baddbmm(bias.unsqueeze(1), x.unsqueeze(1), weight).squeeze(1)


class TokenLayout:
    """Which packed row holds which real token, for per-token tensors kept across a rollout.

    Why: when one env slot changes robot, re-packing every slot's tokens would copy all the
    per-token parameters (~3 MB for the small model). Here the slot's new tokens reuse its old
    rows, more go at the end, and rows left over are filled with the last rows, so only the
    changed slot's rows and a few moved ones are written. Rows stay dense (0..R-1).
    """

    def __init__(self, slots: int):
        self.slots = slots
        self.owner: list[tuple[int, int]] = []  # packed row -> (sample, token slot)
        self.rows_of: dict[int, list[int]] = {}  # sample -> its packed rows, in token order

    def reset(self, real: list[list[int]]) -> None:
        """Row-major layout of samples whose real token slots are ``real[b]``."""
        self.owner = [(b, s) for b, slots in enumerate(real) for s in slots]
        self.rows_of = {}
        for row, (b, _) in enumerate(self.owner):
            self.rows_of.setdefault(b, []).append(row)

    def replace(self, real: dict[int, list[int]]) -> tuple[list[int], list[int], list[int]]:
        """New real token slots for the samples in ``real``; returns the rows to move
        (``src`` -> ``dst``, old tokens of other samples) and the rows that receive the new
        tokens, in the order of ``real`` and of its slots."""
        holes = sorted(r for b in real for r in self.rows_of.pop(b))
        written: list[int] = []
        for b, slots in real.items():
            rows = self.rows_of[b] = []
            for s in slots:
                if len(written) < len(holes):
                    row = holes[len(written)]
                    self.owner[row] = (b, s)
                else:
                    row = len(self.owner)
                    self.owner.append((b, s))
                written.append(row)
                rows.append(row)
        left = holes[len(written) :]
        src: list[int] = []
        dst: list[int] = []
        free = set(left)
        for hole in left:
            while len(self.owner) - 1 in free:  # trailing holes just go
                free.discard(len(self.owner) - 1)
                self.owner.pop()
            if hole not in free:
                continue
            last = len(self.owner) - 1
            b, s = self.owner.pop()
            self.owner[hole] = (b, s)
            rows = self.rows_of[b]
            rows[rows.index(last)] = hole
            free.discard(hole)
            src.append(last)
            dst.append(hole)
        return src, dst, written

    def tokens(self, batch: int, device: torch.device) -> Tokens:
        index = torch.tensor([b * self.slots + s for b, s in self.owner], device=device)
        return Tokens.at(index, batch, self.slots)
