"""The env-stepping side of the vector env: a worker process's body and its env objects.

Why a module of its own: this is all the code that steps envs, in a worker process
(:func:`_worker_main`, the ``Process`` target, imported by module path under the
forkserver / spawn start methods) or in the calling process with ``in_process=True`` (the
parent then holds one :class:`_EnvSlots` itself). It knows nothing of samplers, seeds or the
parent's bookkeeping: it resets the ``(env, robot, seed)`` items it is sent, steps on the
raw step byte, and writes observations, rewards and flags into the shared buffers.

* :class:`_EnvPool`: free env objects per robot (each compiled once per worker), with
  optional LRU eviction.
* :class:`_EnvSlots`: one worker's consecutive env slots and their two step paths: the
  batched one (:meth:`_EnvSlots._step_batched`, every env :func:`_batchable`), and each env
  writing its own rows (:meth:`_EnvSlots._step_each`, with :func:`_stepper`: the fast-step
  contract of :mod:`modumorph.envs.contract` where the env offers it, else ``step`` copied in).
* :class:`_EnvFailure`: an env's exception as the one-line message the parent raises.
"""

from __future__ import annotations

import math
import pickle
import signal
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import gymnasium as gym
import numpy as np

from modumorph.allocator import HeapTrimmer
from modumorph.envs.contract import fast_steps
from modumorph.envs.observations import ProprioBatch
from modumorph.envs.vector_shared import (
    _STEP,
    _STEPPED,
    EnvFactory,
    _info_scalars,
    _Layout,
    _obs_spec,
    _one_line,
)

# -- the envs of one worker -------------------------------------------------------------------


class _EnvFailure(Exception):
    """An env (or its factory) raised; carries which env/robot and the one-line cause."""

    def __init__(self, env_index: int, robot_id: int, phase: str, cause: str):
        self.message = f"env {env_index} (robot {robot_id}) failed in {phase}: {cause}"
        super().__init__(self.message)


class _EnvPool:
    """Env objects not in use, per robot, so that a robot's model is compiled once per worker.

    A robot keeps ``keep`` free envs (1, or the ``copies`` of :meth:`_EnvSlots.preload`): an
    env released while its robot already has that many free is closed. Why: a robot run in
    several slots at once would otherwise keep every copy ever made, and over a long run the
    pool would grow towards slots x robots envs; bounded, a worker holds at most its slots'
    envs plus ``keep`` per robot (what :mod:`modumorph.runs.memory` counts), and a robot
    switch still costs no compile. A reset env does not depend on what it ran before, so
    closing one changes no result. With ``max_envs`` set, the free env released longest ago
    is also closed whenever more than ``max_envs`` env objects exist (in use plus free); envs
    in use are never evicted.

    After a close the pool's :class:`~modumorph.allocator.HeapTrimmer` hands freed pages
    back to the system once they add up: a closed env's compiled blocks leave holes in the C
    heap, and without it a worker's memory creeps up over a long run. In a worker process
    (``trim_when_idle``) the trim waits until the worker is idle (:func:`_worker_main`).
    """

    def __init__(self, make_env: EnvFactory, obs_spec: dict[str, Any], max_envs: int | None,
                 trim_when_idle: bool = False):  # fmt: skip
        self.make_env = make_env
        self.obs_spec = obs_spec
        self.max_envs = max_envs
        self.free: OrderedDict[int, list[gym.Env]] = OrderedDict()  # oldest release first
        self.total = 0  # env objects alive, in use or free
        self.built = 0  # make_env calls so far
        self.keep = 1  # free envs kept per robot
        self.trimmer = HeapTrimmer()
        self.trim_when_idle = trim_when_idle

    def count(self, robot: int) -> int:
        return len(self.free.get(robot, ()))

    def take(self, robot: int, slot: int) -> gym.Env:
        """A free env of ``robot``, or a newly built one (``slot`` is for error messages)."""
        free = self.free.get(robot)
        if free:
            env = free.pop()
            if not free:
                del self.free[robot]
            return env
        return self.build(robot, slot)

    def build(self, robot: int, slot: int) -> gym.Env:
        try:
            env = self.make_env(robot)
        except Exception as exc:
            raise _EnvFailure(slot, robot, "make_env", _one_line(exc)) from exc
        self.built += 1
        self.total += 1
        spec = _obs_spec(env.observation_space)
        if spec != self.obs_spec:
            raise _EnvFailure(
                slot,
                robot,
                "make_env",
                f"observation space {spec} differs from robot 0's {self.obs_spec}",
            )
        self._evict()
        return env

    def give(self, robot: int, env: gym.Env) -> None:
        free = self.free.setdefault(robot, [])
        if len(free) >= self.keep:
            self._close(env)
            return
        free.append(env)
        self.free.move_to_end(robot)
        self._evict()

    def _evict(self) -> None:
        while self.max_envs is not None and self.total > self.max_envs and self.free:
            robot, envs = next(iter(self.free.items()))
            env = envs.pop(0)
            if not envs:
                del self.free[robot]
            self._close(env)

    def _close(self, env: gym.Env) -> None:
        self.total -= 1
        _close_quietly(env)
        if self.trimmer.after_free() and not self.trim_when_idle:
            self.trimmer.trim()

    def close(self) -> None:
        for envs in self.free.values():
            for env in envs:
                _close_quietly(env)
        self.free.clear()
        self.total = 0


