"""The observation normaliser is state of the policy: in its state dict, loaded with it."""

from __future__ import annotations

import numpy as np
import torch

from modumorph.policies import make_policy
from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.inputs import torch_observation
from modumorph.policies.normalize import ObsNormalizer, with_normalizer


def _trained_normalizer(policy: ActorCritic) -> None:
    rng = np.random.default_rng(0)
    mask = np.ones((6, 12), np.int8)
    mask[:, 7:] = 0
    for _ in range(3):
        policy.obs_norm.update(rng.normal(2.0, 3.0, (6, 12, 52)), mask)


def test_statistics_are_buffers_of_the_policy_state_dict():
    policy = make_policy("modumorph", size="small")
    _trained_normalizer(policy)
    state = policy.state_dict()
    for key in ("mean", "var", "count"):
        want = getattr(policy.obs_norm.rms, key)
        assert state[f"obs_norm.{key}"].dtype == torch.float64
        np.testing.assert_array_equal(state[f"obs_norm.{key}"].numpy(), want)
    assert not any(n.startswith("obs_norm") for n, _ in policy.named_parameters())
    fresh = make_policy("modumorph", size="small")
    fresh.load_state_dict(state)
    for key in ("mean", "var", "count"):
        np.testing.assert_array_equal(
            getattr(fresh.obs_norm.rms, key), getattr(policy.obs_norm.rms, key)
        )


def test_one_adapter_normalises_with_the_policy_statistics():
    policy = make_policy("modumorph", size="small")
    _trained_normalizer(policy)
    rng = np.random.default_rng(1)
    mask = np.zeros((2, 12), np.int8)
    mask[:, :5] = 1
    obs = {"proprioceptive": rng.normal(size=(2, 12, 52)).astype(np.float32),
           "context": np.zeros((2, 12, 35), np.float32), "limb_mask": mask,
           "action_mask": np.repeat(mask[..., None], 2, -1)}  # fmt: skip
    out = torch_observation(obs, policy.obs_norm)
    want = policy.obs_norm.normalize(obs["proprioceptive"], mask)
    assert torch.equal(out["proprioceptive"], torch.from_numpy(want))
    assert out["proprioceptive"][:, 5:].abs().sum() == 0  # padded tokens stay exactly 0
    assert set(out) == {"proprioceptive", "context", "limb_mask", "action_mask"}


def test_an_old_checkpoint_layout_is_mapped():
    """Checkpoints written before the normaliser moved into the policy: its statistics were a
    separate entry beside the model."""
    policy = make_policy("modumorph", size="small")
    _trained_normalizer(policy)
    state = policy.state_dict()
    old_model = {k: v for k, v in state.items() if not k.startswith("obs_norm.")}
    old_entry = policy.obs_norm.statistics()  # numpy, as the old trainer saved it
    mapped = with_normalizer(old_model, old_entry, "ckpt.pt")
    assert mapped.keys() == state.keys()
    for key, value in state.items():
        assert torch.equal(mapped[key], value), key
    assert with_normalizer(state, None, "ckpt.pt") is state
    norm = ObsNormalizer(12, 52)
    try:
        with_normalizer(old_model, {"mean": 0}, "ckpt.pt")
    except Exception as exc:  # a one-line error naming the file
        assert "ckpt.pt" in str(exc) and "obs_norm" in str(exc)
    else:
        raise AssertionError("a broken obs_norm entry was accepted")
    assert norm.frozen is False
