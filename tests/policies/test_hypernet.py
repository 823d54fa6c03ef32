"""Hypernetwork: Bias-HyperInit gives every limb of every robot the same base parameters."""

from __future__ import annotations

import math

import torch

from modumorph.policies import make_policy
from modumorph.policies.grouping import Tokens


def test_bias_hyperinit(robots):
    policy = make_policy("hn", "vt", size="small")
    for net in (policy.actor, policy.critic):
        hn = net.hypernet
        gens = [hn.embed_weight, hn.embed_bias, *hn.decoder_weight, *hn.decoder_bias]
        assert all((g.weight == 0).all() for g in gens)
        assert hn.embed_weight.bias.abs().max() <= 0.1
        assert hn.embed_weight.bias.std() > 0.05  # U(-0.1, 0.1) has std 0.058
        for g in hn.decoder_weight:  # hidden decoder layers too
            assert g.bias.abs().max() <= 0.01 and g.bias.std() > 0.004
        assert all((g.bias == 0).all() for g in [hn.embed_bias, *hn.decoder_bias])
        # The base layers HN replaces are not built.
        assert net.embed is None and net.decoder is None


def test_identical_generated_parameters_at_init(robots):
    policy = make_policy("hn", "vt", size="small")
    inp = policy.prepare(robots.observe(torch.arange(8), height_map=True), torch.arange(8))
    mod = policy.actor.compute_modulation(inp.groups)
    w, b = mod.embed
    hn = policy.actor.hypernet
    assert w.shape == (8, 12, 52, 64)
    assert torch.equal(w, hn.embed_weight.bias.view(52, 64).expand_as(w))
    assert (b == 0).all()
    for (dw, db), gen in zip(mod.decoder, hn.decoder_weight, strict=True):
        assert torch.equal(dw, gen.bias.view(dw.shape[2:]).expand_as(dw))
        assert (db == 0).all()


def test_init_hn_equals_a_plain_model_with_those_weights(robots):
    """HN at init == MetaMorph* whose shared layers hold the generated parameters."""
    torch.manual_seed(0)
    hn = make_policy("hn", "vt", size="small").eval()
    star = make_policy("metamorph-star", "vt", size="small").eval()
    for src, dst in ((hn.actor, star.actor), (hn.critic, star.critic)):
        dst.encoder.load_state_dict(src.encoder.state_dict())
        dst.height_map.load_state_dict(src.height_map.state_dict())
        gen = src.hypernet
        with torch.no_grad():
            dst.embed.weight.copy_(gen.embed_weight.bias.view(52, 64).T)
            dst.embed.bias.zero_()
            linears = [m for m in dst.decoder if isinstance(m, torch.nn.Linear)]
            for lin, g in zip(linears, gen.decoder_weight, strict=True):
                lin.weight.copy_(g.bias.view(lin.in_features, lin.out_features).T)
                lin.bias.zero_()
    obs = robots.observe(torch.tensor([0, 3, 5, 5]), torch.Generator().manual_seed(2), True)
    with torch.no_grad():
        a = hn.act(obs, deterministic=True)
        b = star.act(obs, deterministic=True)
    for x, y in zip(a, b, strict=True):
        assert torch.allclose(x, y, atol=1e-5)


def test_generated_embedding_is_scaled_by_sqrt_d(robots):
    policy = make_policy("hn", size="small")
    inp = policy.prepare(robots.observe(torch.tensor([1])), None)
    w = policy.actor.hypernet.embed_weight.bias.view(52, 64)
    layer0 = policy.actor.encoder.layers[0]
    seen = {}

    def grab(module, args):
        seen["x"] = args[0]

    hook = layer0.register_forward_pre_hook(grab)
    with torch.no_grad():
        policy.action_mean(inp)
    hook.remove()
    # the encoder takes the real tokens alone
    expected = Tokens.of(inp.limb_mask).pack((inp.proprio @ w) * math.sqrt(64))
    assert torch.allclose(seen["x"], expected, atol=1e-5)


def test_trained_generators_make_limbs_differ(robots, perturb):
    policy = perturb(make_policy("hn", size="small"))
    inp = policy.prepare(robots.observe(torch.arange(2)), torch.arange(2))
    w, _ = policy.actor.compute_modulation(inp.groups).embed
    assert not torch.allclose(w[0, 0], w[0, 1])
    assert not torch.allclose(w[0, 1], w[1, 1])
