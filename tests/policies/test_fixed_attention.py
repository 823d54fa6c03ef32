"""Fixed attention depends on the morphology alone."""

from __future__ import annotations

import torch

from modumorph.policies import make_policy


def _attention(policy, obs, ids=None):
    inp = policy.prepare(obs, ids)
    record: list[torch.Tensor] = []
    with torch.no_grad():
        policy.action_mean(inp, record)
    return torch.stack(record, 1)  # (B, L, H, S, S)


def test_same_robot_same_attention_whatever_the_state(robots, obs_of, perturb):
    policy = perturb(make_policy("modumorph", size="small"))
    a = _attention(policy, obs_of([2, 5], seed=0))
    b = _attention(policy, obs_of([2, 5], seed=1))  # same robots, other proprioception
    assert a.shape == (2, 3, 2, 12, 12)
    assert torch.equal(a, b)
    # Rows are distributions over the robot's real limbs only.
    mask = robots.limb_mask[[2, 5]]
    assert torch.allclose(a.sum(-1), torch.ones_like(a.sum(-1)))
    assert (a.masked_select(~mask[:, None, None, None, :].expand_as(a)) == 0).all()


def test_attention_differs_between_robots(robots, obs_of, perturb):
    policy = perturb(make_policy("fa", size="small"))
    obs = obs_of([3, 3])
    obs["context"][1] = robots.context[4] * robots.limb_mask[3].unsqueeze(-1)
    att = _attention(policy, obs)
    assert not torch.allclose(att[0], att[1], atol=1e-4)


def test_control_standard_attention_follows_the_state(obs_of, perturb):
    """The same probe on MetaMorph* sees state-dependent attention, so it can tell them apart."""
    policy = perturb(make_policy("metamorph-star", size="small"))
    a = _attention(policy, obs_of([2], seed=0))
    b = _attention(policy, obs_of([2], seed=1))
    assert not torch.allclose(a, b, atol=1e-4)


def test_values_come_from_the_state_stream(obs_of, perturb):
    policy = perturb(make_policy("fa", size="small")).eval()
    with torch.no_grad():
        m0, _, _ = policy.act(obs_of([1], seed=0), deterministic=True)
        m1, _, _ = policy.act(obs_of([1], seed=1), deterministic=True)
    assert not torch.allclose(m0, m1)
