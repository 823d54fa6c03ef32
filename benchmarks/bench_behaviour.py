"""Does this checkout behave bit for bit like a baseline commit? Training, resume, evaluation.

Usage (from the repository root)::

    python benchmarks/bench_behaviour.py --base COMMIT [--iterations 10] [--eval-robots 20]
        [--episodes 2] [--train-robots default] [--record]

A refactoring that keeps behaviour must give the same numbers with the same seed on the same
machine (a committed record would differ across CPUs, so both sides run here, now). The
baseline is checked out into a temporary git worktree and each side runs ``python -m
modumorph`` with ``PYTHONPATH=<its checkout>/src``, so the commands are exactly what a user
types and each side imports its own library. Three checks:

* ``train``: the main job (``modumorph train --preset cpu``, on ``--train-robots``) for
  ``--iterations`` iterations on each side: every column of ``metrics.csv`` but the timings
  equal, and every tensor of the final checkpoint equal bit for bit.
* ``resume``: the baseline trains a run of ``--iterations`` iterations and is stopped (SIGTERM,
  the clean stop) after about half; the stopped run is copied, and each side resumes its copy
  to the end (``--resume``): both resumed runs equal. This is what a long study does when its
  code changes between two stretches of a run.
* ``evaluate``: each side evaluates the baseline's trained run with ``--episodes`` episodes on
  the first ``--eval-robots`` files of the test suite: the per-robot returns equal.

Prints one line per check and, with ``--record``, appends a record (``benchmarks/results/behaviour.jsonl``): the
two commits, the machine, and for each check whether it held and the first difference found.
Exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import add_record_flag, checkout, record

ROOT = Path(__file__).resolve().parents[1]
TIMING = ("steps_per_s", "time_sim", "time_inference", "time_update")
SAMPLES_PER_ITERATION = 16 * 256  # the cpu preset: 16 envs x 256 steps


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", required=True, help="baseline commit")
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--train-robots", default="default", help="training suite (default: the "
                   "embedded default, the main job's)")  # fmt: skip
    p.add_argument("--test-robots", default="unimal-100/test")
    p.add_argument("--eval-robots", type=int, default=20, help="how many test files")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--work", help="keep the runs here (default: a temporary folder)")
    add_record_flag(p)
    return p.parse_args(argv)


def modumorph(tree: Path, *args: str, stop_after: int | None = None) -> None:
    """``python -m modumorph ARGS`` on ``tree``'s library; with ``stop_after``, SIGTERM once
    that many iterations are logged (the clean stop; SIGINT is ignored by a process a shell
    started in the background), and wait for it to save."""
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    cmd = [sys.executable, "-m", "modumorph", *args]
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip
    if stop_after is not None:
        metrics = Path(args[args.index("--out") + 1]) / "metrics.csv"
        while proc.poll() is None and rows(metrics) < stop_after:
            time.sleep(0.5)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate()
    if proc.returncode not in ((0,) if stop_after is None else (0, 130)):
        raise SystemExit(f"bench_behaviour: {' '.join(cmd)} failed ({proc.returncode}):\n"
                         f"{out[-3000:]}")  # fmt: skip


def rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except OSError:
        return 0


def metrics_difference(a: Path, b: Path) -> str | None:
    """The first difference of two ``metrics.csv`` outside the timing columns, or None."""
    with open(a / "metrics.csv") as fa, open(b / "metrics.csv") as fb:
        ra, rb = list(csv.DictReader(fa)), list(csv.DictReader(fb))
    if len(ra) != len(rb):
        return f"metrics.csv: {len(ra)} vs {len(rb)} rows"
    for i, (x, y) in enumerate(zip(ra, rb, strict=True)):
        for key in x:
            if key not in TIMING and x[key] != y.get(key):
                return f"metrics.csv row {i + 1} {key}: {x[key]} vs {y.get(key)}"
    return None


def checkpoint_difference(a: Path, b: Path) -> tuple[str | None, int]:
    """The first tensor or value that differs between the two runs' checkpoints, and how
    many tensors were compared."""
    import torch

    ca = torch.load(a / "checkpoint.pt", map_location="cpu", weights_only=True)
    cb = torch.load(b / "checkpoint.pt", map_location="cpu", weights_only=True)
    count = 0

    def walk(x, y, where: str) -> str | None:
        nonlocal count
        if isinstance(x, torch.Tensor) or isinstance(y, torch.Tensor):
            count += 1
            same = (isinstance(x, torch.Tensor) and isinstance(y, torch.Tensor)
                    and x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y))  # fmt: skip
            return None if same else where
        if isinstance(x, dict) and isinstance(y, dict):
            if set(x) != set(y):
                return f"{where}: keys {sorted(set(x) ^ set(y))[:5]}"
            for k in x:
                found = walk(x[k], y[k], f"{where}.{k}")
                if found:
                    return found
            return None
        if isinstance(x, list | tuple) and isinstance(y, list | tuple):
            if len(x) != len(y):
                return f"{where}: length {len(x)} vs {len(y)}"
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                found = walk(u, v, f"{where}[{i}]")
                if found:
                    return found
            return None
        if "time" in where.lower() or "wall" in where.lower():
            return None
        return None if x == y else f"{where}: {x!r} vs {y!r}"

    return walk(ca, cb, "checkpoint"), count


def returns_difference(a: Path, b: Path) -> tuple[str | None, int]:
    """The first robot whose episode returns or lengths differ, and the episodes compared."""
    ra = json.loads((a / "returns.json").read_text())["robots"]
    rb = json.loads((b / "returns.json").read_text())["robots"]
    if set(ra) != set(rb):
        return f"returns.json: robots {sorted(set(ra) ^ set(rb))[:3]}", 0
    for name in ra:
        for key in ("returns", "lengths"):
            if ra[name][key] != rb[name][key]:
                return f"returns.json {name} {key}: {ra[name][key]} vs {rb[name][key]}", 0
    return None, sum(len(r["returns"]) for r in ra.values())


def eval_suite(work: Path, test: str, count: int) -> Path:
    """The first ``count`` files of the test suite, as a suite folder of their own."""
    sys.path.insert(0, str(ROOT / "src"))
    from modumorph.robots.suites import resolve_suite

    suite = resolve_suite(test)
    out = work / "eval_suite"
    for sub in ("xml", "metadata"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for path in suite.paths[:count]:
        shutil.copy(path, out / "xml" / path.name)
        meta = path.parent.parent / "metadata" / (path.stem + ".json")
        if meta.is_file():
            shutil.copy(meta, out / "metadata" / meta.name)
    return out


def main(argv=None) -> int:
    args = parse(argv)
    work = Path(args.work or tempfile.mkdtemp(prefix="bench-behaviour-")).resolve()
    base, sha = checkout(args.base, work / "base_tree")
    steps = str(args.iterations * SAMPLES_PER_ITERATION)
    train = ["train", "--preset", "cpu", "--robots", args.train_robots, "--no-eval",
             "--no-progress", "--force"]  # fmt: skip
    results = {}
    try:
        runs = {side: work / f"train_{side}" for side in ("base", "new")}
        for side, tree in (("base", base), ("new", ROOT)):
            modumorph(tree, *train, "--out", str(runs[side]), f"total_steps={steps}")
        diff = metrics_difference(runs["base"], runs["new"])
        ckpt, tensors = checkpoint_difference(runs["base"], runs["new"])
        results["train"] = {"same": diff is None and ckpt is None, "first_difference":
                            diff or ckpt, "iterations": rows(runs["base"] / "metrics.csv"),
                            "tensors": tensors}  # fmt: skip

        stopped = work / "resume_stopped"
        modumorph(base, *train, "--out", str(stopped), f"total_steps={steps}",
                  stop_after=max(1, args.iterations // 2))  # fmt: skip
        at = rows(stopped / "metrics.csv")
        resumed = {}
        for side, tree in (("base", base), ("new", ROOT)):
            resumed[side] = work / f"resume_{side}"
            shutil.rmtree(resumed[side], ignore_errors=True)
            shutil.copytree(stopped, resumed[side])
            (resumed[side] / "run.lock").unlink(missing_ok=True)
            modumorph(tree, "train", "--resume", str(resumed[side]), "--no-eval",
                      "--no-progress")  # fmt: skip
        diff = metrics_difference(resumed["base"], resumed["new"])
        ckpt, tensors = checkpoint_difference(resumed["base"], resumed["new"])
        results["resume"] = {"same": diff is None and ckpt is None, "first_difference":
                             diff or ckpt, "stopped_after": at,
                             "iterations": rows(resumed["base"] / "metrics.csv"),
                             "tensors": tensors}  # fmt: skip

        suite = eval_suite(work, args.test_robots, args.eval_robots)
        for side, tree in (("base", base), ("new", ROOT)):
            modumorph(tree, "evaluate", str(runs["base"]), "--robots", str(suite),
                      "--episodes", str(args.episodes), "--out", f"behaviour_{side}",
                      "--no-progress")  # fmt: skip
        ev = runs["base"] / "evaluation"
        diff, count = returns_difference(ev / "behaviour_base", ev / "behaviour_new")
        results["evaluate"] = {"same": diff is None, "first_difference": diff,
                               "robots": args.eval_robots, "episodes": count}  # fmt: skip
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                       capture_output=True)  # fmt: skip
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    for name, r in results.items():
        verdict = "same" if r["same"] else f"DIFFERENT ({r['first_difference']})"
        detail = ", ".join(f"{k}={v}" for k, v in r.items() if k not in ("same",
                           "first_difference"))  # fmt: skip
        print(f"{name}: {verdict} [{detail}]")
    held = all(r["same"] for r in results.values())
    record(args, "behaviour_vs_base_commit", {"base": sha, "checks": results, "all_same": held},
           ratio=None, precision="as the cpu preset resolves it",
           baseline=f"commit {sha[:10]}, run on this machine by the same invocation")  # fmt: skip
    return 0 if held else 1


if __name__ == "__main__":
    raise SystemExit(main())
