"""PPO's update step with KL early stopping (paper Appendix B; the published code's update order).

Read top to bottom: for each epoch a fresh permutation, for each minibatch a forward pass, the
KL check *before* any backward pass (a minibatch over the threshold is not applied and the rest
of the update is abandoned), then the clipped policy loss, the clipped value loss and one Adam
step after gradient-norm clipping. Statistics of every epoch are kept, including the
distribution of the probability ratio, for the paper's dropout analysis (``fig:dropout``).
A non-finite gradient norm stops the update before its step (:class:`NonFiniteError`).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from modumorph.errors import ModumorphError
from modumorph.runs.logger import RATIO_BINS
from modumorph.runs.train_config import PPOConfig
from modumorph.training.storage import minibatches


class NonFiniteError(ModumorphError):
    """A loss, gradient or parameter became NaN or infinite: the update diverged.

    Raised before the optimizer steps on a non-finite gradient (a NaN loss gives NaN
    gradients), so the parameters stay those of the last finite step; the runner then stops
    with the iteration named and keeps the checkpoint of the last finite iteration."""


@dataclass
class UpdateStats:
    """What one update did, for the logs."""

    policy_loss: float = 0.0
    value_loss: float = 0.0
    entropy: float = 0.0
    approx_kl: float = 0.0
    clip_fraction: float = 0.0
    minibatches: int = 0
    early_stop_epoch: int | None = None  # epoch (0-based) whose minibatch crossed the KL limit
    early_stop_minibatch: int | None = None
    ratio_hist: list[np.ndarray] = field(default_factory=list)  # one histogram per epoch
    grad_norm: float = 0.0

    def as_row(self) -> dict:
        return {
            "policy_loss": self.policy_loss,
            "value_loss": self.value_loss,
            "entropy": self.entropy,
            "approx_kl": self.approx_kl,
            "clip_fraction": self.clip_fraction,
            "minibatches": self.minibatches,
            "early_stop_epoch": -1 if self.early_stop_epoch is None else self.early_stop_epoch,
            "grad_norm": self.grad_norm,
        }


def _fused(device: torch.device) -> bool:
    """Adam's fused kernel (one pass over all parameters instead of a loop over the tensors)
    where PyTorch has it."""
    return device.type in ("cpu", "cuda")


def make_optimizer(policy: torch.nn.Module, ppo: PPOConfig, device: torch.device):
    """PPO's Adam over the trainable parameters (the same update rule fused or not; the
    results agree to float rounding, not bitwise)."""
    return torch.optim.Adam(
        [p for p in policy.parameters() if p.requires_grad],
        lr=ppo.lr,
        eps=ppo.adam_eps,
        weight_decay=ppo.weight_decay,
        fused=_fused(device) or None,
    )


def keep_fused(optimizer: torch.optim.Optimizer, device: torch.device) -> None:
    """``load_state_dict`` copies each saved group's ``fused``/``foreach`` flags: keep this
    machine's choice (a checkpoint from another device or version resumes fused here)."""
    for group in optimizer.param_groups:
        group["fused"] = _fused(device) or None
        group["foreach"] = None if group["fused"] else group.get("foreach")


def approx_kl(log_ratio: torch.Tensor, estimator: str) -> torch.Tensor:
    """``mean(logp_old - logp)`` as the reference, or the unbiased ``(r - 1) - log r``."""
    if estimator == "k3":
        return (torch.expm1(log_ratio) - log_ratio).mean()
    return (-log_ratio).mean()


