"""Splitting the training robots over ranks, and a robot sampler that sees every rank.

Sharding: every rank steps the same number of env steps per iteration, so a rank's
iteration time is set by the *mean* per-step cost of its robots, and each robot's share of
the global data by how many robots share its rank. :func:`shard_robots` therefore gives
every rank the same number of robots (within one) and nearly the same total cost, by
dealing the robots out in cost order in a serpentine (0, 1, .., K-1, K-1, .., 0, 0, 1, ..).
The cost of a robot is :func:`robot_cost`, fitted on Unimal-100 (ft, one core): an env step
takes about 78 µs + 3.9 µs per actuated joint, so ``cost = 20 + dof``.

Sampling: :class:`ShardSampler` keeps the suite-wide sampler (say, balanced by episode
length) and draws this rank's robots from its probabilities restricted to the shard. The
episodes a rank finishes are buffered and, at the end of every iteration, gathered from all
ranks and fed to every rank's suite-wide sampler in rank order, so the statistics, and hence
the probabilities, are identical everywhere. This changes nothing for a single rank: the
samplers refresh their probabilities only at iteration ends anyway.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from modumorph.envs.sampling import make_sampler
from modumorph.errors import ConfigError
from modumorph.robots.morphology import load_morphology
from modumorph.robots.suites import Suite
from modumorph.training.distributed import DistContext

__all__ = ["ShardSampler", "local_shard", "robot_cost", "shard_robots"]


def robot_cost(dof: int) -> float:
    """Expected relative cost of one env step of a robot with ``dof`` actuated joints."""
    return 20.0 + float(dof)


def shard_robots(costs: Sequence[float], world_size: int) -> list[list[int]]:
    """Disjoint, sorted robot-id lists, one per rank, balanced in count and in cost."""
    n = len(costs)
    if world_size < 1:
        raise ConfigError(f"world size: expected at least 1, got {world_size}")
    if n < world_size:
        raise ConfigError(
            f"distributed: {n} training robots cannot be split over {world_size} ranks "
            "(every rank needs at least one robot)"
        )
    order = sorted(range(n), key=lambda i: (-float(costs[i]), i))
    shards: list[list[int]] = [[] for _ in range(world_size)]
    for pos, robot in enumerate(order):
        lap, k = divmod(pos, world_size)
        shards[k if lap % 2 == 0 else world_size - 1 - k].append(robot)
    return [sorted(s) for s in shards]


class ShardSampler:
    """The vector env's sampler on rank ``dist.rank``: local ids ``0..n-1`` of its shard.

    ``base`` is the suite-wide sampler (global robot ids); its own generator is not used,
    draws come from this rank's ``rng``. ``shards`` are every rank's shards.
    """

    def __init__(self, base, shards: Sequence[Sequence[int]], dist: DistContext, rng=None):
        self.base = base
        self.shards = [np.asarray(s, dtype=np.int64) for s in shards]
        self.shard = self.shards[dist.rank]
        if self.shard.size == 0:
            raise ConfigError("shard sampler: the shard is empty")
        self.num_robots = int(self.shard.size)
        self.dist = dist
        self.rng = np.random.default_rng(rng)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._refresh()

    def _refresh(self) -> None:
        p = self.base.probabilities()[self.shard]
        self._p = p / p.sum()

    def sample(self, n: int) -> np.ndarray:
        return self.rng.choice(self.num_robots, size=int(n), p=self._p).astype(np.int64)

    def update(self, robot_ids: np.ndarray, lengths: np.ndarray) -> None:
        ids = np.asarray(robot_ids, dtype=np.int64).reshape(-1)
        self._pending.append((self.shard[ids], np.asarray(lengths, np.float64).reshape(-1)))

    def end_iteration(self) -> None:
        """Collective: every rank's episodes of this iteration reach every rank's sampler."""
        mine = (
            (
                np.concatenate([i for i, _ in self._pending]),
                np.concatenate([x for _, x in self._pending]),
            )
            if self._pending
            else (np.zeros(0, np.int64), np.zeros(0))
        )
        self._pending = []
        for ids, lengths in self.dist.gather(mine, "the sampler statistics merge"):
            self.base.update(ids, lengths)
        self.base.end_iteration()
        self._refresh()

    def probabilities(self) -> np.ndarray:
        """The suite-wide distribution that all ranks' draws follow together: every rank
        steps as many envs, so robot i of shard r is drawn with ``p_i / P(r) / K``. It equals
        the base sampler's ``p`` when the shards carry equal probability mass."""
        p = self.base.probabilities()
        out = np.zeros_like(p)
        for shard in self.shards:
            out[shard] += p[shard] / p[shard].sum() / len(self.shards)
        return out

    def reseed(self, seed) -> None:
        self.rng = np.random.default_rng(seed)

    def state_dict(self) -> dict[str, Any]:
        """The suite-wide sampler's state: the same on every rank, valid for any rank count."""
        return self.base.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.base.load_state_dict(state)
        self._refresh()


def local_shard(suite: Suite, sampler: str, dist: DistContext, seed: int):
    """This rank's robots (suite-wide ids), their suite, and the sampler over them (the
    sampler's name alone on a single process)."""
    if not dist.enabled:
        return np.arange(len(suite)), suite, sampler
    costs = [robot_cost(load_morphology(p, require_metadata=False).dof) for p in suite.paths]
    shards = shard_robots(costs, dist.world_size)
    shard = shards[dist.rank]
    local = Suite(root=suite.root, names=tuple(suite.names[i] for i in shard))
    base = make_sampler(sampler, len(suite))
    rng = np.random.SeedSequence(seed, spawn_key=(1,))
    return np.asarray(shard), local, ShardSampler(base, shards, dist, rng)
