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
    """The plain forward packs the real tokens for the encoder (a third of the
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


def _mask(batch: int, counts) -> torch.Tensor:
    mask = torch.zeros(batch, 12, dtype=torch.bool)
    for b, n in enumerate(counts):
        mask[b, :n] = True
    return mask


@pytest.mark.parametrize("real", [10, 64, 63, 65, 2047, 9300, 46000])
def test_padded_rows_round_the_row_count_up_and_unpack_drops_the_extra_rows(real):
    """The bf16 update packs a coarse multiple of rows (oneDNN builds a kernel per shape):
    the real rows first, then copies of the first one; unpack gives exactly the plain
    packing's result, and the extra rows are few."""
    from modumorph.policies.grouping import Tokens

    batch = -(-real // 12) + 1
    counts = [12] * (real // 12) + [real % 12]
    tokens = Tokens.of(_mask(batch, counts + [0] * (batch - len(counts))))
    assert tokens.index.numel() == real
    padded = tokens.padded_rows()
    x = torch.randn(batch, 12, 5, generator=torch.Generator().manual_seed(real))
    plain, rows = tokens.pack(x), padded.pack(x)
    assert rows.shape[0] % 64 == 0 and rows.shape[0] >= real
    assert rows.shape[0] - real <= max(63, real // 32)  # at most ~3 % more rows
    assert torch.equal(rows[:real], plain)  # the same gather
    assert torch.equal(rows[real:], plain[:1].expand(rows.shape[0] - real, 5))
    assert torch.equal(padded.unpack(rows), tokens.unpack(plain))
    assert (padded is tokens) == (rows.shape[0] == real)


@pytest.mark.parametrize("method", ["metamorph-star", "modumorph"])
def test_the_bf16_update_pads_the_rows_and_computes_the_same(method, obs_of, perturb, monkeypatch):
    """Under CPU autocast the encoder runs on the padded row count; outputs and gradients
    are those of the unpadded rows to bf16 rounding (the extra rows get zero gradient).
    In fp32 the rows are not padded."""
    from modumorph.policies.grouping import Tokens

    policy = perturb(make_policy(method, "ft", size="small")).eval()
    ids = torch.tensor([0, 1, 2, 3, 4, 5, 6, 7, 1, 3])
    obs = obs_of(ids)
    actions = torch.randn(len(ids), 12, 2, generator=torch.Generator().manual_seed(3))
    rows_seen: list[int] = []
    plain_pack = Tokens.pack

    def spy(self, t):
        out = plain_pack(self, t)
        rows_seen.append(out.shape[0])
        return out

    monkeypatch.setattr(Tokens, "pack", spy)

    def run(bf16: bool):
        policy.zero_grad()
        rows_seen.clear()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            log_prob, _, value = policy.evaluate_actions(obs, actions, ids)
        (log_prob.float().sum() + value.float().sum()).backward()
        grads = [p.grad.float().clone() for p in policy.parameters() if p.grad is not None]
        return log_prob.detach().float(), value.detach().float(), grads, set(rows_seen)

    real = int(obs["limb_mask"].sum())
    assert real % 64
    lp, v, g, rows = run(bf16=True)
    assert rows == {-(-real // 64) * 64}  # every pack of the encoder: a multiple of 64 rows
    _, _, g_fp32, rows_fp32 = run(bf16=False)
    assert rows_fp32 == {real}
    monkeypatch.setattr(Tokens, "padded_rows", lambda self: self)
    lp_ref, v_ref, g_ref, rows_ref = run(bf16=True)
    assert rows_ref == {real}
    torch.testing.assert_close(lp, lp_ref, rtol=2e-2, atol=5e-2)
    torch.testing.assert_close(v, v_ref, rtol=2e-2, atol=2e-2)
    assert len(g) == len(g_ref) == len(g_fp32) > 0
    flat, flat_ref, flat_fp32 = (torch.cat([t.flatten() for t in x]) for x in (g, g_ref, g_fp32))
    # bf16 rounding only (seen: 0 to 1e-4), far inside bf16's own distance from fp32 (~1 %)
    rel = float((flat - flat_ref).norm() / flat_ref.norm())
    assert rel < 0.3 * float((flat_ref - flat_fp32).norm() / flat_fp32.norm()) and rel < 3e-2
