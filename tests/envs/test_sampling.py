"""Robot samplers: uniform, the reference's balanced replay, checkpoints, names."""

from __future__ import annotations

import json

import numpy as np
import pytest

from modumorph.envs.sampling import BalancedSampler, UniformSampler, make_sampler
from modumorph.errors import ConfigError


def test_uniform_draws_ids_in_range_with_uniform_probabilities():
    sampler = UniformSampler(5, rng=0)
    ids = sampler.sample(2000)
    assert ids.dtype == np.int64 and ids.shape == (2000,)
    assert ids.min() == 0 and ids.max() == 4
    np.testing.assert_allclose(sampler.probabilities(), np.full(5, 0.2))
    np.testing.assert_allclose(np.bincount(ids, minlength=5) / 2000, 0.2, atol=0.04)


def _feed(sampler: BalancedSampler, robot: int, lengths: list[float]) -> None:
    sampler.update(np.full(len(lengths), robot), np.asarray(lengths))


def test_balanced_is_uniform_during_warmup_then_inverse_to_ema_length():
    sampler = BalancedSampler(4, rng=0, warmup_iters=2)
    _feed(sampler, 0, [100.0] * 10)  # L0 = mean of the first 10 episodes = 100
    _feed(sampler, 1, [500.0] * 10 + [1000.0])  # L1 = 0.1 * 1000 + 0.9 * 500 = 550
    _feed(sampler, 2, [50.0] * 9)  # fewer than 10 episodes: still 1000
    # robot 3 has no data at all: 1000
    np.testing.assert_allclose(sampler.lengths(), [100.0, 550.0, 1000.0, 1000.0])

    uniform = np.full(4, 0.25)
    np.testing.assert_allclose(sampler.probabilities(), uniform)
    sampler.end_iteration()
    np.testing.assert_allclose(sampler.probabilities(), uniform)  # iteration 1 < 2
    sampler.end_iteration()
    weights = 1000.0 / np.array([100.0, 550.0, 1000.0, 1000.0])
    np.testing.assert_allclose(sampler.probabilities(), weights / weights.sum())

    draws = np.bincount(sampler.sample(20000), minlength=4) / 20000
    np.testing.assert_allclose(draws, weights / weights.sum(), atol=0.02)


def test_balanced_probabilities_are_a_per_iteration_snapshot_and_use_prob_alpha():
    sampler = BalancedSampler(2, rng=0, warmup_iters=0, prob_alpha=2.0)
    np.testing.assert_allclose(sampler.probabilities(), [0.5, 0.5])
    _feed(sampler, 0, [250.0] * 10)
    np.testing.assert_allclose(sampler.probabilities(), [0.5, 0.5])  # not before end_iteration
    sampler.end_iteration()
    weights = np.array([(1000 / 250) ** 2, 1.0])
    np.testing.assert_allclose(sampler.probabilities(), weights / weights.sum())


@pytest.mark.parametrize("name", ["uniform", "balanced"])
def test_state_dict_round_trip_gives_identical_next_samples(name):
    sampler = make_sampler(name, 6, rng=123)
    sampler.sample(17)
    sampler.update(np.array([0, 1, 1, 5] * 10), np.array([10, 200, 300, 40] * 10))
    for _ in range(3):
        sampler.end_iteration()
    state = json.loads(json.dumps(sampler.state_dict()))  # checkpoint-safe (plain types)

    restored = make_sampler(name, 6, rng=999)
    restored.load_state_dict(state)
    np.testing.assert_array_equal(restored.probabilities(), sampler.probabilities())
    np.testing.assert_array_equal(restored.sample(50), sampler.sample(50))
    if name == "balanced":
        restored.update(np.array([2]), np.array([7]))
        sampler.update(np.array([2]), np.array([7]))
        restored.end_iteration()
        sampler.end_iteration()
        np.testing.assert_array_equal(restored.sample(50), sampler.sample(50))


def test_load_state_dict_rejects_another_sampler_or_suite():
    state = UniformSampler(3, rng=0).state_dict()
    with pytest.raises(ConfigError, match="balanced"):
        BalancedSampler(3, rng=0).load_state_dict(state)
    with pytest.raises(ConfigError, match="3 robots"):
        UniformSampler(4, rng=0).load_state_dict(state)


def test_make_sampler_names_and_options():
    assert isinstance(make_sampler("uniform", 3), UniformSampler)
    balanced = make_sampler("balanced", 3, rng=0, warmup_iters=5, ema_alpha=0.2)
    assert isinstance(balanced, BalancedSampler)
    assert balanced.options.warmup_iters == 5 and balanced.options.ema_alpha == 0.2
    with pytest.raises(ConfigError, match="unknown name 'bogus'"):
        make_sampler("bogus", 3)
    with pytest.raises(ConfigError, match="unknown option"):
        make_sampler("balanced", 3, alpha=1.0)
    with pytest.raises(ConfigError):
        make_sampler("uniform", 3, warmup_iters=1)
    with pytest.raises(ConfigError, match="ema_alpha"):
        BalancedSampler(3, ema_alpha=0.0)
    with pytest.raises(ConfigError, match="num_robots"):
        UniformSampler(0)


def test_reseed_keeps_statistics_and_changes_only_the_generator():
    a = BalancedSampler(3, rng=1, warmup_iters=0)
    _feed(a, 1, [100.0] * 10)
    a.end_iteration()
    probs = a.probabilities()
    a.reseed(7)
    np.testing.assert_array_equal(a.probabilities(), probs)
    b = BalancedSampler(3, rng=7, warmup_iters=0)
    b.load_state_dict({**a.state_dict(), "rng": np.random.default_rng(7).bit_generator.state})
    np.testing.assert_array_equal(a.sample(20), b.sample(20))
