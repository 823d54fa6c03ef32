"""Grouping a batch by robot (``per_robot_cache``) changes no number."""

from __future__ import annotations

import pytest
import torch

from modumorph.policies import RobotGroups, grouped_linear, make_policy
from tests.policies import per_sample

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


def test_grouped_linear_computes_real_slots_and_zeros_the_padding():
    """Robots with different real token slots: each real slot through its robot's weights
    (values and gradients as the per-sample einsum), the padded slots exactly 0."""
    g = torch.Generator().manual_seed(1)
    inverse = torch.tensor([0] * 17 + [1] * 3 + [2] + [3] * 9 + [4] * 2)
    inverse = inverse[torch.randperm(inverse.numel(), generator=g)]
    u, b, s = 5, inverse.numel(), 6
    mask = torch.tensor([[1, 1, 0, 1, 0, 0], [1, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1],
                         [0, 1, 1, 0, 0, 1], [1, 1, 1, 0, 0, 0]], dtype=torch.bool)  # fmt: skip
    groups = RobotGroups(inverse, None, mask, None, identity=False)
    x = torch.randn(b, s, 7, generator=g, requires_grad=True)
    w = torch.randn(u, s, 7, 5, generator=g, requires_grad=True)
    bias = torch.randn(u, s, 5, generator=g, requires_grad=True)
    real = mask[inverse].unsqueeze(-1)
    got = grouped_linear(x, w, bias, groups)
    want = torch.einsum("bsi,bsio->bso", x, w[inverse]) + bias[inverse]
    assert torch.allclose(got, want * real, atol=1e-6)
    assert torch.equal(got[~mask[inverse]], torch.zeros(int((~mask[inverse]).sum()), 5))
    up = torch.randn(b, s, 5, generator=g) * real  # consumers read the real slots alone
    grads = torch.autograd.grad((got * up).sum(), (x, w, bias))
    wants = torch.autograd.grad((want * up).sum(), (x, w, bias))
    for name, a, e in zip(("x", "weight", "bias"), grads, wants, strict=True):
        assert torch.allclose(a, e, atol=1e-5), name


def test_coarse_plans_round_the_sizes_up_and_change_no_number():
    """Under CPU bf16 autocast a chunk size above 32 goes up to a multiple of 8 and the entry
    count to a multiple of 16 (oneDNN builds a kernel per shape); the extra entries read zeros
    and nothing reads them: values and gradients are the exact plan's, padded slots still 0."""
    from modumorph.policies.grouping import GroupPlan, SlotPlan, coarse_shapes

    g = torch.Generator().manual_seed(2)
    inverse = torch.tensor([0] * 97 + [1] * 40 + [2] * 3 + [3] * 51 + [4] * 19)
    inverse = inverse[torch.randperm(inverse.numel(), generator=g)]
    u, b, s = 5, inverse.numel(), 6
    mask = torch.tensor([[1, 1, 0, 1, 0, 0], [1, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1],
                         [0, 1, 1, 0, 0, 1], [1, 1, 1, 0, 0, 0]], dtype=torch.bool)  # fmt: skip
    x = torch.randn(b, s, 7, generator=g, requires_grad=True)
    w = torch.randn(u, s, 7, 5, generator=g, requires_grad=True)
    bias = torch.randn(u, s, 5, generator=g, requires_grad=True)
    up = torch.randn(b, s, 5, generator=g)
    results = []
    for coarse in (False, True):
        groups = RobotGroups(inverse, None, mask, None, identity=False)
        groups._plan = GroupPlan.build(inverse, u, None, coarse)
        groups._slot_plan = SlotPlan.build(groups._plan, mask, coarse)
        y = grouped_linear(x, w, bias, groups)
        results.append((groups._slot_plan, y, torch.autograd.grad((y * up).sum(), (x, w, bias))))
    (exact, y0, g0), (coarse_plan, y1, g1) = results
    assert exact.chunk_size == 42 and coarse_plan.chunk_size == 48
    assert exact.entries % 16 and coarse_plan.entries % 16 == 0
    assert torch.allclose(y1, y0, atol=1e-6)
    assert torch.equal(y1[~mask[inverse]], torch.zeros(int((~mask[inverse]).sum()), 5))
    for a, e in zip(g1, g0, strict=True):
        assert torch.allclose(a, e, atol=1e-5)
    assert not coarse_shapes(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert coarse_shapes(x)
    # RobotGroups picks the coarse plans under CPU bf16 autocast only.
    plain = RobotGroups(inverse, None, mask, None, identity=False)
    assert (plain.slot_plan.chunk_size, plain.slot_plan.entries) == (42, exact.entries)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under = RobotGroups(inverse, None, mask, None, identity=False)
        assert (under.slot_plan.chunk_size, under.slot_plan.entries) == (48, coarse_plan.entries)
    small = torch.tensor([0] * 20 + [1] * 9)  # chunks of 15 stay exact (at most 22 % more rows)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert RobotGroups(small, None, mask[:2], None, identity=False).plan.chunk_size == 15


@pytest.mark.parametrize("method", ["fa", "hn", "modumorph"])
@pytest.mark.parametrize("task", ["ft", "obstacles"])
def test_cache_equals_plain_forward(method, task, robots, obs_of, perturb):
    policy = perturb(make_policy(method, task, size="small"))
    ids = torch.tensor([0, 3, 3, 3, 1, 7, 3, 0, 5, 5, 5, 5, 2])
    obs = obs_of(ids, height_map=task == "obstacles")
    actions = torch.randn(len(ids), 12, 2, generator=torch.Generator().manual_seed(3))
    twin = per_sample(policy)
    plain = twin.evaluate_actions(obs, actions, ids)
    by_id = policy.evaluate_actions(obs, actions, ids)
    by_row = policy.evaluate_actions(obs, actions, None)
    for p, a, r in zip(plain, by_id, by_row, strict=True):
        assert torch.allclose(p, a, atol=ATOL) and torch.allclose(p, r, atol=ATOL)
    # Gradients through the gathered per-robot parameters are the same too.
    grads = []
    for net in (twin, policy):
        net.zero_grad()
        lp, _, v = net.evaluate_actions(obs, actions, ids)
        (lp.mean() + v.pow(2).mean()).backward()
        grads.append([p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for g0, g1 in zip(*grads, strict=True):
        assert torch.allclose(g0, g1, atol=ATOL, rtol=1e-4)
