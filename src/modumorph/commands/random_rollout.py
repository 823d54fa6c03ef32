"""``modumorph rollout``: random-action episodes over a suite in the vector env.

A smoke job that exercises everything below the policy (suites, the generator behind the
embedded default, arenas, observations, worker processes, robot sampling) and prints what a
random controller scores per robot: the baseline any learnt policy must beat.
"""

from __future__ import annotations

import time

import numpy as np

from modumorph.envs.factory import suite_env_factory
from modumorph.envs.tasks import task_config
from modumorph.envs.vector import MultiRobotVectorEnv
from modumorph.robots.morphology import load_morphology
from modumorph.robots.suites import resolve_suite


def run_random_rollout(args) -> int:
    """The command line's flags, passed on as typed arguments."""
    return random_rollout(
        args.robots, args.task, num_envs=args.num_envs, workers=args.workers, steps=args.steps,
        seed=args.seed,
    )  # fmt: skip


def random_rollout(
    robots: str | None, task: str, *, num_envs: int, workers: int, steps: int, seed: int
) -> int:
    """Run ``steps`` vector steps of uniform random actions and print the returns per robot."""
    task_config(task)  # unknown task names fail here, before any worker starts
    suite = resolve_suite(robots)
    for path in suite.paths:  # a broken robot is named now, not when an episode draws it
        load_morphology(path, require_metadata=False)
    make_env, num_robots = suite_env_factory(suite, task)
    rng = np.random.default_rng(seed)
    returns: dict[int, list[float]] = {}
    envs = MultiRobotVectorEnv(
        make_env, num_robots, num_envs, "uniform", num_workers=workers, seed=seed
    )
    try:
        envs.reset(seed=seed)
        shape = envs.action_space.shape
        start = time.perf_counter()
        for _ in range(steps):
            _, _, _, _, infos = envs.step(rng.uniform(-1, 1, shape).astype(np.float32))
            if "_episode" in infos:
                ep = infos["episode"]
                for i in np.flatnonzero(infos["_episode"]):
                    returns.setdefault(int(ep["robot_id"][i]), []).append(float(ep["r"][i]))
        elapsed = time.perf_counter() - start
    finally:
        envs.close()
    env_steps = steps * num_envs
    print(f"suite {suite.root} ({num_robots} robots), task {task}, random actions")
    print(f"{env_steps} env steps in {elapsed:.1f} s: {env_steps / elapsed:.0f} env steps/s")
    if not returns:
        print("no episode finished; run more --steps")
        return 0
    print(f"{'robot':<36} {'episodes':>8} {'mean return':>12}")
    for rid in sorted(returns):
        print(f"{suite.names[rid]:<36} {len(returns[rid]):>8} {np.mean(returns[rid]):>12.2f}")
    all_returns = [r for rs in returns.values() for r in rs]
    print(f"mean return over {len(all_returns)} episodes: {np.mean(all_returns):.2f}")
    return 0
