"""Running observation normalisation and reward scaling (reference facts 1.5), with its bug fixed.

The reference kept one running mean/std per element of the padded (12 x 52) vector and fed the
padded zeros into the statistics, so a slot that is padding for most robots had its mean and
variance dragged towards zero. Here the statistics are still per (token slot, feature), as in
the reference, but only real limbs are counted (``limb_mask``). A slot no robot ever fills keeps
mean 0 and variance 1.

State is plain numpy (float64) so it can be checkpointed and merged across ranks exactly.
"""

from __future__ import annotations

import numpy as np


class RunningMeanStd:
    """Parallel (Chan et al.) running mean/variance with per-element counts."""

    def __init__(self, shape: tuple[int, ...], count_shape: tuple[int, ...] | None = None):
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = np.full(count_shape if count_shape is not None else shape, 1e-4)

    def update_moments(self, mean: np.ndarray, var: np.ndarray, count: np.ndarray) -> None:
        """Merge a batch given by its moments (count may be 0 where nothing was seen)."""
        count = np.broadcast_to(count, self.count.shape).astype(np.float64)
        c = count.reshape(count.shape + (1,) * (self.mean.ndim - count.ndim))
        n = self.count.reshape(c.shape)
        total = n + c
        delta = mean - self.mean
        self.mean = self.mean + delta * np.divide(c, total)
        m2 = self.var * n + var * c + delta**2 * n * c / total
        self.var = m2 / total
        self.count = self.count + count

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.mean = np.asarray(state["mean"], dtype=np.float64).copy()
        self.var = np.asarray(state["var"], dtype=np.float64).copy()
        self.count = np.asarray(state["count"], dtype=np.float64).copy()


class ObsNormalizer:
    """Normalises ``proprioceptive`` (B, S, F) per (slot, feature) over real limbs only."""

    def __init__(self, num_tokens: int, num_features: int, clip: float = 10.0, eps: float = 1e-8):
        self.rms = RunningMeanStd((num_tokens, num_features), count_shape=(num_tokens,))
        self.clip = clip
        self.eps = eps
        self.frozen = False

    def update(self, proprio: np.ndarray, limb_mask: np.ndarray) -> None:
        if self.frozen:
            return
        x = proprio.reshape(-1, *self.rms.mean.shape).astype(np.float64)
        m = limb_mask.reshape(-1, self.rms.mean.shape[0]).astype(np.float64)
        count = m.sum(axis=0)  # (S,)
        safe = np.maximum(count, 1.0)[:, None]
        mean = (x * m[..., None]).sum(axis=0) / safe
        var = (((x - mean) ** 2) * m[..., None]).sum(axis=0) / safe
        self.rms.update_moments(mean, var, count)

    def normalize(self, proprio: np.ndarray, limb_mask: np.ndarray) -> np.ndarray:
        """Normalised float32 copy; padded tokens stay exactly zero."""
        out = (proprio - self.rms.mean) / np.sqrt(self.rms.var + self.eps)
        out = np.clip(out, -self.clip, self.clip).astype(np.float32)
        out *= limb_mask[..., None].astype(np.float32)
        return out

    def state_dict(self) -> dict:
        return self.rms.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.rms.load_state_dict(state)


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
