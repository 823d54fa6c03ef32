"""What a training iteration logs: its finished episodes, per robot, and the update's sums.

Why its own module: the runner's loop then reads as collect, returns, update, log, and the
statistics that must be merged over the ranks before they are logged are written down once
(:class:`EpisodeLog` gathers the episodes of every rank, :class:`UpdateSums` sums the update's
statistics in one all-reduce).
"""

from __future__ import annotations

from collections import deque
from dataclasses import astuple, dataclass
from typing import NamedTuple

import numpy as np

from modumorph.training.distributed import DistContext
from modumorph.training.storage import Batch
from modumorph.training.update import UpdateStats

# Episodes per robot behind the per-robot training curve (as the paper's training curves:
# each robot's mean over its last 10 episodes, then the mean over robots).
ROBOT_WINDOW = 10
# Finished episode returns kept (and checkpointed) for the run's history.
RETURN_HISTORY = 1000


class Episode(NamedTuple):
    """One finished training episode, as logged."""

    ret: float
    length: int
    unstable: bool  # ended by a physics blow-up (kept out of the normaliser)
    fell: bool  # ended by the task's fall rule (not the time limit)


def robot_curve(windows) -> dict[str, float]:
    """The per-robot training statistics: each robot's mean return, episode length and fall
    share over its last ``ROBOT_WINDOW`` episodes, averaged over the robots met so far.

    The per-episode means (``mean_return``) weight a robot by how many episodes it finished
    in the iteration: robots that fall early finish many short ones (and the balanced
    sampler draws them more often), while a robot that walks finishes one per 1000 steps.
    So the per-episode mean follows the fallers; this one gives every robot the same weight,
    like the zero-shot score and the paper's training curves."""
    windows = [w for w in windows if len(w)]
    if not windows:
        nan = float("nan")
        return {"robot_return": nan, "robot_length": nan, "robot_fall_fraction": nan,
                "robots_seen": 0}  # fmt: skip
    per = np.array([[np.mean([e.ret for e in w]), np.mean([e.length for e in w]),
                     np.mean([e.fell for e in w])] for w in windows])  # fmt: skip
    ret, length, fell = per.mean(axis=0)
    return {"robot_return": float(ret), "robot_length": float(length),
            "robot_fall_fraction": float(fell), "robots_seen": len(windows)}  # fmt: skip


