"""The rollout storage: one iteration's transitions, their returns, and the PPO minibatches.

Why its own module: the trainer's loop then reads as collect, returns, update, and the buffer
layout (time-major ``(T, N, ...)`` tensors on the learner's device, rewards and episode ends
as numpy for the advantage estimate) is written down once. ``add`` writes one vector env
step, :meth:`RolloutStorage.compute_returns` runs GAE over the whole rollout and
:meth:`RolloutStorage.batch` flattens it to the ``T * N`` samples the PPO update draws its
minibatches from (:func:`minibatches`).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch import Tensor

from modumorph.training.gae import compute_gae

Batch = dict  # "obs" (a dict of tensors) and flat (T * N, ...) tensors, see RolloutStorage.batch


class RolloutStorage:
    """``steps`` x ``num_envs`` transitions; the observation layout is taken from ``example``
    (the policy's input dict of one step, (N, ...) tensors)."""

    def __init__(
        self,
        steps: int,
        num_envs: int,
        num_tokens: int,
        example: dict[str, Tensor],
        device: torch.device,
        dropout_seeds: bool = False,
    ):
        t, n, dev = steps, num_envs, device
        self.steps, self.num_envs, self.num_tokens = steps, num_envs, num_tokens
        self.device = device
        self.obs = {
            k: torch.zeros((t, *v.shape), dtype=v.dtype, device=dev) for k, v in example.items()
        }
        self.actions = torch.zeros((t, n, num_tokens, 2), device=dev)
        self.log_probs = torch.zeros(t, n, device=dev)
        self.values = torch.zeros(t, n, device=dev)
        self.robot_ids = torch.zeros((t, n), dtype=torch.long, device=dev)
        self.seeds = torch.zeros((t, n), dtype=torch.long, device=dev) if dropout_seeds else None
        self.rewards = np.zeros((t, n), np.float32)
        self.terminated = np.zeros((t, n), bool)
        self.truncated = np.zeros((t, n), bool)  # ended by the time limit alone
        self.final_values = np.zeros((t, n), np.float32)  # V(final obs) where truncated
        self.advantages: np.ndarray | None = None
        self.returns: np.ndarray | None = None

    def add(
        self,
        t: int,
        obs: dict[str, Tensor],
        action: Tensor,
        log_prob: Tensor,
        robot_ids: Tensor,
        seeds: Tensor | None = None,
    ) -> None:
        """What the policy saw and did at step ``t`` (the env's answer: :meth:`add_outcome`).
        :attr:`values` is filled after the rollout, for all steps at once (see
        :meth:`inputs`)."""
        for key, value_t in obs.items():
            self.obs[key][t] = value_t
        self.actions[t], self.log_probs[t] = action, log_prob
        self.robot_ids[t] = robot_ids
        if self.seeds is not None and seeds is not None:
            self.seeds[t] = seeds

    def add_outcome(
        self, t: int, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray
    ) -> None:
        """Step ``t``'s (scaled) reward and how episodes ended; a step that is both
        terminated and truncated counts as terminated."""
        self.rewards[t] = reward
        self.terminated[t], self.truncated[t] = terminated, truncated & ~terminated

    def compute_returns(
        self, last_values: np.ndarray, gamma: float, lam: float, bootstrap_truncated: bool
    ) -> None:
        """GAE advantages and return targets of the whole rollout (see :mod:`.gae`)."""
        self.advantages, self.returns = compute_gae(
            self.rewards, self.values.cpu().numpy(), self.terminated, self.truncated,
            self.final_values, last_values, gamma, lam, bootstrap_truncated,
        )  # fmt: skip

    def inputs(self) -> tuple[dict[str, Tensor], Tensor, Tensor | None]:
        """What the policy saw, as ``T * N`` samples (time-major): observations, robot ids
        and dropout seeds (None without), views of the storage."""
        t, n = self.steps, self.num_envs
        obs = {k: v.reshape(t * n, *v.shape[2:]) for k, v in self.obs.items()}
        seeds = None if self.seeds is None else self.seeds.reshape(-1)
        return obs, self.robot_ids.reshape(-1), seeds

    def batch(self) -> Batch:
        """The rollout as ``T * N`` samples (time-major), after :meth:`compute_returns`."""
        assert self.advantages is not None and self.returns is not None
        t, n, dev = self.steps, self.num_envs, self.device
        obs, robot_ids, seeds = self.inputs()
        out = {
            "obs": obs,
            "actions": self.actions.reshape(t * n, self.num_tokens, 2),
            "log_probs": self.log_probs.reshape(-1),
            "values": self.values.reshape(-1),
            "advantages": torch.from_numpy(self.advantages.reshape(-1)).to(dev),
            "returns": torch.from_numpy(self.returns.reshape(-1)).to(dev),
            "robot_ids": robot_ids,
        }
        if seeds is not None:
            out["dropout_seeds"] = seeds
        return out


def minibatches(batch: Batch, size: int, generator: torch.Generator) -> Iterator[tuple[int, Batch]]:
    """One epoch: a fresh permutation of the samples cut into ``n // size`` minibatches
    (the remainder is dropped, as the published code does), as (index, minibatch)."""
    n = batch["actions"].shape[0]
    perm = torch.randperm(n, generator=generator).to(batch["actions"].device)
    for k in range(n // size):
        idx = perm[k * size : (k + 1) * size]
        out = {key: value[idx] for key, value in batch.items() if key != "obs"}
        out["obs"] = {key: value[idx] for key, value in batch["obs"].items()}
        yield k, out
