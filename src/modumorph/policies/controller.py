"""The per-limb transformer controller (MetaMorph base) with optional FA / HN / node-wise parts.

One instance is one network of the actor-critic (the actor with 2 outputs per token, the critic
with 1). Data flow per token, as in the published MetaMorph code: embedding (shared Linear, HN-generated or node-wise)
x sqrt(d) -> [+ learnt PE] -> [dropout] -> pre-LN encoder (standard or fixed attention) ->
[concat tiled height-map features] -> decoder (shared MLP, HN-generated or node-wise).

Under HN the shared embedding and decoder are *not* created (the reference creates them and
leaves them unused), so parameter counts are lower by exactly their size.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from modumorph.errors import ModumorphError

from .grouping import (
    RobotGroups,
    Tokens,
    coarse_shapes,
    gather_robots,
    grouped_linear,
    token_linear,
)
from .inputs import PolicyInput
from .modulation import ContextEncoder, HyperNetwork, Modulation, NodeWiseParams
from .policy_config import PolicyConfig
from .seeded_dropout import seeded_keep_mask
from .transformer import Encoder, init_output_layer, make_mlp


class TokenController(nn.Module):
    """Transformer over limb tokens mapping (B, S, 52) to (B, S, out_dim)."""

    def __init__(self, cfg: PolicyConfig, out_dim: int):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        hm_dim = cfg.height_map.out_dim if cfg.height_map is not None else 0
        self.decoder_dims = [d + hm_dim, *cfg.decoder_dims, out_dim]
        self.embed: nn.Linear | None = None
        if not (cfg.hypernet_embed or cfg.node_wise_embed):
            self.embed = nn.Linear(cfg.obs_dim, d)
            nn.init.uniform_(self.embed.weight, -cfg.embed_init, cfg.embed_init)
        self.pos = nn.Parameter(torch.randn(cfg.num_tokens, d)) if cfg.pos_embedding else None
        self.dropout = nn.Dropout(cfg.embed_dropout) if cfg.embed_dropout > 0 else None
        self.dropout_salt = out_dim  # actor (2) and critic (1) draw different masks
        self.encoder = Encoder(d, cfg.num_layers, cfg.num_heads, cfg.ff_dim, cfg.fixed_attention)
        self.height_map = None
        if cfg.height_map is not None:
            self.height_map = make_mlp(
                [cfg.height_map.input_dim, *cfg.height_map.hidden_dims], final_relu=True
            )
        self.decoder: nn.Sequential | None = None
        if not (cfg.hypernet_decoder or cfg.node_wise_decoder):
            self.decoder = make_mlp(self.decoder_dims, final_relu=False)
            init_output_layer(self.decoder[-1], cfg.decoder_init)
        self.fa_context = (
            ContextEncoder(cfg.context_dim, cfg.fa_context_dims, cfg.embed_init)
            if cfg.fixed_attention
            else None
        )
        self.hypernet = HyperNetwork(cfg, self.decoder_dims) if cfg.hypernet else None
        self.node_wise = NodeWiseParams(cfg, self.decoder_dims) if cfg.node_wise else None
        # Layout, not model: False runs the encoder on the padded tokens too (as the published
        # code does; the outputs at real tokens agree to float tolerance). Tests compare both.
        self.pack_encoder = True

    # -- per-robot part -------------------------------------------------------------------------
    def compute_modulation(self, groups: RobotGroups) -> Modulation:
        """FA attention, HN- or node-wise parameters for the U robots of ``groups``."""
        mod = Modulation()
        if self.fa_context is not None:
            emb = self.fa_context(groups.context)
            mod.attention = [
                layer.fixed_attention_weights(emb, groups.limb_mask)
                for layer in self.encoder.layers
            ]
        if self.hypernet is not None:
            mod.embed, mod.decoder = self.hypernet(groups.context)
        if self.node_wise is not None:
            ids = groups.robot_ids
            if ids is None:
                raise ModumorphError(
                    "node-wise parameters need robot_ids (the env info 'robot_id' of every sample)"
                )
            if int(ids.min()) < 0 or int(ids.max()) >= self.cfg.num_robots:
                raise ModumorphError(
                    f"robot_ids must be in [0, {self.cfg.num_robots}) for "
                    f"node-wise parameters, got {ids.min()}..{ids.max()}"
                )
            embed, decoder = self.node_wise(ids)
            mod.embed = embed if embed is not None else mod.embed
            mod.decoder = decoder if decoder is not None else mod.decoder
        return mod

    # -- forward --------------------------------------------------------------------------------
    def forward(
        self,
        inp: PolicyInput,
        modulation: Modulation | None = None,
        record: list[Tensor] | None = None,
    ) -> Tensor:
        """``inp`` (proprio (B, S, 52), masks, groups, ...) -> (B, S, out_dim).

        ``modulation`` is this network's per-robot part already indexed like ``inp.groups``
        (a rollout's per-env-slot store, see ``RolloutStepper``); without it the part is
        computed here for the robots of ``inp.groups``. ``inp.dropout_seeds`` (B,) makes the
        embedding-dropout mask a function of the sample (see :mod:`.seeded_dropout`).
        ``inp.tokens`` (the real tokens of the limb mask) computes the real tokens alone; the
        padded ones come out 0, and the per-token parameters of ``modulation`` are then given
        per real token, (R, ...). ``record`` collects the attention weights of every layer.
        """
        cfg = self.cfg
        proprio, limb_mask, groups, tokens = inp.proprio, inp.limb_mask, inp.groups, inp.tokens
        mod = modulation
        if cfg.per_robot:
            if groups is None:
                raise ModumorphError(
                    f"{cfg.method}: this controller needs robot groups (context and/or robot_ids)"
                )
            if mod is None:
                mod = self.compute_modulation(groups)
        if tokens is not None:
            proprio = tokens.pack(proprio)
        if self.embed is not None:
            x = self.embed(proprio)
        else:
            assert mod is not None and mod.embed is not None
            x = self._per_token(proprio, mod.embed, groups, tokens)
        if cfg.embed_scale:
            x = x * math.sqrt(cfg.d_model)
        if self.pos is not None:
            x = x + (self.pos if tokens is None else self.pos.index_select(0, tokens.slot))
        x = self._embed_dropout(x, limb_mask, inp.dropout_seeds, tokens)
        attention = None
        if mod is not None and mod.attention is not None:
            attention = [gather_robots(a, groups) for a in mod.attention]
        if tokens is None and self.pack_encoder and not bool(limb_mask.all()):
            # The padded layout (PPO's update, evaluation): the encoder's row-wise layers
            # (projections, feed-forward, LayerNorm; most of the update's work) run on the
            # real tokens alone (under CPU bf16 with a few copies of the first: oneDNN caches
            # a kernel per shape, Tokens.padded_rows); padded positions come out 0 and are
            # masked downstream.
            real = Tokens.of(limb_mask)
            if coarse_shapes(x):
                real = real.padded_rows()
            x = real.unpack(self.encoder(real.pack(x), limb_mask, attention, record, real))
        else:
            x = self.encoder(x, limb_mask, attention, record, tokens)
        if self.height_map is not None:
            if inp.height_map is None:
                raise ModumorphError(
                    f"{cfg.method}: obs['height_map'] (B, "
                    f"{cfg.height_map.input_dim}) is required for this task"
                )
            hm = self.height_map(inp.height_map).to(x.dtype)
            if tokens is None:
                hm = hm.unsqueeze(1).expand(-1, x.shape[1], -1)
            else:
                hm = hm.index_select(0, tokens.sample)
            x = torch.cat([x, hm], dim=-1)
        if self.decoder is not None:
            x = self.decoder(x)
        else:
            assert mod is not None and mod.decoder is not None
            n = len(mod.decoder)
            for j, layer in enumerate(mod.decoder):
                x = self._per_token(x, layer, groups, tokens)
                if j < n - 1:
                    x = torch.relu(x)
        return x if tokens is None else tokens.unpack(x)

    @staticmethod
    def _per_token(
        x: Tensor, layer: tuple[Tensor, Tensor], groups: RobotGroups, tokens: Tokens | None
    ) -> Tensor:
        if tokens is None:
            return grouped_linear(x, layer[0], layer[1], groups)
        return token_linear(x, layer[0], layer[1])

    def _embed_dropout(
        self, x: Tensor, limb_mask: Tensor, seeds: Tensor | None, tokens: Tokens | None
    ) -> Tensor:
        """Embedding dropout; on real tokens alone the mask is drawn for the padded shape and
        packed, so that it is the one the padded computation would draw."""
        if self.dropout is None or not self.training:
            return x
        shape = (*limb_mask.shape, x.shape[-1])
        if seeds is not None:
            keep = seeded_keep_mask(seeds, shape[1:], self.dropout.p, self.dropout_salt)
            return x * (keep if tokens is None else tokens.pack(keep)).to(x.dtype)
        if tokens is None:
            return self.dropout(x)
        return x * tokens.pack(self.dropout(x.new_ones(shape)))
