"""The trainer's rollout through ``RolloutStepper`` equals one through the plain per-sample path."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from modumorph.robots.generate import generate_suite
from modumorph.robots.suites import open_suite
from modumorph.training.config import resolve_train_config
from modumorph.training.trainer import Trainer


class _PlainStepper:
    """The stepper's interface over ``cache=False`` (the reference per-sample computation)."""

    def __init__(self, policy):
        self.policy = policy

    def act(self, obs, robot_ids=None, deterministic=False, dropout_seeds=None):
        return self.policy.act(obs, robot_ids, deterministic, False, dropout_seeds)

    def value(self, obs, robot_ids=None, dropout_seeds=None):
        return self.policy.value(obs, robot_ids, False, dropout_seeds)


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("suite")
    generate_suite(root, count=4, seed=11)
    return root


def _collect(suite: Path, method: str, plain: bool) -> dict:
    layer = {"robots": str(suite), "method": method, "eval_robots": None, "deterministic": True,
             "ppo": {"num_envs": 4, "rollout_steps": 96}}  # fmt: skip
    trainer = Trainer(resolve_train_config("smoke", layer), open_suite(suite), None, False)
    try:
        if plain:
            policy = trainer.policy
            trainer.policy.rollout_stepper = lambda: _PlainStepper(policy)
        obs, robot_ids = trainer._reset_envs()
        return trainer._collect(obs, robot_ids)[2]
    finally:
        trainer.envs.close()


@pytest.mark.parametrize("method", ["modumorph", "metamorph"])
def test_collect_equals_the_plain_path(suite, method):
    fast, plain = _collect(suite, method, False), _collect(suite, method, True)
    ids = fast["robot_ids"].view(96, 4)
    assert (ids != ids[:1]).any()  # some env slot changed robot at an episode end
    assert torch.equal(fast["robot_ids"], plain["robot_ids"])
    for key in ("actions", "log_probs", "values", "returns"):
        assert torch.allclose(fast[key], plain[key], atol=1e-5), key
    for key, value in fast["obs"].items():
        assert torch.allclose(value.float(), plain["obs"][key].float(), atol=1e-5), key
