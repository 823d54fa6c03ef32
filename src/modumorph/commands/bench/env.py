"""``modumorph bench env``: vector-env throughput against the raw physics limit beside it.

An env-steps-per-second figure alone says little (it depends on the machine, the robots and
the load). So the same run also measures the physics-only limit: ``mujoco.mj_step`` x
frame_skip with random controls on the *same compiled models* (same arena), in the same
number of worker processes, with no observation, reward or IPC work, and with robots
switched as often as the env run resets them. The two phases alternate in rounds so that
both see the same background load. The ratio ``env / physics`` is the fraction of the
physics limit that the whole env stack (env Python code, vector env, IPC) reaches.

``--profile`` instead runs one worker's share of envs in-process under cProfile and prints
the functions that dominate a step.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import multiprocessing as mp
import os
import pstats
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modumorph.envs.vector import EnvFactory, MultiRobotVectorEnv
from modumorph.errors import ConfigError, ModumorphError


@dataclass(frozen=True)
class BenchOptions:
    """What ``modumorph bench env`` measures; see ``--help``."""

    robots: str | None = None
    task: str = "ft"
    num_envs: int = 32
    workers: int = 2
    seconds: float = 20.0
    rounds: int = 4
    copies: int = 2
    max_robots: int | None = None
    seed: int = 0
    context: str = "forkserver"
    profile: bool = False
    json: bool = False


# -- the real env factory ----------------------------------------------------------------------


def default_robots() -> str:
    """Unimal-100's training robots when installed, else the embedded generated suite."""
    from modumorph.robots.suites import benchmark_manifest

    try:
        installed = "train" in ((benchmark_manifest() or {}).get("splits") or {})
    except ModumorphError:  # an unreadable install record: the embedded suite still works
        installed = False
    return "unimal-100/train" if installed else "default"


def real_env_factory(
    robots: str | Path | None = None, task: str = "ft", limit: int | None = None
) -> tuple[EnvFactory, int]:
    """``(make_env, num_robots)`` for a suite directory (sorted robot order)."""
    from modumorph.envs.factory import suite_env_factory
    from modumorph.robots.suites import resolve_suite

    suite = resolve_suite(robots if robots is not None else default_robots())
    return suite_env_factory(suite, task, limit=limit)


# -- the two measurements ----------------------------------------------------------------------


class EnvRunner:
    """The vector env under test, kept alive across rounds (idle workers cost no CPU)."""

    def __init__(self, factory: EnvFactory, num_robots: int, opts: BenchOptions):
        self.envs = MultiRobotVectorEnv(
            factory,
            num_robots,
            opts.num_envs,
            "uniform",
            num_workers=opts.workers,
            seed=opts.seed,
            context=opts.context,
        )
        t0 = time.perf_counter()
        self.envs_built = self.envs.preload(copies=opts.copies)
        self.preload_s = time.perf_counter() - t0
        self.envs.reset(seed=opts.seed)
        self.rng = np.random.default_rng(opts.seed)
        self.steps = self.episodes = self.unstable = 0
        self.elapsed = 0.0
        self.lengths: list[int] = []

    def run(self, seconds: float, record: bool = True) -> tuple[int, float]:
        """Step for ``seconds`` with random actions; returns (env steps, elapsed)."""
        shape, n = self.envs.action_space.shape, self.envs.num_envs
        steps, episodes = 0, 0
        start = time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            action = self.rng.uniform(-1.0, 1.0, shape).astype(np.float32)
            _, _, _, _, info = self.envs.step(action)
            steps += n
            finished = info["_episode"]
            if finished.any():
                episodes += int(finished.sum())
                if record:
                    self.lengths.extend(info["episode"]["l"][finished].tolist())
                    if "unstable" in info:
                        self.unstable += int(info["unstable"].sum())
        if record:
            self.episodes += episodes
            self.steps += steps
            self.elapsed += elapsed
        return steps, elapsed

    def steps_per_episode(self) -> int:
        """Env steps between resets (renewal estimate: not biased to short episodes)."""
        return max(1, round(self.steps / self.episodes)) if self.episodes else 1000

    def close(self) -> None:
        self.envs.close()


