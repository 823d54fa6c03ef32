"""The rollout fast path (``RolloutStepper``) gives the plain path's numbers and is never stale."""

from __future__ import annotations

import random

import pytest
import torch

from modumorph.errors import ModumorphError
from modumorph.policies import make_policy
from modumorph.policies.grouping import TokenLayout
from modumorph.policies.stepper import RolloutStepper
from tests.policies import per_sample

ATOL = 1e-5
NODE_WISE = {"node_wise_embed": True, "node_wise_decoder": True, "num_robots": 8}


def _policy(method: str, task: str = "ft", perturb=None, **flags):
    policy = make_policy(method, task, size="small", **flags)
    return perturb(policy) if perturb is not None else policy


def _same(got, want, atol: float = ATOL) -> None:
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        assert torch.allclose(g, w, atol=atol), float((g - w).abs().max())


def _both(stepper, policy, obs, ids, seed: int):
    """The stepper's and the plain path's act on the same random draws."""
    twin = per_sample(policy)
    torch.manual_seed(seed)
    got = stepper.act(obs, ids)
    torch.manual_seed(seed)
    want = twin.act(obs, ids)
    return got, want


def _count_computes(policy) -> list[int]:
    """Records the number of robots of every ``compute_modulation`` call of the actor."""
    calls: list[int] = []
    original = policy.actor.compute_modulation
    policy.actor.compute_modulation = lambda g: calls.append(g.num_robots) or original(g)
    return calls


@pytest.mark.parametrize(
    "method,flags",
    [
        ("modumorph", {}),
        ("fa", {}),
        ("hn", {}),
        ("metamorph-star", {}),
        ("metamorph", {}),
        ("mlp", {}),
        ("metamorph-star", NODE_WISE),
        ("fa", {"node_wise_embed": True, "num_robots": 8}),
    ],
)
@pytest.mark.parametrize("task", ["ft", "obstacles"])
def test_equals_plain_path_across_episode_ends(method, flags, task, robots, obs_of, perturb):
    policy = _policy(method, task, perturb, **flags)
    stepper = RolloutStepper(policy)
    g = torch.Generator().manual_seed(7)
    ids = torch.tensor([0, 3, 3, 5, 1, 7])
    changed_steps = 0
    with torch.inference_mode():
        for t in range(30):
            obs = obs_of(ids, seed=t, height_map=task == "obstacles")
            _same(*_both(stepper, policy, obs, ids, seed=t))
            torch.manual_seed(t)
            cached = policy.act(obs, ids)  # the per-batch grouped forward agrees too
            torch.manual_seed(t)
            _same(stepper.act(obs, ids), cached)
            torch.manual_seed(t)  # same dropout masks (metamorph) for both values
            value = stepper.value(obs, ids)
            torch.manual_seed(t)
            _same([value], [per_sample(policy).value(obs, ids)])
            # Episode ends: some slots get another robot (seen before or not).
            ends = torch.rand(len(ids), generator=g) < 0.25
            changed_steps += int(ends.any())
            ids = torch.where(ends, torch.randint(0, 8, ids.shape, generator=g), ids)
    assert changed_steps >= 5


def test_recomputes_only_new_robots(robots, obs_of, perturb):
    policy = _policy("modumorph", perturb=perturb)
    stepper = RolloutStepper(policy)
    calls = _count_computes(policy)
    with torch.no_grad():
        stepper.act(obs_of([0, 1, 2, 3]), torch.tensor([0, 1, 2, 3]))
        assert calls == [4]  # the first step: every slot, in one batch
        stepper.act(obs_of([0, 1, 2, 3], seed=1), torch.tensor([0, 1, 2, 3]))
        assert calls == [4]  # same robots, new proprioception: nothing recomputed
        ids = torch.tensor([0, 6, 2, 3])
        got = stepper.act(obs_of(ids, seed=2), ids, deterministic=True)
        assert calls == [4, 1]  # slot 1's episode ended: only the new robot
        ids = torch.tensor([1, 6, 2, 0])
        got = stepper.act(obs_of(ids, seed=3), ids, deterministic=True)
        assert calls == [4, 1]  # robots met earlier in the rollout are copied, not computed
        want = per_sample(policy).act(obs_of(ids, seed=3), ids, deterministic=True)
    _same(got, want)


