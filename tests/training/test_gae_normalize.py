"""GAE with truncation bootstrap, and the masked normalisers, on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modumorph.policies.normalize import ObsNormalizer
from modumorph.training.gae import compute_gae
from modumorph.training.reward_scale import RewardScaler


def test_gae_matches_hand_computation_with_termination_and_truncation():
    g, lam = 0.9, 0.5
    r = np.array([[1.0], [2.0], [3.0], [4.0]])
    v = np.array([[0.5], [1.0], [1.5], [2.0]])
    term = np.array([[0], [1], [0], [0]])  # episode A ends (fall) at t=1
    trunc = np.array([[0], [0], [1], [0]])  # episode B is cut at t=2, its final obs has V=10
    final_v = np.array([[0.0], [0.0], [10.0], [0.0]])
    last_v = np.array([3.0])
    adv, ret = compute_gae(r, v, term, trunc, final_v, last_v, g, lam)
    d3 = 4 + g * 3.0 - 2.0
    d2 = 3 + g * 10.0 - 1.5  # bootstrapped from the true final observation
    d1 = 2 - 1.0  # terminal: no bootstrap
    d0 = 1 + g * 1.0 - 0.5
    expected = [d0 + g * lam * d1, d1, d2, d3]
    np.testing.assert_allclose(adv[:, 0], expected, rtol=1e-6)
    np.testing.assert_allclose(ret, adv + v, rtol=1e-6)
    # the reference's behaviour: a time-out step gets zero advantage, target V(s_t)
    adv_ref, ret_ref = compute_gae(r, v, term, trunc, final_v, last_v, g, lam, False)
    assert adv_ref[2, 0] == 0.0 and ret_ref[2, 0] == pytest.approx(1.5)


def test_obs_normalizer_ignores_padded_tokens():
    rng = np.random.default_rng(0)
    norm = ObsNormalizer(num_tokens=3, num_features=2)
    x = rng.normal(5.0, 2.0, size=(4000, 3, 2))
    mask = np.ones((4000, 3), dtype=np.int8)
    mask[:, 2] = 0
    x[:, 2] = 0.0  # padding
    mask[:2000, 1] = 0  # slot 1 is padding for half of the samples
    x[:2000, 1] = 0.0
    for chunk in range(0, 4000, 32):
        norm.update(x[chunk : chunk + 32], mask[chunk : chunk + 32])
    mean, var = norm.rms.mean, norm.rms.var
    np.testing.assert_allclose(mean[:2], 5.0, atol=0.15)  # padded zeros did not pull it to 2.5
    np.testing.assert_allclose(var[:2], 4.0, rtol=0.1)
    np.testing.assert_allclose(mean[2], 0.0)  # never seen: stays at the initial state
    np.testing.assert_allclose(var[2], 1.0)
    out = norm.normalize(x[:10], mask[:10])
    assert out.dtype == np.float32 and not out[:, 2].any()
    assert abs(out[:, 0].mean()) < 1.0


def test_obs_normalizer_can_count_padded_zeros_as_the_reference_did():
    """``padded_tokens=True``: every slot of every sample enters the statistics, so a slot
    that is padding half of the time has its mean pulled halfway to zero."""
    rng = np.random.default_rng(0)
    norm = ObsNormalizer(num_tokens=3, num_features=2, padded_tokens=True)
    x = rng.normal(5.0, 2.0, size=(4000, 3, 2))
    mask = np.ones((4000, 3), dtype=np.int8)
    mask[:, 2] = 0
    x[:, 2] = 0.0
    mask[:2000, 1] = 0
    x[:2000, 1] = 0.0
    for chunk in range(0, 4000, 32):
        norm.update(x[chunk : chunk + 32], mask[chunk : chunk + 32])
    mean, var = norm.rms.mean, norm.rms.var
    np.testing.assert_allclose(mean[0], 5.0, atol=0.15)  # a real limb in every sample
    np.testing.assert_allclose(mean[1], 2.5, atol=0.15)  # half padding: half the mean
    np.testing.assert_allclose(var[1], 4.0 / 2 + 6.25, rtol=0.1)  # mixture of N(5, 4) and 0
    np.testing.assert_allclose(norm.rms.count, 4000, rtol=1e-6)  # every slot counted
    assert var[2].max() < 1e-6 and abs(mean[2]).max() < 1e-6  # all-padding slot: zeros
    out = norm.normalize(x[:10], mask[:10])
    assert not out[:, 2].any() and not out[:2000, 1].any()  # padded tokens stay exactly 0


def test_reward_scaler_divides_by_return_std_and_resets_on_done():
    scaler = RewardScaler(num_envs=2, gamma=0.5)
    out = scaler(np.array([1.0, 1.0]), np.array([False, True]))
    assert scaler.returns.tolist() == [1.0, 0.0]
    assert out.shape == (2,) and out[0] == out[1]
    state = scaler.state_dict()
    other = RewardScaler(num_envs=2, gamma=0.5)
    other.load_state_dict(state)
    a = scaler(np.array([2.0, 3.0]), np.array([False, False]))
    b = other(np.array([2.0, 3.0]), np.array([False, False]))
    np.testing.assert_array_equal(a, b)


def test_host_copy_is_a_deep_copy_on_the_cpu_and_checkpoints_round_trip(tmp_path):
    """The failure snapshot must not share storage with the live state (it is taken after
    every update and saved only if a later one fails)."""
    from modumorph.runs.checkpoint import host_copy, load_checkpoint, save_checkpoint

    live = {"w": torch.ones(3), "stats": {"mean": np.zeros(2)}, "hist": [torch.arange(2)],
            "pair": (1, "a"), "step": 5}  # fmt: skip
    snap = host_copy(live)
    live["w"].add_(1)
    live["stats"]["mean"][:] = 7
    live["hist"][0].add_(1)
    assert torch.equal(snap["w"], torch.ones(3)) and snap["w"].device.type == "cpu"
    assert snap["stats"]["mean"].tolist() == [0, 0] and snap["hist"][0].tolist() == [0, 1]
    assert snap["pair"] == (1, "a") and snap["step"] == 5
    save_checkpoint(snap, tmp_path / "c.pt")
    back = load_checkpoint(tmp_path / "c.pt")
    assert torch.equal(back["w"], snap["w"]) and back["stats"]["mean"].tolist() == [0, 0]