class PhysicsLoop:
    """mj_step x frame_skip with random ctrl on given models; no Python observation work.

    A slot switches to a random model (fresh ``MjData``) every ``episode_steps`` steps, as
    an env switches robot at each reset.
    """

    def __init__(self, models: list[Any], frame_skip: int, num_slots: int, rng: Any):
        import mujoco

        self.mujoco = mujoco
        self.models, self.frame_skip, self.rng = models, frame_skip, rng
        self.slots = [self._fresh() for _ in range(num_slots)]

    def _fresh(self) -> list[Any]:
        model = self.models[int(self.rng.integers(len(self.models)))]
        return [model, self.mujoco.MjData(model), 0]

    def run(self, seconds: float, episode_steps: int) -> tuple[int, float]:
        """Step every slot in turn for ``seconds``; returns (env steps, elapsed)."""
        mj_step, uniform, frame_skip = self.mujoco.mj_step, self.rng.uniform, self.frame_skip
        count = 0
        start = time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            for i, slot in enumerate(self.slots):
                model, data = slot[0], slot[1]
                data.ctrl[:] = uniform(-1.0, 1.0, model.nu)
                mj_step(model, data, nstep=frame_skip)
                slot[2] += 1
                if slot[2] >= episode_steps:
                    self.slots[i] = self._fresh()
            count += len(self.slots)
        return count, elapsed


def _models_of(envs: list[Any]) -> tuple[list[Any], int]:
    """The compiled models of ``envs`` (same arena as the env) and their frame skip."""
    frame_skip = 4
    for env in envs:
        config = getattr(env.unwrapped, "config", None)
        frame_skip = int(getattr(config, "frame_skip", frame_skip))
    return [env.unwrapped.model for env in envs], frame_skip


def _physics_worker(
    index: int, conn: Any, factory: EnvFactory, num_robots: int, num_slots: int, seed: int
) -> None:
    """A :class:`PhysicsLoop` over every robot, run on ``(seconds, episode_steps)`` commands."""
    try:
        envs = [factory(robot) for robot in range(num_robots)]
        models, frame_skip = _models_of(envs)
        for env in envs:
            env.close()
        loop = PhysicsLoop(models, frame_skip, num_slots, np.random.default_rng([seed, index]))
        conn.send(("ok", None))
        while (command := conn.recv()) is not None:
            conn.send(("ok", loop.run(*command)))
    except EOFError:
        pass
    except Exception as exc:  # reported to the parent, which fails with it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


class PhysicsRunner:
    """``opts.workers`` processes stepping raw MuJoCo on the same models as the envs."""

    def __init__(self, factory: EnvFactory, num_robots: int, opts: BenchOptions):
        ctx = mp.get_context(opts.context)
        shares = [len(s) for s in np.array_split(np.arange(opts.num_envs), opts.workers)]
        self.conns, self.procs = [], []
        for index, share in enumerate(shares):
            parent, child = ctx.Pipe()
            proc = ctx.Process(
                target=_physics_worker,
                daemon=True,
                args=(index, child, factory, num_robots, share, opts.seed),
            )
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        self._gather()
        self.steps_per_s_time = 0.0  # sum of rate x time, for the time-weighted mean rate
        self.elapsed = 0.0

    def _gather(self) -> list[Any]:
        out = []
        for conn in self.conns:
            try:
                status, payload = conn.recv()
            except EOFError:
                raise ConfigError("physics benchmark: a worker died") from None
            if status == "error":
                raise ConfigError(f"physics benchmark worker failed: {payload}")
            out.append(payload)
        return out

    def run(self, seconds: float, episode_steps: int) -> float:
        """All workers at once for ``seconds``; returns env steps per second (summed)."""
        for conn in self.conns:
            conn.send((seconds, episode_steps))
        results = self._gather()
        rate = sum(count / elapsed for count, elapsed in results)
        span = max(elapsed for _, elapsed in results)
        self.steps_per_s_time += rate * span
        self.elapsed += span
        return rate

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(None)
            except OSError:
                pass
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()


SINGLE_PROCESS_ROBOTS = 64


