"""Pre-LN transformer encoder over limb tokens, with optional fixed (morphology-only) attention.

Written out by hand rather than with ``nn.MultiheadAttention`` so that a layer can take an
attention matrix computed elsewhere (fixed attention, possibly cached per robot) and so that the
attention weights can be recorded for tests. Parameter names, shapes and initialisation follow
``nn.MultiheadAttention``/``TransformerEncoderLayer``, which the published code uses: in-projection
xavier-uniform with zero bias, out-projection bias 0, Linear defaults elsewhere, LayerNorm 1/0.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .grouping import Tokens


def softmax_rows(scores: Tensor) -> Tensor:
    """``softmax(scores.float(), -1)`` for attention scores (..., S, S) with a short last dim.

    Why not ``torch.softmax(..., -1)`` on CPU: PyTorch's CPU kernel over a last dim as short
    as 12 vectorises poorly on some CPUs; the same softmax taken over dim 0 of the
    transposed (S, N) view runs its vectorised kernel across rows, and is as fast everywhere
    as the better of the two. Same values to float rounding; other devices keep the plain
    call.
    """
    scores = scores.float()
    if scores.device.type != "cpu":
        return torch.softmax(scores, dim=-1)
    rows = scores.reshape(-1, scores.shape[-1])
    return torch.softmax(rows.t(), dim=0).t().reshape(scores.shape)


# On CPU, PyTorch's fused attention wins only for the rollout's few samples: for a
# minibatch or the batched value pass the explicit form (two matrix products and a
# softmax) is faster, forward and backward, and under bf16 autocast it is at any size
# (12 tokens are too few for the fused kernel's tiling).
FUSED_ATTENTION_MAX_BATCH_CPU = 64


def _fused_attention_pays(x: Tensor, batch: int) -> bool:
    """Whether ``F.scaled_dot_product_attention`` beats the explicit form here (as measured,
    ``docs/training.md``): never under autocast; in fp32 on accelerators, and on CPU for
    small batches only."""
    if torch.is_autocast_enabled(x.device.type):
        return False
    return x.device.type != "cpu" or batch <= FUSED_ATTENTION_MAX_BATCH_CPU


class EncoderLayer(nn.Module):
    """``x <- x + Attn(LN1(x)); x <- x + FF(LN2(x))`` (pre-LN, no dropout).

    With fixed attention (paper Sec. 3.2) the layer also owns ``norm_context``; query
    and key come from ``LN_ctx(context embedding)``, the value from ``LN1(x)``, so the attention
    matrix depends on the morphology alone and :meth:`fixed_attention_weights` can be computed
    once per robot.
    """

    def __init__(self, d_model: int, num_heads: int, ff_dim: int, fixed_attention: bool = False):
        super().__init__()
        self.d_model = d_model
        self.num_heads = num_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
        self.out_proj = nn.Linear(d_model, d_model)
        self.linear1 = nn.Linear(d_model, ff_dim)
        self.linear2 = nn.Linear(ff_dim, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm_context = nn.LayerNorm(d_model) if fixed_attention else None
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, h: Tensor, first: int, count: int, tokens: Tokens | None) -> Tensor:
        """Projections ``first`` .. ``first + count - 1`` (0 query, 1 key, 2 value) of ``h``
        as heads, one contiguous (count, B, H, S, d/H) tensor, zeros on the padding.

        Why together: one linear layer, one unpack to the padded layout and one head
        transpose for all of them, instead of one each (the same numbers: the rows of one
        in-projection); the attention's matrix products then read contiguous heads."""
        d = self.d_model
        w = self.in_proj_weight[first * d : (first + count) * d]
        bias = self.in_proj_bias[first * d : (first + count) * d]
        t = F.linear(h, w, bias)
        if tokens is not None:
            t = tokens.unpack(t)
        b, s = t.shape[:2]
        return t.view(b, s, count, self.num_heads, -1).permute(2, 0, 3, 1, 4).contiguous()

    def fixed_attention_weights(self, context_embedding: Tensor, limb_mask: Tensor) -> Tensor:
        """Softmax attention (U, H, S, S) from a context embedding (U, S, d); padded keys get 0."""
        if self.norm_context is None:
            raise RuntimeError("this layer was built without fixed attention")
        c = self.norm_context(context_embedding)
        q, k = self._heads(c, 0, 2, None).unbind(0)
        scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
        scores = scores.masked_fill(~limb_mask[:, None, None, :], float("-inf"))
        # torch.softmax, not softmax_rows: per robot the tensor is small, and the rollout
        # (which reads these weights) keeps its bits.
        return torch.softmax(scores.float(), dim=-1)

    def forward(
        self,
        x: Tensor,
        limb_mask: Tensor,
        attention: Tensor | None = None,
        record: list[Tensor] | None = None,
        tokens: Tokens | None = None,
    ) -> Tensor:
        """``x`` (B, S, d); ``limb_mask`` (B, S) bool, True = real; ``attention`` (B, H, S, S).

        With ``tokens``, ``x`` is the real tokens alone, (R, d) (see :class:`Tokens`).
        """
        b, s = limb_mask.shape
        d = self.d_model
        h = self.norm1(x)
        if attention is None:
            q, k, v = self._heads(h, 0, 3, tokens).unbind(0)
            if record is None and _fused_attention_pays(x, b):
                o = F.scaled_dot_product_attention(q, k, v, attn_mask=limb_mask[:, None, None, :])
            else:
                scores = torch.matmul(q, k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
                scores = scores.masked_fill(~limb_mask[:, None, None, :], float("-inf"))
                probs = softmax_rows(scores)
                if record is not None:
                    record.append(probs)
                o = torch.matmul(probs.to(v.dtype), v)
        else:
            v = self._heads(h, 2, 1, tokens)[0]
            if record is not None:
                record.append(attention)
            o = torch.matmul(attention.to(v.dtype), v)
        o = o.transpose(1, 2).reshape(b, s, d)
        x = x + self.out_proj(o if tokens is None else tokens.pack(o))
        return x + self.linear2(F.relu(self.linear1(self.norm2(x))))


class Encoder(nn.Module):
    """``num_layers`` pre-LN layers that all start from the *same* weights (reference deep-copies
    one initialised layer, like ``nn.TransformerEncoder``); no final LayerNorm."""

    def __init__(
        self,
        d_model: int,
        num_layers: int,
        num_heads: int,
        ff_dim: int,
        fixed_attention: bool = False,
    ):
        super().__init__()
        layer = EncoderLayer(d_model, num_heads, ff_dim, fixed_attention)
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))

    def forward(
        self,
        x: Tensor,
        limb_mask: Tensor,
        attention: list[Tensor] | None = None,
        record: list[Tensor] | None = None,
        tokens: Tokens | None = None,
    ) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x, limb_mask, None if attention is None else attention[i], record, tokens)
        return x


def make_mlp(dims: list[int] | tuple[int, ...], final_relu: bool) -> nn.Sequential:
    """Linear layers over ``dims`` with ReLU between them (and after the last if asked)."""
    mods: list[nn.Module] = []
    for i in range(len(dims) - 1):
        mods.append(nn.Linear(dims[i], dims[i + 1]))
        if final_relu or i < len(dims) - 2:
            mods.append(nn.ReLU())
    return nn.Sequential(*mods)


def init_output_layer(layer: nn.Linear, scale: float) -> None:
    """Reference DECODER_INIT: weight U(-scale, scale), bias 0 (small initial actions/values)."""
    nn.init.uniform_(layer.weight, -scale, scale)
    nn.init.zeros_(layer.bias)
