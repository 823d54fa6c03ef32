"""The ``evaluate`` and ``compare`` subcommands, added to the main CLI by :func:`register`.

Handlers return an exit code and raise ``ModumorphError`` for user errors (the main CLI prints
those as one line and exits 2). Heavy imports happen inside the handlers so that ``--help``
stays instant.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from modumorph.errors import ModumorphError

EVALUATE_USAGE = """\
modumorph evaluate RUN_DIR [--robots DIR] [--episodes N] [--deterministic]
                   [--terminate-on-fall] [--protocol paper|published] [--workers W]
                   [--seed S] [--out NAME] [--json]
modumorph evaluate RUN_DIR --variants DIR [--robots DIR] [...the same options]
modumorph evaluate pretrained:NAME --out DIR [...the same options]"""
COMPARE_USAGE = """\
modumorph compare RUN_DIR [RUN_DIR ...] [--by method] [--eval NAME]
                  [--format md|latex|csv] [--out FILE]"""


def register(subparsers) -> None:
    """Add ``evaluate`` and ``compare`` to the main CLI's subparsers."""
    ev = subparsers.add_parser(
        "evaluate",
        help="zero-shot returns of a trained run on a robot suite or its variants",
        usage=EVALUATE_USAGE,
        description="Run a run's checkpoint zero-shot (frozen normalisers) on every robot of a "
        "suite; write every episode's return to RUN_DIR/evaluation/NAME/ (returns.json, "
        "returns.csv, robots.csv) and print the per-robot table and the suite mean. "
        "Interrupted evaluations continue where they stopped when the same command is rerun. "
        "A shipped controller, pretrained:NAME, is read-only: its files go to --out DIR.",
    )
    ev.add_argument("run_dir", metavar="RUN_DIR",
                    help="a training run directory, or pretrained:NAME")  # fmt: skip
    ev.add_argument("--robots", help="suite dir or default[:test] (default: the run's "
                    "eval_robots, normally the test split of its training suite); with "
                    "--variants: the unvaried robots")  # fmt: skip
    ev.add_argument("--variants", metavar="DIR",
                    help="a `modumorph robots vary` output (kinematics/ and dynamics/)")  # fmt: skip
    ev.add_argument("--protocol", choices=["paper", "published"], default="paper",
                    help="paper: 64 rollouts per robot; published: the published script's "
                    "first episode of each of 32 envs (default: paper)")  # fmt: skip
    ev.add_argument("--episodes", type=int, help="episodes per robot (default: 64 paper, "
                    "32 published)")  # fmt: skip
    ev.add_argument("--deterministic", action="store_true",
                    help="act with the Gaussian's mean (default: sampled actions)")  # fmt: skip
    ev.add_argument("--terminate-on-fall", action="store_true",
                    help="end episodes on falls in every task, as in training (default: the "
                    "published rule, falls waived on ft and vt only)")  # fmt: skip
    ev.add_argument("--seed", type=int, default=1409, help="evaluation seed (default 1409)")
    ev.add_argument("--workers", type=int, help="env worker processes, 0 = in-process "
                    "(default: the run's workers, at most the CPU count)")  # fmt: skip
    ev.add_argument("--episode-steps", type=int, default=1000,
                    help="episode time limit in steps (default 1000, the env's)")  # fmt: skip
    ev.add_argument("--out", metavar="NAME", help="output folder name under RUN_DIR/evaluation "
                    "(default: <suite folder>_<protocol tag>); for pretrained:NAME the output "
                    "folder itself (required)")  # fmt: skip
    ev.add_argument("--no-progress", action="store_true", help="no per-robot progress lines")
    ev.add_argument("--json", action="store_true", help="print only the summary as one JSON "
                    "object on stdout (suite mean, per-robot means, protocol); the rest goes to "
                    "stderr")  # fmt: skip
    ev.set_defaults(handler=run_evaluate)

    cmp = subparsers.add_parser(
        "compare",
        help="table of methods x tasks over seeds, best and Welch's-test ties marked",
        usage=COMPARE_USAGE,
        description="Group runs by method (or any config key) across seeds and by task; each "
        "cell is the mean ± std over seeds of the per-seed suite means. The best per task is "
        "bold; entries not significantly different from it (Welch's t-test) are underlined "
        "(LaTeX), marked † (Markdown) or flagged (CSV).",
    )
    cmp.add_argument("runs", nargs="+", metavar="RUN_DIR", help="training run directories")
    cmp.add_argument("--by", default="method", help="config key to group by (default method)")
    cmp.add_argument("--eval", dest="evaluation", metavar="NAME",
                     help="which evaluation of each run (default: the complete one on the "
                     "run's own test split; ambiguity is an error, never a silent pick)")  # fmt: skip
    cmp.add_argument("--format", choices=["md", "latex", "csv"], default="md")
    cmp.add_argument("--out", metavar="FILE", help="write the table here (default: stdout)")
    cmp.add_argument("--alpha", type=float, default=0.05, help="significance level (0.05)")
    cmp.add_argument("--ddof", type=int, default=0, choices=[0, 1],
                     help="std over seeds: 0 = population (numpy, default), 1 = sample")  # fmt: skip
    cmp.add_argument("--decimals", type=int, help="digits after the point (default: by size)")
    cmp.add_argument("--transpose", action="store_true",
                     help="environments as rows, methods as columns (the paper's orientation)")  # fmt: skip
    cmp.set_defaults(handler=run_compare)


