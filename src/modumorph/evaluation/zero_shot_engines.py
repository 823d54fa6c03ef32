"""The two engines of a zero-shot evaluation: robot by robot, or many robots at once.

Both are observers of the one episode loop (:class:`~.episode_loop.EpisodeLoop`): they
decide which episode runs in which env slot, with which reset seed and which action noise,
and what each episode returned; the loop steps the envs and acts.

Both run the same episodes (:mod:`.zero_shot` says which): env ``k`` of block ``j`` of a
robot starts from the seed that env ``k`` of a ``protocol.block``-env vector env gets at
``reset(seed=block_seeds(...)[0])``, and at its ``t``-th step acts with row ``k`` of the
``t``-th noise draw of the block's generator (one ``(block, S, 2)`` draw per step, the shape
the robot-by-robot engine's batch has).

* :func:`run_per_robot`: a vector env of ``protocol.block`` envs, one block after the other.
  With 1 or 2 episodes per robot only 1 or 2 envs step at a time, each step paying a whole
  policy call.
* :func:`run_batched`: the envs of several robots' blocks side by side in one vector env of
  any size, one policy call for all of them per step, each finished slot refilled at once
  with the next episode to run (:meth:`MultiRobotVectorEnv.reset_envs` with that episode's
  own seed). Why the returns stay the same bit for bit: a row's action mean does not depend
  on the other rows of the batch (the policy computes each sample's tokens on their own;
  the tests check it against :func:`run_per_robot`), each env's trajectory depends only on
  its reset seed and its actions, and each episode keeps its own noise rows.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from modumorph.envs.vector import first_episode_seed
from modumorph.errors import ModumorphError

from .episode_loop import EpisodeLoop


@dataclass
class RobotResult:
    """Every episode of one robot, in slot order."""

    name: str
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    unstable: int = 0  # episodes that ended because the physics blew up

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))


def block_seeds(seed: int, robot: str, block: int) -> tuple[int, int]:
    """(vector-env reset seed, action-noise seed) of one block of one robot."""
    digest = int.from_bytes(hashlib.sha256(robot.encode("utf-8")).digest()[:8], "little")
    env_seed, noise_seed = np.random.SeedSequence([seed, digest, block]).generate_state(
        2, dtype=np.uint64
    )
    return int(env_seed) & (2**63 - 1), int(noise_seed) & (2**63 - 1)


def block_counts(protocol) -> list[int]:
    """Recorded envs of each block of a robot: full blocks, then the rest."""
    block, episodes = protocol.block, protocol.episodes
    return [min(block, episodes - j * block) for j in range(-(-episodes // block))]


def _not_ended(name: str, protocol) -> ModumorphError:
    return ModumorphError(
        f"robot {name}: an episode did not end within {protocol.episode_steps} "
        "steps (the env ignores its time limit)"
    )


def _unstable(info: dict, i: int) -> bool:
    return "_unstable" in info and bool(info["_unstable"][i] and info["unstable"][i])


# -- robot by robot -----------------------------------------------------------------------------


def run_per_robot(loop: EpisodeLoop, envs, names, protocol, todo, on_result) -> list:
    """Each robot's blocks in turn in ``envs`` (``protocol.block`` envs; its sampler
    ``.robot`` is set to the robot evaluated, so that autoresets stay on it)."""
    out = []
    for robot in todo:
        envs.sampler.robot = robot
        result = RobotResult(names[robot])
        for j, count in enumerate(block_counts(protocol)):
            loop.run(envs, _OneBlock(robot, j, count, protocol, result))
        out.append(result)
        if on_result is not None:
            on_result(result)
    return out


class _OneBlock:
    """The loop's observer for block ``j`` of a robot: the first episode of ``count`` of the
    envs, added to ``result`` (the rest run but are not recorded)."""

    def __init__(self, robot: int, j: int, count: int, protocol, result: RobotResult):
        self.robot, self.count, self.protocol, self.result = robot, count, protocol, result
        self.env_seed, noise_seed = block_seeds(protocol.seed, result.name, j)
        self.gen = torch.Generator().manual_seed(noise_seed)

    def start(self, envs):
        n = envs.num_envs
        obs, info = envs.reset(seed=self.env_seed, options={"robot_ids": [self.robot] * n})
        self.returns = np.zeros(n)
        self.lengths = np.zeros(n, np.int64)
        self.unstable = np.zeros(n, bool)
        self.done = np.zeros(n, bool)
        self.done[self.count :] = True
        self.steps = 0
        return obs, info["robot_id"]

    def noise(self, shape):
        """One ``(block, S, 2)`` draw of the block's generator per step."""
        return None if self.protocol.deterministic else torch.randn(shape, generator=self.gen)

    def record(self):
        return None

    def stepped(self, envs, action, obs, reward, terminated, truncated, info):
        self.steps += 1
        if "_episode" in info:
            for i in np.flatnonzero(info["_episode"] & ~self.done):
                self.returns[i] = info["episode"]["r"][i]
                self.lengths[i] = info["episode"]["l"][i]
                self.unstable[i] = _unstable(info, i)
                self.done[i] = True
        if self.done.all():
            count, result = self.count, self.result
            result.returns.extend(float(r) for r in self.returns[:count])
            result.lengths.extend(int(x) for x in self.lengths[:count])
            result.unstable += int(self.unstable[:count].sum())
            return None
        if self.steps > self.protocol.episode_steps:
            raise _not_ended(self.result.name, self.protocol)
        return obs, info["robot_id"]


