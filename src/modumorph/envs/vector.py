"""Many robots, many envs, few processes: the multi-robot vectorised environment.

Why it looks like this (what the published code did, and what we do instead):

* The reference ran 32 envs in 16 ``SubprocVecEnv`` workers, pickling every observation dict
  through a pipe at every step, and chose each episode's robot from a ``sampling.json`` file
  that the learner rewrote one iteration late. Here N envs run in W workers (default: one per
  CPU), each worker steps its envs in series, and observations, rewards, flags and actions
  live in **shared memory** preallocated as ``(N, ...)`` arrays. The pipes carry only tiny
  control messages (one raw byte per step each way unless an episode ended, a list of
  ``(env, robot, seed)`` resets, finished-episode info scalars).
* The robot of every new episode is drawn in the calling process by a
  :class:`~modumorph.envs.sampling.RobotSampler` at the step where the previous episode
  ended, and sent with the reset: no file, no lag.
* One env object is one robot with its MuJoCo model compiled once. Each worker keeps a pool
  ``{robot_id: [free env objects]}`` filled lazily, so switching robots between episodes
  reuses compiled models instead of recompiling.

Autoreset is **same-step**: when env *i*'s episode ends at a step, the returned ``obs[i]`` is
the first observation of its next episode (robot already chosen), ``reward[i]`` /
``terminated[i]`` / ``truncated[i]`` belong to the finished step, and the true last
observation is ``infos["final_obs"][key][i]`` (``infos["_final_obs"][i]`` is True). See
``docs/vector_env.md`` for the full step contract.

Determinism: every episode is reset with an explicit seed drawn from env *i*'s own stream
``SeedSequence(seed, spawn_key=(0, i))``, so trajectories do not depend on how envs are
spread over workers or which pooled env object serves an episode; in-process and
multi-process runs with the same seed are identical.

This module is the parent's side: the public env, its options, starting and stopping the
workers, seeds, the sampler and the step contract. What steps the envs (in a worker process
or in-process) is in :mod:`modumorph.envs.vector_worker`; the buffer layout and the pipe
messages both sides share are in :mod:`modumorph.envs.vector_shared`.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from modumorph.envs.sampling import RobotSampler, make_sampler
from modumorph.envs.vector_shared import (
    _STEP,
    _STEPPED,
    EnvFactory,
    _Layout,
    _obs_spec,
    _one_line,
)
from modumorph.envs.vector_shared import RESERVED_INFO_KEYS as RESERVED_INFO_KEYS
from modumorph.envs.vector_worker import _EnvFailure, _EnvPool, _EnvSlots, _worker_main
from modumorph.errors import ConfigError, ModumorphError

__all__ = ["MultiRobotVectorEnv", "VectorEnvOptions", "EnvFactory", "first_episode_seed"]


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask on Linux, else the CPU count)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


@dataclass(frozen=True)
class VectorEnvOptions:
    """How a :class:`MultiRobotVectorEnv` runs (everything except the envs and the sampler)."""

    num_workers: int | None = None
    """Worker processes; None: one per available CPU (at most num_envs); 0: in-process."""
    seed: int = 0
    """Root of the per-env episode-seed streams (and of a sampler given by name)."""
    context: str = "forkserver"
    """Start method: "forkserver" (default on POSIX) or "spawn". Never "fork": the parent
    usually runs torch threads, and forking a threaded process can deadlock."""
    in_process: bool = False
    """Run every env in the calling process (tests, debugging, profiling)."""
    copy_obs: bool = True
    """Return copies of the observation buffers (safe to keep); False returns read-only
    views that the next step overwrites (read-only because the workers rewrite only the
    entries that change: a write into a view would persist)."""
    auto_update_sampler: bool = True
    """Feed every finished episode to ``sampler.update`` (the trainer then only calls
    :meth:`MultiRobotVectorEnv.end_iteration`)."""
    step_timeout_s: float | None = None
    """Fail if a worker does not answer a step or reset within this time; None: wait as long
    as the worker is alive (a dead worker is always detected)."""
    start_timeout_s: float = 300.0
    """Time a worker may take to start (import, unpickle the factory) or to preload."""
    spin_wait_s: float = 0.02
    """The first worker polls for its next command for up to this long before it blocks
    (0: every worker blocks at once). Why: where an idle CPU halts (a VM's vCPU), waking a
    process on it costs far more than a message to a partner that is awake, and every step
    starts after the policy has acted for a few ms. One polling worker keeps one CPU awake, and the
    others wake beside the parent, which blocks as soon as it has sent the step. Only one
    polls, so that the policy's CPU stays the policy's; none polls where the process has a
    single CPU. Several training ranks on one machine leave it off (``Trainer``)."""
    max_cached_envs: int | None = None
    """Per worker: close the least recently used free env objects beyond this many (in use
    plus free; envs in use are never closed). None: keep one free env per robot (more after
    ``preload(copies=k)``) beside the envs in use, which is what makes robot switches free
    while the pool stays bounded by slots + robots."""

    def __post_init__(self) -> None:
        if self.context not in ("forkserver", "spawn"):
            raise ConfigError(
                f"context: expected 'forkserver' or 'spawn', got {self.context!r} ('fork' is "
                "unsafe with a threaded parent)"
            )
        if not self.spin_wait_s >= 0:
            raise ConfigError(f"spin_wait_s: expected >= 0, got {self.spin_wait_s}")
        if self.num_workers is not None and self.num_workers < 0:
            raise ConfigError(f"num_workers: expected >= 0 or None, got {self.num_workers}")


# -- stopping workers -------------------------------------------------------------------------


def _shutdown(
    procs: list[Any], conns: list[Connection], cores: list[_EnvSlots], grace_s: float = 5.0
) -> None:
    """Stop workers (politely, then by force) and close in-process envs; safe to call twice."""
    for conn in conns:
        try:
            conn.send(("close", None))
        except (OSError, ValueError):
            pass
    deadline = time.monotonic() + grace_s
    for proc in procs:
        proc.join(timeout=max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=2.0)
    for conn in conns:
        conn.close()
    for core in cores:
        core.close()
    procs.clear()
    conns.clear()
    cores.clear()


# -- the vector env ---------------------------------------------------------------------------


class MultiRobotVectorEnv(VectorEnv):
    """N envs over a suite of robots, robots drawn per episode by ``sampler``.

    Args:
        make_env: picklable ``make_env(robot_id) -> gymnasium.Env`` (one robot per env
            object; a module-level function or a ``functools.partial`` of one).
        num_robots: size of the suite; robot ids are ``0 .. num_robots - 1``.
        num_envs: N, the number of envs stepped together.
        sampler: a :class:`~modumorph.envs.sampling.RobotSampler`, or a name for
            :func:`~modumorph.envs.sampling.make_sampler` (seeded from ``seed``).
        num_workers, seed, context, in_process: see :class:`VectorEnvOptions`; further
            options as keywords.

    ``step`` returns ``(obs, reward, terminated, truncated, infos)``:

    * ``obs``: ``{key: (N, ...)}`` in the env's dtypes; rows of finished envs already hold
      the first observation of their next episode.
    * ``reward`` float32 (N,), ``terminated`` / ``truncated`` bool (N,) of the step taken.
    * ``infos["robot_id"]`` int64 (N,): robot of each env's *current* episode.
    * ``infos["final_obs"]``: ``{key: (N, ...)}``, the observation each env's action led
      to (before any autoreset); ``infos["_final_obs"]`` bool (N,) marks the finished envs.
      Where no env finished, ``final_obs`` is ``obs`` itself (same arrays).
    * ``infos["episode"]``: ``{"r": float64, "l": int64, "robot_id": int64}`` (N,) for the
      finished episodes (0 / 0 / -1 elsewhere), mask ``infos["_episode"]``.
    * every bool/int/float entry the env put in the info of a finished step (for example
      ``unstable``) as an (N,) array ``infos[key]`` with mask ``infos["_" + key]``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(
        self,
        make_env: EnvFactory,
        num_robots: int,
        num_envs: int,
        sampler: RobotSampler | str = "uniform",
        num_workers: int | None = None,
        seed: int = 0,
        context: str = "forkserver",
        in_process: bool = False,
        **options: Any,
    ):
        unknown = set(options) - set(VectorEnvOptions.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"vector env: unknown option(s) {', '.join(sorted(unknown))}")
        self.options = VectorEnvOptions(
            num_workers=num_workers,
            seed=seed,
            context=context,
            in_process=in_process,
            **options,
        )
        if num_envs < 1:
            raise ConfigError(f"num_envs: expected a positive integer, got {num_envs}")
        if num_robots < 1:
            raise ConfigError(f"num_robots: expected a positive integer, got {num_robots}")
        self.num_envs = int(num_envs)
        self.num_robots = int(num_robots)
        self._make_env = make_env
        self._procs: list[Any] = []
        self._conns: list[Connection] = []
        self._cores: list[_EnvSlots] = []
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns, self._cores)
        self._pending: str | None = None
        self._has_reset = False

        if isinstance(sampler, str):
            sampler = make_sampler(
                sampler, self.num_robots, np.random.SeedSequence(seed, spawn_key=(1,))
            )
        if getattr(sampler, "num_robots", self.num_robots) != self.num_robots:
            raise ConfigError(
                f"sampler: built for {sampler.num_robots} robots, the vector env has "
                f"{self.num_robots}"
            )
        self.sampler: RobotSampler = sampler
        self._seed_streams(seed)

        # Probe robot 0 for the spaces (identical across robots by contract).
        probe = make_env(0)
        self.single_observation_space = probe.observation_space
        self.single_action_space = probe.action_space
        if not isinstance(self.single_action_space, gym.spaces.Box):
            raise ModumorphError(
                f"vector env: action_space must be a Box, got {type(self.single_action_space).__name__}"
            )
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._obs_spec = _obs_spec(self.single_observation_space)

        n = self.num_envs
        specs: list[tuple[str, tuple[int, ...], np.dtype]] = []
        for key, (shape, dtype) in self._obs_spec.items():
            specs.append((f"obs/{key}", (n, *shape), dtype))
        specs += [
            (
                "action",
                (n, *self.single_action_space.shape),
                np.dtype(self.single_action_space.dtype),
            ),
            ("reward", (n,), np.dtype(np.float32)),
            ("terminated", (n,), np.dtype(np.bool_)),
            ("truncated", (n,), np.dtype(np.bool_)),
        ]
        self._layout = _Layout(specs)

        cpus = usable_cpus()
        # One CPU alone: a polling worker would take it from the parent while it acts.
        self._spin_s = self.options.spin_wait_s if cpus >= 2 else 0.0
        workers = self.options.num_workers
        if workers is None:
            workers = min(n, cpus)
        workers = 0 if self.options.in_process else min(int(workers), n)
        self.num_workers = workers
        self._robot_ids = np.zeros(n, dtype=np.int64)
        self._ep_return = np.zeros(n, dtype=np.float64)
        self._ep_length = np.zeros(n, dtype=np.int64)

        self._built = [1] + [0] * max(0, workers - 1)  # make_env calls per worker (+ probe)
        if workers == 0:
            buffers = {f.name: np.zeros(f.shape, f.dtype) for f in self._layout.fields}
            pool = _EnvPool(make_env, self._obs_spec, self.options.max_cached_envs)
            pool.built = pool.total = 1
            pool.give(0, probe)  # the probe serves robot 0 later: one compile fewer
            self._cores.append(_EnvSlots(range(n), buffers, pool))
            self._slices = [np.arange(n)]
        else:
            probe.close()
            try:
                pickle.dumps(make_env)
            except Exception as exc:
                raise ConfigError(
                    "make_env: must be picklable to reach worker processes (a module-level "
                    f"function or functools.partial of one): {_one_line(exc)}"
                ) from exc
            shared = mp.get_context(self.options.context).RawArray("B", self._layout.nbytes)
            buffers = self._layout.views(shared)
            self._shared = shared
            self._slices = [s for s in np.array_split(np.arange(n), workers)]
            self._start_workers(shared)
        self._buf = buffers
        self._obs_view = {k: buffers[f"obs/{k}"] for k in self._obs_spec}
        self._obs_readonly = {k: _readonly(v) for k, v in self._obs_view.items()}

    # -- workers -----------------------------------------------------------------------------

    def _start_workers(self, shared: Any) -> None:
        ctx = mp.get_context(self.options.context)
        for index, slots in enumerate(self._slices):
            parent_conn, child_conn = ctx.Pipe(duplex=True)
            proc = ctx.Process(
                target=_worker_main,
                name=f"modumorph-vecenv-{index}",
                args=(
                    index,
                    child_conn,
                    self._make_env,
                    slots.tolist(),
                    self._layout,
                    shared,
                    self._obs_spec,
                    self.options.max_cached_envs,
                    self._spin_s if index == 0 else 0.0,
                ),
                daemon=True,
            )
            proc.start()
            child_conn.close()
            self._procs.append(proc)
            self._conns.append(parent_conn)
        self._gather(range(len(self._procs)), "start", self.options.start_timeout_s)

    def _describe_worker(self, index: int) -> str:
        slots = self._slices[index]
        robots = sorted(set(self._robot_ids[slots].tolist())) if self._has_reset else []
        where = f"envs {slots[0]}-{slots[-1]}" if len(slots) > 1 else f"env {slots[0]}"
        return f"worker {index} ({where}" + (f", robots {robots})" if robots else ")")

    def _fail(self, message: str) -> None:
        # A failed worker may be stuck mid-step: do not wait long for a polite exit.
        _shutdown(self._procs, self._conns, self._cores, grace_s=1.0)
        self.close()
        raise ModumorphError(f"vector env: {message}")

    def _send(self, index: int, message: tuple[str, Any] | bytes) -> None:
        """Send a pickled control message, or raw bytes (:data:`_STEP`)."""
        try:
            if isinstance(message, bytes):
                self._conns[index].send_bytes(message)
            else:
                self._conns[index].send(message)
        except (OSError, ValueError):
            self._fail(f"{self._describe_worker(index)} is gone ({_exit_text(self._procs[index])})")

    def _gather(self, indices: Sequence[int], phase: str, timeout: float | None) -> dict[int, Any]:
        """Wait for one reply from each worker in ``indices``; fail fast on error or death."""
        try:
            return self._gather_replies(indices, phase, timeout)
        except KeyboardInterrupt:
            self.close()  # replies still in flight would desynchronise the pipes
            raise

    def _gather_replies(
        self, indices: Sequence[int], phase: str, timeout: float | None
    ) -> dict[int, Any]:
        results: dict[int, Any] = {}
        errors: list[str] = []
        if timeout is None:
            # Plain blocking reads: a dead worker's end of the pipe closes, so recv() raises
            # EOFError. Cheaper than a select() per step, which matters on small machines.
            for index in indices:
                self._receive(index, phase, results, errors)
        else:
            pending = {self._conns[i]: i for i in indices}
            sentinels = {self._procs[i].sentinel: i for i in indices}
            deadline = time.monotonic() + timeout
            while pending:
                left = max(0.0, deadline - time.monotonic())
                ready = wait(
                    [*pending, *(s for s, i in sentinels.items() if i not in results)], left
                )
                if not ready:
                    names = ", ".join(self._describe_worker(i) for i in pending.values())
                    self._fail(f"{names} did not answer {phase} within {timeout} s")
                for obj in ready:
                    index = pending.pop(obj, None) if isinstance(obj, Connection) else None
                    if index is None:  # a sentinel: the worker exited
                        index = sentinels[obj]
                        conn = self._conns[index]
                        if conn not in pending or conn.poll():
                            continue  # already answered, or its reply is still to be read
                        pending.pop(conn)
                    self._receive(index, phase, results, errors)
        if errors:
            self._fail(errors[0])
        return results

    def _receive(self, index: int, phase: str, results: dict[int, Any], errors: list[str]) -> None:
        try:
            raw = self._conns[index].recv_bytes()
        except (EOFError, OSError):
            errors.append(
                f"{self._describe_worker(index)} died during {phase} "
                f"({_exit_text(self._procs[index])})"
            )
            return
        if raw == _STEPPED:
            results[index] = None
            return
        status, payload = pickle.loads(raw)
        if status == "error":
            errors.append(payload)
        else:
            results[index] = payload

    # -- seeding -----------------------------------------------------------------------------

    def _seed_streams(self, seed: int) -> None:
        self._env_rngs = [_env_stream(seed, i) for i in range(self.num_envs)]

    def _draw(self, n: int) -> np.ndarray:
        robots = np.asarray(self.sampler.sample(n), dtype=np.int64)
        if robots.shape != (n,) or (n and (robots.min() < 0 or robots.max() >= self.num_robots)):
            self._fail(
                f"sampler.sample({n}) returned {robots.tolist()}, expected {n} ids in "
                f"[0, {self.num_robots})"
            )
        return robots

    def _episode_seed(self, env_index: int) -> int:
        return _next_episode_seed(self._env_rngs[env_index])

    # -- resets ------------------------------------------------------------------------------

    def _reset_envs(
        self, env_indices: np.ndarray, robots: np.ndarray, seeds: Sequence[int] | None = None
    ) -> None:
        """Start new episodes of ``robots`` in ``env_indices`` (in the workers) and wait;
        their seeds are the next draws of the envs' streams unless ``seeds`` gives them."""
        if seeds is None:
            seeds = [self._episode_seed(int(i)) for i in env_indices]
        items = [
            (int(i), int(r), int(s)) for i, r, s in zip(env_indices, robots, seeds, strict=True)
        ]
        self._robot_ids[env_indices] = robots
        self._ep_return[env_indices] = 0.0
        self._ep_length[env_indices] = 0
        if self.num_workers == 0:
            self._built[0] = self._run_in_process(lambda core: core.reset(items))
            return
        by_worker: dict[int, list[tuple[int, int, int]]] = {}
        bounds = [int(s[-1]) for s in self._slices]
        for item in items:
            worker = int(np.searchsorted(bounds, item[0]))
            by_worker.setdefault(worker, []).append(item)
        for worker, worker_items in by_worker.items():
            self._send(worker, ("reset", worker_items))
        replies = self._gather(list(by_worker), "reset", self.options.step_timeout_s)
        self._note_built(replies)

    def _run_in_process(self, fn: Callable[[_EnvSlots], Any]) -> Any:
        try:
            return fn(self._cores[0])
        except _EnvFailure as exc:
            self._fail(exc.message)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start a new episode in every env.

        ``seed`` (optional) re-derives the per-env episode-seed streams *and reseeds the
        sampler's generator* (its statistics are kept); without it the streams continue
        (the first reset uses the constructor's ``seed``) and the sampler is untouched, so
        a sampler restored from a checkpoint keeps its exact state.
        ``options={"robot_ids": [...]}`` (N ints) bypasses the sampler, e.g. for evaluation.
        """
        self._check_open()
        if self._pending is not None:
            raise ModumorphError("vector env: reset() called while a step_async() is pending")
        if seed is not None:
            self._seed_streams(seed)
            self.sampler.reseed(np.random.SeedSequence(seed, spawn_key=(1,)))
        robots = None if options is None else options.get("robot_ids")
        if robots is None:
            robots = self._draw(self.num_envs)
        else:
            robots = np.asarray(robots, dtype=np.int64).reshape(-1)
            if (
                robots.shape != (self.num_envs,)
                or robots.min() < 0
                or robots.max() >= self.num_robots
            ):
                raise ConfigError(
                    f"reset options robot_ids: expected {self.num_envs} ids in "
                    f"[0, {self.num_robots}), got {robots.tolist()}"
                )
        self._has_reset = True
        self._reset_envs(np.arange(self.num_envs), robots)
        return self._obs_out(), {"robot_id": self._robot_ids.copy()}

    def reset_envs(
        self, env_indices: Sequence[int], robot_ids: Sequence[int], seeds: Sequence[int]
    ) -> dict[str, np.ndarray]:
        """Start new episodes in ``env_indices`` only: of ``robot_ids``, each env reset with
        its seed of ``seeds``; the other envs carry on. Returns every env's observation
        (``robot_ids`` then holds the new robots).

        Why: an evaluation gives every episode a seed of its own, whichever env slot runs
        it, and refills finished slots with new episodes between steps. Neither the
        sampler nor the per-env seed streams are used or advanced.
        """
        self._check_open()
        if self._pending is not None:
            raise ModumorphError("vector env: reset_envs() called while a step_async() is pending")
        if not self._has_reset:
            raise ModumorphError("vector env: call reset() before reset_envs()")
        idx = np.asarray(env_indices, dtype=np.int64).reshape(-1)
        robots = np.asarray(robot_ids, dtype=np.int64).reshape(-1)
        seeds = [int(s) for s in seeds]
        if (
            robots.shape != idx.shape
            or len(seeds) != idx.size
            or np.unique(idx).size != idx.size
            or (idx.size and (idx.min() < 0 or idx.max() >= self.num_envs))
            or (robots.size and (robots.min() < 0 or robots.max() >= self.num_robots))
            or any(s < 0 for s in seeds)
        ):
            raise ConfigError(
                f"reset_envs: expected distinct env indices in [0, {self.num_envs}) with one "
                f"robot id in [0, {self.num_robots}) and one non-negative seed each, got envs "
                f"{idx.tolist()}, robots {robots.tolist()}, seeds {seeds}"
            )
        if idx.size:
            self._reset_envs(idx, robots, seeds)
        return self._obs_out()

    # -- steps -------------------------------------------------------------------------------

    def step_async(self, actions: np.ndarray) -> None:
        """Write ``actions`` (N, *action_shape) to shared memory and start all workers."""
        self._check_open()
        if not self._has_reset:
            raise ModumorphError("vector env: call reset() before step()")
        if self._pending is not None:
            raise ModumorphError("vector env: step_async() called twice without step_wait()")
        actions = np.asarray(actions)
        expected = self._buf["action"].shape
        if actions.shape != expected:
            raise ModumorphError(
                f"vector env: actions must have shape {expected} (num_envs x the env's action "
                f"shape {tuple(self.single_action_space.shape)}), got {actions.shape}"
            )
        np.copyto(self._buf["action"], actions, casting="same_kind")
        if self.num_workers > 0:
            for index in range(self.num_workers):
                self._send(index, _STEP)
        self._pending = "step"

    def step_wait(
        self,
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Finish the step started by :meth:`step_async`; see the class docstring."""
        if self._pending != "step":
            raise ModumorphError("vector env: step_wait() without step_async()")
        self._pending = None
        if self.num_workers == 0:
            finished, self._built[0] = self._run_in_process(lambda core: core.step())
        else:
            replies = self._gather(range(self.num_workers), "step", self.options.step_timeout_s)
            # None: the worker stepped and no episode of its envs ended (_STEPPED).
            full = {index: reply for index, reply in replies.items() if reply is not None}
            finished = [item for index in sorted(full) for item in full[index][0]]
            self._note_built({index: reply[1] for index, reply in full.items()})

        reward = self._buf["reward"].copy()
        terminated = self._buf["terminated"].copy()
        truncated = self._buf["truncated"].copy()
        done = terminated | truncated
        self._ep_return += reward
        self._ep_length += 1
        n = self.num_envs
        infos: dict[str, Any] = {"_final_obs": done}
        episode = {
            "r": np.zeros(n, dtype=np.float64),
            "l": np.zeros(n, dtype=np.int64),
            "robot_id": np.full(n, -1, dtype=np.int64),
        }
        if not done.any():
            obs = self._obs_out()
            infos["final_obs"] = obs
        else:
            idx = np.flatnonzero(done)
            # Every row still holds the observation the step led to: copy before the reset.
            infos["final_obs"] = {k: v.copy() for k, v in self._obs_view.items()}
            episode["r"][idx] = self._ep_return[idx]
            episode["l"][idx] = self._ep_length[idx]
            episode["robot_id"][idx] = self._robot_ids[idx]
            infos.update(_stack_info_scalars(finished, n))
            if self.options.auto_update_sampler:
                self.sampler.update(episode["robot_id"][idx], episode["l"][idx])
            self._reset_envs(idx, self._draw(idx.size))
            obs = self._obs_out()
        infos["episode"] = episode
        infos["_episode"] = done.copy()
        infos["robot_id"] = self._robot_ids.copy()
        return obs, reward, terminated, truncated, infos

    def step(
        self, actions: np.ndarray
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        self.step_async(actions)
        return self.step_wait()

    def _obs_out(self) -> dict[str, np.ndarray]:
        if self.options.copy_obs:
            return {k: v.copy() for k, v in self._obs_view.items()}
        return dict(self._obs_readonly)

    # -- sampler, lifecycle ------------------------------------------------------------------

    def end_iteration(self) -> None:
        """Tell the sampler a training iteration ended (warm-up count, new probabilities)."""
        self.sampler.end_iteration()

    def preload(self, robot_ids: Sequence[int] | None = None, copies: int = 1) -> int:
        """Build (compile) envs now, in every worker in parallel, until each of
        ``robot_ids`` (default: all) has ``copies`` env objects per worker.

        Otherwise a worker builds a robot's env the first time it draws that robot (and
        another one the first time it runs that robot in two envs at once), so early
        iterations pay the compile cost. Returns :attr:`envs_built`.
        """
        self._check_open()
        if self._pending is not None:
            raise ModumorphError("vector env: preload() called while a step_async() is pending")
        robots = list(range(self.num_robots)) if robot_ids is None else [int(r) for r in robot_ids]
        if self.num_workers == 0:
            self._built[0] = self._run_in_process(lambda core: core.preload(robots, copies))
            return self.envs_built
        for index in range(self.num_workers):
            self._send(index, ("preload", (robots, copies)))
        self._note_built(
            self._gather(range(self.num_workers), "preload", self.options.start_timeout_s)
        )
        return self.envs_built

    def _note_built(self, built: dict[int, int]) -> None:
        for index, count in built.items():
            self._built[index] = count + (index == 0)  # worker 0's entry includes the probe

    @property
    def envs_built(self) -> int:
        """Env objects built so far, the parent's probe of robot 0 included (each one
        compiled a MuJoCo model); stops growing once every worker has cached its robots."""
        return int(sum(self._built))

    @property
    def robot_ids(self) -> np.ndarray:
        """Robot of each env's current episode (int64, (N,))."""
        return self._robot_ids.copy()

    def _check_open(self) -> None:
        if self.closed:
            raise ModumorphError("vector env: used after close()")

    def close_extras(self, **kwargs: Any) -> None:
        """Stop the workers and close every env; idempotent, also runs on GC and exit."""
        self._pending = None
        self._finalizer()


def _env_stream(seed: int, env_index: int) -> np.random.Generator:
    """Env ``env_index``'s stream of episode seeds under the root ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, env_index)))


def _next_episode_seed(stream: np.random.Generator) -> int:
    return int(stream.integers(2**63 - 1))


def first_episode_seed(seed: int, env_index: int) -> int:
    """The seed env ``env_index`` starts its episode with at ``reset(seed=seed)``: what an
    evaluation gives :meth:`MultiRobotVectorEnv.reset_envs` to run that episode in any slot."""
    return _next_episode_seed(_env_stream(seed, env_index))


def _exit_text(proc: Any) -> str:
    """How a worker ended, for error messages: its exit code, or the signal that killed it
    (an OOM kill or ``kill -9`` is SIGKILL), rather than a bare exit code of -9 or None."""
    proc.join(timeout=2.0)  # its pipe closed as it died: the exit status follows at once
    code = proc.exitcode
    if code is None:
        return "its pipe closed but the process has not exited yet"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"killed by {name}"
    return f"exit code {code}"


def _readonly(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


def _stack_info_scalars(
    finished: list[tuple[int, dict[str, bool | int | float]]], n: int
) -> dict[str, np.ndarray]:
    """Per-key (N,) arrays plus ``_key`` masks from the finished envs' info scalars."""
    values: dict[str, list[tuple[int, bool | int | float]]] = {}
    for slot, scalars in finished:
        for key, value in scalars.items():
            values.setdefault(key, []).append((slot, value))
    out: dict[str, np.ndarray] = {}
    for key, entries in values.items():
        kinds = {type(v) for _, v in entries}
        dtype = np.bool_ if kinds == {bool} else np.int64 if kinds <= {int, bool} else np.float64
        arr = np.zeros(n, dtype=dtype)
        mask = np.zeros(n, dtype=np.bool_)
        for slot, value in entries:
            arr[slot] = value
            mask[slot] = True
        out[key] = arr
        out[f"_{key}"] = mask
    return out