def test_a_reused_id_with_another_body_is_recomputed(robots, obs_of, perturb):
    policy = _policy("modumorph", perturb=perturb)
    stepper = RolloutStepper(policy)
    with torch.no_grad():
        stepper.act(obs_of([3, 4]), torch.tensor([3, 4]))
        other = obs_of([5, 4])  # robot 5's body under id 3, in the same slot
        got = stepper.act(other, torch.tensor([3, 4]), deterministic=True)
        want = per_sample(policy).act(other, None, deterministic=True)
        _same(got, want)
        # And id 3 in another slot later must not bring back the first body's results.
        moved = obs_of([4, 5])
        got = stepper.act(moved, torch.tensor([4, 3]), deterministic=True)
        want = per_sample(policy).act(moved, None, deterministic=True)
    _same(got, want)


def test_observation_buffers_changed_in_place_are_seen(robots, obs_of, perturb):
    """The trainer's observations may be views of env buffers that the next step overwrites:
    the stored key must be a copy, not the caller's tensor."""
    policy = _policy("fa", perturb=perturb)
    stepper = RolloutStepper(policy)
    obs = obs_of([1, 2])
    with torch.no_grad():
        stepper.act(obs, None)
        for key, value in obs_of([6, 2], seed=1).items():
            obs[key].copy_(value)  # slot 0 now holds robot 6, no ids to tell
        _same(
            stepper.act(obs, None, deterministic=True),
            per_sample(policy).act(obs, None, deterministic=True),
        )
        obs["context"].mul_(1.5)  # same limb masks, other bodies
        _same(
            stepper.act(obs, None, deterministic=True),
            per_sample(policy).act(obs, None, deterministic=True),
        )


def test_node_wise_tells_robots_apart_by_id_alone(robots, obs_of, perturb):
    """Node-wise parameters read no context: two ids with the same body still differ."""
    policy = _policy("metamorph-star", perturb=perturb, **NODE_WISE)
    stepper = RolloutStepper(policy)
    obs = obs_of([2, 2])
    with torch.no_grad():
        first = stepper.act(obs, torch.tensor([2, 2]), deterministic=True)
        got = stepper.act(obs, torch.tensor([2, 5]), deterministic=True)
        want = per_sample(policy).act(obs, torch.tensor([2, 5]), deterministic=True)
    _same(got, want)
    assert not torch.allclose(got[0][1], first[0][1], atol=1e-4)


def test_parameter_changes_and_batch_size_changes_refresh_everything(robots, obs_of, perturb):
    policy = _policy("modumorph", perturb=perturb)
    stepper = RolloutStepper(policy)
    ids = torch.tensor([1, 2, 4])
    obs = obs_of(ids)
    with torch.no_grad():
        before = stepper.act(obs, ids, deterministic=True)
        for p in policy.parameters():  # in place, as an optimizer step
            p.mul_(1.1)
        after = stepper.act(obs, ids, deterministic=True)
        _same(after, per_sample(policy).act(obs, ids, deterministic=True))
        assert not torch.allclose(after[0], before[0], atol=1e-4)
        fresh = make_policy("modumorph", size="small")
        policy.load_state_dict(fresh.state_dict())
        _same(stepper.act(obs, ids, deterministic=True), fresh.act(obs, ids, deterministic=True))
        fewer = obs_of(ids[:2])  # e.g. a subset of the envs
        _same(
            stepper.act(fewer, ids[:2], deterministic=True),
            per_sample(policy).act(fewer, ids[:2], deterministic=True),
        )
        # Switching between ids and no ids is a new key, not a stale one.
        _same(
            stepper.act(obs, None, deterministic=True),
            per_sample(policy).act(obs, None, deterministic=True),
        )