# A worker idle this long is waiting for the learner's update (a rollout's next step comes
# within milliseconds), so a due heap trim runs then.
IDLE_TRIM_S = 0.05


def _close_quietly(env: gym.Env) -> None:
    try:
        env.close()
    except Exception:  # noqa: S110 - closing is best effort
        pass


class _EnvSlots:
    """Steps a set of env slots in series; the same code runs in a worker or in-process.

    Each step writes every env's observation into its row of the shared ``obs/*`` buffers,
    the last observation of a finished episode included: the parent copies those rows into
    ``final_obs`` before the reset that overwrites them. Envs that offer the fast-step
    contract (the UNIMAL env) write their rows directly; any other env's ``step`` result is
    copied in.
    """

    def __init__(
        self,
        slots: Sequence[int],
        buffers: dict[str, np.ndarray],
        pool: _EnvPool,
    ):
        self.slots = list(slots)
        self.obs = {k: buffers[f"obs/{k}"] for k in pool.obs_spec}
        self.rows = {slot: {k: buf[slot] for k, buf in self.obs.items()} for slot in self.slots}
        self.action = buffers["action"]
        self.reward = buffers["reward"]
        self.terminated = buffers["terminated"]
        self.truncated = buffers["truncated"]
        # The slots are consecutive env indices: one slice covers them in the (N,) buffers.
        self.span = slice(self.slots[0], self.slots[-1] + 1)
        self.action_rows = self.action[self.span]
        self.pool = pool
        self.active: dict[int, tuple[int, gym.Env]] = {}  # slot -> (robot, env)
        self.steppers: dict[int, Callable[[np.ndarray, dict], tuple]] = {}
        # Envs whose proprioceptive observations are written together (see _batchable).
        self.batched: dict[int, gym.Env] = {}
        proprio = self.obs.get("proprioceptive")
        self.batch = None
        if proprio is not None and proprio.dtype == np.float32 and proprio.ndim == 3:
            self.batch = ProprioBatch(len(self.slots), proprio.shape[1])
            self.proprio_rows = proprio[self.span]

    def reset(self, items: Sequence[tuple[int, int, int]]) -> int:
        """Reset ``(slot, robot, seed)`` items; returns the number of envs built so far.

        The items' old envs serve the items of the same robot first, and only the rest go
        back to the pool. Why: the pool keeps ``keep`` free envs per robot, so when several
        slots of one robot end at the same step (a block of an evaluation, envs truncated
        together in training), handing them all back before taking would close all but one
        and compile the others again."""
        released: dict[int, list[gym.Env]] = {}
        for slot, _, _ in items:
            if slot in self.active:
                robot, env = self.active.pop(slot)
                released.setdefault(robot, []).append(env)
        try:
            self._reset_items(items, released)
        finally:
            for robot, envs in released.items():
                for env in envs:
                    self.pool.give(robot, env)
        return self.pool.built

    def _reset_items(
        self, items: Sequence[tuple[int, int, int]], released: dict[int, list[gym.Env]]
    ) -> None:
        for slot, robot, seed in items:
            spare = released.get(robot)
            env = spare.pop(0) if spare else self.pool.take(robot, slot)
            self.active[slot] = (robot, env)
            self.steppers[slot] = _stepper(env)
            self._bind_batch(slot, env)
            try:
                obs, info = env.reset(seed=seed)
                reported = info.get("robot_id", robot)
                if int(reported) != robot:
                    raise ValueError(
                        f"make_env({robot}) built an env reporting robot_id {reported}"
                    )
                for key, buf in self.rows[slot].items():
                    buf[...] = obs[key]
            except Exception as exc:
                raise _EnvFailure(slot, robot, "reset", _one_line(exc)) from exc

    def preload(self, robots: Sequence[int], copies: int = 1) -> int:
        """Build envs until each robot has ``copies`` (in use + free); returns envs built so far."""
        self.pool.keep = max(self.pool.keep, copies)
        in_use: dict[int, int] = {}
        for robot, _ in self.active.values():
            in_use[robot] = in_use.get(robot, 0) + 1
        for robot in robots:
            for _ in range(copies - in_use.get(robot, 0) - self.pool.count(robot)):
                self.pool.give(robot, self.pool.build(robot, self.slots[0]))
        return self.pool.built

    def _bind_batch(self, slot: int, env: gym.Env) -> None:
        if self.batch is None:
            return
        index = slot - self.span.start
        if _batchable(env, self.batch.staging.num_tokens):
            self.batched[slot] = env
            self.batch.bind(index, env.proprio_writer)
        else:
            self.batched.pop(slot, None)
            self.batch.writers[index] = None

    def step(self) -> tuple[list[tuple[int, dict[str, bool | int | float]]], int]:
        """Step every slot with its action row; returns the finished slots' info scalars
        and the number of envs built so far."""
        if len(self.batched) == len(self.slots):
            results = self._step_batched()
        else:
            results = self._step_each()
        finished = []
        rewards, terminations, truncations = [], [], []
        for slot, (reward, terminated, truncated, info) in zip(self.slots, results, strict=True):
            rewards.append(reward)
            terminations.append(terminated)
            truncations.append(truncated)
            if terminated or truncated:
                finished.append((slot, _info_scalars(info)))
        # One conversion per buffer instead of three scalar writes per env.
        self.reward[self.span] = rewards
        self.terminated[self.span] = terminations
        self.truncated[self.span] = truncations
        return finished, self.pool.built

    def _step_each(self) -> list[tuple]:
        """Every env steps and writes its own observation rows."""
        results = []
        action, rows, steppers = self.action, self.rows, self.steppers
        for slot in self.slots:
            try:
                results.append(steppers[slot](action[slot], rows[slot]))
            except Exception as exc:
                raise _EnvFailure(slot, self.active[slot][0], "step", _one_line(exc)) from exc
        return results

    def _step_batched(self) -> list[tuple]:
        """Every env steps its physics, then one :class:`ProprioBatch` write fills all the
        proprioceptive rows, then each env writes the rest of its observation (height map,
        unstable-state clean-up). The rows hold every static entry since the reset."""
        states = []
        action, envs, batch, start = self.action, self.batched, self.batch, self.span.start
        # One finiteness check for all action rows (a finite sum has no NaN or inf); if it
        # fails, each env checks and cleans its own controls.
        finite = math.isfinite(np.add.reduce(self.action_rows, axis=None))
        for slot in self.slots:
            try:
                states.append(envs[slot].step_state(action[slot], finite))
                batch.gather(slot - start)  # while its MjData is in cache
            except Exception as exc:
                raise _EnvFailure(slot, self.active[slot][0], "step", _one_line(exc)) from exc
        batch.finish(self.proprio_rows)
        for slot, state in zip(self.slots, states, strict=True):
            try:
                envs[slot].write_obs(self.rows[slot], safe=state[4], statics=False, proprio=False)
            except Exception as exc:
                raise _EnvFailure(slot, self.active[slot][0], "step", _one_line(exc)) from exc
        return [state[:4] for state in states]

    def close(self) -> None:
        for _, env in self.active.values():
            _close_quietly(env)
        self.active.clear()
        self.steppers.clear()
        self.batched.clear()
        self.pool.close()


