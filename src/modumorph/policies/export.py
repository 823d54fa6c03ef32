"""Freeze a trained actor for ONE robot into a standalone deployment module.

For a fixed robot everything that depends on the morphology is constant (paper Sec. 3.3): the
HN-generated (or node-wise) embedding and decoder parameters and the FA attention matrices are
computed once here and stored as buffers, and the context networks are dropped. Padded tokens
are dropped too: the module runs the transformer over the robot's real limbs only, which is
exact because padded tokens are never attended to.

The result maps ``proprioceptive`` (B, S, 52) [+ ``height_map`` (B, 1410)] to the action mean
(B, S, 2), zero on padded tokens and masked slots. The proprioception it takes is the env's,
raw: the policy's observation normaliser (its statistics as they are at export) is part of the
module, as it is part of the policy, so a deployed controller needs nothing else. :func:`to_exported_program` turns it into a
``torch.export`` program (saved/loaded with ``torch.export.save/load``; running it needs torch
only) and :func:`to_torchscript` into TorchScript (deprecated by PyTorch but still available).
ONNX is not offered: it needs the ``onnx``/``onnxscript`` packages, which are not dependencies.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modumorph.errors import ModumorphError

from .actor_critic import ActorCritic, Obs
from .controller import TokenController
from .mlp import MLPController
from .normalize import ObsNormalizer
from .transformer import EncoderLayer


class DeployedLayer(nn.Module):
    """An encoder layer over real tokens only, with its fixed attention (H, n, n) baked in."""

    def __init__(self, layer: EncoderLayer, attention: Tensor | None):
        super().__init__()
        self.d_model = layer.d_model
        self.num_heads = layer.num_heads
        self.fixed = attention is not None
        self.eps = layer.norm1.eps
        for name, t in (
            ("w_in", layer.in_proj_weight),
            ("b_in", layer.in_proj_bias),
            ("w_out", layer.out_proj.weight),
            ("b_out", layer.out_proj.bias),
            ("w1", layer.linear1.weight),
            ("b1", layer.linear1.bias),
            ("w2", layer.linear2.weight),
            ("b2", layer.linear2.bias),
            ("ln1_w", layer.norm1.weight),
            ("ln1_b", layer.norm1.bias),
            ("ln2_w", layer.norm2.weight),
            ("ln2_b", layer.norm2.bias),
        ):
            self.register_buffer(name, t.detach().clone())
        self.register_buffer(
            "attention", attention.detach().clone() if attention is not None else torch.zeros(0)
        )

    def _heads(self, t: Tensor) -> Tensor:
        return t.reshape(t.shape[0], t.shape[1], self.num_heads, -1).transpose(1, 2)

    def forward(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        h = F.layer_norm(x, [d], self.ln1_w, self.ln1_b, self.eps)
        if self.fixed:
            v = self._heads(F.linear(h, self.w_in[2 * d :], self.b_in[2 * d :]))
            o = torch.matmul(self.attention, v)
        else:
            qkv = F.linear(h, self.w_in, self.b_in)
            q, k, v = (
                self._heads(qkv[..., :d]),
                self._heads(qkv[..., d : 2 * d]),
                self._heads(qkv[..., 2 * d :]),
            )
            o = F.scaled_dot_product_attention(q, k, v)
        x = x + F.linear(o.transpose(1, 2).reshape(b, n, d), self.w_out, self.b_out)
        h = F.layer_norm(x, [d], self.ln2_w, self.ln2_b, self.eps)
        return x + F.linear(F.relu(F.linear(h, self.w1, self.b1)), self.w2, self.b2)


class PerTokenLinear(nn.Module):
    """``y[:, k] = x[:, k] @ W[k] + b[k]`` with fixed per-token weights (n, in, out)."""

    def __init__(self, weight: Tensor, bias: Tensor):
        super().__init__()
        self.register_buffer("weight", weight.detach().clone())
        self.register_buffer("bias", bias.detach().clone())

    def forward(self, x: Tensor) -> Tensor:
        return torch.einsum("bni,nio->bno", x, self.weight) + self.bias


class FrozenLinear(nn.Module):
    """A shared Linear layer frozen into buffers."""

    def __init__(self, layer: nn.Linear):
        super().__init__()
        self.register_buffer("weight", layer.weight.detach().clone())
        self.register_buffer("bias", layer.bias.detach().clone())

    def forward(self, x: Tensor) -> Tensor:
        return F.linear(x, self.weight, self.bias)


class FrozenNormalizer(nn.Module):
    """The policy's observation normalisation with fixed statistics: the arithmetic of
    :meth:`~modumorph.policies.normalize.ObsNormalizer.normalize` (float64, clip, float32,
    padded tokens 0), so a deployed module sees exactly the inputs the policy saw."""

    def __init__(self, obs_norm: ObsNormalizer, limb_mask: Tensor):
        super().__init__()
        stats = obs_norm.statistics()
        self.register_buffer("mean", torch.from_numpy(stats["mean"]))
        self.register_buffer("std", torch.from_numpy(np.sqrt(stats["var"] + obs_norm.eps)))
        self.register_buffer("limb_mask", limb_mask.float().clone().unsqueeze(-1))
        self.clip = float(obs_norm.clip)

    def forward(self, proprioceptive: Tensor) -> Tensor:
        x = (proprioceptive.double() - self.mean) / self.std
        return torch.clamp(x, -self.clip, self.clip).float() * self.limb_mask


class DeployedPolicy(nn.Module):
    """Actor mean of one robot: (B, S, 52) [+ (B, 1410)] -> (B, S, 2)."""

    def __init__(
        self,
        num_tokens: int,
        token_index: Tensor,
        action_mask: Tensor,
        embed: nn.Module,
        scale: float,
        pos: Tensor | None,
        layers: list[DeployedLayer],
        height_map: nn.Module | None,
        decoder: list[nn.Module],
        normalizer: nn.Module | None = None,
    ):
        super().__init__()
        self.normalizer = normalizer if normalizer is not None else nn.Identity()
        self.num_tokens = num_tokens
        self.register_buffer("token_index", token_index.clone())
        self.register_buffer("action_mask", action_mask.float().clone())
        self.embed = embed
        self.scale = scale
        self.use_pos = pos is not None
        self.register_buffer("pos", pos.detach().clone() if pos is not None else torch.zeros(0))
        self.layers = nn.ModuleList(layers)
        self.use_height_map = height_map is not None
        self.height_map_dim = height_map[0].in_features if height_map is not None else 0
        self.height_map = height_map if height_map is not None else nn.Identity()
        self.decoder = nn.ModuleList(decoder)

    def forward(self, proprioceptive: Tensor, height_map: Tensor | None = None) -> Tensor:
        x = self.normalizer(proprioceptive).index_select(1, self.token_index)
        x = self.embed(x) * self.scale
        if self.use_pos:
            x = x + self.pos
        for layer in self.layers:
            x = layer(x)
        if self.use_height_map:
            assert height_map is not None
            hm = self.height_map(height_map)
            x = torch.cat([x, hm.unsqueeze(1).expand(-1, x.shape[1], -1)], dim=-1)
        n = len(self.decoder)
        for j, dec in enumerate(self.decoder):
            x = dec(x)
            if j < n - 1:
                x = F.relu(x)
        out = torch.zeros(x.shape[0], self.num_tokens, x.shape[2], dtype=x.dtype, device=x.device)
        return out.index_copy(1, self.token_index, x) * self.action_mask


class DeployedMLP(nn.Module):
    """The MLP baseline's actor frozen for one robot (its limb mask and action mask)."""

    def __init__(
        self,
        actor: MLPController,
        limb_mask: Tensor,
        action_mask: Tensor,
        normalizer: nn.Module | None = None,
    ):
        super().__init__()
        self.normalizer = normalizer if normalizer is not None else nn.Identity()
        self.body = copy.deepcopy(actor.body).requires_grad_(False)
        self.head = copy.deepcopy(actor.head).requires_grad_(False)
        self.use_height_map = actor.height_map is not None
        self.height_map = (
            copy.deepcopy(actor.height_map).requires_grad_(False)
            if actor.height_map is not None
            else nn.Identity()
        )
        self.height_map_dim = actor.height_map[0].in_features if self.use_height_map else 0
        self.out_dim = actor.out_dim
        self.register_buffer("limb_mask", limb_mask.float().clone().unsqueeze(-1))
        self.register_buffer("action_mask", action_mask.float().clone())

    def forward(self, proprioceptive: Tensor, height_map: Tensor | None = None) -> Tensor:
        b = proprioceptive.shape[0]
        x = (self.normalizer(proprioceptive) * self.limb_mask).reshape(b, -1)
        if self.use_height_map:
            assert height_map is not None
            x = torch.cat([x, self.height_map(height_map)], dim=-1)
        y = self.head(self.body(x)).reshape(b, self.action_mask.shape[0], self.out_dim)
        return y * self.action_mask


