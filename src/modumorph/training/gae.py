"""Generalised advantage estimation with correct handling of truncated episodes.

The published code zeroed the TD error of a time-out step, so the return target
of the last step of a 1000-step episode was V(s_t) and its advantage 0: the true final
observation, thrown away by auto-reset, was never used. We bootstrap a truncated step from the
value of its real final observation (which the vector env keeps), and a terminated step from 0.
``bootstrap_truncated=False`` reproduces the reference for comparison.
"""

from __future__ import annotations

import numpy as np


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    final_values: np.ndarray,
    last_values: np.ndarray,
    gamma: float = 0.99,
    lam: float = 0.95,
    bootstrap_truncated: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and return targets, both (T, N) float32.

    rewards, values, terminated, truncated, final_values: (T, N); ``final_values[t]`` is
    V(final observation of the episode that ended at step t) where ``truncated[t]`` (ignored
    elsewhere). last_values: (N,) value of the observation after the last step.
    """
    T = rewards.shape[0]
    adv = np.zeros_like(values, dtype=np.float64)
    gae = np.zeros(values.shape[1], dtype=np.float64)
    term = terminated.astype(bool)
    trunc = truncated.astype(bool) & ~term
    for t in reversed(range(T)):
        next_v = last_values if t == T - 1 else values[t + 1]
        next_v = np.where(trunc[t], final_values[t], next_v)
        delta = rewards[t] + gamma * next_v * (~term[t]) - values[t]
        if not bootstrap_truncated:
            delta = np.where(trunc[t], 0.0, delta)
        ended = term[t] | trunc[t]
        gae = delta + gamma * lam * (~ended) * gae
        adv[t] = gae
    returns = adv + values
    return adv.astype(np.float32), returns.astype(np.float32)
