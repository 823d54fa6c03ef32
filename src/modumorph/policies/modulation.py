"""Context modulation: the FA context encoder, the hypernetwork (HN), node-wise parameters, and
the rollout's store of per-robot results.

Everything here depends on the robot alone (its context rows and limb mask, or its index), never
on the time-varying proprioception, which is what makes per-robot caching exact (paper Sec. 3.3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .policy_config import PolicyConfig


class ContextEncoder(nn.Module):
    """MLP over per-limb context with a ReLU after every layer (output is non-negative).

    The first layer's weight is U(-init, init) (reference CONTEXT/HN_EMBED_INIT 0.1), the rest
    keep PyTorch defaults. FA uses 3 layers, HN 2 (paper Appendix A.1).
    """

    def __init__(self, in_dim: int, dims: tuple[int, ...], first_init: float = 0.1):
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for i, dim in enumerate(dims):
            lin = nn.Linear(prev, dim)
            if i == 0:
                nn.init.uniform_(lin.weight, -first_init, first_init)
            layers += [lin, nn.ReLU()]
            prev = dim
        self.net = nn.Sequential(*layers)

    def forward(self, context: Tensor) -> Tensor:
        return self.net(context)


def _generator(in_dim: int, out_dim: int, bias_init: float) -> nn.Linear:
    """Bias-HyperInit head (Beck et al. 2022): weight 0, bias ~ U(+-bias_init) (0 -> zeros)."""
    lin = nn.Linear(in_dim, out_dim)
    nn.init.zeros_(lin.weight)
    if bias_init > 0:
        nn.init.uniform_(lin.bias, -bias_init, bias_init)
    else:
        nn.init.zeros_(lin.bias)
    return lin


LayerParams = tuple[Tensor, Tensor]  # weight (U, S, in, out), bias (U, S, out)


class HyperNetwork(nn.Module):
    """Generates each limb's embedding and decoder parameters from its context (paper Sec. 3.1).

    At initialisation every generator weight is 0, so every limb of every robot receives the
    generator biases: the same parameters for all, drawn like the base layer they replace
    (embedding weight U(+-0.1), decoder weights U(+-0.01), all generated biases 0).
    """

    def __init__(self, cfg: PolicyConfig, decoder_dims: list[int]):
        super().__init__()
        self.obs_dim, self.d_model = cfg.obs_dim, cfg.d_model
        self.decoder_dims = list(decoder_dims)
        self.context = ContextEncoder(cfg.context_dim, cfg.hn_context_dims, cfg.embed_init)
        hc = cfg.hn_context_dims[-1]
        self.embed_weight = self.embed_bias = None
        if cfg.hypernet_embed:
            self.embed_weight = _generator(hc, cfg.obs_dim * cfg.d_model, cfg.embed_init)
            self.embed_bias = _generator(hc, cfg.d_model, 0.0)
        self.decoder_weight = self.decoder_bias = None
        if cfg.hypernet_decoder:
            pairs = list(zip(decoder_dims[:-1], decoder_dims[1:], strict=True))
            self.decoder_weight = nn.ModuleList(
                _generator(hc, i * o, cfg.decoder_init) for i, o in pairs
            )
            self.decoder_bias = nn.ModuleList(_generator(hc, o, 0.0) for _, o in pairs)

    def forward(self, context: Tensor) -> tuple[LayerParams | None, list[LayerParams] | None]:
        """``context`` (U, S, C) -> embedding (W, b) and decoder [(W, b), ...] per (robot, limb)."""
        h = self.context(context)
        u, s, _ = h.shape
        embed = None
        if self.embed_weight is not None:
            w = self.embed_weight(h).view(u, s, self.obs_dim, self.d_model)
            embed = (w, self.embed_bias(h))
        decoder = None
        if self.decoder_weight is not None:
            dims = self.decoder_dims
            decoder = [
                (gw(h).view(u, s, dims[j], dims[j + 1]), gb(h))
                for j, (gw, gb) in enumerate(
                    zip(self.decoder_weight, self.decoder_bias, strict=True)
                )
            ]
        return embed, decoder


class NodeWiseParams(nn.Module):
    """Separate embedding/decoder parameters per (robot index, limb slot) (paper Sec. 3.1.1).

    Initialised like the shared base layer, independently for every node: embedding weight
    U(+-0.1) and bias U(+-1/sqrt(in)); decoder hidden layers PyTorch's Linear default
    U(+-1/sqrt(in)); last decoder layer weight U(+-0.01), bias 0.
    """

    def __init__(self, cfg: PolicyConfig, decoder_dims: list[int]):
        super().__init__()
        r, s = cfg.num_robots, cfg.num_tokens
        self.embed_weight = self.embed_bias = None
        if cfg.node_wise_embed:
            bound = 1.0 / math.sqrt(cfg.obs_dim)
            self.embed_weight = nn.Parameter(
                torch.empty(r, s, cfg.obs_dim, cfg.d_model).uniform_(
                    -cfg.embed_init, cfg.embed_init
                )
            )
            self.embed_bias = nn.Parameter(torch.empty(r, s, cfg.d_model).uniform_(-bound, bound))
        self.decoder_weight = self.decoder_bias = None
        if cfg.node_wise_decoder:
            ws, bs = [], []
            n = len(decoder_dims) - 1
            for j, (i, o) in enumerate(zip(decoder_dims[:-1], decoder_dims[1:], strict=True)):
                last = j == n - 1
                wb = cfg.decoder_init if last else 1.0 / math.sqrt(i)
                ws.append(nn.Parameter(torch.empty(r, s, i, o).uniform_(-wb, wb)))
                b = torch.zeros(r, s, o) if last else torch.empty(r, s, o).uniform_(-wb, wb)
                bs.append(nn.Parameter(b))
            self.decoder_weight = nn.ParameterList(ws)
            self.decoder_bias = nn.ParameterList(bs)

    def forward(self, robot_ids: Tensor) -> tuple[LayerParams | None, list[LayerParams] | None]:
        embed = None
        if self.embed_weight is not None:
            embed = (self.embed_weight[robot_ids], self.embed_bias[robot_ids])
        decoder = None
        if self.decoder_weight is not None:
            decoder = [
                (w[robot_ids], b[robot_ids])
                for w, b in zip(self.decoder_weight, self.decoder_bias, strict=True)
            ]
        return embed, decoder


@dataclass
class Modulation:
    """Per-robot quantities of one network for U robots (leading axis U everywhere)."""

    attention: list[Tensor] | None = None  # per layer (U, H, S, S)
    embed: LayerParams | None = None
    decoder: list[LayerParams] | None = None

    def flat(self) -> list[Tensor]:
        out: list[Tensor] = list(self.attention or [])
        if self.embed is not None:
            out += list(self.embed)
        for w, b in self.decoder or []:
            out += [w, b]
        return out

    def rebuild(self, tensors: list[Tensor]) -> Modulation:
        """A Modulation of the same structure as ``self`` holding ``tensors`` (see :meth:`flat`)."""
        it = iter(tensors)
        att = None if self.attention is None else [next(it) for _ in self.attention]
        emb = None if self.embed is None else (next(it), next(it))
        dec = None if self.decoder is None else [(next(it), next(it)) for _ in self.decoder]
        return Modulation(att, emb, dec)


class RobotEntries:
    """Per-robot results of one rollout by robot id (``RolloutStepper``): a robot that comes
    back, in another env slot or a later episode, is copied instead of recomputed.

    An entry is used only when the context and limb mask given equal the stored ones, so a
    reused id never gives another body's results; the owner empties the store whenever the
    parameters change. Emptied past ``max_robots`` entries (at paper size an entry is ~0.7 MB
    for both networks).
    """

    def __init__(self, max_robots: int = 1024):
        self.max_robots = max_robots
        self.entries: dict[int, tuple[Tensor, Tensor | None, list[Tensor]]] = {}

    def clear(self) -> None:
        self.entries.clear()

    def get(
        self, robot_id: int | None, mask: Tensor, context: Tensor | None
    ) -> list[Tensor] | None:
        entry = None if robot_id is None else self.entries.get(robot_id)
        if entry is None or not torch.equal(entry[0], mask):
            return None
        if (entry[1] is None) != (context is None):
            return None
        if context is not None and not torch.equal(entry[1], context):
            return None
        return entry[2]

    def put(
        self, robot_id: int | None, mask: Tensor, context: Tensor | None, tensors: list[Tensor]
    ) -> None:
        if robot_id is None:
            return
        if len(self.entries) >= self.max_robots:
            self.entries.clear()
        self.entries[robot_id] = (mask, context, tensors)
