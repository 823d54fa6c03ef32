"""Without PE, reordering a robot's limbs (with context and masks) permutes the outputs."""

from __future__ import annotations

import pytest
import torch

from modumorph.policies import make_policy


def _permute(obs, perm):
    return {k: (v[:, perm] if k != "height_map" else v) for k, v in obs.items()}


def _run(policy, obs, actions):
    with torch.no_grad():
        mean, _, value = policy.act(obs, deterministic=True)
        log_prob, _, _ = policy.evaluate_actions(obs, actions)
    return mean, value, log_prob


@pytest.mark.parametrize("method", ["fa", "hn", "modumorph"])
def test_outputs_are_permuted_the_same_way(method, robots, obs_of, perturb):
    policy = perturb(make_policy(method, "vt", size="small")).eval()
    with torch.no_grad():  # the Gaussian's std is per token *position*: keep it uniform here
        policy.log_std.fill_(-0.1)
    obs = obs_of([1, 4, 6], height_map=True)
    actions = torch.randn(3, 12, 2, generator=torch.Generator().manual_seed(0))
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(1))
    mean, value, log_prob = _run(policy, obs, actions)
    pmean, pvalue, plog_prob = _run(policy, _permute(obs, perm), actions[:, perm])
    assert torch.allclose(pmean, mean[:, perm], atol=1e-5)
    assert torch.allclose(pvalue, value, atol=1e-5)
    assert torch.allclose(plog_prob, log_prob, atol=1e-4)


def test_control_learnt_pe_breaks_equivariance(robots, obs_of, perturb):
    policy = perturb(make_policy("metamorph", size="small")).eval()
    obs = obs_of([1, 4, 6])
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        mean = policy.act(obs, deterministic=True)[0]
        pmean = policy.act(_permute(obs, perm), deterministic=True)[0]
    assert not torch.allclose(pmean, mean[:, perm], atol=1e-4)