def ppo_update(
    policy,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, torch.Tensor],
    cfg: PPOConfig,
    generator: torch.Generator,
    bf16: bool = False,
    dist=None,
) -> UpdateStats:
    """One PPO update over ``batch`` (flattened T*N samples).

    ``batch`` holds ``obs`` (dict), ``actions``, ``log_probs``, ``values``, ``advantages``
    (already normalised), ``returns``, ``robot_ids`` and, with consistent dropout, the
    rollout's ``dropout_seeds``. ``dist`` (a
    :class:`~modumorph.training.distributed.DistContext`, optional) makes the update
    data-parallel: the KL of each minibatch is averaged over ranks before the early-stopping
    decision, so every rank stops at the same minibatch, and gradients are averaged over
    ranks before clipping, so every rank takes the same step. Each rank's minibatch is
    ``cfg.minibatch_size`` of its own samples; the global minibatch is ranks times that.
    """
    stats = UpdateStats()
    params = [p for p in policy.parameters() if p.requires_grad]
    sums = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "kl": 0.0, "clip": 0.0}
    device = batch["actions"].device
    autocast = (
        torch.autocast(device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()
    )
    policy.train()
    for epoch in range(cfg.epochs):
        hist = np.zeros(len(RATIO_BINS) - 1, dtype=np.int64)
        for k, mb in minibatches(batch, cfg.minibatch_size, generator):
            with autocast:
                log_prob, entropy, value = policy.evaluate_actions(
                    mb["obs"], mb["actions"], mb["robot_ids"], dropout_seeds=mb.get("dropout_seeds")
                )
            log_ratio = log_prob.float() - mb["log_probs"]
            kl = approx_kl(log_ratio.detach(), cfg.kl_estimator)
            if dist is not None:  # identity for a single process
                kl = dist.mean(kl, "the KL early-stopping decision")
            if cfg.kl_early_stop and cfg.kl_threshold is not None and kl > cfg.kl_threshold:
                stats.early_stop_epoch, stats.early_stop_minibatch = epoch, k
                stats.approx_kl = float(kl)
                break
            ratio = torch.exp(log_ratio)
            adv = mb["advantages"]
            surrogate = torch.min(
                ratio * adv, torch.clamp(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv
            )
            policy_loss = -surrogate.mean()
            value = value.float()
            ret = mb["returns"]
            if cfg.value_clip is not None:
                old = mb["values"]
                clipped = old + torch.clamp(value - old, -cfg.value_clip, cfg.value_clip)
                value_loss = 0.5 * torch.max((value - ret) ** 2, (clipped - ret) ** 2).mean()
            else:
                value_loss = 0.5 * ((value - ret) ** 2).mean()
            ent = entropy.float().mean()
            loss = cfg.value_coef * value_loss + policy_loss - cfg.entropy_coef * ent
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if dist is not None:
                dist.average_gradients(params)
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm))
            if not math.isfinite(grad_norm):  # the same on every rank: gradients are averaged
                raise NonFiniteError(
                    f"non-finite gradient (norm {grad_norm}) in the PPO update at epoch {epoch}, "
                    f"minibatch {k} (policy loss {policy_loss.item():.4g}, value loss "
                    f"{value_loss.item():.4g}, entropy {ent.item():.4g}); no step was taken"
                )
            optimizer.step()
            with torch.no_grad():
                r = ratio.detach().float()
                hist += np.histogram(r.clamp(0, 2).cpu().numpy(), bins=RATIO_BINS)[0]
                sums["clip"] += float(((r - 1).abs() > cfg.clip_eps).float().mean())
            sums["policy_loss"] += policy_loss.item()
            sums["value_loss"] += value_loss.item()
            sums["entropy"] += ent.item()
            sums["kl"] += float(kl)
            stats.grad_norm = grad_norm
            stats.minibatches += 1
        stats.ratio_hist.append(hist)
        if stats.early_stop_epoch is not None:
            break
    m = max(stats.minibatches, 1)
    stats.policy_loss = sums["policy_loss"] / m
    stats.value_loss = sums["value_loss"] / m
    stats.entropy = sums["entropy"] / m
    stats.clip_fraction = sums["clip"] / m
    if stats.early_stop_epoch is None:
        stats.approx_kl = sums["kl"] / m
    return stats


def learning_rate(cfg: PPOConfig, iteration: float, total_iterations: int) -> float:
    """Cosine (or linear) decay with a linear warm-up, set once per iteration (as the published
    code schedules it: by iteration, not by minibatch)."""
    frac = iteration / max(total_iterations, 1)
    if cfg.lr_schedule == "cos":
        scale = cfg.min_lr + (1 - cfg.min_lr) * 0.5 * (1 + np.cos(np.pi * frac))
    elif cfg.lr_schedule == "lin":
        scale = cfg.min_lr + (1 - cfg.min_lr) * (1 - frac)
    else:
        scale = 1.0
    if iteration < cfg.warmup_iters:
        alpha = iteration / cfg.warmup_iters
        scale *= cfg.warmup_factor * (1 - alpha) + alpha
    return float(cfg.lr * scale)