def _batchable(env: gym.Env, num_tokens: int) -> bool:
    """Whether ``env`` offers the fast-step contract (:func:`fast_steps`) for this token
    count, so that its proprioceptive rows can be written in one batch."""
    return fast_steps(env) and env.proprio_writer.staging.num_tokens == num_tokens


def _stepper(env: gym.Env) -> Callable[[np.ndarray, dict[str, np.ndarray]], tuple]:
    """``(action_row, obs_rows) -> (reward, terminated, truncated, info)`` for ``env``.

    The fast-step contract (:func:`fast_steps`) when the env offers it: step, then write only
    the entries that change, since the rows hold this env's full observation from its reset.
    Otherwise ``step`` on a copy of the action row (the env may keep it; the buffer changes
    next step), its observation copied into the rows.
    """
    if fast_steps(env):
        step_state, write_obs = env.step_state, env.write_obs

        def step_rows(action: np.ndarray, rows: dict[str, np.ndarray]) -> tuple:
            reward, terminated, truncated, info, unstable = step_state(action)
            write_obs(rows, safe=unstable, statics=False)
            return reward, terminated, truncated, info

        return step_rows

    def step(action: np.ndarray, rows: dict[str, np.ndarray]) -> tuple:
        obs, reward, terminated, truncated, info = env.step(action.copy())
        for key, buf in rows.items():
            buf[...] = obs[key]
        return reward, terminated, truncated, info

    return step


