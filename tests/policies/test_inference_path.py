"""One inference path: the plain forward and the caller's RolloutStepper, nothing hidden."""

from __future__ import annotations

import ast
from pathlib import Path

import torch

from modumorph.policies import make_policy
from modumorph.policies.stepper import RolloutStepper


def test_no_hidden_per_robot_store_and_no_cache_flag(robots, obs_of):
    policy = make_policy("modumorph", size="small")
    for net in (policy.actor, policy.critic):
        assert not hasattr(net, "memo")
    ids = torch.tensor([1, 2, 2])
    with torch.no_grad():
        a = policy.act(obs_of(ids), ids, deterministic=True)[0]
        b = RolloutStepper(policy).act(obs_of(ids), ids, deterministic=True)[0]
    assert torch.allclose(a, b, atol=1e-5)
    import inspect

    for name in ("act", "value", "evaluate_actions", "prepare", "forward"):
        assert "cache" not in inspect.signature(getattr(policy, name)).parameters, name


def test_no_import_circle_between_the_model_and_the_stepper():
    """actor_critic.py imports nothing of stepper.py (which builds on it), not even lazily."""
    import modumorph.policies.actor_critic as ac

    tree = ast.parse(Path(ac.__file__).read_text())
    names = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    names += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [n for n in names if n.endswith("stepper")]


def test_act_with_a_generator_draws_in_both_modes(robots, obs_of):
    """Seeded sampling: the noise comes from the generator, drawn even for the mean, so both
    modes leave the generator in the same state; the sample is the masked mean plus
    ``exp(log_std) * noise``, the sum the evaluation's episode loop forms with its own noise."""
    policy = make_policy("modumorph", size="small").eval()
    ids = torch.tensor([0, 3])
    obs = obs_of(ids)
    with torch.no_grad():
        g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
        mean = policy.act(obs, ids, deterministic=True, generator=g1)[0]
        sampled = policy.act(obs, ids, generator=g2)[0]
        assert torch.equal(g1.get_state(), g2.get_state())
        noise = torch.randn(mean.shape, generator=torch.Generator().manual_seed(5))
        want = mean + torch.exp(policy.log_std) * noise
        mask = obs["action_mask"] != 0
        want = torch.where(mask, want, torch.zeros_like(want))
    assert torch.allclose(sampled, want, atol=1e-6)