class _Printer:
    """Header and resume count on stdout (stderr with ``--json``, whose stdout is the JSON
    object alone); one progress line per robot on stderr."""

    def __init__(self, show_progress: bool, stream=None):
        self.show_progress = show_progress
        self.stream = stream  # None: stdout at the time of printing
        self.folder = None  # the evaluation running now

    def say(self, text: str) -> None:
        print(text, file=self.stream or sys.stdout, flush=True)

    def start(self, ev) -> None:
        from modumorph.evaluation.evaluate import format_header
        from modumorph.evaluation.unseen import overlap_warning

        self.folder = ev.path
        self.say(format_header(ev))
        warning = overlap_warning(ev.identity) if ev.identity is not None else None
        if warning is not None:  # on stderr, before the first episode
            print(f"modumorph: {warning}", file=sys.stderr, flush=True)
        done = len(ev.results)
        if done:
            self.say(f"  resuming: {done} of {len(ev.names)} robots already evaluated")

    def robot(self, done: int, total: int, result) -> None:
        if self.show_progress:
            print(f"[{done}/{total}] {result.name}: mean {result.mean:.2f} over "
                  f"{len(result.returns)} episodes", file=sys.stderr, flush=True)  # fmt: skip


def _workers(args, cfg) -> int:
    workers = cfg.workers if args.workers is None else args.workers
    if workers < 0:
        raise ModumorphError(f"--workers: expected 0 or more, got {workers}")
    from modumorph.envs.vector import usable_cpus  # (the CPUs this process may use, not all)

    return min(workers, usable_cpus()) if args.workers is None else workers


def run_evaluate(args) -> int:
    from modumorph.evaluation.loading import load_run_policy
    from modumorph.evaluation.zero_shot import make_protocol
    from modumorph.runs.pretrained import is_pretrained, resolve_pretrained

    if args.episodes is not None and args.episodes < 1:
        raise ModumorphError(f"--episodes: expected a positive number, got {args.episodes}")
    if is_pretrained(args.run_dir):  # its folder is read-only: everything goes to --out
        resolve_pretrained(args.run_dir)
        if not args.out:
            raise ModumorphError(f"{args.run_dir}: a pretrained controller is read-only; pass "
                                 "--out DIR for the evaluation files")  # fmt: skip
        if Path(args.out).exists() and not Path(args.out).is_dir():
            raise ModumorphError(f"--out {args.out}: exists and is not a folder")
    elif args.out is not None and (
        not args.out.strip() or Path(args.out).is_absolute() or ".." in Path(args.out).parts
    ):
        raise ModumorphError(
            f"--out: expected a folder name under RUN_DIR/evaluation, got {args.out!r}"
        )
    if args.variants:  # check the folder before loading anything heavy
        from modumorph.evaluation.variants import open_variants

        open_variants(args.variants)
    loaded = load_run_policy(args.run_dir)
    protocol = make_protocol(
        args.protocol, args.episodes, args.deterministic, args.terminate_on_fall, args.seed,
        args.episode_steps,
    )  # fmt: skip
    workers = _workers(args, loaded.config)
    printer = _Printer(not args.no_progress, sys.stderr if args.json else None)
    try:
        return _evaluate(args, loaded, protocol, workers, printer)
    except KeyboardInterrupt:
        where = f" in {printer.folder}" if printer.folder else ""
        print(f"interrupted; finished robots are saved{where}; rerun the same command to "
              "continue", file=sys.stderr)  # fmt: skip
        return 130