def _single(obs: Obs) -> Obs:
    """Accept one robot's obs unbatched ((S, 52) ...) or batched (first sample is used)."""
    out = {}
    for k, v in obs.items():
        v = torch.as_tensor(v)
        unbatched = {
            "proprioceptive": 2,
            "context": 2,
            "limb_mask": 1,
            "action_mask": 2,
            "height_map": 1,
        }.get(k)
        out[k] = v.unsqueeze(0) if unbatched is not None and v.dim() == unbatched else v[:1]
    return out


@torch.no_grad()
def export_policy(
    policy: ActorCritic, obs: Obs, robot_id: int | None = None, normalize: bool = True
) -> nn.Module:
    """Freeze ``policy``'s actor for the robot described by ``obs`` (its context and masks).

    ``robot_id`` is needed for node-wise variants. The returned module is in eval mode and
    shares no tensors with ``policy``. It takes the env's raw proprioception and normalises it
    with the policy's statistics as they are now (``normalize=False``: it takes proprioception
    already normalised, as the policy's own networks do).
    """
    one = _single(obs)
    ids = None if robot_id is None else torch.tensor([robot_id])
    inp = policy.prepare(one, ids)
    limb_mask, action_mask = inp.limb_mask[0], inp.action_mask[0]
    norm = FrozenNormalizer(policy.obs_norm, limb_mask) if normalize else None
    actor = policy.actor
    if isinstance(actor, MLPController):
        return DeployedMLP(actor, limb_mask, action_mask, norm).eval()
    if not isinstance(actor, TokenController):
        raise ModumorphError(f"cannot export a {type(actor).__name__}")
    cfg = policy.cfg
    idx = torch.nonzero(limb_mask).flatten()
    mod = actor.compute_modulation(inp.groups) if cfg.per_robot else None
    if actor.embed is not None:
        embed: nn.Module = FrozenLinear(actor.embed)
    else:
        w, b = mod.embed
        embed = PerTokenLinear(w[0, idx], b[0, idx])
    layers = []
    for li, layer in enumerate(actor.encoder.layers):
        att = None
        if mod is not None and mod.attention is not None:
            # Padded keys have weight exactly 0, so real rows over real keys are the full rows.
            att = mod.attention[li][0][:, idx][:, :, idx]
        layers.append(DeployedLayer(layer, att))
    if actor.decoder is not None:
        decoder: list[nn.Module] = [
            FrozenLinear(m) for m in actor.decoder if isinstance(m, nn.Linear)
        ]
    else:
        decoder = [PerTokenLinear(w[0, idx], b[0, idx]) for w, b in mod.decoder]
    pos = actor.pos[idx] if actor.pos is not None else None
    hm = copy.deepcopy(actor.height_map).requires_grad_(False) if actor.height_map else None
    scale = math.sqrt(cfg.d_model) if cfg.embed_scale else 1.0
    return DeployedPolicy(
        cfg.num_tokens, idx, action_mask, embed, scale, pos, layers, hm, decoder, norm
    ).eval()


