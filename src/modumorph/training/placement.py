"""Where a run's learner goes and how its batch is split over ranks, checked up front.

Every check here runs before anything is written or any worker starts, so a layout that
cannot work is a one-line configuration error, not a failure inside the first update.
"""

from __future__ import annotations

import dataclasses

import torch

from modumorph.errors import ConfigError
from modumorph.runs.devices import pick_device
from modumorph.runs.train_config import PPOConfig, TrainConfig
from modumorph.training.distributed import DistContext


def learner_device(cfg: TrainConfig) -> str:
    """The device setting to use: bitwise-exact (deterministic) runs stay on the CPU."""
    if not cfg.deterministic:
        return cfg.device
    if cfg.device not in ("auto", "cpu"):
        raise ConfigError(f"deterministic: bitwise resume needs device=cpu, got {cfg.device!r}")
    return "cpu"


def single_process(cfg: TrainConfig) -> DistContext:
    """The context of a run without a process group, on the learner device of ``cfg``."""
    device = pick_device(learner_device(cfg), 0)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # pinned buffers and caches go with the learner's GPU
    return DistContext(device=device, timeout_s=cfg.dist_timeout_s)


def check_bf16(cfg: TrainConfig, device: torch.device) -> None:
    """bf16 autocast on a GPU without bfloat16 would fail inside the first update."""
    if cfg.bf16 and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ConfigError(
            f"bf16: {torch.cuda.get_device_name(device)} has no bfloat16; set bf16=false"
        )


def check_layout(cfg: TrainConfig, world_size: int) -> PPOConfig:
    """This rank's PPO config, or a clear error before anything is written."""
    if world_size > 1 and cfg.deterministic:
        raise ConfigError("deterministic: exact resume is for single-process runs only")
    return local_ppo(cfg.ppo, world_size, cfg.global_batch)


def local_ppo(ppo: PPOConfig, world_size: int, global_batch: bool) -> PPOConfig:
    """This rank's PPO sizes: the configured ones, or (``global_batch``) a 1/K share of them."""
    if not global_batch or world_size == 1:
        return ppo
    for name in ("num_envs", "minibatch_size"):
        if getattr(ppo, name) % world_size:
            raise ConfigError(
                f"global_batch: ppo.{name}={getattr(ppo, name)} is not divisible by the "
                f"{world_size} ranks"
            )
    return dataclasses.replace(
        ppo, num_envs=ppo.num_envs // world_size, minibatch_size=ppo.minibatch_size // world_size
    )