def test_autocast_change_refreshes(robots, obs_of, perturb):
    policy = _policy("hn", perturb=perturb)
    stepper = RolloutStepper(policy)
    ids = torch.tensor([0, 5])
    obs = obs_of(ids)
    with torch.no_grad():
        stepper.act(obs, ids, deterministic=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            got = stepper.act(obs, ids, deterministic=True)
            want = per_sample(policy).act(obs, ids, deterministic=True)
        _same(got, want, atol=1e-3)
        _same(
            stepper.act(obs, ids, deterministic=True),
            per_sample(policy).act(obs, ids, deterministic=True),
        )


def test_checks_inputs_and_gradient_mode(robots, obs_of):
    policy = _policy("modumorph")
    stepper = RolloutStepper(policy)
    ids = torch.tensor([0, 1])
    with pytest.raises(ModumorphError, match="gradients off"):
        stepper.act(obs_of(ids), ids)
    bad = obs_of(ids)
    bad["limb_mask"] = torch.zeros_like(bad["limb_mask"])
    with torch.no_grad(), pytest.raises(ModumorphError, match="real limb"):
        stepper.act(bad, ids)
    with torch.no_grad():
        stepper.act(obs_of(ids), ids)
        bad = obs_of(ids)
        bad["limb_mask"][1] = 0  # a slot whose robot changed to an impossible one
        with pytest.raises(ModumorphError, match="real limb"):
            stepper.act(bad, ids)
        missing = {k: v for k, v in obs_of(ids).items() if k != "context"}
        with pytest.raises(ModumorphError, match="context"):
            stepper.act(missing, ids)
    plain = RolloutStepper(_policy("metamorph-star"))  # nothing per robot, masks still
    with torch.no_grad():
        plain.act(obs_of(ids), ids)
        with pytest.raises(ModumorphError, match="real limb"):
            plain.act(bad, ids)
    node_wise = RolloutStepper(_policy("metamorph-star", **NODE_WISE))
    with torch.no_grad(), pytest.raises(ModumorphError, match="robot_ids"):
        node_wise.act(obs_of(ids), None)


def test_no_host_round_trip_in_the_step(robots, obs_of, perturb, monkeypatch):
    """Nothing in the step converts to numpy, which would fail on a CUDA learner."""
    policy = _policy("modumorph", "obstacles", perturb)
    stepper = RolloutStepper(policy)

    def forbidden(*args, **kwargs):
        raise AssertionError("Tensor.numpy() in the rollout step")

    monkeypatch.setattr(torch.Tensor, "numpy", forbidden)
    with torch.inference_mode():
        for ids in ([0, 1, 2], [0, 4, 2], [3, 4, 2]):
            stepper.act(obs_of(ids, height_map=True), torch.tensor(ids))
            stepper.value(obs_of(ids, height_map=True), torch.tensor(ids))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_on_cuda_equals_plain_path(robots, obs_of, perturb):
    policy = _policy("modumorph", "obstacles", perturb).cuda()
    stepper = RolloutStepper(policy)
    with torch.inference_mode():
        for t, ids in enumerate(([0, 1, 2], [0, 4, 2], [3, 4, 2])):
            ids = torch.tensor(ids, device="cuda")
            obs = {k: v.cuda() for k, v in obs_of(ids.cpu(), seed=t, height_map=True).items()}
            got = stepper.act(obs, ids, deterministic=True)
            want = per_sample(policy).act(obs, ids, deterministic=True)
            assert all(x.device.type == "cuda" for x in got)
            _same(got, want, atol=1e-4)


def test_token_layout_stays_dense_and_moves_few_rows():
    """Replaying the layout's moves and writes on a fake store gives every real token its row."""
    rng = random.Random(0)
    s, n = 12, 16
    for _ in range(300):
        real = [sorted(rng.sample(range(s), rng.randint(1, s))) for _ in range(n)]
        layout = TokenLayout(s)
        layout.reset(real)
        store = layout.owner + [None] * (s * n - len(layout.owner))  # row -> its token's data
        for _ in range(5):
            changed = {
                b: sorted(rng.sample(range(s), rng.randint(1, s)))
                for b in rng.sample(range(n), rng.randint(1, 4))
            }
            src, dst, written = layout.replace(changed)
            assert not set(src) & set(dst) and not set(src) & set(written)
            old = list(store)
            for a, b in zip(src, dst, strict=True):
                store[b] = old[a]
            tokens = [(b, t) for b, slots in changed.items() for t in slots]
            for row, token in zip(written, tokens, strict=True):
                store[row] = token
            for b, slots in changed.items():
                real[b] = slots
            used = len(layout.owner)
            assert store[:used] == layout.owner
            assert sorted(layout.owner) == sorted((b, t) for b in range(n) for t in real[b])
            assert len(src) <= sum(len(v) for v in changed.values()) + s * len(changed)
    index = layout.tokens(n, torch.device("cpu")).index
    assert sorted(index.tolist()) == sorted(b * s + t for b in range(n) for t in real[b])