def _worker_main(
    index: int,
    conn: Connection,
    make_env: EnvFactory,
    slots: list[int],
    layout: _Layout,
    shared: Any,
    obs_spec: dict[str, tuple[tuple[int, ...], np.dtype]],
    max_envs: int | None,
    spin_s: float = 0.0,
) -> None:
    """Body of a worker process: answer control messages until "close" or a closed pipe.

    ``spin_s``: poll for the next message this long before blocking on it (see
    ``VectorEnvOptions.spin_wait_s``).

    Every reply is ``("ok", result)`` or ``("error", one-line message)``; results carry the
    worker's count of built envs so that the parent can report compile activity.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    pool = _EnvPool(make_env, obs_spec, max_envs, trim_when_idle=True)
    core = _EnvSlots(slots, layout.views(shared), pool)
    handlers: dict[str, Callable[[Any], Any]] = {
        "step": lambda _: core.step(),
        "reset": core.reset,
        "preload": lambda arg: core.preload(*arg),
    }
    try:
        conn.send(("ok", None))
        while True:
            # a due trim runs once no message has come for a while: during the update
            if pool.trimmer.due and not conn.poll(IDLE_TRIM_S):
                pool.trimmer.trim()
            if spin_s > 0 and not conn.poll(0):
                deadline = time.perf_counter() + spin_s
                while not conn.poll(0) and time.perf_counter() < deadline:
                    pass
            raw = conn.recv_bytes()
            command, arg = ("step", None) if raw == _STEP else pickle.loads(raw)
            if command == "close":
                break
            try:
                result = handlers[command](arg)
            except _EnvFailure as exc:
                conn.send(("error", exc.message))
                continue
            except Exception as exc:
                conn.send(("error", f"worker {index}: {command}: {_one_line(exc)}"))
                continue
            if command == "step" and not result[0]:
                conn.send_bytes(_STEPPED)  # steps build no envs: the count is unchanged
            else:
                conn.send(("ok", result))
    except (EOFError, BrokenPipeError, ConnectionResetError, KeyboardInterrupt):
        pass  # the parent went away
    finally:
        core.close()
        conn.close()
