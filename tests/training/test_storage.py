"""The rollout storage and the named statistics merge of the trainer."""

from __future__ import annotations

import numpy as np
import torch

from modumorph.training.gae import compute_gae
from modumorph.training.metrics import UpdateSums
from modumorph.training.storage import RolloutStorage, minibatches
from modumorph.training.update import UpdateStats


def _filled(t: int = 5, n: int = 3) -> RolloutStorage:
    g = torch.Generator().manual_seed(0)
    example = {
        "proprioceptive": torch.zeros(n, 4, 52),
        "limb_mask": torch.ones(n, 4, dtype=torch.int8),
    }
    st = RolloutStorage(t, n, 4, example, torch.device("cpu"), dropout_seeds=True)
    rng = np.random.default_rng(1)
    for k in range(t):
        obs = {
            "proprioceptive": torch.randn(n, 4, 52, generator=g),
            "limb_mask": example["limb_mask"],
        }
        action, log_prob = torch.randn(n, 4, 2, generator=g), torch.randn(n, generator=g)
        st.add(k, obs, action, log_prob, torch.arange(n) + k, torch.arange(n) * 10 + k)
        st.values[k] = torch.randn(n, generator=g)  # the trainer fills them after the rollout
        term = rng.random(n) < 0.2
        trunc = rng.random(n) < 0.2
        st.add_outcome(k, rng.normal(size=n).astype(np.float32), term, trunc)
        st.final_values[k] = rng.normal(size=n)
    return st


def test_storage_returns_are_gae_of_what_was_added():
    st = _filled()
    last = np.array([0.5, -1.0, 2.0], np.float32)
    st.compute_returns(last, 0.9, 0.8, True)
    assert not (st.terminated & st.truncated).any()  # terminated wins
    adv, ret = compute_gae(st.rewards, st.values.numpy(), st.terminated, st.truncated,
                           st.final_values, last, 0.9, 0.8, True)  # fmt: skip
    batch = st.batch()
    np.testing.assert_array_equal(batch["advantages"].numpy(), adv.reshape(-1))
    np.testing.assert_array_equal(batch["returns"].numpy(), ret.reshape(-1))
    # time-major flattening: sample t * N + i is env i at step t
    assert torch.equal(batch["robot_ids"].view(5, 3), torch.arange(3) + torch.arange(5)[:, None])
    assert torch.equal(batch["obs"]["proprioceptive"].view(5, 3, 4, 52), st.obs["proprioceptive"])
    assert torch.equal(batch["dropout_seeds"].view(5, 3)[:, 1], 10 + torch.arange(5))


def test_minibatches_cover_a_permutation_and_drop_the_rest():
    st = _filled()
    st.compute_returns(np.zeros(3, np.float32), 0.9, 0.8, True)
    batch = st.batch()
    gen = torch.Generator().manual_seed(3)
    parts = list(minibatches(batch, 4, gen))
    assert [k for k, _ in parts] == [0, 1, 2]  # 15 samples: 3 of 4, 3 dropped
    perm = torch.randperm(15, generator=torch.Generator().manual_seed(3))
    for k, mb in parts:
        idx = perm[k * 4 : (k + 1) * 4]
        for key in ("actions", "log_probs", "values", "advantages", "returns", "robot_ids"):
            assert torch.equal(mb[key], batch[key][idx]), key
        assert torch.equal(mb["obs"]["proprioceptive"], batch["obs"]["proprioceptive"][idx])


class _TwoRanks:
    """A stand-in for a 2-rank DistContext whose other rank sent ``other``."""

    world_size = 2

    def __init__(self, other: np.ndarray):
        self.other = other

    def sum_array(self, values, what):
        return np.asarray(values, np.float64) + self.other


def test_update_sums_are_merged_by_name():
    batch = {"values": torch.tensor([0.0, 1.0]), "returns": torch.tensor([1.0, 3.0])}
    stats = UpdateStats(policy_loss=0.5, value_loss=2.0, entropy=-1.0, clip_fraction=0.25,
                        grad_norm=4.0)  # fmt: skip
    mine = UpdateSums.of(batch, stats, stop=False)
    assert (mine.samples, mine.return_sum, mine.return_sq) == (2, 4.0, 10.0)
    assert (mine.error_sum, mine.error_sq) == (3.0, 5.0)
    other = UpdateSums.of(batch, UpdateStats(policy_loss=1.5), stop=True)
    merged = mine.merged(_TwoRanks(np.array(list(vars(other).values()))), "test")
    assert merged.policy_loss == 2.0 and merged.value_loss == 2.0 and merged.stop == 1.0
    assert merged.samples == 4 and merged.grad_norm == 4.0
    # var(returns) = 1, var(returns - values) = 0.25 over the 4 merged samples
    assert abs(merged.explained_variance() - 0.75) < 1e-12
