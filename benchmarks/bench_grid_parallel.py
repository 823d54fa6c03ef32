"""The study grid's layout: one run on the whole machine against two runs side by side.

Usage (from the repository root)::

    python benchmarks/bench_grid_parallel.py [--arm modumorph] [--task ft] [--iterations 10]
        [--skip 2] [--robots unimal-100/train] [--record]

``modumorph study run`` trains ``--parallel K`` runs at once, each with ``cpus / K`` env workers
and torch threads. This script runs the study's own training command (the built-in plan's
preset, overrides and arm, exactly as the driver builds it) for ``--iterations`` iterations in
three phases on this machine: one run with the machine's default share (what ``--parallel 1``
does), two runs side by side with one worker and one thread each (``--parallel 2`` on 2
cores, seeds 1409 and 1410), and one run again, so that both layouts see the same drift.

A run's rate is the median of its per-iteration ``steps_per_s`` after the first ``--skip``
iterations (robots compile as they are first drawn); the two-run layout's rate is the sum of
its two runs' rates (they start together and run the same iterations, so they overlap). The
printed ratio is the two-run layout's rate over the mean of the one-run phases: above 1, the
grid finishes sooner with ``--parallel 2``.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import add_record_flag, record

SHARED_TRAIN = Path("/work/shared/unimals_100/train")


def study_argv(arm_name: str, task: str, robots: str, seed: int, iterations: int,
               out: Path) -> list[str]:  # fmt: skip
    """The driver's training command for one run of the built-in plan, cut to ``iterations``."""
    import dataclasses

    from modumorph.study.driver import train_args
    from modumorph.study.plan import Cell, StudyRun, default_plan

    plan = dataclasses.replace(default_plan(), robots=robots)
    given = dict(o.split("=", 1) for o in plan.overrides)
    samples = int(given["ppo.num_envs"]) * int(given["ppo.rollout_steps"])
    cell = Cell(task, (arm_name,), steps=iterations * samples)
    return train_args(plan, StudyRun(cell, plan.arm(arm_name), seed), out)


def run_phase(argvs: list[list[str]], share: list[str], skip: int) -> dict:
    """Start every command at once, wait for all; per run the median steady steps/s."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    start = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-m", "modumorph", *a, *share], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for a in argvs]  # fmt: skip
    errors = [p.communicate()[1] for p in procs]
    wall = time.perf_counter() - start
    rates = []
    for argv, proc, err in zip(argvs, procs, errors, strict=True):
        if proc.returncode != 0:
            raise SystemExit(f"modumorph {' '.join(argv)} failed:\n{err[-2000:]}")
        out = Path(argv[argv.index("--out") + 1])
        with open(out / "metrics.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        steady = rows[skip:] or rows
        rates.append(statistics.median(float(r["steps_per_s"]) for r in steady))
    return {"steps_per_s_each": [round(r, 1) for r in rates],
            "steps_per_s": round(sum(rates), 1), "wall_s": round(wall, 1)}  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default_robots = str(SHARED_TRAIN) if SHARED_TRAIN.is_dir() else "unimal-100/train"
    p.add_argument("--arm", default="modumorph", help="an arm of the built-in plan")
    p.add_argument("--task", default="ft")
    p.add_argument("--robots", default=default_robots)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--skip", type=int, default=2, help="warm-up iterations left out")
    add_record_flag(p)
    args = p.parse_args(argv)
    cpus = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory(prefix="grid-layout-") as tmp:

        def runs(tag: str, seeds: list[int]) -> list[list[str]]:
            return [study_argv(args.arm, args.task, args.robots, s, args.iterations,
                               Path(tmp) / f"{tag}-s{s}") for s in seeds]  # fmt: skip

        share_two = [f"workers={max(1, cpus // 2)}", f"torch_threads={max(1, cpus // 2)}"]
        phases = {}
        for name, argvs, share in (("one_a", runs("one_a", [1409]), []),
                                   ("two", runs("two", [1409, 1410]), share_two),
                                   ("one_b", runs("one_b", [1409]), [])):  # fmt: skip
            phases[name] = run_phase(argvs, share, args.skip)
            print(f"{name}: {phases[name]}", flush=True)
    one = statistics.mean([phases["one_a"]["steps_per_s"], phases["one_b"]["steps_per_s"]])
    ratio = phases["two"]["steps_per_s"] / one
    print(f"one run: {one:.0f} env steps/s; two runs side by side: "
          f"{phases['two']['steps_per_s']:.0f} together ({ratio:.2f}x)")  # fmt: skip
    from modumorph.runs.train_config import cpu_supports_bf16

    record(args, "grid_two_runs_vs_one",
           {**phases, "arm": args.arm, "task": args.task, "iterations": args.iterations,
            "skip": args.skip, "share_two": share_two},
           baseline="one run with the default share of the machine, before and after the two "
           "runs (mean)", ratio=ratio,
           precision="bf16" if cpu_supports_bf16() else "fp32")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
