"""Soak benchmark: does a long training run's memory stay flat?

Usage (from the repository root)::

    python benchmarks/bench_soak.py [--minutes 60] [--robots unimal-100/train]
        [--eval-robots unimal-100/train] [--note TEXT] [--quick]

``modumorph train --preset cpu`` runs in this process on the training robots with a step
budget it does not reach; after ``--minutes`` it gets SIGTERM (the clean stop: the last update
is saved). Then ``modumorph evaluate`` runs the trained policy briefly on a large suite (one
short episode per robot). At every training iteration (the trainer's per-iteration log is
wrapped, nothing else) and every ``--eval-every`` seconds of the evaluation, the resident
memory (``VmRSS`` from ``/proc``) of the learner (this process) and of each env worker is
sampled, with the env objects each worker has built so far.

Why the envs built matter: a worker keeps one free compiled env per robot it has run beside
the envs of its slots (at most slots + robots env objects), so its memory rises until it has
drawn every robot; on 100 robots and a slow machine that can take longer than the warm-up.
``envs_built`` counts the compiles (a copy of a robot closed and built again counts again), and
``growth_net_of_envs`` subtracts ``runs.memory.ENV_BYTES`` per env built since the baseline:
an upper bound of what the pool can explain, so growth that remains is what a leak would show.

Growth: the first ``--warmup`` fraction of the training *time* is warm-up (the allocator
reaching its working set, the optimizer's state made, the env pools filling). The baseline is
the median of the samples in the next ``--window`` fraction of the time, the end the median of
the last ``--window`` fraction; by time, since a shared machine's iteration rate varies
several-fold. ``ratio`` = end / baseline per process and ``growth`` = ratio - 1 (the target is
under 0.10). The evaluation is reported by its peak and the same ratio over its own samples.

Writes the curve (``--curve``, CSV: phase, iteration, seconds, then per process its RSS in MB
and, for workers, the envs built) and appends one JSON record to ``--record`` (default
``benchmarks/results/soak.jsonl``).
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHARED_TRAIN = Path("/work/shared/unimals_100/train")
KEYS = ("phase", "iteration", "seconds")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default_robots = str(SHARED_TRAIN) if SHARED_TRAIN.is_dir() else "unimal-100/train"
    p.add_argument("--minutes", type=float, default=60.0, help="training time (default 60)")
    p.add_argument("--robots", default=default_robots, help="training suite")
    p.add_argument("--eval-robots", default=None,
                   help="suite evaluated after training (default: the training suite)")  # fmt: skip
    p.add_argument("--eval-episode-steps", type=int, default=100,
                   help="steps of the one evaluation episode per robot (default 100)")  # fmt: skip
    p.add_argument("--eval-every", type=float, default=2.0, help="seconds between eval samples")
    p.add_argument(
        "--warmup", type=float, default=0.2, help="fraction of the training time that is warm-up"
    )
    p.add_argument("--window", type=float, default=0.1, help="fraction of the time per median")
    p.add_argument("--runs-dir", default=str(Path(tempfile.gettempdir()) / "modumorph-soak"))
    p.add_argument("--curve", default=str(REPO / "benchmarks" / "results" / "soak_curve.csv"))
    p.add_argument("--record", default=str(REPO / "benchmarks" / "results" / "soak.jsonl"))
    p.add_argument("--no-record", action="store_true", help="print only, append no record")
    p.add_argument("--note", default="", help="free text kept in the record (machine load)")
    p.add_argument("--overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="extra config overrides of the training run")  # fmt: skip
    p.add_argument("--quick", action="store_true",
                   help="the embedded suite, to check the script (not a "
                   "measurement; no record)")  # fmt: skip
    return p.parse_args(argv)


# -- processes --------------------------------------------------------------------------------


def rss_mb(pid: int) -> float | None:
    """Resident memory of ``pid`` in MB (``VmRSS``), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children first), from ``/proc/PID/task/*/children``."""
    out, todo = [], [pid]
    while todo:
        parent = todo.pop(0)
        try:
            tasks = os.listdir(f"/proc/{parent}/task")
        except OSError:
            continue
        for tid in tasks:
            try:
                kids = Path(f"/proc/{parent}/task/{tid}/children").read_text().split()
            except OSError:
                continue
            for kid in map(int, kids):
                if kid not in out:
                    out.append(kid)
                    todo.append(kid)
    return out


def cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


# -- phases -----------------------------------------------------------------------------------


def train_phase(argv: list[str], seconds: float, rows: list) -> int:
    """``modumorph train`` in this process until ``seconds`` have passed, sampling after
    every iteration's log; returns the iterations done."""
    from modumorph.commands import main
    from modumorph.training import trainer as trainer_module

    original = trainer_module.Trainer.log
    start = time.monotonic()
    state = {"stopped": False, "iterations": 0}

    def logged(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        now = time.monotonic() - start
        row = {"phase": "train", "iteration": self.iteration, "seconds": round(now, 1),
               "learner": rss_mb(os.getpid())}  # fmt: skip
        for index, proc in enumerate(self.envs._procs):
            row[f"worker{index}"] = rss_mb(proc.pid)
            row[f"worker{index}_envs"] = self.envs._built[index]
        rows.append(row)
        state["iterations"] = self.iteration
        if now >= seconds and not state["stopped"]:
            state["stopped"] = True
            # SIGTERM, the trainer's clean stop (this update is saved): SIGINT is ignored
            # by a process that a shell started in the background
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    trainer_module.Trainer.log = logged
    try:
        code = main(argv)
    finally:
        trainer_module.Trainer.log = original
    if code not in (0, 130):
        raise SystemExit(f"bench_soak: training ended with status {code}")
    return state["iterations"]


def eval_phase(argv: list[str], every: float, rows: list) -> float:
    """``modumorph evaluate`` in this process, sampled every ``every`` seconds (its env
    workers: the fork server's children, numbered in start order)."""
    from modumorph.commands import main

    done = threading.Event()
    start = time.monotonic()
    names: dict[int, str] = {}

    def sample():
        while not done.wait(every):
            row = {"phase": "eval", "iteration": None,
                   "seconds": round(time.monotonic() - start, 1),
                   "learner": rss_mb(os.getpid())}  # fmt: skip
            for pid in descendants(os.getpid()):
                if b"resource_tracker" in cmdline(pid):
                    continue
                if pid not in names:
                    names[pid] = "forkserver" if not names else f"worker{len(names) - 1}"
                if names[pid] != "forkserver":
                    row[names[pid]] = rss_mb(pid)
            rows.append(row)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        code = main(argv)
    finally:
        done.set()
        thread.join()
    if code != 0:
        raise SystemExit(f"bench_soak: evaluation ended with status {code}")
    return time.monotonic() - start


# -- figures ----------------------------------------------------------------------------------


def _names(rows: list[dict]) -> list[str]:
    return sorted({k for r in rows for k in r} - set(KEYS) - {k for r in rows for k in r
                                                             if k.endswith("_envs")})  # fmt: skip


def windows(rows: list[dict], warmup: float, window: float) -> tuple[list[dict], list[dict]]:
    """The samples of the baseline window (``warmup`` to ``warmup + window`` of the phase's
    time) and of the end window (its last ``window``), by time, not by sample count: the
    iteration rate of a shared machine varies several-fold, and a warm-up is a stretch of
    the run, not a number of iterations. Each window holds at least one sample."""
    t0, t1 = rows[0]["seconds"], rows[-1]["seconds"]
    span = max(t1 - t0, 1e-9)
    start = [r for r in rows if warmup <= (r["seconds"] - t0) / span < warmup + window]
    end = [r for r in rows if (r["seconds"] - t0) / span >= 1 - window]
    if not start:
        start = [next((r for r in rows if (r["seconds"] - t0) / span >= warmup), rows[-1])]
    return start, end or rows[-1:]


def growth(rows: list[dict], warmup: float, window: float, env_mb: float = 0.0) -> dict:
    """Per process: baseline and end (MB, medians of a window after the warm-up and at the
    end), ratio end / baseline, and for workers the envs built at both and the ratio net of
    the envs built in between (``env_mb`` each)."""
    out = {}
    for name in _names(rows):
        have = [r for r in rows if r.get(name) is not None]
        if len(have) < 3:
            continue
        start, end = windows(have, warmup, window)
        base = statistics.median(r[name] for r in start)
        last = statistics.median(r[name] for r in end)
        item = {"baseline_mb": round(base, 1), "end_mb": round(last, 1),
                "ratio": round(last / base, 4)}  # fmt: skip
        envs = f"{name}_envs"
        if all(envs in r for r in have):
            built_base = statistics.median(r[envs] for r in start)
            built_end = statistics.median(r[envs] for r in end)
            item["envs_baseline"], item["envs_end"] = built_base, built_end
            net = last - env_mb * (built_end - built_base)
            item["ratio_net_of_envs"] = round(net / base, 4)
        out[name] = item
    return out


def write_curve(path: Path, rows: list[dict]) -> None:
    cols = sorted({k for r in rows for k in r} - set(KEYS))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([*KEYS, *(c if c.endswith("_envs") else f"{c}_mb" for c in cols)])
        for r in rows:
            values = [r.get(c) for c in cols]
            writer.writerow([r["phase"], r["iteration"], r["seconds"]]
                            + [round(v, 1) if isinstance(v, float) else ("" if v is None else v)
                               for v in values])  # fmt: skip


def git_commit() -> str | None:
    from _common import git_commit as commit_of

    return commit_of(REPO)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.quick:
        args.robots, args.no_record = "default", True
    eval_robots = args.eval_robots or args.robots
    commit, started = git_commit(), dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    runs = Path(args.runs_dir)
    runs.mkdir(parents=True, exist_ok=True)
    run = Path(tempfile.mkdtemp(prefix="soak-", dir=runs))
    train_argv = ["train", "--preset", "cpu", "--robots", args.robots, "--out", str(run),
                  "--force", "--no-eval", "--no-progress", "total_steps=1000000000",
                  *args.overrides]  # fmt: skip
    eval_argv = ["evaluate", str(run), "--robots", eval_robots, "--episodes", "1",
                 "--episode-steps", str(args.eval_episode_steps), "--no-progress",
                 "--out", "soak", "--json"]  # fmt: skip
    rows: list[dict] = []
    iterations = train_phase(train_argv, args.minutes * 60, rows)
    eval_seconds = eval_phase(eval_argv, args.eval_every, rows)

    import mujoco
    import torch
    import yaml

    from modumorph.runs.memory import ENV_BYTES

    cfg = yaml.safe_load((run / "config.yaml").read_text())
    env_mb = ENV_BYTES[cfg["task"]] / 2**20
    train_rows = [r for r in rows if r["phase"] == "train"]
    eval_rows = [r for r in rows if r["phase"] == "eval"]
    figures = growth(train_rows, args.warmup, args.window, env_mb)
    eval_figures = growth(eval_rows, args.warmup, args.window)
    eval_peak = {n: round(max(r[n] for r in eval_rows if r.get(n) is not None), 1)
                 for n in _names(eval_rows)}  # fmt: skip
    write_curve(Path(args.curve), rows)
    watched = [n for n in figures if n == "learner" or n.startswith("worker")]
    numbers = {
        "train_minutes": round(train_rows[-1]["seconds"] / 60, 1) if train_rows else 0.0,
        "iterations": iterations,
        "samples": len(train_rows),
        "warmup_samples": sum(
            1 for r in train_rows if r["seconds"] < args.warmup * train_rows[-1]["seconds"]
        ),  # fmt: skip
        "growth": {n: round(figures[n]["ratio"] - 1, 4) for n in watched},
        "growth_net_of_envs": {
            n: round(f["ratio_net_of_envs"] - 1, 4)
            for n, f in figures.items()
            if "ratio_net_of_envs" in f
        },  # fmt: skip
        "envs_built": {
            n: [f["envs_baseline"], f["envs_end"]] for n, f in figures.items() if "envs_end" in f
        },  # fmt: skip
        "env_mb_assumed": round(env_mb, 2),
        "end_mb": {n: figures[n]["end_mb"] for n in watched},
        "eval_seconds": round(eval_seconds, 1),
        "eval_peak_mb": eval_peak,
        "eval_ratio": {n: f["ratio"] for n, f in eval_figures.items()},
    }
    print(f"soak: {iterations} iterations in {numbers['train_minutes']:g} min on {args.robots}, "
          f"then {eval_seconds:.0f} s of evaluation on {eval_robots}")  # fmt: skip
    for name in watched:
        f = figures[name]
        line = (f"  {name:>8}: {f['baseline_mb']:7.1f} MB after warm-up -> {f['end_mb']:7.1f} MB "
                f"at the end, growth {100 * (f['ratio'] - 1):+.1f} %")  # fmt: skip
        if "ratio_net_of_envs" in f:
            line += (f" (envs built {f['envs_baseline']:g} -> {f['envs_end']:g}; net of them "
                     f"{100 * (f['ratio_net_of_envs'] - 1):+.1f} %)")  # fmt: skip
        print(line)
    for name, peak in eval_peak.items():
        ratio = eval_figures.get(name, {}).get("ratio", 1.0)
        print(f"  eval {name:>8}: peak {peak:7.1f} MB, end / baseline {ratio:.3f}")
    print(f"curve: {args.curve}")
    from modumorph.runs.devices import cpu_model, cpu_simd_flags

    model, flags = cpu_model(), cpu_simd_flags()
    record = {
        "what": "soak: resident memory of the learner and each env worker over a long "
        "cpu-preset training run (in-process), then a short evaluation on a large suite",
        "command": " ".join(["python", "benchmarks/bench_soak.py", *(argv or sys.argv[1:])]),
        "train_command": "modumorph " + " ".join(train_argv),
        "eval_command": "modumorph " + " ".join(eval_argv),
        "commit": commit,
        "cpu_model": model,
        "cpu_flags": flags,
        "cores": os.cpu_count(),
        "precision": "bf16" if cfg.get("bf16") else "fp32",
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "date": started,
        "note": args.note,
        "numbers": numbers,
        "baseline": {n: figures[n]["baseline_mb"] for n in watched},
        "ratio": {n: figures[n]["ratio"] for n in watched},
    }
    if not args.no_record:
        path = Path(args.record)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
        print(f"record: {path}")
    else:
        print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
