"""Soak benchmark: does a long training run's memory stay flat?

Usage (from the repository root)::

    python benchmarks/bench_soak.py [--minutes 60] [--robots unimal-100/train]
        [--eval-robots unimal-100/train] [--note TEXT] [--quick]

``modumorph train --preset cpu`` runs as a subprocess on the training robots with a step
budget it does not reach; after ``--minutes`` it gets SIGINT (the clean stop: the last update
is saved). Then ``modumorph evaluate`` runs the trained policy briefly on a large suite (one
short episode per robot). At every training iteration (a new row in the run's
``metrics.jsonl``) and every ``--eval-every`` seconds of the evaluation, the resident memory
(``VmRSS`` from ``/proc``) of the learner and of each of its processes is sampled: the
multiprocessing fork server, its resource tracker and the env workers (children of the fork
server, numbered in start order).

Growth: the first ``--warmup`` fraction of the training samples is warm-up (the allocator
reaching its working set, every robot compiled in every worker, the optimizer's state made).
The baseline is the median of the next ``--window`` fraction of samples, the end the median
of the last ``--window`` fraction; ``ratio`` = end / baseline per process and ``growth`` =
ratio - 1 (the target is under 0.10). The evaluation is reported by its peak and the same
ratio over its own samples.

Writes the curve (``--curve``, CSV: phase, iteration, seconds, then one RSS column in MB per
process) and appends one JSON record to ``--record`` (default ``benchmarks/results/soak.jsonl``).
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SHARED_TRAIN = Path("/work/shared/unimals_100/train")
FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile")
PAGE_MB = 1 / 1024  # VmRSS is in kB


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
    p.add_argument("--warmup", type=float, default=0.2, help="fraction of samples that is warm-up")
    p.add_argument("--window", type=float, default=0.1, help="fraction of samples per median")
    p.add_argument("--runs-dir", default=str(Path(tempfile.gettempdir()) / "modumorph-soak"))
    p.add_argument("--curve", default=str(REPO / "benchmarks" / "results" / "soak_curve.csv"))
    p.add_argument("--record", default=str(REPO / "benchmarks" / "results" / "soak.jsonl"))
    p.add_argument("--no-record", action="store_true", help="print only, append no record")
    p.add_argument("--note", default="", help="free text kept in the record (machine load)")
    p.add_argument("--overrides", nargs="*", default=[], metavar="KEY=VALUE",
                   help="extra config overrides of the training run")  # fmt: skip
    p.add_argument("--quick", action="store_true",
                   help="about a minute on the embedded suite to check the script (not a "
                   "measurement; no record)")  # fmt: skip
    return p.parse_args(argv)


# -- processes --------------------------------------------------------------------------------


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * PAGE_MB
    except (OSError, ValueError):
        return None
    return None


def _children(pid: int) -> list[int]:
    out = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            out += [int(c) for c in Path(f"/proc/{pid}/task/{tid}/children").read_text().split()]
        except OSError:
            pass
    return sorted(set(out))


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


class ProcessTree:
    """Names the processes under a root pid, stably across samples: ``root``, ``forkserver``,
    ``resource_tracker``, and ``worker0``... for the fork server's children in start order
    (a worker that is replaced gets the next number)."""

    def __init__(self, root: int, root_name: str):
        self.root = root
        self.root_name = root_name
        self.names: dict[int, str] = {root: root_name}
        self._workers = 0

    def sample(self) -> dict[str, float]:
        for child in _children(self.root):
            if child in self.names:
                continue
            cmd = _cmdline(child)
            if "resource_tracker" in cmd:
                self.names[child] = "resource_tracker"
            elif "forkserver" in cmd:
                self.names[child] = "forkserver"
            else:
                self.names[child] = f"{self.root_name}_child{child}"
        for pid, name in list(self.names.items()):
            if name != "forkserver":
                continue
            for worker in _children(pid):
                if worker not in self.names:
                    self.names[worker] = f"worker{self._workers}"
                    self._workers += 1
        out = {}
        for pid, name in self.names.items():
            rss = _rss_mb(pid)
            if rss is not None:
                out[name] = rss
        return out


# -- phases -----------------------------------------------------------------------------------


def _count_lines(path: Path) -> int:
    try:
        with open(path, "rb") as fh:
            return sum(1 for line in fh if line.endswith(b"\n"))
    except OSError:
        return 0


def train_phase(cmd: list[str], run: Path, seconds: float, rows: list) -> int:
    """Train until ``seconds`` have passed, sampling at every new iteration; returns the
    iterations done."""
    proc = subprocess.Popen(cmd, cwd=REPO)
    tree = ProcessTree(proc.pid, "learner")
    start, seen, stopped = time.monotonic(), 0, False
    try:
        while proc.poll() is None:
            time.sleep(0.5)
            now = time.monotonic() - start
            if not stopped and now >= seconds:
                proc.send_signal(signal.SIGINT)
                stopped = True
            done = _count_lines(run / "metrics.jsonl")
            if done > seen:
                seen = done
                rows.append({"phase": "train", "iteration": done, "seconds": round(now, 1),
                             **tree.sample()})  # fmt: skip
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode not in (0, 130):
        raise SystemExit(f"bench_soak: training ended with status {proc.returncode}")
    return seen


def eval_phase(cmd: list[str], every: float, rows: list) -> float:
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL)
    tree = ProcessTree(proc.pid, "evaluator")
    start = time.monotonic()
    while proc.poll() is None:
        rows.append({"phase": "eval", "iteration": None,
                     "seconds": round(time.monotonic() - start, 1), **tree.sample()})  # fmt: skip
        time.sleep(every)
    if proc.returncode != 0:
        raise SystemExit(f"bench_soak: evaluation ended with status {proc.returncode}")
    return time.monotonic() - start


# -- figures ----------------------------------------------------------------------------------


def growth(rows: list[dict], warmup: float, window: float) -> tuple[dict, dict, dict]:
    """Per process: the post-warm-up baseline (MB), the end (MB) and end / baseline."""
    names = sorted({k for r in rows for k in r} - {"phase", "iteration", "seconds"})
    baseline, end, ratio = {}, {}, {}
    for name in names:
        values = [r[name] for r in rows if name in r]
        if len(values) < 3:
            continue
        skip = int(len(values) * warmup)
        width = max(1, int(len(values) * window))
        base = statistics.median(values[skip : skip + width])
        last = statistics.median(values[-width:])
        baseline[name], end[name] = round(base, 1), round(last, 1)
        ratio[name] = round(last / base, 4)
    return baseline, end, ratio


def write_curve(path: Path, rows: list[dict]) -> None:
    names = sorted({k for r in rows for k in r} - {"phase", "iteration", "seconds"})
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["phase", "iteration", "seconds"] + [f"{n}_mb" for n in names])
        for r in rows:
            writer.writerow([r["phase"], r["iteration"], r["seconds"]]
                            + [round(r[n], 1) if n in r else "" for n in names])  # fmt: skip


def git_commit() -> str | None:
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain",
                                "--untracked-files=no"], check=True, capture_output=True,
                               text=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{head}+dirty" if dirty else head


def cpu_info() -> tuple[str, list[str]]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor(), []
    model = next((line.split(":", 1)[1].strip() for line in text.splitlines()
                  if line.startswith("model name")), platform.processor())  # fmt: skip
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines()
                  if line.startswith("flags")), [])  # fmt: skip
    return model, [f for f in FLAGS if f in flags]


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.quick:
        args.minutes, args.robots, args.no_record = min(args.minutes, 1.0), "default", True
    eval_robots = args.eval_robots or args.robots
    commit, started = git_commit(), dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    runs = Path(args.runs_dir)
    runs.mkdir(parents=True, exist_ok=True)
    run = Path(tempfile.mkdtemp(prefix="soak-", dir=runs))
    py = [sys.executable, "-m", "modumorph"]
    train_cmd = py + ["train", "--preset", "cpu", "--robots", args.robots, "--out", str(run),
                      "--force", "--no-eval", "--no-progress", "total_steps=1000000000",
                      *args.overrides]  # fmt: skip
    eval_cmd = py + ["evaluate", str(run), "--robots", eval_robots, "--episodes", "1",
                     "--episode-steps", str(args.eval_episode_steps), "--no-progress",
                     "--out", "soak"]  # fmt: skip
    rows: list[dict] = []
    iterations = train_phase(train_cmd, run, args.minutes * 60, rows)
    eval_seconds = eval_phase(eval_cmd, args.eval_every, rows)
    train_rows = [r for r in rows if r["phase"] == "train"]
    eval_rows = [r for r in rows if r["phase"] == "eval"]
    baseline, end, ratio = growth(train_rows, args.warmup, args.window)
    _, _, eval_ratio = growth(eval_rows, args.warmup, args.window)
    eval_peak = {k: round(max(r[k] for r in eval_rows if k in r), 1)
                 for k in sorted({k for r in eval_rows for k in r}
                                 - {"phase", "iteration", "seconds"})}  # fmt: skip
    write_curve(Path(args.curve), rows)
    precision = "fp32"
    config = run / "config.yaml"
    if config.is_file():
        import yaml

        precision = "bf16" if yaml.safe_load(config.read_text()).get("bf16") else "fp32"
    numbers = {
        "train_minutes": args.minutes,
        "iterations": iterations,
        "samples": len(train_rows),
        "warmup_samples": int(len(train_rows) * args.warmup),
        "end_mb": end,
        "growth": {k: round(v - 1, 4) for k, v in ratio.items()},
        "max_growth_learner_and_workers": round(
            max(
                (v - 1 for k, v in ratio.items() if k == "learner" or k.startswith("worker")),
                default=float("nan"),
            ),
            4,
        ),  # fmt: skip
        "eval_seconds": round(eval_seconds, 1),
        "eval_peak_mb": eval_peak,
        "eval_ratio": eval_ratio,
    }
    print(f"soak: {iterations} iterations in {args.minutes:g} min on {args.robots}, "
          f"then {eval_seconds:.0f} s of evaluation on {eval_robots}")  # fmt: skip
    for name in sorted(ratio):
        print(f"  {name:>18}: {baseline[name]:8.1f} MB after warm-up -> {end[name]:8.1f} MB "
              f"at the end, growth {100 * (ratio[name] - 1):+.1f} %")  # fmt: skip
    for name, peak in eval_peak.items():
        print(
            f"  eval {name:>13}: peak {peak:8.1f} MB, end / baseline {eval_ratio.get(name, 1):.3f}"
        )
    print(f"curve: {args.curve}")
    import mujoco
    import torch

    model, flags = cpu_info()
    record = {
        "what": "soak: resident memory of the learner and env workers over a long cpu-preset "
        "training run, then a short evaluation on a large suite",
        "command": " ".join(["python", "benchmarks/bench_soak.py", *(argv or sys.argv[1:])]),
        "train_command": " ".join(train_cmd[2:]),
        "eval_command": " ".join(eval_cmd[2:]),
        "commit": commit,
        "cpu_model": model,
        "cpu_flags": flags,
        "cores": os.cpu_count(),
        "precision": precision,
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "date": started,
        "note": args.note,
        "numbers": numbers,
        "baseline": baseline,
        "ratio": ratio,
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
