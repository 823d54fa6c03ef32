"""The per-robot cache (in-batch grouping and the cross-call memo) changes no number."""

from __future__ import annotations

import pytest
import torch

from modumorph.policies import RobotGroups, grouped_linear, make_policy

ATOL = 1e-5


def test_grouped_linear_matches_per_sample_einsum():
    g = torch.Generator().manual_seed(0)
    # Very unequal robot counts, including robots seen once, to exercise the chunking.
    inverse = torch.tensor([0] * 23 + [1] + [2] * 5 + [3] * 2 + [0] * 4)
    inverse = inverse[torch.randperm(35, generator=g)]
    u, b, s = 4, inverse.numel(), 3
    mask = torch.ones(u, s, dtype=torch.bool)
    groups = RobotGroups(inverse, None, mask, None, identity=False)
    x = torch.randn(b, s, 7, generator=g)
    w = torch.randn(u, s, 7, 5, generator=g)
    bias = torch.randn(u, s, 5, generator=g)
    want = torch.einsum("bsi,bsio->bso", x, w[inverse]) + bias[inverse]
    assert torch.allclose(grouped_linear(x, w, bias, groups), want, atol=1e-6)


@pytest.mark.parametrize("method", ["fa", "hn", "modumorph"])
@pytest.mark.parametrize("task", ["ft", "obstacles"])
def test_cache_equals_plain_forward(method, task, robots, obs_of, perturb):
    policy = perturb(make_policy(method, task, size="small"))
    ids = torch.tensor([0, 3, 3, 3, 1, 7, 3, 0, 5, 5, 5, 5, 2])
    obs = obs_of(ids, height_map=task == "obstacles")
    actions = torch.randn(len(ids), 12, 2, generator=torch.Generator().manual_seed(3))
    plain = policy.evaluate_actions(obs, actions, ids, cache=False)
    by_id = policy.evaluate_actions(obs, actions, ids, cache=True)
    by_row = policy.evaluate_actions(obs, actions, None, cache=True)
    for p, a, r in zip(plain, by_id, by_row, strict=True):
        assert torch.allclose(p, a, atol=ATOL) and torch.allclose(p, r, atol=ATOL)
    # Gradients through the gathered per-robot parameters are the same too.
    grads = []
    for cache in (False, True):
        policy.zero_grad()
        lp, _, v = policy.evaluate_actions(obs, actions, ids, cache=cache)
        (lp.mean() + v.pow(2).mean()).backward()
        grads.append([p.grad.clone() for p in policy.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for g0, g1 in zip(*grads, strict=True):
        assert torch.allclose(g0, g1, atol=ATOL, rtol=1e-4)


def test_memo_reuses_and_invalidates(robots, obs_of, perturb):
    policy = perturb(make_policy("modumorph", size="small"))
    ids = torch.tensor([1, 2, 4, 4])
    with torch.no_grad():
        first = policy.act(obs_of(ids, seed=0), ids, deterministic=True)
        assert sorted(policy.actor.memo.slots) == [1, 2, 4]
        computed = []
        original = policy.actor.compute_modulation
        policy.actor.compute_modulation = lambda g: computed.append(g) or original(g)
        obs = obs_of(torch.tensor([4, 2, 6]), seed=1)
        got = policy.act(obs, torch.tensor([4, 2, 6]), deterministic=True)
        assert len(computed) == 1 and computed[0].robot_ids.tolist() == [6]  # only the new one
        del policy.actor.compute_modulation
        want = policy.act(obs, torch.tensor([4, 2, 6]), deterministic=True, cache=False)
    for a, b in zip(got, want, strict=True):
        assert torch.allclose(a, b, atol=ATOL)
    assert first[0].shape == (4, 12, 2)

    # A parameter update (in place, as an optimizer step does) empties the memo.
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(1.1)
    with torch.no_grad():
        after = policy.act(obs, torch.tensor([4, 2, 6]), deterministic=True)
        fresh = policy.act(obs, torch.tensor([4, 2, 6]), deterministic=True, cache=False)
    assert not torch.allclose(after[0], got[0], atol=1e-4)
    for a, b in zip(after, fresh, strict=True):
        assert torch.allclose(a, b, atol=ATOL)


def test_memo_recomputes_a_reused_id_with_other_context(robots, obs_of, perturb):
    policy = perturb(make_policy("fa", size="small"))
    with torch.no_grad():
        policy.act(obs_of([3]), torch.tensor([3]), deterministic=True)
        other = obs_of([5])  # robot 5's body under id 3
        got = policy.act(other, torch.tensor([3]), deterministic=True)
        want = policy.act(other, None, deterministic=True, cache=False)
    assert torch.allclose(got[0], want[0], atol=ATOL)


def test_memo_survives_switching_between_inference_and_no_grad(robots, obs_of, perturb):
    policy = perturb(make_policy("hn", size="small"))
    with torch.inference_mode():
        policy.act(obs_of([1, 2]), torch.tensor([1, 2]), deterministic=True)
    with torch.no_grad():
        other = obs_of([5])  # id 2 now names another body: the stored entry is replaced
        got = policy.act(other, torch.tensor([2]), deterministic=True)[0]
        want = policy.act(other, None, deterministic=True, cache=False)[0]
    assert torch.allclose(got, want, atol=ATOL)


def test_memo_with_repeated_robots_in_a_larger_store(robots, obs_of, perturb):
    """After all 8 robots are stored, a batch of 3 robots x 4 samples gathers by chunks."""
    policy = perturb(make_policy("modumorph", "obstacles", size="small"))
    with torch.no_grad():
        policy.act(obs_of(range(8), height_map=True), torch.arange(8))
        ids = torch.tensor([5, 1, 5, 7, 1, 5, 7, 7, 1, 5, 1, 7])
        obs = obs_of(ids, seed=4, height_map=True)
        got = policy.act(obs, ids, deterministic=True)
        want = policy.act(obs, ids, deterministic=True, cache=False)
    assert len(policy.actor.memo.slots) == 8
    for a, b in zip(got, want, strict=True):
        assert torch.allclose(a, b, atol=ATOL)
