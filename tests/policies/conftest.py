"""Shared fixtures for the controller tests: small synthetic robots and weight perturbation.

Helpers are handed out as fixtures (not imported) so that this conftest never clashes with
another folder's conftest module.
"""

from __future__ import annotations

import pytest
import torch

from modumorph.policies import random_robots


@pytest.fixture(autouse=True)
def _one_thread():
    """Small models run fastest single-threaded, and the test machine is shared."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def robots():
    """Eight random 3-11-limb robots, padded to 12 tokens."""
    return random_robots(8, generator=torch.Generator().manual_seed(0))


def _perturb(module: torch.nn.Module, scale: float = 0.05, seed: int = 1) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
    return module


@pytest.fixture
def perturb():
    """Add noise to every parameter so that HN generators (zero at init) become limb-specific
    and nothing is accidentally symmetric."""
    return _perturb


@pytest.fixture
def obs_of(robots):
    """``obs_of(ids, seed=0, height_map=False)``: a batch of observations of ``robots``."""

    def make(ids, seed: int = 0, height_map: bool = False):
        return robots.observe(torch.as_tensor(ids), torch.Generator().manual_seed(seed), height_map)

    return make
