"""The per-env-slot inference cache: the policy's per-robot work kept per slot between steps.

Split from :mod:`.actor_critic` because it is an optimisation of :meth:`ActorCritic.act` /
:meth:`ActorCritic.value` for loops that step the same env slots again and again (training's
rollouts, the evaluation's episode loop), not part of the model: the caller creates one
``RolloutStepper(policy)`` per loop. It uses only the policy's public methods.
"""

from __future__ import annotations

import torch
from torch import Tensor

from modumorph.errors import ModumorphError

from .actor_critic import ActorCritic, Obs
from .grouping import RobotGroups, TokenLayout, Tokens
from .inputs import PolicyInput
from .modulation import Modulation, RobotEntries


class RolloutStepper:
    """:meth:`ActorCritic.act` / :meth:`~ActorCritic.value` for the N env slots of a rollout,
    keeping each slot's per-robot work from step to step.

    Why: a rollout calls the policy T times on the same N envs, and a slot's robot changes
    only when its episode ends. The per-batch path deduplicates the batch, looks every robot
    up in the memo and gathers its attention and generated weights again at every step; here
    they are laid out per slot once and kept, and only the slots whose robot changed are
    recomputed (a robot met earlier in the rollout is copied from :class:`RobotEntries`).
    The layout is per real token (:class:`Tokens`): padded tokens, ~40% of the slots, are
    not computed at all.

    Never stale: a slot is refilled when its robot id, context, limb mask or action mask
    differs from the stored one, and every slot when any parameter or the autocast state
    changes (see :meth:`_signature_of`) or the batch size changes. Outputs equal the plain
    forward (:meth:`ActorCritic.act`) to float tolerance, with the same random draws.
    Gradients must be off (rollouts only).
    """

    def __init__(self, policy: ActorCritic):
        self.policy = policy
        cfg = policy.cfg
        self.transformer = cfg.architecture == "transformer"
        self.per_robot = self.transformer and cfg.per_robot
        self._signature: object = None
        # The per-robot networks' parameters, whose changes invalidate every stored piece.
        self._params = (*policy.actor.parameters(), *policy.critic.parameters())
        self._key: tuple[Tensor | None, Tensor, Tensor, Tensor | None] | None = None
        self._layout = TokenLayout(cfg.num_tokens)  # packed rows of the per-token tensors
        self._layout_shape: tuple[int, int] = (0, 0)
        self._store: list[Tensor] = []  # the flat modulation of both networks (see _refill)
        self._whole: list[bool] = []  # per flat tensor: per slot (attention) or per token
        self._tokens_at: Tokens | None = None
        self._template: tuple[Modulation, Modulation] | None = None  # structure of _mods
        self._robots = RobotEntries()
        self._mods: tuple[Modulation, Modulation] | None = None
        self._groups: RobotGroups | None = None
        self._tokens: Tokens | None = None  # None: action slots outside the limbs

    def prepare(self, obs: Obs, robot_ids: Tensor | None = None) -> PolicyInput:
        """The checked input, with the slots' stored modulation refreshed where stale."""
        if torch.is_grad_enabled():
            raise ModumorphError("RolloutStepper: call it with gradients off (no_grad)")
        policy = self.policy
        if not self.transformer:
            return policy.prepare(obs, robot_ids)
        proprio, limb_mask, action_mask, height_map, context = policy.check(obs)
        ids = policy.robot_ids_of(robot_ids, proprio) if self.per_robot else None
        if self.per_robot and ids is None and context is None:
            raise ModumorphError(f"{policy.cfg.method}: node-wise parameters need robot_ids")
        dev = limb_mask.device
        signature = None
        if self.per_robot:
            signature = self._signature_of(dev)
        key = (ids, limb_mask, action_mask, context)
        if self._key is None or signature != self._signature or not self._same_kind(key):
            self._refresh(None, signature, key)
        else:
            rows = self._changed(key)
            if rows is not None:
                self._refresh(rows, signature, key)
        if self._tokens is None:  # padded slots that act: the plain layout, as it is
            return policy.prepare(obs, robot_ids)
        return PolicyInput(
            proprio,
            limb_mask,
            action_mask,
            height_map,
            self._groups,
            modulation=self._mods,
            tokens=self._tokens,
        )

    def _signature_of(self, device: torch.device) -> object:
        """Changes whenever any parameter is updated in place (optimizer step,
        load_state_dict) or moved, or the autocast state changes; ``_version`` is PyTorch's
        in-place counter. Two flat tuples (not one of pairs): this runs at every step."""
        params = (
            tuple([p.data_ptr() for p in self._params]),
            tuple([p._version for p in self._params]),
        )
        dt = (
            torch.get_autocast_dtype(device.type)
            if torch.is_autocast_enabled(device.type)
            else None
        )
        return params, dt

    def act(
        self,
        obs: Obs,
        robot_ids: Tensor | None = None,
        deterministic: bool = False,
        dropout_seeds: Tensor | None = None,
        generator: torch.Generator | None = None,
        *,
        with_value: bool = True,
        record: list[Tensor] | None = None,
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """:meth:`ActorCritic.act` on the slots' stored work (same random draws)."""
        return self.policy.act(
            self.prepare(obs, robot_ids), None, deterministic, dropout_seeds, generator,
            with_value=with_value, record=record,
        )  # fmt: skip

    def value(
        self, obs: Obs, robot_ids: Tensor | None = None, dropout_seeds: Tensor | None = None
    ) -> Tensor:
        """:meth:`ActorCritic.value` on the slots' stored work."""
        return self.policy.value(self.prepare(obs, robot_ids), None, dropout_seeds)

    def _same_kind(self, key: tuple) -> bool:
        """Whether the stored key has this batch size and, like this call, ids or none."""
        old = self._key
        assert old is not None
        return old[1].shape == key[1].shape and (old[0] is None) == (key[0] is None)

    def _changed(self, key: tuple) -> Tensor | None:
        """Rows whose key part (robot id, limb mask, action mask, context) differs from the
        stored one; None if none (one ``torch.equal`` per part in the common case)."""
        old = self._key
        assert old is not None
        if all(k is None or torch.equal(o, k) for o, k in zip(old, key, strict=True)):
            return None
        changed = (old[1] != key[1]).any(1) | (old[2] != key[2]).flatten(1).any(1)
        if key[0] is not None:
            changed |= old[0] != key[0]
        if key[3] is not None:
            changed |= (old[3] != key[3]).flatten(1).any(1)
        return torch.nonzero(changed).flatten()

    def _refresh(self, rows: Tensor | None, signature: object, key: tuple) -> None:
        """Refill ``rows`` (None: every slot, from scratch) and store the new key."""
        ids, limb_mask, action_mask, context = key
        fresh = limb_mask if rows is None else limb_mask[rows]
        if not bool(fresh.any(1).all()):  # slots not refreshed were checked before
            raise ModumorphError("observation 'limb_mask': every sample needs a real limb")
        if signature != self._signature:
            self._robots.clear()
        self._signature = signature
        n = limb_mask.shape[0]
        with torch.inference_mode():
            if self.per_robot:
                if rows is None:
                    self._mods = None  # a full refill
                self._layout_shape = tuple(limb_mask.shape)
                self._refill(list(range(n)) if rows is None else rows.tolist(), key)
            # Clones: the observation tensors may be views of env buffers reused next step.
            self._key = tuple(None if t is None else t.clone() for t in key)
        mask = self._key[1]
        outside = bool((action_mask & ~mask.unsqueeze(-1)).any())
        self._tokens = None if outside else self._tokens_at if self.per_robot else Tokens.of(mask)
        if self.per_robot:
            dev = mask.device
            self._groups = RobotGroups(torch.arange(n, device=dev), None, mask, self._key[0], True)

    def _refill(self, rows: list[int], key: tuple) -> None:
        """New pieces for ``rows`` (stored robots, or computed in one batch), written into the
        slots' modulation: attention per slot (N, H, S, S), the rest per real token (R, ...)
        in the rows of :attr:`_layout` (a full refill re-packs everything)."""
        ids, limb_mask, _, context = key
        ids_l = [None] * len(rows) if ids is None else ids[rows].tolist()
        ctx_l = [None] * len(rows) if context is None else list(context[rows])
        found = zip(ids_l, limb_mask[rows], ctx_l, strict=True)
        sources = [self._robots.get(i, m, c) for i, m, c in found]
        miss = [k for k, src in enumerate(sources) if src is None]
        if miss:
            for k, piece in zip(miss, self._compute([rows[k] for k in miss], key), strict=True):
                sources[k] = piece
        n, s = limb_mask.shape
        real = {r: torch.nonzero(limb_mask[r]).flatten().tolist() for r in rows}
        if self._mods is None or len(rows) == n:
            self._layout.reset([real[r] for r in range(n)])
            order = [sources[rows.index(r)] for r in range(n)]
            self._store = [self._packed(torch.cat(col), w) for col, w in self._columns(order)]
        else:
            src, dst, written = self._layout.replace(real)
            dev = limb_mask.device
            src_t, dst_t = torch.tensor(src, device=dev), torch.tensor(dst, device=dev)
            slots, written_t = torch.tensor(rows, device=dev), torch.tensor(written, device=dev)
            for stored, (col, whole) in zip(self._store, self._columns(sources), strict=True):
                if whole:
                    stored.index_copy_(0, slots, torch.cat(col))
                    continue
                if src:
                    stored.index_copy_(0, dst_t, stored.index_select(0, src_t))
                stored.index_copy_(0, written_t, torch.cat(col))
        used = len(self._layout.owner)
        flat = [t if whole else t[:used] for t, whole in zip(self._store, self._whole, strict=True)]
        assert self._template is not None
        n0 = len(self._template[0].flat())
        self._mods = (self._template[0].rebuild(flat[:n0]), self._template[1].rebuild(flat[n0:]))
        self._tokens_at = self._layout.tokens(n, limb_mask.device)

    def _columns(self, pieces: list[list[Tensor]]):
        """(the k-th tensor of every piece, whether it is per slot) for each flat tensor k."""
        return zip(zip(*pieces, strict=True), self._whole, strict=True)

    def _packed(self, t: Tensor, whole: bool) -> Tensor:
        """Storage for a full refill: per-slot tensors as they are; per-token ones with room
        for every token slot (N * S rows), so later refills write in place."""
        if whole:
            return t
        n, s = self._layout_shape
        out = t.new_empty(n * s, *t.shape[1:])
        out[: t.shape[0]] = t
        return out

    def _compute(self, rows: list[int], key: tuple) -> list[list[Tensor]]:
        """Both networks' modulation of the slots ``rows``, one piece per slot (actor first;
        attention (1, H, S, S), the rest (n_limbs, ...)), also put in the robot store."""
        ids, limb_mask, _, context = key
        r = torch.tensor(rows, device=limb_mask.device)
        sub_mask = limb_mask[r]
        sub_context = None if context is None else context[r]
        sub_ids = None if ids is None else ids[r]
        sub = RobotGroups.build(sub_mask, sub_context, sub_ids, cache=False)
        new = (
            self.policy.actor.compute_modulation(sub),
            self.policy.critic.compute_modulation(sub),
        )
        self._template = new
        attention = [len(m.attention or []) for m in new]
        parts = [(t, j < attention[0]) for j, t in enumerate(new[0].flat())]
        parts += [(t, j < attention[1]) for j, t in enumerate(new[1].flat())]
        self._whole = [whole for _, whole in parts]
        pieces = []
        for u in range(len(rows)):
            piece = [t[u : u + 1] if whole else t[u][sub_mask[u]] for t, whole in parts]
            pieces.append(piece)
            rid = None if sub_ids is None else int(sub_ids[u])
            ctx = None if sub_context is None else sub_context[u]
            self._robots.put(rid, sub_mask[u], ctx, piece)
        return pieces
