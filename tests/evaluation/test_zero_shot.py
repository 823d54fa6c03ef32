"""The batched engine (several robots' blocks per step) against the robot-by-robot one:
the same returns whatever the batch, order, subset or worker count; results in order."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from modumorph.errors import ConfigError, ModumorphError
from modumorph.evaluation.zero_shot import EvalProtocol, evaluate_robots
from tests.evaluation import DummyEnv, ScriptedPolicy, identity_normalizer

NAMES = ("r0", "r1", "r2", "r3", "r4")


class VariedEnv(DummyEnv):
    """Episodes of 2-9 steps drawn at reset (or ``long`` steps for robot 0, or never ending),
    so that slots finish at different steps; the return depends on the reset seed and on the
    action noise (DummyEnv's reward)."""

    def __init__(self, robot_id: int, long: int = 0, endless: bool = False):
        super().__init__(robot_id, jitter=1.0)
        self.long, self.endless = long, endless

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.length = self.long if self.long and self.robot_id == 0 else 2 + int(8 * self.u)
        if self.endless and self.robot_id == 1:
            self.length = 10**9
        return obs, info


def make_varied(robot_id: int, long: int = 0, endless: bool = False) -> VariedEnv:
    return VariedEnv(robot_id, long, endless)


def _returns(results) -> dict[str, tuple[np.ndarray, list[int]]]:
    return {r.name: (np.asarray(r.returns), r.lengths) for r in results}


def _assert_same(got, expected) -> None:
    """Equal arrays (the float32 tolerance first, for a readable failure)."""
    assert [r.name for r in got] == [r.name for r in expected]
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(g.returns, e.returns, rtol=1e-6, atol=1e-6, err_msg=g.name)
        assert np.array_equal(g.returns, e.returns) and g.lengths == e.lengths, g.name
        assert g.unstable == e.unstable


PROTOCOL = EvalProtocol(episodes=5, envs_per_robot=2, episode_steps=12, seed=5)


@pytest.mark.numerics
@pytest.mark.parametrize("batch", [2, 3, 8])
@pytest.mark.parametrize("deterministic", [False, True])
def test_batched_equals_robot_by_robot_with_uneven_episodes(batch, deterministic):
    protocol = EvalProtocol(**{**PROTOCOL.__dict__, "deterministic": deterministic})
    run = functools.partial(evaluate_robots, ScriptedPolicy(0.25), identity_normalizer(),
                            make_varied, NAMES, protocol)  # fmt: skip
    expected = run(batch=1)
    assert len({length for r in expected for length in r.lengths}) > 3  # uneven indeed
    _assert_same(run(batch=batch), expected)


@pytest.mark.numerics
def test_batched_in_workers_equals_robot_by_robot_in_process():
    run = functools.partial(evaluate_robots, ScriptedPolicy(0.25), identity_normalizer(),
                            make_varied, NAMES, PROTOCOL)  # fmt: skip
    _assert_same(run(batch=3, workers=2), run(batch=1))


@pytest.mark.numerics
def test_a_robots_returns_do_not_depend_on_the_order_or_the_other_robots():
    run = functools.partial(evaluate_robots, ScriptedPolicy(0.25), identity_normalizer(),
                            make_varied, NAMES, PROTOCOL, batch=3)  # fmt: skip
    everyone = {r.name: r for r in run()}
    for todo in ([4, 2, 0], [3], [1, 0, 4, 3, 2]):
        got = run(todo=todo)
        _assert_same(got, [everyone[NAMES[i]] for i in todo])


def test_results_come_in_order_when_later_robots_end_first():
    """Robot 0's episodes last 11 steps, the others' at most 9: the later robots end first,
    yet every robot is handed on in order, each once, and only after it ended."""
    seen = []
    results = evaluate_robots(ScriptedPolicy(), identity_normalizer(),
                              functools.partial(make_varied, long=11), NAMES, PROTOCOL,
                              on_result=seen.append, batch=5)  # fmt: skip
    assert [r.name for r in seen] == [r.name for r in results] == list(NAMES)
    assert results[0].lengths == [11] * 5 and max(max(r.lengths) for r in results[1:]) < 11
    assert all(len(r.returns) == len(r.lengths) == 5 for r in results)


@pytest.mark.parametrize("batch", [1, 3])
def test_an_episode_that_does_not_end_is_a_one_line_error(batch):
    seen = []
    with pytest.raises(ModumorphError, match=r"^robot r1: an episode did not end within 12 "):
        evaluate_robots(ScriptedPolicy(), identity_normalizer(),
                        functools.partial(make_varied, endless=True), NAMES, PROTOCOL,
                        on_result=seen.append, batch=batch)  # fmt: skip
    assert [r.name for r in seen] == ["r0"][: len(seen)]  # nothing after the failing robot


def test_a_bad_batch_is_a_one_line_error():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ConfigError, match="evaluation batch: expected a positive integer"):
            evaluate_robots(ScriptedPolicy(), identity_normalizer(), make_varied, NAMES,
                            PROTOCOL, batch=bad)  # fmt: skip


@pytest.mark.numerics
def test_the_real_controller_on_real_robots_gives_the_same_returns_batched():
    """The shipped controller on real robots, falls ending episodes: each row's action
    is computed with the other rows of the batch, and must come out the same as in the
    robot's own batch (and so must the episodes)."""
    from modumorph.evaluation.loading import load_run_policy
    from modumorph.evaluation.zero_shot import suite_factory
    from modumorph.robots.suites import Suite, open_suite
    from tests.conftest import shared_suite

    loaded = load_run_policy("pretrained:ft-cpu")
    suite = open_suite(shared_suite("train"))
    names = suite.names[:4]
    protocol = EvalProtocol(episodes=3, envs_per_robot=2, episode_steps=40, seed=3,
                            terminate_on_fall=True)  # fmt: skip
    make_env, _ = suite_factory(Suite(suite.root, names), "ft", protocol, 12)
    run = functools.partial(evaluate_robots, loaded.policy, loaded.obs_norm, make_env, names,
                            protocol)  # fmt: skip
    expected = run(batch=1)
    _assert_same(run(batch=2), expected)
    _assert_same(run(batch=3, workers=2), expected)


@pytest.mark.parametrize(
    ("episodes", "most", "slots"),
    [(80, 32, 27), (40, 32, 20), (64, 32, 32), (5, 32, 5), (204, 32, 30), (1, 1, 1)],
)
def test_batched_slots_spread_the_episodes_over_the_fewest_rounds(episodes, most, slots):
    """As many rounds as ``most`` slots would take, each as full as the others."""
    from modumorph.evaluation.zero_shot import even_slots

    assert even_slots(episodes, most) == slots
    rounds = -(-episodes // most)
    assert slots <= most and -(-episodes // slots) == rounds
