"""The PPO update on a fixed batch: KL early stopping, learning-rate schedule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modumorph.policies import make_policy, random_robots
from modumorph.runs.train_config import PPOConfig
from modumorph.training.update import keep_fused, learning_rate, make_optimizer, ppo_update


def _batch(policy, n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    robots = random_robots(5, generator=g)
    ids = torch.randint(0, 5, (n,), generator=g)
    obs = robots.observe(ids, g)
    with torch.no_grad():
        actions, log_probs, values = policy.act(obs, ids)
    adv = torch.randn(n, generator=g)
    return {"obs": obs, "actions": actions, "log_probs": log_probs, "values": values,
            "advantages": adv, "returns": values + adv, "robot_ids": ids}  # fmt: skip


def test_kl_early_stop_fires_before_any_step():
    torch.manual_seed(0)
    policy = make_policy("metamorph-star", "ft", size="small")
    batch = _batch(policy)
    batch["log_probs"] = batch["log_probs"] + 1.0  # as if the policy had moved: KL = 1
    before = [p.detach().clone() for p in policy.parameters()]
    cfg = PPOConfig(num_envs=1, rollout_steps=256, minibatch_size=64, epochs=4, kl_threshold=0.05)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    stats = ppo_update(policy, opt, batch, cfg, torch.Generator().manual_seed(0))
    assert stats.early_stop_epoch == 0 and stats.early_stop_minibatch == 0
    assert stats.minibatches == 0 and stats.approx_kl == pytest.approx(1.0, abs=1e-4)
    for a, b in zip(before, policy.parameters(), strict=True):
        assert torch.equal(a, b)  # the offending minibatch was not applied


def test_update_improves_the_surrogate_without_early_stop():
    torch.manual_seed(0)
    policy = make_policy("modumorph", "ft", size="small")
    batch = _batch(policy)
    cfg = PPOConfig(num_envs=1, rollout_steps=256, minibatch_size=64, epochs=2, kl_threshold=None)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-4)
    stats = ppo_update(policy, opt, batch, cfg, torch.Generator().manual_seed(0))
    assert stats.minibatches == 8 and stats.early_stop_epoch is None
    assert len(stats.ratio_hist) == 2 and stats.ratio_hist[0].sum() == 256
    with torch.no_grad():
        log_prob, _, _ = policy.evaluate_actions(batch["obs"], batch["actions"], batch["robot_ids"])
    ratio = torch.exp(log_prob - batch["log_probs"])
    assert float((ratio * batch["advantages"]).mean()) > float(batch["advantages"].mean())


def test_learning_rate_schedule_matches_reference():
    cfg = PPOConfig(lr=3e-4)
    factors = [learning_rate(cfg, i, 1220) / 3e-4 for i in range(6)]
    cos = [0.5 * (1 + np.cos(np.pi * i / 1220)) for i in range(6)]
    warm = [0.1, 0.28, 0.46, 0.64, 0.82, 1.0]
    np.testing.assert_allclose(factors, [w * c for w, c in zip(warm, cos, strict=True)], rtol=1e-6)
    assert learning_rate(cfg, 1220, 1220) == pytest.approx(0.0, abs=1e-12)


def test_the_fused_optimizer_takes_the_same_steps_as_the_loop():
    """The trainer's fused Adam (CPU) against PyTorch's per-tensor Adam on the same update:
    the same parameters to float32 rounding, and a resume from a loop optimizer's state
    stays fused."""
    cfg = PPOConfig(num_envs=1, rollout_steps=256, minibatch_size=64, epochs=2, kl_threshold=None)
    torch.manual_seed(0)
    fused_policy = make_policy("modumorph", "ft", size="small")
    loop_policy = make_policy("modumorph", "ft", size="small")
    loop_policy.load_state_dict(fused_policy.state_dict())
    batch = _batch(fused_policy)
    fused = make_optimizer(fused_policy, cfg, torch.device("cpu"))
    trainable = [p for p in loop_policy.parameters() if p.requires_grad]
    loop = torch.optim.Adam(trainable, lr=cfg.lr, eps=cfg.adam_eps, foreach=False)
    assert fused.param_groups[0]["fused"]
    for policy, opt in ((fused_policy, fused), (loop_policy, loop)):
        ppo_update(policy, opt, batch, cfg, torch.Generator().manual_seed(0))
    for (name, a), b in zip(fused_policy.named_parameters(), loop_policy.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)
    fused.load_state_dict(loop.state_dict())
    assert not fused.param_groups[0]["fused"]  # what load_state_dict does by itself
    keep_fused(fused, torch.device("cpu"))
    assert fused.param_groups[0]["fused"] and fused.param_groups[0]["foreach"] is None
    ppo_update(fused_policy, fused, batch, cfg, torch.Generator().manual_seed(1))