def measure_single_process(
    factory: EnvFactory, num_robots: int, opts: BenchOptions, episode_steps: int
) -> dict[str, Any]:
    """One worker's share of envs, in-process, against the physics loop on the *same* env
    objects' models, alternating in one process: the cost of the env's Python code and the
    vector env's bookkeeping, free of IPC and of scheduling noise from other processes.
    Uses the first ``SINGLE_PROCESS_ROBOTS`` robots to bound memory and compile time."""
    robots = min(num_robots, SINGLE_PROCESS_ROBOTS)
    share = -(-opts.num_envs // opts.workers)
    made: list[Any] = []

    def recording(robot: int) -> Any:
        env = factory(robot)
        made.append(env)
        return env

    envs = MultiRobotVectorEnv(recording, robots, share, "uniform", in_process=True, seed=opts.seed)
    try:
        envs.preload()
        models, frame_skip = _models_of(made)  # the probe of robot 0 + one per other robot
        envs.preload(copies=opts.copies)
        envs.reset(seed=opts.seed)
        loop = PhysicsLoop(models, frame_skip, share, np.random.default_rng(opts.seed))
        rng = np.random.default_rng(opts.seed)
        for _ in range(100):  # warm-up
            envs.step(rng.uniform(-1.0, 1.0, envs.action_space.shape).astype(np.float32))
        built = envs.envs_built
        chunk = opts.seconds / 4 / opts.rounds
        env_steps = env_time = physics_steps = physics_time = 0.0
        for _ in range(opts.rounds):
            start = time.perf_counter()
            while (elapsed := time.perf_counter() - start) < chunk:
                envs.step(rng.uniform(-1.0, 1.0, envs.action_space.shape).astype(np.float32))
                env_steps += share
            env_time += elapsed
            count, elapsed = loop.run(chunk, episode_steps)
            physics_steps += count
            physics_time += elapsed
        built = envs.envs_built - built
    finally:
        envs.close()
    env_rate, physics_rate = env_steps / env_time, physics_steps / physics_time
    return {
        "single_process_env_steps_per_s": env_rate,
        "single_process_physics_steps_per_s": physics_rate,
        "single_process_ratio": env_rate / physics_rate,
        "single_process_envs": share,
        "single_process_robots": robots,
        "single_process_envs_built_while_measuring": built,
    }


def profile_envs(factory: EnvFactory, num_robots: int, opts: BenchOptions) -> str:
    """cProfile one worker's share of envs in-process; the top functions by own time."""
    share = max(1, opts.num_envs // max(1, opts.workers))
    envs = MultiRobotVectorEnv(
        factory, num_robots, share, "uniform", in_process=True, seed=opts.seed
    )
    envs.preload(copies=opts.copies)
    envs.reset(seed=opts.seed)
    built = envs.envs_built
    rng = np.random.default_rng(opts.seed)
    profiler = cProfile.Profile()
    steps = 0
    start = time.perf_counter()
    profiler.enable()
    while time.perf_counter() - start < opts.seconds:
        envs.step(rng.uniform(-1.0, 1.0, envs.action_space.shape).astype(np.float32))
        steps += 1
    profiler.disable()
    built = envs.envs_built - built
    envs.close()
    text = io.StringIO()
    stats = pstats.Stats(profiler, stream=text)
    total = stats.total_tt  # type: ignore[attr-defined]
    text.write(
        f"{steps * share} env steps in-process ({share} envs), "
        f"{1e6 * total / max(1, steps * share):.1f} us per env step under the profiler, "
        f"{built} envs built while profiling (see make_env below)\n"
    )
    stats.sort_stats("tottime").print_stats(20)
    stats.sort_stats("cumulative").print_stats(25)
    return text.getvalue()


# -- command line ------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="modumorph bench env",
        description="Env steps per second of the multi-robot vector env (random actions), "
        "beside the physics-only rate (mj_step x frame_skip) on the same models and workers.",
    )
    p.add_argument(
        "--robots",
        default=None,
        help="suite folder or name (default: unimal-100/train when installed, else the "
        "embedded suite)",
    )
    p.add_argument("--task", default="ft", help="task arena (default ft)")
    p.add_argument("--num-envs", type=int, default=32, help="envs stepped together (32)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (2)")
    p.add_argument("--seconds", type=float, default=20.0, help="measured seconds per phase")
    p.add_argument(
        "--rounds", type=int, default=4, help="alternate env and physics phases this many times (4)"
    )
    p.add_argument(
        "--copies",
        type=int,
        default=2,
        help="env objects per robot and worker to build before measuring (2), so "
        "that a robot drawn by two envs of one worker needs no compile mid-run",
    )
    p.add_argument("--max-robots", type=int, default=None, help="use the first N robots only")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--context", default="forkserver", choices=["forkserver", "spawn"])
    p.add_argument(
        "--profile",
        action="store_true",
        help="profile one worker's envs in-process instead of benchmarking",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(opts: BenchOptions) -> dict[str, Any]:
    """Both measurements, interleaved in ``opts.rounds`` rounds; the ``--json`` dict.

    Interleaving (env, physics, env, physics, ...) exposes both to the same background load,
    which matters on a shared machine; the per-round ratios show how steady that load was.
    """
    if opts.num_envs < 1 or opts.workers < 1 or opts.seconds <= 0 or opts.rounds < 1:
        raise ConfigError(
            "bench env: --num-envs, --workers, --seconds and --rounds must be positive"
        )
    robots = opts.robots if opts.robots is not None else default_robots()
    factory, num_robots = real_env_factory(robots, opts.task, opts.max_robots)
    env = EnvRunner(factory, num_robots, opts)
    physics = None
    try:
        physics = PhysicsRunner(factory, num_robots, opts)
        env.run(min(2.0, opts.seconds / 5), record=False)  # warm-up: pools, caches
        built_before = env.envs.envs_built
        chunk = opts.seconds / opts.rounds
        ratios = []
        for _ in range(opts.rounds):
            steps, elapsed = env.run(chunk)
            physics_rate = physics.run(chunk, env.steps_per_episode())
            ratios.append(steps / elapsed / physics_rate)
        built_while_measuring = env.envs.envs_built - built_before
        episode_steps = env.steps_per_episode()
    finally:
        env.close()
        if physics is not None:
            physics.close()
    single = measure_single_process(factory, num_robots, opts, episode_steps)
    env_rate = env.steps / env.elapsed
    physics_rate = physics.steps_per_s_time / physics.elapsed
    return {
        "env_steps_per_s": env_rate,
        "physics_steps_per_s": physics_rate,
        "ratio": env_rate / physics_rate,
        "round_ratios": ratios,
        **single,
        "episodes": len(env.lengths),
        "mean_finished_episode_length": float(np.mean(env.lengths)) if env.lengths else None,
        "steps_per_reset": env.steps_per_episode(),
        "unstable_episodes": env.unstable,
        "preload_s": env.preload_s,
        "envs_built_by_preload": env.envs_built,
        "envs_built_while_measuring": built_while_measuring,
        "robots": robots,
        "num_robots": num_robots,
        "cpu_count": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0],
        **{k: v for k, v in asdict(opts).items() if k not in ("robots", "json", "profile")},
    }


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    opts = BenchOptions(**{k.replace("-", "_"): v for k, v in vars(args).items()})
    if opts.profile:
        robots = opts.robots if opts.robots is not None else default_robots()
        factory, num_robots = real_env_factory(robots, opts.task, opts.max_robots)
        print(profile_envs(factory, num_robots, opts))
        return 0
    result = run(opts)
    if opts.json:
        print(json.dumps(result))
        return 0
    print(
        f"robots: {result['robots']} ({result['num_robots']}), task {opts.task}, "
        f"{opts.num_envs} envs in {opts.workers} workers, {opts.seconds:g} s per phase, "
        f"load avg {result['load_avg_1m']:.2f} on {result['cpu_count']} CPUs"
    )
    print(
        f"vector env    {result['env_steps_per_s']:10.0f} env steps/s "
        f"({result['episodes']} episodes, a reset every {result['steps_per_reset']} steps)"
    )
    print(
        f"physics only  {result['physics_steps_per_s']:10.0f} env steps/s "
        f"(mj_step x frame_skip on the same models, same robot-switch rate)"
    )
    print(
        f"compiles      {result['envs_built_by_preload']} env objects preloaded in "
        f"{result['preload_s']:.1f} s, {result['envs_built_while_measuring']} more built "
        "while measuring (a robot running in two envs of one worker needs a second one)"
    )
    rounds = ", ".join(f"{r:.0%}" for r in result["round_ratios"])
    print(f"ratio         {result['ratio']:10.1%} of the physics-only rate (rounds: {rounds})")
    print(
        f"one process   {result['single_process_ratio']:10.1%} "
        f"({result['single_process_env_steps_per_s']:.0f} vs "
        f"{result['single_process_physics_steps_per_s']:.0f} env steps/s: "
        f"{result['single_process_envs']} envs in-process on "
        f"{result['single_process_robots']} robots, no IPC, same models)"
    )
    return 0