# -- many robots at once ------------------------------------------------------------------------


class _Block:
    """One block of one robot in a batched rollout: its seeds, noise draws and episodes."""

    def __init__(self, robot: int, name: str, index: int, count: int, protocol):
        self.robot, self.count = robot, count
        env_seed, noise_seed = block_seeds(protocol.seed, name, index)
        self.seeds = [first_episode_seed(env_seed, k) for k in range(count)]
        self.gen = torch.Generator().manual_seed(noise_seed)
        self.draws: list[torch.Tensor] = []
        self.returns = np.zeros(count)
        self.lengths = np.zeros(count, np.int64)
        self.unstable = np.zeros(count, bool)
        self.left = count  # episodes not ended yet

    def noise(self, t: int, shape: tuple[int, ...]) -> torch.Tensor:
        """The block's ``t``-th draw, ``(block, S, 2)``: drawn in order and kept while the
        block runs (its envs may start at different steps)."""
        while len(self.draws) <= t:
            self.draws.append(torch.randn(shape, generator=self.gen))
        return self.draws[t]


class EpisodeQueue:
    """The episodes of robots ``todo`` still to start, in order (robot, block, env), and
    each robot's blocks as they run."""

    def __init__(self, names: Sequence[str], protocol, todo: Sequence[int]):
        self.names, self.protocol, self.todo = names, protocol, list(todo)
        self.counts = block_counts(protocol)
        self.items = [
            (pos, j, k)
            for pos in range(len(self.todo))
            for j, count in enumerate(self.counts)
            for k in range(count)
        ]
        self.next = 0  # the first item not started
        self.blocks: dict[int, list[_Block]] = {}  # position in todo -> blocks started
        self.emitted = 0  # robots handed on so far

    def __len__(self) -> int:
        return len(self.items)

    def upcoming(self, n: int) -> list[int]:
        """Robots of the next ``n`` episodes to start (fewer at the end)."""
        return [self.todo[pos] for pos, _, _ in self.items[self.next : self.next + n]]

    def pop(self, n: int) -> list[tuple[_Block, int]]:
        """The next ``n`` episodes (fewer at the end) as (block, env index in the block)."""
        out = []
        for pos, j, k in self.items[self.next : self.next + n]:
            started = self.blocks.setdefault(pos, [])
            if j == len(started):
                robot = self.todo[pos]
                started.append(_Block(robot, self.names[robot], j, self.counts[j], self.protocol))
            out.append((started[j], k))
        self.next += len(out)
        return out

    def ended(self) -> list[RobotResult]:
        """The robots whose episodes all ended, and every robot's before them, in order
        (each handed on once)."""
        out = []
        while self.emitted < len(self.todo):
            started = self.blocks.get(self.emitted, [])
            if len(started) < len(self.counts) or any(b.left for b in started):
                break
            result = RobotResult(self.names[self.todo[self.emitted]])
            for b in started:
                result.returns.extend(float(r) for r in b.returns)
                result.lengths.extend(int(x) for x in b.lengths)
                result.unstable += int(b.unstable.sum())
            del self.blocks[self.emitted]
            out.append(result)
            self.emitted += 1
        return out


