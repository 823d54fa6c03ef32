"""Node-wise variants: separate parameters per (robot index, limb slot)."""

from __future__ import annotations

import pytest
import torch

from modumorph.errors import ModumorphError
from modumorph.policies import make_policy
from tests.policies import per_sample


def _policy(**flags):
    return make_policy("metamorph-star", size="small", num_robots=8, **flags)


def test_init_like_the_base_layers():
    nw = _policy(node_wise_embed=True, node_wise_decoder=True).actor.node_wise
    assert nw.embed_weight.shape == (8, 12, 52, 64)
    assert nw.embed_weight.abs().max() <= 0.1 and nw.embed_weight.std() > 0.05
    assert nw.embed_bias.abs().max() <= 1 / 52**0.5
    assert nw.decoder_weight[-1].abs().max() <= 0.01 and (nw.decoder_bias[-1] == 0).all()
    assert not torch.equal(nw.embed_weight[0, 1], nw.embed_weight[1, 1])  # independent draws


@pytest.mark.parametrize(
    "flags",
    [
        {"node_wise_embed": True},
        {"node_wise_decoder": True},
        {"node_wise_embed": True, "fixed_attention": True},
    ],
)
def test_outputs_depend_on_the_robot_index(flags, robots, obs_of):
    policy = _policy(**flags).eval()
    obs = {k: v.expand(3, *v.shape[1:]) for k, v in obs_of([2]).items()}  # 3 identical samples
    ids = torch.tensor([2, 5, 2])
    with torch.no_grad():
        mean = policy.act(obs, ids, deterministic=True)[0]
        plain = per_sample(policy).act(obs, ids, deterministic=True)[0]
    assert torch.allclose(mean, plain, atol=1e-5)
    assert torch.allclose(mean[0], mean[2], atol=1e-6)
    assert not torch.allclose(mean[0], mean[1], atol=1e-4)


def test_robot_ids_are_required_and_checked(obs_of):
    policy = _policy(node_wise_decoder=True)
    with pytest.raises(ModumorphError, match="robot_ids"):
        policy.act(obs_of([1]))
    with pytest.raises(ModumorphError, match=r"\[0, 8\)"):
        policy.act(obs_of([1]), torch.tensor([8]))
