"""The observation normaliser, part of the policy: running statistics over real limbs only.

The published code kept one running mean/std per element of the padded (12 x 52) vector and fed
the padded zeros into the statistics, so a slot that is padding for most robots had its mean and
variance dragged towards zero. Here the statistics are still per (token slot, feature), but only
real limbs are counted (``limb_mask``); a slot no robot ever fills keeps mean 0 and variance 1.
``ObsNormalizer(padded_tokens=True)`` (``ppo.norm_padded_tokens=true``) counts the padded zeros
again, as the published code did.

Why it lives with the policy: a policy's weights mean nothing without the statistics its inputs
were normalised with, so :class:`~modumorph.policies.actor_critic.ActorCritic` owns one
(``policy.obs_norm``) and its statistics are buffers of the policy's state dict (``obs_norm.mean``,
``obs_norm.var``, ``obs_norm.count``): one checkpoint entry, and evaluation and export read them
from the policy. The working state is plain numpy (float64), so that it can be merged across
ranks exactly (the trainer merges it once per iteration); the buffers are refreshed from it
whenever the state dict is read and pulled into it when one is loaded.

Unstable physics is kept out of the statistics. One robot whose physics blows up (a huge
gear, a broken model) produces observations of 1e8 and more in the steps before the env ends
its episode as ``unstable``; merged into the shared per-(slot, feature) statistics they would
squash every other robot's normalised observations to zero. So the observation normaliser
remembers its last ``lookback`` updates, and :meth:`ObsNormalizer.forget` replays them without
the rows of an episode that ended unstable. Stable runs are unchanged bit for bit (nothing is
ever replayed), and the replay is exact: the statistics are what they would have been had
those rows never been seen. The trainer commits the remembered updates at the end of each
iteration's rollout, so an episode's rows are taken back as far as its last ``lookback`` steps
within the iteration in which it blew up.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch import nn

# Updates (vector env steps) an unstable episode's observations are taken back from: physics
# that blows up does so within a few steps of the episode's start or of what set it off.
UNSTABLE_LOOKBACK = 64


def merge_moments(mean, var, count, b_mean, b_var, b_count):
    """Chan et al.'s parallel merge of (mean, var, count) with a batch's moments.

    ``count`` may have fewer dimensions than ``mean`` (per-slot counts of per-feature
    statistics) and may be zero on either side.
    """
    b_count = np.broadcast_to(np.asarray(b_count, dtype=np.float64), np.shape(count))
    c = b_count.reshape(b_count.shape + (1,) * (np.ndim(mean) - b_count.ndim))
    n = np.asarray(count, dtype=np.float64).reshape(c.shape)
    total = n + c
    w = np.divide(c, total, out=np.zeros_like(total), where=total > 0)
    delta = b_mean - mean
    new_mean = mean + delta * w
    m2 = var * n + b_var * c + delta**2 * n * w
    new_var = np.divide(m2, total, out=np.broadcast_to(var, m2.shape).copy(), where=total > 0)
    return new_mean, new_var, count + b_count


class RunningMeanStd:
    """Parallel (Chan et al.) running mean/variance with per-element counts.

    Besides the statistics, it keeps the moments of everything merged since the last
    :meth:`merge_rounds` (the *delta*), so that ranks which started from the same statistics
    can combine what each saw into exactly the statistics of all the data, in rank order.
    """

    def __init__(self, shape: tuple[int, ...], count_shape: tuple[int, ...] | None = None):
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = np.full(count_shape if count_shape is not None else shape, 1e-4)
        self.track_delta = False  # set for distributed runs (see merge_rounds)
        self._start_delta()

    def _start_delta(self) -> None:
        self._start = (self.mean.copy(), self.var.copy(), self.count.copy())
        self._delta = (np.zeros_like(self.mean), np.zeros_like(self.var), np.zeros_like(self.count))

    def update_moments(self, mean: np.ndarray, var: np.ndarray, count: np.ndarray) -> None:
        """Merge a batch given by its moments (count may be 0 where nothing was seen)."""
        self.mean, self.var, self.count = merge_moments(
            self.mean, self.var, self.count, mean, var, count
        )
        if self.track_delta:
            self._delta = merge_moments(*self._delta, mean, var, count)

    def delta_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Moments of the data merged since the last :meth:`merge_rounds`."""
        return tuple(x.copy() for x in self._delta)

    def merge_rounds(self, deltas: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
        """Statistics = those at the last merge + every rank's delta, in the order given."""
        stats = tuple(x.copy() for x in self._start)
        for delta in deltas:
            stats = merge_moments(*stats, *delta)
        self.mean, self.var, self.count = stats
        self._start_delta()

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.mean = np.asarray(state["mean"], dtype=np.float64).copy()
        self.var = np.asarray(state["var"], dtype=np.float64).copy()
        self.count = np.asarray(state["count"], dtype=np.float64).copy()
        self._start_delta()

    def snapshot(self) -> tuple:
        """Everything an update changes (statistics and delta), to :meth:`restore` later."""
        return (self.mean.copy(), self.var.copy(), self.count.copy(),
                tuple(x.copy() for x in self._delta))  # fmt: skip

    def restore(self, snap: tuple) -> None:
        self.mean, self.var, self.count = (x.copy() for x in snap[:3])
        self._delta = tuple(x.copy() for x in snap[3])


class ObsNormalizer(nn.Module):
    """Normalises ``proprioceptive`` (B, S, F) per (slot, feature) over real limbs only.

    ``padded_tokens=True`` (``ppo.norm_padded_tokens``) brings back the reference's statistics:
    every slot of every observation is counted, so padded tokens' zeros enter the mean and
    variance of the slots they pad. Only the statistics change; padded tokens still normalise
    to exactly zero, which the policies ignore either way (they mask padded tokens).
    """

    def __init__(
        self,
        num_tokens: int,
        num_features: int,
        clip: float = 10.0,
        eps: float = 1e-8,
        padded_tokens: bool = False,
        lookback: int = 0,
    ):
        """``lookback``: how many recent updates :meth:`forget` can take rows back from
        (0: none, as for a frozen evaluation normaliser)."""
        super().__init__()
        self.rms = RunningMeanStd((num_tokens, num_features), count_shape=(num_tokens,))
        self.clip = clip
        self.eps = eps
        self.padded_tokens = padded_tokens
        self.frozen = False
        # (statistics before the update, its rows, its mask, rows taken back) per update.
        self._recent: deque = deque(maxlen=lookback) if lookback > 0 else deque(maxlen=0)
        self._replaying = False
        shape = (num_tokens, num_features)
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.full((num_tokens,), 1e-4, dtype=torch.float64))

    def update(self, proprio: np.ndarray, limb_mask: np.ndarray) -> None:
        if self.frozen:
            return
        if self._recent.maxlen and not self._replaying:
            excluded = np.zeros(len(proprio), dtype=bool)
            self._recent.append(
                (self.rms.snapshot(), np.array(proprio), np.array(limb_mask), excluded)
            )
        x = proprio.reshape(-1, *self.rms.mean.shape).astype(np.float64)
        m = limb_mask.reshape(-1, self.rms.mean.shape[0]).astype(np.float64)
        if self.padded_tokens:
            m = np.ones_like(m)
        count = m.sum(axis=0)  # (S,)
        safe = np.maximum(count, 1.0)[:, None]
        mean = (x * m[..., None]).sum(axis=0) / safe
        var = (((x - mean) ** 2) * m[..., None]).sum(axis=0) / safe
        self.rms.update_moments(mean, var, count)

    def forget(self, steps_back: np.ndarray) -> int:
        """Take rows back out of the statistics: row ``i`` of each of the last
        ``steps_back[i]`` updates (0: keep the row), as far back as ``lookback`` reaches.
        The statistics become exactly those of the remembered updates without these rows.
        Returns how many row observations were taken back."""
        steps_back = np.asarray(steps_back, dtype=np.int64)
        depth = min(int(steps_back.max(initial=0)), len(self._recent))
        if depth <= 0 or self.frozen:
            return 0
        replay = [self._recent.pop() for _ in range(depth)][::-1]  # oldest first
        self.rms.restore(replay[0][0])
        taken = 0
        self._replaying = True
        try:
            for age, (_, proprio, mask, excluded) in zip(range(depth, 0, -1), replay, strict=True):
                drop = (steps_back >= age) & ~excluded
                taken += int(drop.sum())
                excluded |= drop
                self._recent.append((self.rms.snapshot(), proprio, mask, excluded))
                keep = ~excluded
                if keep.any():
                    self.update(proprio[keep], mask[keep])
        finally:
            self._replaying = False
        return taken

    def commit(self) -> None:
        """Forget the remembered updates (their rows stay in the statistics): at the end of
        an iteration, before the statistics are merged across ranks or checkpointed."""
        self._recent.clear()

    def normalize(self, proprio: np.ndarray, limb_mask: np.ndarray) -> np.ndarray:
        """Normalised float32 copy; padded tokens stay exactly zero."""
        out = (proprio - self.rms.mean) / np.sqrt(self.rms.var + self.eps)
        out = np.clip(out, -self.clip, self.clip).astype(np.float32)
        out *= limb_mask[..., None].astype(np.float32)
        return out

    def statistics(self) -> dict[str, np.ndarray]:
        """Copies of the current statistics (``mean``, ``var``, ``count``), as numpy."""
        return self.rms.state_dict()

    def _publish(self) -> None:
        """Copy the working statistics into the buffers (on whatever device they are)."""
        with torch.no_grad():
            for name in ("mean", "var", "count"):
                buf = getattr(self, name)
                buf.copy_(torch.from_numpy(getattr(self.rms, name)).to(buf.device))

    def _save_to_state_dict(self, destination, prefix, keep_vars):
        self._publish()
        super()._save_to_state_dict(destination, prefix, keep_vars)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.rms.load_state_dict(
            {name: getattr(self, name).detach().cpu().numpy() for name in ("mean", "var", "count")}
        )


NORMALIZER_KEYS = ("mean", "var", "count")


def with_normalizer(model: dict, entry: object, where: str) -> dict:
    """A model state dict of a checkpoint written before the normaliser became part of the
    policy (its statistics in a separate ``obs_norm`` entry, ``entry``), in today's layout;
    today's state dicts are returned as they are. ``where`` names the file in errors."""
    if "obs_norm.mean" in model or entry is None:
        return model
    if not isinstance(entry, dict) or any(k not in entry for k in NORMALIZER_KEYS):
        from modumorph.errors import ModumorphError

        raise ModumorphError(
            f"{where}: the 'obs_norm' entry is not observation statistics (mean, var, count)"
        )
    out = dict(model)
    for k in NORMALIZER_KEYS:
        out[f"obs_norm.{k}"] = torch.as_tensor(np.asarray(entry[k], dtype=np.float64))
    return out