def _evaluate(args, loaded, protocol, workers: int, printer: _Printer) -> int:
    from modumorph.evaluation.evaluate import evaluate_run, format_table
    from modumorph.robots.suites import (
        BENCHMARK,
        DOWNLOAD_COMMAND,
        held_out_split,
        resolve_suite,
    )

    out = args.out
    if loaded.pretrained:  # read-only: the evaluation folder is --out itself
        target = Path(args.out).resolve()
        loaded.evaluation_root, out = target.parent, target.name
    if args.variants:
        from modumorph.evaluation.variants import evaluate_variants, format_report

        report = evaluate_variants(loaded, args.variants, protocol, workers, args.robots,
                                   out, printer)  # fmt: skip
        for group, ev in report.evaluations.items():
            printer.say(f"{group}: suite mean {ev.suite_mean:.2f} over {len(ev.names)} robots")
        printer.say(format_report(report))
        if args.json:
            groups = {group: json_summary(ev) for group, ev in report.evaluations.items()}
            print(json.dumps({"run": loaded.label, "variants": groups}))
        return 0
    from modumorph.runs.resolve import eval_suite_spec

    # a shipped controller: the held-out split of its training suite, wherever it trained
    default = held_out_split(loaded.config.robots) if loaded.pretrained else None
    spec = args.robots or default or eval_suite_spec(loaded.config)
    if not spec:
        cfg = loaded.config
        why = "has no eval_robots" if cfg.eval_robots is None else (
            f"trained on {cfg.robots}, which has no test split"
        )  # fmt: skip
        raise ModumorphError(f"{loaded.label}: the run {why}; pass --robots DIR")
    try:
        suite = resolve_suite(spec)
    except ModumorphError:
        if not loaded.pretrained or args.robots:
            raise
        how = f" or run: {DOWNLOAD_COMMAND}" if spec.startswith(BENCHMARK) else ""
        raise ModumorphError(f"{loaded.label}: its held-out robots {spec} are not installed "
                             f"here; pass --robots DIR (e.g. --robots default:test){how}") from None  # fmt: skip
    ev = evaluate_run(loaded, suite, protocol, workers, out, progress=printer)
    printer.say(format_table(ev))
    printer.say(f"wrote {ev.path}/returns.json, returns.csv, robots.csv")
    if args.json:
        print(json.dumps({"run": loaded.label, **json_summary(ev)}))
    return 0


def json_summary(ev) -> dict:
    """What ``evaluate --json`` prints for one evaluation: the suite mean (the mean of the
    per-robot means) with its spread over robots, every robot's mean, and the protocol; the
    episodes themselves are in the evaluation's returns.json."""
    full = ev.to_json()
    return {
        "suite": full.get("suite"),
        "task": full.get("task"),
        "method": full.get("method"),
        "checkpoint": full.get("checkpoint"),
        "protocol": full.get("protocol"),
        "num_robots": full["num_robots"],
        "complete": full["complete"],
        "suite_mean": full["suite_mean"],
        "suite_std_over_robots": full["suite_std_over_robots"],
        "suite_mean_distinct_unseen": full.get("suite_mean_distinct_unseen"),
        "num_distinct_unseen": full.get("num_distinct_unseen"),
        "robot_means": {name: r["mean"] for name, r in full["robots"].items()},
        "evaluation": str(ev.path),
    }


def run_compare(args) -> int:
    from modumorph.evaluation.compare import compare_runs
    from modumorph.evaluation.compare_formats import render
    from modumorph.fileio import write_text_atomic

    if not 0 < args.alpha < 1:
        raise ModumorphError(f"--alpha: expected a level in (0, 1), got {args.alpha}")
    table = compare_runs(args.runs, args.by, args.evaluation, args.alpha, args.ddof)
    text = render(table, args.format, args.decimals, args.transpose)
    if args.out:
        write_text_atomic(Path(args.out), text)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        print(text, end="")
    return 0
