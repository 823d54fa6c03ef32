"""Deployment export gives the policy's action mean for its robot."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from modumorph.policies import (
    METHODS,
    export_policy,
    load_deployed,
    make_policy,
    save_deployed,
    to_exported_program,
    to_torchscript,
)
from tests.policies import per_sample

ATOL = 1e-5


def _mean(policy, obs):
    with torch.no_grad():
        return per_sample(policy).act(obs, deterministic=True)[0]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("task", ["ft", "vt"])
def test_eager_export_matches(method, task, robots, obs_of, perturb):
    policy = perturb(make_policy(method, task, size="small")).eval()
    obs = obs_of([6] * 5, height_map=task == "vt")
    deployed = export_policy(policy, obs)
    args = [obs["proprioceptive"]] + ([obs["height_map"]] if task == "vt" else [])
    with torch.no_grad():
        assert torch.allclose(deployed(*args), _mean(policy, obs), atol=ATOL)
    # The module is standalone: later training does not change it.
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(1.0)
        assert not torch.allclose(deployed(*args), _mean(policy, obs), atol=ATOL)


def test_export_drops_the_context_networks(robots, obs_of, perturb):
    policy = perturb(make_policy("modumorph", size="small"))
    deployed = export_policy(policy, obs_of([2]))
    names = {n for n, _ in deployed.named_modules()}
    assert not any("hypernet" in n or "context" in n for n in names)


@pytest.mark.parametrize(("method", "task"), [("modumorph", "vt"), ("metamorph", "ft")])
def test_torch_export_and_torchscript_match(method, task, robots, obs_of, perturb, tmp_path):
    policy = perturb(make_policy(method, task, size="small")).eval()
    obs = obs_of([4] * 3, height_map=task == "vt")
    deployed = export_policy(policy, obs)
    args = [obs["proprioceptive"]] + ([obs["height_map"]] if task == "vt" else [])
    want = _mean(policy, obs)
    program = to_exported_program(deployed).module()
    with torch.no_grad():
        assert torch.allclose(program(*args), want, atol=ATOL)
        assert torch.allclose(program(*(a[:1] for a in args)), want[:1], atol=ATOL)  # any batch
    path = save_deployed(deployed, tmp_path / "policy.pt2")
    with torch.no_grad():
        assert torch.allclose(load_deployed(path)(*args), want, atol=ATOL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = to_torchscript(deployed)
    with torch.no_grad():
        assert torch.allclose(scripted(*args), want, atol=ATOL)


@pytest.mark.parametrize("method", ["modumorph", "mlp"])
def test_export_carries_the_observation_normaliser(method, robots, obs_of, perturb):
    """The deployed module takes the env's raw proprioception: the policy's normaliser (its
    statistics at export) is part of it, as it is part of the policy."""
    from modumorph.policies.inputs import torch_observation

    policy = perturb(make_policy(method, size="small")).eval()
    obs = {k: v.numpy() for k, v in obs_of([3] * 4).items()}
    rng = np.random.default_rng(0)
    raw = (obs["proprioceptive"] * 4.0 + 2.5).astype(np.float32)
    policy.obs_norm.update(rng.normal(2.0, 3.0, raw.shape), obs["limb_mask"])
    policy.obs_norm.frozen = True
    seen = torch_observation({**obs, "proprioceptive": raw}, policy.obs_norm)
    deployed = export_policy(policy, seen)
    with torch.no_grad():
        assert torch.allclose(deployed(torch.from_numpy(raw)), _mean(policy, seen), atol=ATOL)
        plain = export_policy(policy, seen, normalize=False)
        assert torch.allclose(plain(seen["proprioceptive"]), _mean(policy, seen), atol=ATOL)
