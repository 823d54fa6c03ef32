"""Reward scaling and the distributed merge of running statistics (training only).

The observation normaliser is part of the policy (:mod:`modumorph.policies.normalize`); the
reward scaler is the algorithm's (:class:`~.ppo.PPO`), so it lives here.
"""

from __future__ import annotations

import numpy as np

from modumorph.policies.normalize import RunningMeanStd


def sync_statistics(rms: RunningMeanStd, dist, what: str) -> None:
    """Collective: every rank ends with the statistics of all ranks' data (bit-identical)."""
    if dist is None or not dist.enabled:
        return
    if not rms.track_delta:
        raise RuntimeError("sync_statistics: set rms.track_delta before the data comes in")
    rms.merge_rounds(dist.gather(rms.delta_state(), what))


class RewardScaler:
    """Divides rewards by the running std of the discounted return (no mean subtraction)."""

    def __init__(self, num_envs: int, gamma: float = 0.99, clip: float = 10.0, eps: float = 1e-8):
        self.rms = RunningMeanStd(())
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.gamma = gamma
        self.clip = clip
        self.eps = eps

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.returns = self.returns * self.gamma + reward
        self.rms.update_moments(self.returns.mean(), self.returns.var(), len(self.returns))
        scaled = np.clip(reward / np.sqrt(self.rms.var + self.eps), -self.clip, self.clip)
        self.returns[done] = 0.0
        return scaled.astype(np.float32)

    def state_dict(self) -> dict:
        return {"rms": self.rms.state_dict(), "returns": self.returns.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.rms.load_state_dict(state["rms"])
        self.returns = np.asarray(state["returns"], dtype=np.float64).copy()
