"""Distributed training speed: 1 rank x 2 env workers against 2 ranks x 1 env worker.

Usage (from the repository root)::

    python benchmarks/bench_distributed.py [--iterations 8] [--skip 2] [--rounds 2] [--json]

Both layouts run the real ``modumorph train --preset cpu`` command (task ft, the embedded
default suite of 100 generated robots, seed 1409, no evaluation) for the same number of
iterations of the **same global batch**: 16 envs x 256 steps, minibatch 1024, 3 epochs. The
2-rank run is launched with ``torchrun --standalone --nproc-per-node 2`` and
``global_batch=true``, so each rank steps 8 envs and uses minibatches of 512 while the
gradients are averaged: the algorithm is the 1-rank one. Both use the same precision (the
cpu preset's bf16 choice, or ``--bf16 on|off``).

Each run's steps/s is the median of its per-iteration ``steps_per_s`` (rank 0's metrics,
global samples over iteration wall time) after the first ``--skip`` iterations (robots are
compiled lazily as they are first drawn). Layouts alternate within every round so that both
see the same background load. The printed ratio is the *scaling efficiency* on this machine:
2-rank steps/s over 1-rank steps/s with the same cores (1.0 = no cost for going
distributed).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import add_record_flag, record

BATCH = 16 * 256


def run_layout(ranks: int, iterations: int, out: Path, bf16: str | None) -> dict:
    args = ["train", "--preset", "cpu", "--out", str(out), "--force", "--no-eval",
            "--no-progress", f"total_steps={iterations * BATCH}"]  # fmt: skip
    if bf16 is not None:
        args.append(f"bf16={'true' if bf16 == 'on' else 'false'}")
    if ranks == 1:
        cmd = [sys.executable, "-m", "modumorph", *args, "workers=2"]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               "--nproc-per-node", str(ranks), "-m", "modumorph", *args,
               "workers=1", "global_batch=true"]  # fmt: skip
    # Neither layout inherits a thread limit: one rank uses torch's default (all cores), each
    # of K ranks sets cores / K itself (torchrun would otherwise export OMP_NUM_THREADS=1).
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {"rows": rows, "wall_s": wall}


def summarise(rows: list[dict], skip: int) -> dict:
    steady = rows[skip:] or rows
    col = lambda name: [float(r[name]) for r in steady]  # noqa: E731
    return {
        "steps_per_s": statistics.median(col("steps_per_s")),
        "time_sim": statistics.median(col("time_sim")),
        "time_inference": statistics.median(col("time_inference")),
        "time_update": statistics.median(col("time_update")),
        "final_mean_return": float(rows[-1]["mean_return"]),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iterations", type=int, default=8)
    p.add_argument("--skip", type=int, default=2, help="warm-up iterations left out")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--bf16", choices=["on", "off"], default=None)
    p.add_argument("--json", action="store_true")
    add_record_flag(p)
    a = p.parse_args(argv)
    results: dict[str, list[dict]] = {"1x2": [], "2x1": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.rounds):
            for name, ranks in (("1x2", 1), ("2x1", 2)):
                run = run_layout(ranks, a.iterations, Path(tmp) / f"{name}_{r}", a.bf16)
                results[name].append({**summarise(run["rows"], a.skip), "wall_s": run["wall_s"]})
    best = {k: max(v, key=lambda x: x["steps_per_s"]) for k, v in results.items()}
    med = {k: statistics.median(x["steps_per_s"] for x in v) for k, v in results.items()}
    out = {
        "one_rank_two_workers_steps_per_s": med["1x2"],
        "two_ranks_one_worker_steps_per_s": med["2x1"],
        "ratio": med["2x1"] / med["1x2"],
        "cores": len(os.sched_getaffinity(0)),
        "global_batch": BATCH,
        "iterations": a.iterations,
        "runs": results,
    }
    numbers = {k: v for k, v in out.items() if k != "runs"}
    numbers["round_ratios"] = [t["steps_per_s"] / o["steps_per_s"]
                               for o, t in zip(results["1x2"], results["2x1"], strict=True)]  # fmt: skip
    record(a, "distributed_two_ranks_vs_one", numbers, ratio=out["ratio"],
           baseline="1 rank x 2 env workers on the same cores, same global batch, same run",
           precision={"on": "bf16", "off": "fp32"}.get(a.bf16, "cpu preset"))  # fmt: skip
    if a.json:
        print(json.dumps(out))
        return 0
    print(f"cpu preset, global batch {BATCH}, {a.iterations} iterations (first {a.skip} "
          f"left out), {a.rounds} rounds, {out['cores']} cores")  # fmt: skip
    for name, label in (("1x2", "1 rank x 2 workers"), ("2x1", "2 ranks x 1 worker")):
        b = best[name]
        print(f"  {label:<20} {med[name]:8.0f} steps/s (median of rounds; best round: sim "
              f"{b['time_sim']:.2f} s, inference {b['time_inference']:.2f} s, update "
              f"{b['time_update']:.2f} s per iteration; wall {b['wall_s']:.0f} s)")  # fmt: skip
    print(f"  scaling efficiency (2 ranks / 1 rank, same cores): {out['ratio']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