def run_batched(loop: EpisodeLoop, envs, queue: EpisodeQueue, on_result) -> list:
    """The episodes of ``queue`` in the slots of ``envs`` (whose sampler autoresets onto
    ``queue.upcoming``, see :class:`EvalSampler`), each finished slot refilled at once;
    results and ``on_result`` in ``todo`` order, each robot once it and every robot
    before it have ended."""
    slots = _Slots(queue, on_result)
    loop.run(envs, slots)
    return slots.out


class _Slots:
    """The loop's observer for the batched engine: which episode runs in each env slot."""

    def __init__(self, queue: EpisodeQueue, on_result):
        self.queue, self.protocol, self.on_result = queue, queue.protocol, on_result
        self.out: list[RobotResult] = []

    def start(self, envs):
        n = envs.num_envs
        self.slot: list[tuple[_Block, int] | None] = [None] * n  # (block, env k) of each slot
        self.steps = np.zeros(n, np.int64)  # steps of each slot's episode so far
        obs, _ = envs.reset(options={"robot_ids": self.queue.upcoming(n)})
        return self._fill(envs, list(range(n)), obs), envs.robot_ids

    def _fill(self, envs, free: list[int], obs):
        """The next episodes of the queue in the slots ``free`` (each from its own seed)."""
        items = self.queue.pop(len(free))
        if not items:
            return obs
        for i, item in zip(free, items, strict=False):
            self.slot[i], self.steps[i] = item, 0
        robots, seeds = [b.robot for b, _ in items], [b.seeds[k] for b, k in items]
        return envs.reset_envs(free[: len(items)], robots, seeds)

    def noise(self, shape):
        """Each running episode's row of its block's draw for its step; idle slots (their
        episodes are not recorded) act with the mean."""
        if self.protocol.deterministic:
            return None
        draw, idle = (self.protocol.block, *shape[1:]), torch.zeros(shape[1:])
        rows = [
            idle if item is None else item[0].noise(int(t), draw)[item[1]]
            for item, t in zip(self.slot, self.steps, strict=True)
        ]
        return torch.stack(rows)

    def record(self):
        return None

    def stepped(self, envs, action, obs, reward, terminated, truncated, info):
        self.steps += 1
        ended = info["_episode"]
        for i, item in enumerate(self.slot):
            if item is None:
                continue
            block, k = item
            if ended[i]:
                block.returns[k] = info["episode"]["r"][i]
                block.lengths[k] = info["episode"]["l"][i]
                block.unstable[k] = _unstable(info, i)
                block.left -= 1
                if not block.left:
                    block.draws = []  # every episode of the block has ended
                self.slot[i] = None
            elif self.steps[i] > self.protocol.episode_steps:
                raise _not_ended(self.queue.names[block.robot], self.protocol)
        for result in self.queue.ended():
            self.out.append(result)
            if self.on_result is not None:
                self.on_result(result)
        obs = self._fill(envs, [int(i) for i in np.flatnonzero(ended)], obs)
        if all(item is None for item in self.slot):
            return None
        return obs, envs.robot_ids


# -- the sampler of both ------------------------------------------------------------------------


class EvalSampler:
    """Autoresets of an evaluation's vector env: onto the robot evaluated (robot by robot),
    or (batched, ``upcoming`` given) onto the robots of the next episodes to start, and an
    env left without one onto the robot it ran. The vector env draws for its finished envs
    in ascending order right after passing their robots to :meth:`update` (with
    ``auto_update_sampler``), and the rollout refills them in that order, so the reset with
    each episode's own seed that follows reuses the env object the autoreset took."""

    def __init__(self, num_robots: int, upcoming: Callable[[int], list[int]] | None = None):
        self.num_robots = num_robots
        self.robot = 0
        self.upcoming = upcoming
        self.ended: list[int] = []  # robots of the envs that just finished, in env order

    def sample(self, n: int) -> np.ndarray:
        if self.upcoming is None:
            return np.full(int(n), self.robot, dtype=np.int64)
        robots = self.upcoming(int(n))
        robots += self.ended[len(robots) : n] or [self.robot] * (n - len(robots))
        return np.asarray(robots, dtype=np.int64)

    def update(self, robot_ids, lengths) -> None:
        self.ended = [int(r) for r in robot_ids]

    def end_iteration(self) -> None:
        pass

    def probabilities(self) -> np.ndarray:
        p = np.zeros(self.num_robots)
        p[self.robot] = 1.0
        return p

    def reseed(self, seed) -> None:
        pass

    def state_dict(self) -> dict:
        return {"robot": self.robot}

    def load_state_dict(self, state: dict) -> None:
        self.robot = int(state["robot"])