class EpisodeLog:
    """The finished episodes of a run: this iteration's (per robot, suite-wide ids), each
    robot's last ``ROBOT_WINDOW`` and the robots that went unstable."""

    def __init__(self, shard: np.ndarray, names: tuple[str, ...]):
        self.shard, self.names = shard, names  # shard: local robot id -> suite-wide id
        self.returns: list[float] = []  # the last RETURN_HISTORY returns
        self.iteration: dict[int, list[Episode]] = {}
        self.windows: dict[int, deque[Episode]] = {}
        self.unstable: dict[str, list[int]] = {}  # robot -> [unstable episodes, episodes]

    def record(self, infos: dict, terminated: np.ndarray) -> np.ndarray | None:
        """Note the finished episodes; returns which envs' episodes ended with unstable
        physics (None if none did)."""
        if "_episode" not in infos:
            return None
        ep = infos["episode"]
        unstable = None
        if "_unstable" in infos:  # an info entry of the finished steps that had it
            unstable = infos["_unstable"] & infos["unstable"].astype(bool)
        for i in np.flatnonzero(infos["_episode"]):
            r, length = float(ep["r"][i]), int(ep["l"][i])
            rid = int(self.shard[int(ep["robot_id"][i])])  # suite-wide id
            bad = bool(unstable is not None and unstable[i])
            fell = bool(terminated[i]) and not bad  # the task's termination: a fall
            self.iteration.setdefault(rid, []).append(Episode(r, length, bad, fell))
        return unstable if unstable is not None and unstable.any() else None

    def gather(self, dist: DistContext) -> tuple[list[Episode], dict, dict]:
        """This iteration's finished episodes of every rank (in robot order), the mean
        return and length per robot, and how many episodes of each robot that went unstable
        ended so."""
        mine = self.iteration
        self.iteration = {}
        merged: dict[int, list[Episode]] = {}
        for part in dist.gather(mine, "the episode statistics gather"):
            for rid, eps in part.items():
                merged.setdefault(rid, []).extend(Episode(*e) for e in eps)
        episodes = [e for rid in sorted(merged) for e in merged[rid]]
        for rid, eps in merged.items():
            self.windows.setdefault(rid, deque(maxlen=ROBOT_WINDOW)).extend(eps)
        names = self.names
        robots = {
            names[rid]: [
                float(np.mean([e.ret for e in eps])),
                float(np.mean([e.length for e in eps])),
            ]
            for rid, eps in sorted(merged.items())
        }
        unstable = {}
        for rid, eps in sorted(merged.items()):
            bad = sum(e.unstable for e in eps)
            total = self.unstable.setdefault(names[rid], [0, 0])
            total[0] += bad
            total[1] += len(eps)
            if bad:
                unstable[names[rid]] = bad
        self.returns.extend(e.ret for e in episodes)
        del self.returns[: max(0, len(self.returns) - RETURN_HISTORY)]
        return episodes, robots, unstable

    def state_dict(self) -> dict:
        return {
            "episode_returns": list(self.returns[-RETURN_HISTORY:]),
            "robot_window": {rid: [tuple(e) for e in w] for rid, w in self.windows.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.returns = list(state.get("episode_returns", []))
        self.windows = {  # a checkpoint without 'robot_window' starts the windows afresh
            int(rid): deque((Episode(*e) for e in eps), maxlen=ROBOT_WINDOW)
            for rid, eps in state.get("robot_window", {}).items()
        }


def episode_row(episodes: list[Episode]) -> dict:
    """The per-episode means of this iteration's finished episodes."""
    nan = float("nan")
    return {
        "mean_return": float(np.mean([e.ret for e in episodes])) if episodes else nan,
        "mean_length": float(np.mean([e.length for e in episodes])) if episodes else nan,
        # of the episodes that ended this iteration, those that the task ended (a fall)
        "fall_fraction": float(np.mean([e.fell for e in episodes])) if episodes else nan,
        "episodes": len(episodes),
    }


@dataclass
class UpdateSums:
    """One rank's sums for the logged statistics, summed over the ranks by name (each field
    is one element of a single all-reduce, in field order)."""

    samples: float
    return_sum: float
    return_sq: float
    error_sum: float  # of returns - values
    error_sq: float
    policy_loss: float
    value_loss: float
    entropy: float
    clip_fraction: float
    grad_norm: float
    stop: float  # 1 where a stop signal has arrived

    @staticmethod
    def of(batch: Batch, stats: UpdateStats, stop: bool) -> UpdateSums:
        values, returns = batch["values"].double(), batch["returns"].double()
        err = returns - values
        return UpdateSums(
            returns.numel(), float(returns.sum()), float((returns**2).sum()),
            float(err.sum()), float((err**2).sum()), stats.policy_loss, stats.value_loss,
            stats.entropy, stats.clip_fraction, stats.grad_norm, float(stop),
        )  # fmt: skip

    def merged(self, dist: DistContext, what: str) -> UpdateSums:
        """The sums over every rank (the same object on a single process)."""
        total = dist.sum_array(np.array(astuple(self), dtype=np.float64), what)
        return UpdateSums(*(float(x) for x in total))

    def mean_into(self, stats: UpdateStats, ranks: int) -> None:
        """Set ``stats``' losses and norms to their means over the ranks (of merged sums)."""
        stats.policy_loss, stats.value_loss = self.policy_loss / ranks, self.value_loss / ranks
        stats.entropy, stats.clip_fraction = self.entropy / ranks, self.clip_fraction / ranks
        stats.grad_norm = self.grad_norm / ranks

    def explained_variance(self) -> float:
        """1 - Var(returns - values) / Var(returns) over the merged samples (0 if constant)."""
        n = self.samples
        var = self.return_sq / n - (self.return_sum / n) ** 2
        var_err = self.error_sq / n - (self.error_sum / n) ** 2
        return float(1 - var_err / var) if var > 0 else 0.0
