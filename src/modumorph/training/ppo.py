"""The PPO algorithm: the rollout storage, the returns and the update of one policy.

The runner (:mod:`.trainer`) steps the envs; this class does the rest of an iteration, in the
order of rsl_rl's ``PPO``: :meth:`PPO.act` samples the actions of one step,
:meth:`PPO.process_env_step` stores the step with its scaled reward, :meth:`PPO.end_rollout`
fills the values, :meth:`PPO.compute_returns` runs GAE and :meth:`PPO.update` takes the
update (:func:`~.update.ppo_update`) with the advantages normalised over every rank's buffer.
It owns what the update changes: the optimizer, the minibatch generator and the reward
scaler; the observation normaliser is the policy's own.
"""

from __future__ import annotations

import numpy as np
import torch

from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.stepper import RolloutStepper
from modumorph.runs.train_config import PPOConfig
from modumorph.training.distributed import DistContext
from modumorph.training.reward_scale import RewardScaler, sync_statistics
from modumorph.training.storage import Batch, RolloutStorage
from modumorph.training.update import (
    NonFiniteError,
    UpdateStats,
    keep_fused,
    learning_rate,
    make_optimizer,
    ppo_update,
)


class PPO:
    """Multi-robot PPO on ``policy`` with this rank's sizes ``cfg`` (see
    :func:`~.placement.check_layout`); ``seed`` starts the minibatch and dropout-seed
    generator, ``bf16`` autocasts the update."""

    def __init__(
        self,
        policy: ActorCritic,
        cfg: PPOConfig,
        dist: DistContext,
        seed: int,
        bf16: bool = False,
    ):
        self.policy, self.cfg, self.dist, self.bf16 = policy, cfg, dist, bf16
        self.device = dist.device
        self.generator = torch.Generator().manual_seed(seed)
        self.optimizer = make_optimizer(policy, cfg, self.device)
        self.reward_scaler = RewardScaler(cfg.num_envs, cfg.gamma, clip=cfg.reward_clip)
        for rms in (policy.obs_norm.rms, self.reward_scaler.rms):
            rms.track_delta = dist.enabled  # merged across ranks every iteration
        # Act in the same mode as the update: with dropout, sample the rollout through it
        # (and, by default, replay each sample's mask in the update via its seed).
        self.dropout = policy.cfg.embed_dropout > 0
        self.seeded = self.dropout and cfg.consistent_dropout
        self.storage: RolloutStorage | None = None
        self._stepper: RolloutStepper | None = None
        self._step = 0
        self._transition: tuple | None = None  # what act() did, stored with the env's answer

    # -- the rollout ----------------------------------------------------------------------------
    def start_rollout(self, obs: dict[str, torch.Tensor]) -> None:
        """A fresh storage shaped after ``obs``, and the policy in its rollout mode."""
        cfg = self.cfg
        self.storage = RolloutStorage(
            cfg.rollout_steps, cfg.num_envs, self.policy.cfg.num_tokens, obs, self.device,
            dropout_seeds=self.seeded,
        )  # fmt: skip
        self.policy.train(self.dropout)
        # Keeps each env slot's per-robot work (FA attention, HN weights) between steps.
        self._stepper = RolloutStepper(self.policy)
        self._step = 0

    def act(self, obs: dict[str, torch.Tensor], robot_ids: torch.Tensor) -> torch.Tensor:
        """Sampled actions of one step (the values come after the rollout, in one batch)."""
        seeds = None
        if self.seeded:
            n = self.cfg.num_envs
            seeds = torch.randint(0, 2**31 - 1, (n,), generator=self.generator).to(self.device)
        with torch.inference_mode():
            action, log_prob, _ = self._stepper.act(
                obs, robot_ids, dropout_seeds=seeds, with_value=False
            )
        self._transition = (obs, action, log_prob, robot_ids, seeds)
        return action

    def process_env_step(
        self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray
    ) -> np.ndarray:
        """Store the step with its scaled reward; returns the envs whose episode the time
        limit alone ended (their final values are set by :meth:`set_final_values`)."""
        t = self._step
        self.storage.add(t, *self._transition)
        self._transition = None
        scaled = self.reward_scaler(reward.astype(np.float64), terminated | truncated)
        self.storage.add_outcome(t, scaled, terminated, truncated)
        self._step += 1
        if not self.cfg.bootstrap_truncated:
            return np.zeros_like(truncated)
        return self.storage.truncated[t]

    def set_final_values(
        self, rows: np.ndarray, final_obs: dict[str, torch.Tensor], robot_ids: torch.Tensor
    ) -> None:
        """V(true final observation) of the truncated ``rows`` of the last stored step."""
        idx = np.flatnonzero(rows)
        out = np.zeros(len(rows), np.float32)
        training = self.policy.training
        self.policy.eval()  # bootstrap values without dropout noise
        with torch.inference_mode():
            out[idx] = self.policy.value(final_obs, robot_ids).cpu().numpy()
        self.policy.train(training)
        self.storage.final_values[self._step - 1] = out

    def bootstrap_values(self, obs: dict[str, torch.Tensor], robot_ids: torch.Tensor) -> np.ndarray:
        """V(obs) of the observation after the last step, which bootstraps the returns."""
        self.policy.eval()  # bootstrap values without dropout noise
        with torch.inference_mode():
            return self._stepper.value(obs, robot_ids).cpu().numpy()

    def end_rollout(self) -> None:
        """V(obs) of every stored step, in one batched pass (see :meth:`_rollout_values`)."""
        self.policy.train(self.dropout)  # the values as the actions were taken
        with torch.inference_mode():
            self._rollout_values()
        self.policy.eval()
        self._stepper = None

    def _rollout_values(self) -> None:
        """V(obs) of every step of the rollout, in chunks of a minibatch, into the storage.

        Why after the loop and not at each step: nothing needs a value before the returns,
        and one critic pass over the whole rollout on the update's threads costs about a
        third of 256 passes over 16 envs on one thread (whose time is mostly per-call
        overhead). The numbers are the per-step ones to float rounding: same inputs, same
        weights, same precision (fp32, like the actor's rollout), the stored dropout seeds."""
        storage = self.storage
        obs, ids, seeds = storage.inputs()
        out = storage.values.view(-1)
        size = max(1, self.cfg.minibatch_size)
        for lo in range(0, out.numel(), size):
            part = slice(lo, lo + size)
            chunk = {k: v[part] for k, v in obs.items()}
            out[part] = self.policy.value(chunk, ids[part], None if seeds is None else seeds[part])

    # -- returns and update ---------------------------------------------------------------------
    def compute_returns(self, storage: RolloutStorage, last_values: np.ndarray) -> Batch:
        """GAE returns of ``storage`` (truncated episodes bootstrapped), as one batch."""
        cfg = self.cfg
        storage.compute_returns(last_values, cfg.gamma, cfg.gae_lambda, cfg.bootstrap_truncated)
        return storage.batch()

    def normalise_advantages(self, batch: Batch) -> None:
        """Buffer-wide, as the reference; over all ranks' buffers in a distributed run."""
        adv = batch["advantages"].double()
        sums = self.dist.sum_array(
            np.array([adv.numel(), float(adv.sum()), float((adv**2).sum())]),
            "the advantage statistics",
        )
        mean = sums[1] / sums[0]
        std = float(np.sqrt(max(sums[2] / sums[0] - mean**2, 0.0)))
        batch["advantages"] = ((adv - mean) / (std + 1e-5)).float()

    def set_learning_rate(self, done: float, total: int) -> float:
        """Set the learning rate of iteration ``done`` of ``total`` (fractions allowed)."""
        lr = learning_rate(self.cfg, done, total)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        return lr

    def update(self, batch: Batch) -> UpdateStats:
        """PPO's update on this rank's batch (gradients averaged over the ranks), then the
        normalisers' statistics merged over the ranks: all of them are the model's state."""
        dist = self.dist
        self.normalise_advantages(batch)
        stats = ppo_update(
            self.policy, self.optimizer, batch, self.cfg, self.generator, self.bf16, dist=dist
        )
        self.check_finite_parameters()
        sync_statistics(self.policy.obs_norm.rms, dist, "the observation statistics merge")
        sync_statistics(self.reward_scaler.rms, dist, "the return statistics merge")
        return stats

    def check_finite_parameters(self) -> None:
        """Every parameter still finite after the update (one device sync for all); a huge
        step can overflow a weight even where every gradient was finite."""
        params = [p for p in self.policy.parameters() if p.requires_grad]
        if bool(torch.stack([torch.isfinite(p).all() for p in params]).all()):
            return
        for name, p in self.policy.named_parameters():
            if not bool(torch.isfinite(p).all()):
                raise NonFiniteError(f"parameter {name} is not finite after the PPO update")

    # -- state ----------------------------------------------------------------------------------
    def load_optimizer_state(self, state: dict) -> None:
        self.optimizer.load_state_dict(state)
        keep_fused(self.optimizer, self.device)  # a saved group's flags would replace ours
