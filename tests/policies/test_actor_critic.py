"""Gaussian head, value, initialisation and input checks of the actor-critic."""

from __future__ import annotations

import math

import pytest
import torch

from modumorph.errors import ModumorphError
from modumorph.policies import make_policy


def test_log_prob_entropy_and_value(robots, obs_of, perturb):
    policy = perturb(make_policy("modumorph", "vt", size="small")).eval()
    obs = obs_of([0, 1, 2, 3], height_map=True)
    actions = torch.randn(4, 12, 2, generator=torch.Generator().manual_seed(0))
    log_prob, entropy, value = policy.evaluate_actions(obs, actions)
    inp = policy.prepare(obs)
    mean = policy.action_mean(inp)
    dist = torch.distributions.Normal(mean, policy.log_std.exp().expand_as(mean))
    real = obs["action_mask"].bool()
    want_lp = (dist.log_prob(actions) * real).sum((1, 2))
    want_ent = (dist.entropy() * real).sum((1, 2))
    assert torch.allclose(log_prob, want_lp, atol=1e-5)
    assert torch.allclose(entropy, want_ent, atol=1e-5)
    tokens = policy.critic(inp)[..., 0]
    limbs = obs["limb_mask"].bool()
    want_v = torch.stack([tokens[i][limbs[i]].mean() for i in range(4)])
    assert torch.allclose(value, want_v, atol=1e-6)


def test_act_samples_around_the_mean_and_zeroes_masked_slots(robots, obs_of):
    policy = make_policy("metamorph-star", size="small")
    obs = obs_of([5] * 400)
    torch.manual_seed(0)
    with torch.no_grad():
        action, log_prob, _ = policy.act(obs)
        mean, mean_lp, _ = policy.act(obs, deterministic=True)
    real = obs["action_mask"].bool()
    assert (action[~real] == 0).all() and (mean[~real] == 0).all()
    noise = (action - mean)[real]
    assert abs(noise.std().item() - 0.9) < 0.03
    assert (mean_lp > log_prob).all()  # the mode is the most likely action
    assert torch.allclose(
        mean_lp,
        torch.full_like(
            mean_lp, -real[0].sum().item() * (math.log(0.9) + 0.5 * math.log(2 * math.pi))
        ),
    )


def test_std_fixed_by_default_and_trainable_on_request():
    assert not make_policy("fa", size="small").log_std.requires_grad
    p = make_policy("fa", size="small", learn_std=True, action_std=0.5)
    assert p.log_std.requires_grad and torch.allclose(p.log_std.exp(), torch.tensor(0.5))


def test_actor_and_critic_share_nothing():
    p = make_policy("modumorph", size="small")
    a = {id(t) for t in p.actor.parameters()}
    c = {id(t) for t in p.critic.parameters()}
    assert a and c and not a & c


def test_base_initialisation():
    torch.manual_seed(0)
    net = make_policy("metamorph").actor
    assert net.embed.weight.abs().max() <= 0.1
    assert net.embed.bias.abs().max() <= 1 / math.sqrt(52)
    assert net.decoder[-1].weight.abs().max() <= 0.01 and (net.decoder[-1].bias == 0).all()
    assert abs(net.pos.std().item() - 1.0) < 0.05 and net.pos.shape == (12, 128)
    first = net.encoder.layers[0].state_dict()
    for layer in net.encoder.layers[1:]:  # deep copies of one initialised layer
        assert all(torch.equal(first[k], v) for k, v in layer.state_dict().items())
    assert (net.encoder.layers[0].in_proj_bias == 0).all()
    assert net.dropout.p == 0.1


def test_batch_size_comes_from_the_tensors(robots, obs_of):
    policy = make_policy("hn", size="small")
    for b in (1, 3, 7):
        action, log_prob, value = policy.act(obs_of(list(range(b))))
        assert action.shape == (b, 12, 2) and log_prob.shape == (b,) and value.shape == (b,)


def test_masks_in_any_dtype(robots, obs_of):
    policy = make_policy("fa", size="small").eval()
    obs = obs_of([1, 2])
    ref = policy.act(obs, deterministic=True)[0]
    for dtype in (torch.bool, torch.float32, torch.int64):
        cast = dict(
            obs, limb_mask=obs["limb_mask"].to(dtype), action_mask=obs["action_mask"].to(dtype)
        )
        assert torch.equal(policy.act(cast, deterministic=True)[0], ref)


def test_bad_inputs_raise_one_line_errors(robots, obs_of):
    policy = make_policy("modumorph", "vt", size="small")
    obs = obs_of([1], height_map=True)
    with pytest.raises(ModumorphError, match="proprioceptive"):
        policy.act(dict(obs, proprioceptive=obs["proprioceptive"][:, :11]))
    with pytest.raises(ModumorphError, match="height_map"):
        policy.act({k: v for k, v in obs.items() if k != "height_map"})
    with pytest.raises(ModumorphError, match="context"):
        policy.act({k: v for k, v in obs.items() if k != "context"})


def test_bf16_autocast_runs_close_to_fp32(robots, obs_of):
    policy = make_policy("modumorph", "obstacles", size="small")
    obs = obs_of([0, 1, 1, 2], height_map=True)
    actions = torch.randn(4, 12, 2, generator=torch.Generator().manual_seed(0))
    lp32, _, v32 = policy.evaluate_actions(obs, actions)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        lp16, _, v16 = policy.evaluate_actions(obs, actions)
    assert lp16.dtype == torch.float32
    assert torch.allclose(lp16, lp32, rtol=2e-2, atol=5e-2)
    (lp16.mean() + v16.mean()).backward()


def test_seeded_dropout_gives_the_same_log_prob_in_rollout_and_update():
    """With stored per-sample seeds the update sees the rollout's dropout masks (ratio = 1)."""
    from modumorph.policies import make_policy, random_robots

    g = torch.Generator().manual_seed(0)
    policy = make_policy("metamorph", "ft", size="small")
    policy.train()  # dropout active in both phases
    robots = random_robots(4, generator=g)
    ids = torch.randint(0, 4, (64,), generator=g)
    obs = robots.observe(ids, g)
    seeds = torch.randint(0, 2**31 - 1, (64,), generator=g)
    action, log_prob, value = policy.act(obs, ids, dropout_seeds=seeds)
    perm = torch.randperm(64, generator=g)  # the update sees samples in another order
    sub = {k: v[perm] for k, v in obs.items()}
    lp2, _, v2 = policy.evaluate_actions(sub, action[perm], ids[perm], dropout_seeds=seeds[perm])
    torch.testing.assert_close(lp2, log_prob[perm], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(v2, value[perm], rtol=1e-5, atol=1e-5)
    # control: fresh dropout masks (the reference's behaviour) change the log-probabilities
    lp3, _, _ = policy.evaluate_actions(sub, action[perm], ids[perm])
    assert (lp3 - log_prob[perm]).abs().max() > 1e-3
    # and the masks really drop about 10% of the units
    from modumorph.policies.seeded_dropout import seeded_keep_mask

    mask = seeded_keep_mask(seeds, (12, 64), 0.1, salt=2)
    assert abs(float((mask == 0).float().mean()) - 0.1) < 0.01