def _examples(deployed: nn.Module, batch: int) -> tuple[Tensor, ...]:
    s = deployed.action_mask.shape[0]
    x = torch.zeros(batch, s, 52)
    if deployed.height_map_dim:
        return x, torch.zeros(batch, deployed.height_map_dim)
    return (x,)


def to_exported_program(deployed: nn.Module, batch: int = 4) -> torch.export.ExportedProgram:
    """``torch.export`` the deployed module with a dynamic batch axis."""
    args = _examples(deployed, batch)
    b = torch.export.Dim("batch", min=1, max=1 << 16)
    shapes = tuple({0: b} for _ in args)
    return torch.export.export(deployed, args, dynamic_shapes=shapes)


def to_torchscript(deployed: nn.Module) -> torch.jit.ScriptModule:
    """TorchScript version (``torch.jit.script``; deprecated upstream, kept for C++ users)."""
    return torch.jit.script(deployed)


def save_deployed(deployed: nn.Module, path: str | Path) -> Path:
    """Save as a ``torch.export`` program (``.pt2``); load with :func:`load_deployed`."""
    path = Path(path)
    torch.export.save(to_exported_program(deployed), str(path))
    return path


def load_deployed(path: str | Path) -> nn.Module:
    """Load a program saved by :func:`save_deployed` as a callable module (torch only)."""
    return torch.export.load(str(path)).module()
