"""Single-robot MLP baseline (paper Sec. 4: "an MLP of 3 hidden layers, each with 256 units").

Input: the padded proprioceptive observation flattened to S * 52, with padded tokens zeroed
first (so the content of padding cannot leak into outputs), concatenated with the height-map
features (1410-64-64, ReLU) where the task has one ("early" fusion: an MLP has no tokens to tile
over). Output: S x out_dim, reshaped per token, so the actor gives S x 2 means and the critic S
per-limb values that the actor-critic averages over real limbs, as the reference does.

The layers are the published MLP's (an input layer and two 256 x 256 layers: 592,420
parameters for ft, actor and critic together). Deliberate difference: the output layer is
initialised like the transformer decoder (U(+-0.01), bias 0) rather than PyTorch's default, so
that initial actions are near zero for every method.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from modumorph.errors import ModumorphError

from .inputs import PolicyInput
from .policy_config import PolicyConfig
from .transformer import init_output_layer, make_mlp


class MLPController(nn.Module):
    """Maps (B, S, 52) [+ (B, 1410)] to (B, S, out_dim) through a plain MLP."""

    def __init__(self, cfg: PolicyConfig, out_dim: int):
        super().__init__()
        self.cfg = cfg
        self.out_dim = out_dim
        in_dim = cfg.num_tokens * cfg.obs_dim
        self.height_map = None
        if cfg.height_map is not None:
            self.height_map = make_mlp(
                [cfg.height_map.input_dim, *cfg.height_map.hidden_dims], final_relu=True
            )
            in_dim += cfg.height_map.out_dim
        self.body = make_mlp([in_dim, *cfg.mlp_hidden_dims], final_relu=True)
        self.head = nn.Linear(cfg.mlp_hidden_dims[-1], cfg.num_tokens * out_dim)
        init_output_layer(self.head, cfg.decoder_init)

    def forward(
        self, inp: PolicyInput, modulation: object = None, record: list[Tensor] | None = None
    ) -> Tensor:
        """The controller interface of :class:`TokenController` (an MLP has no per-robot part
        and no attention: ``modulation`` and ``record`` are ignored)."""
        proprio, limb_mask, height_map = inp.proprio, inp.limb_mask, inp.height_map
        b, s, _ = proprio.shape
        x = (proprio * limb_mask.unsqueeze(-1).to(proprio.dtype)).reshape(b, -1)
        if self.height_map is not None:
            if height_map is None:
                raise ModumorphError("mlp: obs['height_map'] is required for this task")
            x = torch.cat([x, self.height_map(height_map).to(x.dtype)], dim=-1)
        return self.head(self.body(x)).view(b, s, self.out_dim)
