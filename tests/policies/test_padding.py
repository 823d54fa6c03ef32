"""Padded tokens and padded action slots must not influence any real output."""

from __future__ import annotations

import pytest
import torch

from modumorph.policies import METHODS, make_policy


def _scramble_padding(obs, seed: int):
    """Random junk in every padded token of proprioception and context."""
    g = torch.Generator().manual_seed(seed)
    out = {k: v.clone() for k, v in obs.items()}
    pad = (obs["limb_mask"] == 0).unsqueeze(-1)
    for key in ("proprioceptive", "context"):
        junk = torch.randn(out[key].shape, generator=g) * 5
        out[key] = torch.where(pad, junk, out[key])
    return out


def _outputs(policy, obs, actions, ids):
    with torch.no_grad():
        mean, _, value = policy.act(obs, ids, deterministic=True)
        log_prob, entropy, value2 = policy.evaluate_actions(obs, actions, ids)
    return mean, value, log_prob, entropy, value2


@pytest.mark.parametrize("task", ["ft", "obstacles"])
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("with_ids", [True, False])
def test_padding_changes_no_real_output(method, task, with_ids, robots, obs_of, perturb):
    policy = perturb(make_policy(method, task, size="small")).eval()
    ids = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 1, 3])
    obs = obs_of(ids, height_map=task == "obstacles")
    real = obs["action_mask"] != 0
    g = torch.Generator().manual_seed(5)
    actions = torch.randn(len(ids), 12, 2, generator=g)
    other_actions = torch.where(real, actions, torch.randn(actions.shape, generator=g) * 9)
    rid = ids if with_ids else None
    ref = _outputs(policy, obs, actions, rid)
    got = _outputs(policy, _scramble_padding(obs, 1), other_actions, rid)
    mean_ref, mean_got = ref[0], got[0]
    assert torch.allclose(mean_ref[real], mean_got[real], atol=1e-5)
    assert (mean_got[~real] == 0).all()
    for r, o in zip(ref[1:], got[1:], strict=True):
        assert torch.allclose(r, o, atol=1e-5)

    # Control: the same comparison does see a change of a *real* token.
    changed = {k: v.clone() for k, v in obs.items()}
    changed["proprioceptive"][:, 1] += 1.0
    moved = _outputs(policy, changed, actions, rid)
    assert not torch.allclose(moved[2], ref[2], atol=1e-5)


@pytest.mark.parametrize("method", METHODS)
def test_the_encoder_on_real_tokens_alone_equals_the_padded_encoder(method, obs_of, perturb):
    """The plain forward packs the real tokens for the encoder (issue 13: a third of the
    slots are padding); the padded computation of the published code gives the same outputs
    at every real token, to float32 tolerance, with gradients."""
    policy = perturb(make_policy(method, "ft", size="small")).eval()
    ids = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 1, 3])
    obs = obs_of(ids)
    actions = torch.randn(len(ids), 12, 2, generator=torch.Generator().manual_seed(3))
    results = []
    for packed in (True, False):
        for net in (policy.actor, policy.critic):
            if hasattr(net, "pack_encoder"):
                net.pack_encoder = packed
        policy.zero_grad()
        log_prob, _, value = policy.evaluate_actions(obs, actions, ids)
        (log_prob.sum() + value.sum()).backward()
        grads = [p.grad.clone() for p in policy.parameters() if p.grad is not None]
        results.append((log_prob.detach(), value.detach(), grads))
    (lp_a, v_a, g_a), (lp_b, v_b, g_b) = results
    torch.testing.assert_close(lp_a, lp_b, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(v_a, v_b, rtol=1e-5, atol=1e-5)
    assert len(g_a) == len(g_b) > 0
    for a, b in zip(g_a, g_b, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
