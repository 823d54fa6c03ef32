"""Helpers of the controller tests."""

from __future__ import annotations

import dataclasses

import torch

from modumorph.policies.actor_critic import ActorCritic


def per_sample(policy: ActorCritic) -> ActorCritic:
    """A copy of ``policy`` that computes every sample's per-robot part on its own
    (``per_robot_cache=False``, the published code's computation): the yardstick. Building
    it leaves torch's random stream as it was (callers seed it for both paths' draws)."""
    with torch.random.fork_rng():
        twin = ActorCritic(dataclasses.replace(policy.cfg, per_robot_cache=False))
    twin.load_state_dict(policy.state_dict())
    return twin.train(policy.training)
