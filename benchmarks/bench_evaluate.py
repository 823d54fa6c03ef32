"""Zero-shot evaluation speed: robots stepped side by side against robot by robot.

PYTHONPATH=src python benchmarks/bench_evaluate.py [--policy pretrained:ft-cpu]
    [--robots /work/shared/unimals_100/train] [--count N] [--episodes 1 2] [--batch B]
    [--workers 2] [--episode-steps 1000] [--repeats 1] [--out FILE | --no-record]

For each episode count, runs ``evaluate_robots`` with ``batch=1`` (the robot-by-robot
engine, the baseline) and with ``--batch`` robots at once (default: ``default_batch``) on the
same robots, alternating (the order flips from one episode count and repeat to the next),
each run timed end to end (vector env start-up included). Prints env steps per second
both ways and their ratio, and checks that every robot's returns and lengths are the same
both ways (the largest absolute difference must be 0). Appends one JSON line to
``benchmarks/results/evaluate.jsonl`` (``--out``): what was run, the command, the commit,
the CPU model and flags, the precision (fp32: evaluation uses no autocast), the torch and
MuJoCo versions, the date, the figures, and the 1-minute load average before and after (on
a shared machine, what else was running).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from _common import git_commit

from modumorph.errors import ModumorphError

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "evaluate.jsonl"


def cpu_info() -> tuple[str, list[str]]:
    """(model name, which of the SIMD flags that decide the learner's speed) of this CPU."""
    from modumorph.runs.devices import cpu_model, cpu_simd_flags

    return cpu_model(), cpu_simd_flags()


def run_once(loaded, make_env, names, protocol, workers: int, batch: int) -> dict:
    from modumorph.evaluation.zero_shot import evaluate_robots

    start = time.perf_counter()
    results = evaluate_robots(loaded.policy, loaded.obs_norm, make_env, names, protocol,
                              workers=workers, batch=batch)  # fmt: skip
    seconds = time.perf_counter() - start
    steps = int(sum(sum(r.lengths) for r in results))
    return {"seconds": seconds, "env_steps": steps, "steps_per_s": steps / seconds,
            "results": results}  # fmt: skip


def compare(a: list, b: list) -> tuple[bool, float]:
    """(all returns and lengths equal, the largest absolute difference of a return)."""
    equal = [r.name for r in a] == [r.name for r in b]
    worst = 0.0
    for x, y in zip(a, b, strict=True):
        rx, ry = np.asarray(x.returns), np.asarray(y.returns)
        equal &= rx.shape == ry.shape and np.array_equal(rx, ry) and x.lengths == y.lengths
        if rx.shape == ry.shape:
            worst = max(worst, float(np.abs(rx - ry).max(initial=0.0)))
    return bool(equal), worst


def main(argv: list[str] | None = None) -> int:
    from modumorph.evaluation.loading import load_run_policy
    from modumorph.evaluation.zero_shot import default_batch, make_protocol, suite_factory
    from modumorph.robots.suites import Suite, resolve_suite

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="pretrained:ft-cpu")
    parser.add_argument("--robots", default=str(REPO.parent / "shared/unimals_100/train"))
    parser.add_argument("--count", type=int, default=None, help="the first N robots only")
    parser.add_argument("--episodes", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--episode-steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args(argv)

    import mujoco
    import torch

    loaded = load_run_policy(args.policy)
    suite = resolve_suite(args.robots)
    names = tuple(suite.names[: args.count])
    suite = Suite(suite.root, names)
    model, flags = cpu_info()
    load_before = os.getloadavg()[0]
    print(f"{args.policy} on {len(names)} robots of {suite.root}, {args.workers} workers, "
          f"{args.episode_steps}-step episodes, fp32; CPU {model}")  # fmt: skip
    numbers, flip = [], False
    for episodes in args.episodes:
        protocol = make_protocol("paper", episodes=episodes, episode_steps=args.episode_steps)
        batch = args.batch or default_batch(protocol)
        make_env, _ = suite_factory(suite, loaded.task, protocol, loaded.config.num_tokens,
                                    loaded.config.torso_start_pose)  # fmt: skip
        runs: dict[int, list[dict]] = {1: [], batch: []}
        for _ in range(args.repeats):
            order = (batch, 1) if flip else (1, batch)
            flip = not flip
            for b in order:
                runs[b].append(run_once(loaded, make_env, names, protocol, args.workers, b))
                r = runs[b][-1]
                print(f"  episodes {episodes}, batch {b}: {r['env_steps']} env steps in "
                      f"{r['seconds']:.1f} s = {r['steps_per_s']:.0f} env steps/s")  # fmt: skip
        equal, worst = True, 0.0
        for a, b in zip(runs[1], runs[batch], strict=True):
            same, diff = compare(a["results"], b["results"])
            equal, worst = equal and same, max(worst, diff)
        base = float(np.median([r["steps_per_s"] for r in runs[1]]))
        fast = float(np.median([r["steps_per_s"] for r in runs[batch]]))
        numbers.append({
            "episodes_per_robot": episodes, "batch": batch, "robots": len(names),
            "env_steps": runs[1][0]["env_steps"],
            "per_robot_steps_per_s": [round(r["steps_per_s"], 1) for r in runs[1]],
            "batched_steps_per_s": [round(r["steps_per_s"], 1) for r in runs[batch]],
            "per_robot_median": round(base, 1), "batched_median": round(fast, 1),
            "ratio": round(fast / base, 3), "returns_identical": equal,
            "max_abs_return_difference": worst,
        })  # fmt: skip
        print(f"episodes {episodes}: robot by robot {base:.0f} env steps/s, {batch} robots at "
              f"once {fast:.0f} env steps/s, ratio {fast / base:.2f}; returns identical: "
              f"{equal} (max abs difference {worst})")  # fmt: skip
    record = {
        "what": "evaluate",
        "description": f"zero-shot evaluation speed, {args.policy} on {len(names)} robots of "
        f"{suite.root.name}: batched (several robots per step) vs robot by robot",
        "command": " ".join(["python", "benchmarks/bench_evaluate.py", *sys.argv[1:]]),
        "commit": _commit(),
        "cpu_model": model,
        "cpu_flags": flags,
        "precision": "fp32",
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "numbers": numbers,
        "baseline": "evaluate_robots(batch=1), robot by robot",
        "ratio": {str(n["episodes_per_robot"]): n["ratio"] for n in numbers},
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
    }
    if not args.no_record:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record) + "\n")
        print(f"appended to {args.out}")
    return 0 if all(n["returns_identical"] for n in numbers) else 1


def _commit() -> str | None:
    return git_commit(REPO)


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ModumorphError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
