"""The trainer's rollout through ``RolloutStepper`` equals one through the plain per-sample path."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import modumorph.training.ppo as ppo_module
from modumorph.robots.generate import generate_suite
from modumorph.robots.suites import open_suite
from modumorph.runs.train_config import resolve_train_config
from modumorph.training.trainer import Trainer
from tests.policies import per_sample


class _PlainStepper:
    """The stepper's interface over a per-sample copy of the policy (the reference
    computation): same weights, and the policy's train/eval mode at every call."""

    def __init__(self, policy):
        self.policy, self.twin = policy, per_sample(policy)

    def act(self, obs, robot_ids=None, deterministic=False, dropout_seeds=None, **kw):
        self.twin.train(self.policy.training)
        return self.twin.act(obs, robot_ids, deterministic, dropout_seeds, **kw)

    def value(self, obs, robot_ids=None, dropout_seeds=None):
        self.twin.train(self.policy.training)
        return self.twin.value(obs, robot_ids, dropout_seeds)


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("suite")
    generate_suite(root, count=4, seed=11)
    return root


def _collect(suite: Path, method: str, plain: bool, monkeypatch) -> dict:
    layer = {"robots": str(suite), "method": method, "eval_robots": None, "deterministic": True,
             "ppo": {"num_envs": 4, "rollout_steps": 96}}  # fmt: skip
    trainer = Trainer(resolve_train_config("smoke", layer), open_suite(suite), None, False)
    try:
        if plain:
            monkeypatch.setattr(ppo_module, "RolloutStepper", _PlainStepper)
        obs, robot_ids = trainer.reset_envs()
        return trainer.returns(trainer.collect(obs, robot_ids))
    finally:
        trainer.envs.close()


@pytest.mark.parametrize("method", ["modumorph", "metamorph"])
def test_collect_equals_the_plain_path(suite, method, monkeypatch):
    fast = _collect(suite, method, False, monkeypatch)
    plain = _collect(suite, method, True, monkeypatch)
    ids = fast["robot_ids"].view(96, 4)
    assert (ids != ids[:1]).any()  # some env slot changed robot at an episode end
    assert torch.equal(fast["robot_ids"], plain["robot_ids"])
    for key in ("actions", "log_probs", "values", "returns"):
        assert torch.allclose(fast[key], plain[key], atol=1e-5), key
    for key, value in fast["obs"].items():
        assert torch.allclose(value.float(), plain["obs"][key].float(), atol=1e-5), key


class _RecordingStepper(ppo_module.RolloutStepper):
    """The trainer's stepper that also records, at every step, the critic's value of what
    the actor saw (the per-step values the trainer computed before it batched them)."""

    seen: list[torch.Tensor] = []

    def act(self, obs, robot_ids=None, deterministic=False, dropout_seeds=None, **kw):
        _RecordingStepper.seen.append(self.value(obs, robot_ids, dropout_seeds))
        return super().act(obs, robot_ids, deterministic, dropout_seeds, **kw)


@pytest.mark.parametrize("method", ["modumorph", "metamorph"])
def test_batched_rollout_values_equal_the_per_step_critic(suite, method, monkeypatch):
    """The trainer takes the rollout's values in one batch after the loop; they are the
    critic's values at each step (metamorph: with its seeded embedding dropout, in train
    mode, as the actions were sampled)."""
    _RecordingStepper.seen = []
    monkeypatch.setattr(ppo_module, "RolloutStepper", _RecordingStepper)
    layer = {"robots": str(suite), "method": method, "eval_robots": None, "deterministic": True,
             "ppo": {"num_envs": 4, "rollout_steps": 40, "minibatch_size": 48}}  # fmt: skip
    trainer = Trainer(resolve_train_config("smoke", layer), open_suite(suite), None, False)
    try:
        assert trainer.policy.cfg.embed_dropout == (0.1 if method == "metamorph" else 0.0)
        obs, robot_ids = trainer.reset_envs()
        batch = trainer.returns(trainer.collect(obs, robot_ids))
    finally:
        trainer.envs.close()
    per_step = torch.cat(_RecordingStepper.seen)
    assert per_step.shape == batch["values"].shape == (160,)  # 40 steps x 4 envs, 4 chunks
    assert per_step.abs().max() > 0
    assert torch.allclose(batch["values"], per_step, atol=1e-5, rtol=1e-5)
