"""A benchmark of this checkout against a baseline commit, in alternating rounds.

Usage (from the repository root)::

    python benchmarks/bench_commits.py --base HEAD~1 --rounds 3 --key steps_per_s \\
        -- benchmarks/bench_train.py --json --configs cpu --methods modumorph --cpu-iterations 4

The baseline commit is checked out once into a temporary git worktree (``--base-dir`` keeps
it). Each round runs the benchmark command in the baseline and then in this checkout (the
order alternates from round to round, so a machine that slows down or speeds up during the
run favours neither), each in its own checkout with ``PYTHONPATH=<checkout>/src`` so that
each imports its own library and runs its own copy of the script. The command must print JSON
lines (``--json``); the numeric fields named by ``--key`` (dotted for nested ones:
``ms_per_step.new``) are read from every line, lines matched up by their position. Printed per key and line: the median of each side over the
rounds, the median ratio (this checkout / baseline) and the spread of the per-round ratios.
Machines are noisy: run it on a quiet one.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from _common import add_record_flag, checkout, record

ROOT = Path(__file__).resolve().parents[1]


def parse(argv: list[str] | None = None) -> tuple[argparse.Namespace, list[str]]:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit("bench_commits: give the benchmark command after '--'")
    cut = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--base", default="HEAD", help="baseline commit (default HEAD: the last "
                   "commit against the working tree)")  # fmt: skip
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--key", action="append", required=True, help="numeric JSON field to "
                   "compare (repeatable)")  # fmt: skip
    p.add_argument("--label", action="append", default=[], help="JSON field naming a line "
                   "(repeatable; default: config and method where present)")  # fmt: skip
    p.add_argument("--base-dir", help="keep the baseline worktree here")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_record_flag(p)
    args = p.parse_args(argv[:cut])
    command = argv[cut + 1 :]
    if not command:
        raise SystemExit("bench_commits: the benchmark command after '--' is empty")
    if args.rounds < 1:
        raise SystemExit("bench_commits: --rounds must be >= 1")
    return args, command


def run_once(tree: Path, command: list[str]) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    proc = subprocess.run([sys.executable, *command], cwd=tree, env=env, capture_output=True,
                          text=True)  # fmt: skip
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise SystemExit(
            f"bench_commits: {' '.join(command)} failed in {tree}:\n" + "\n".join(tail)
        )
    rows = []
    for line in proc.stdout.splitlines():
        line = line.strip()
        if line.startswith("{"):
            rows.append(json.loads(line))
    if not rows:
        raise SystemExit(f"bench_commits: no JSON lines from {' '.join(command)} in {tree}")
    return rows


def field(row: dict, key: str):
    """``row[key]``, where a dotted key reads nested objects (``ms_per_step.new``); None if
    absent."""
    value = row
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value


def name_of(row: dict, labels: list[str], index: int) -> str:
    keys = labels or [k for k in ("part", "config", "method") if k in row]
    return "/".join(str(row[k]) for k in keys if k in row) or f"line {index}"


def summarise(base_runs, new_runs, keys, labels) -> list[dict]:
    out = []
    for i, first in enumerate(new_runs[0]):
        for key in keys:
            b = [float(field(run[i], key)) for run in base_runs if field(run[i], key) is not None]
            n = [float(field(run[i], key)) for run in new_runs if field(run[i], key) is not None]
            if not b or not n:
                continue
            ratios = [x / y for x, y in zip(n, b, strict=True) if y]
            out.append({
                "line": name_of(first, labels, i), "key": key,
                "base_median": statistics.median(b), "new_median": statistics.median(n),
                "ratio_median": statistics.median(ratios) if ratios else float("nan"),
                "ratio_min": min(ratios, default=float("nan")),
                "ratio_max": max(ratios, default=float("nan")),
                "rounds": len(ratios),
            })  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    args, command = parse(argv)
    keep = Path(args.base_dir).resolve() if args.base_dir else None
    base_tree, sha = checkout(args.base, keep)
    base_runs, new_runs = [], []
    try:
        for r in range(args.rounds):
            order = [("base", base_tree), ("new", ROOT)]
            if r % 2:
                order.reverse()
            for side, tree in order:
                rows = run_once(tree, command)
                (base_runs if side == "base" else new_runs).append(rows)
                print(f"round {r + 1}/{args.rounds} {side}: " + ", ".join(
                    f"{k}={field(row, k):.4g}" for row in rows for k in args.key
                    if field(row, k) is not None
                ), file=sys.stderr, flush=True)  # fmt: skip
    finally:
        if keep is None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(base_tree)], capture_output=True)  # fmt: skip
            shutil.rmtree(base_tree.parent, ignore_errors=True)
    summary = summarise(base_runs, new_runs, args.key, args.label)
    script = next((Path(c).stem for c in command if c.endswith(".py")), "command")
    record(args, f"{script.removeprefix('bench_')}_vs_base_commit",
           {"base": sha, "rounds": args.rounds, "results": summary},
           ratio=summary[0]["ratio_median"] if summary else None, precision=None,
           baseline=f"commit {sha[:10]} in alternating rounds (median of the first key's "
           "per-round ratios)")  # fmt: skip
    if args.json:
        print(json.dumps({"base": sha, "command": command, "results": summary}))
        return 0
    print(f"this checkout vs {args.base} ({sha[:10]}), {args.rounds} alternating rounds: "
          f"{' '.join(command)}")  # fmt: skip
    print(f"{'line':<28}{'key':<18}{'base':>11}{'new':>11}{'new/base':>10}  spread")
    for s in summary:
        print(f"{s['line']:<28}{s['key']:<18}{s['base_median']:>11.4g}{s['new_median']:>11.4g}"
              f"{s['ratio_median']:>10.3f}  {s['ratio_min']:.3f}-{s['ratio_max']:.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
