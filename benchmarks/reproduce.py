"""The study: a resumable grid of training runs and their zero-shot evaluation, with the
paper's table, training curves and a machine-readable summary written as small files.

    python benchmarks/reproduce.py run --out runs/study --docs docs/reproduction \\
        --methods modumorph metamorph-star --seeds 1409 1410 1411 --steps 5000000
    python benchmarks/reproduce.py status --out runs/study
    python benchmarks/reproduce.py collect --out runs/study

``run`` trains each run of the grid in turn (``modumorph train --no-eval``), evaluates it
zero-shot on the test robots (``modumorph evaluate``), and after every finished run copies a
light record (config, metrics, evaluation; no checkpoint) into ``--docs`` and rebuilds the
table, curves and ``summary.json`` there. Stop it at any time (Ctrl-C, kill): the next
``run`` with the same ``--out`` resumes the run it was in from its last checkpoint. On another
machine, with only the committed ``--docs`` folder, ``run`` skips every run recorded there
as done and starts the others afresh.

The grid is saved as ``study.json`` in ``--out`` (and in ``--docs``); a later ``run`` with a
different grid is refused. Extra ``KEY=VALUE`` arguments are passed to every ``train``.

``run --parallel K`` trains K runs of the grid at once, each with 1/K of the CPUs as env
workers and torch threads (unless the grid sets them), and writes each run's output to
``--out/logs/<run>.log``. On 2 cores, two runs with one worker and one thread each train
about 1.25x the env steps per second of one run with both: one run's inference or update
fills the core that the other's simulation leaves idle. How a run is trained does not
change what it trains; ``K`` is not part of the grid.

A Ctrl-C or a SIGTERM of the driver reaches every training it started; each saves its
checkpoint and exits, and the driver waits for them before it exits (it never kills one).
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import dataclasses
import json
import re
import shutil
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

EVAL_NAME = "study_test"
OVERRIDE = re.compile(r"[A-Za-z_][\w.]*=")  # a train override, KEY=VALUE
# The paper's zero-shot table (test robots, 100M steps for FT, 3 seeds).
PAPER_FT = {
    "metamorph": (1384, 62),
    "metamorph-star": (1266, 105),
    "fa": (1439, 27),
    "hn": (1259, 112),
    "modumorph": (1490, 59),
}
RECORD_FILES = ("config.yaml", "metrics.csv")
EVAL_FILES = ("returns.json", "returns.csv", "robots.csv")


@dataclass(frozen=True)
class Study:
    """The grid. Every run shares everything but its method and seed."""

    task: str = "ft"
    methods: tuple[str, ...] = ("modumorph", "metamorph-star")
    seeds: tuple[int, ...] = (1409, 1410, 1411)
    steps: int = 5_000_000
    robots: str = "unimal-100/train"
    test_robots: str = "unimal-100/test"
    episodes: int = 8
    preset: str = "cpu"
    overrides: tuple[str, ...] = field(default_factory=tuple)

    def runs(self) -> list[tuple[str, str, int]]:
        """(name, method, seed) in the order they are trained: seed-major, so that an
        interrupted study has every method at the same number of seeds."""
        return [(f"{m}-s{s}", m, s) for s in self.seeds for m in self.methods]

    def override_keys(self) -> set[str]:
        """The config fields the grid's KEY=VALUE overrides set."""
        return {o.split("=", 1)[0] for o in self.overrides}


def fail(message: str) -> None:
    print(f"reproduce: error: {message}", file=sys.stderr)
    raise SystemExit(2)


class RunStopped(Exception):
    """A training or evaluation of the grid exited before it finished (the message says
    which, and how to go on)."""


@dataclass(frozen=True)
class Slots:
    """How the runs share the machine: ``parallel`` runs at once, ``cpus`` CPUs each."""

    parallel: int = 1
    cpus: int = 1

    def train_overrides(self, study: Study) -> tuple[str, ...]:
        """workers and torch_threads for one run's share, where the grid leaves them."""
        if self.parallel == 1:
            return ()
        given = study.override_keys()
        return tuple(f"{k}={self.cpus}" for k in ("workers", "torch_threads") if k not in given)

    def eval_options(self, study: Study) -> tuple[str, ...]:
        if self.parallel == 1 or "workers" in study.override_keys():
            return ()
        return ("--workers", str(self.cpus))


class Children:
    """The modumorph commands running now, so that a SIGTERM of the driver reaches them and
    no new one starts after a stop."""

    def __init__(self) -> None:
        self._live: set[subprocess.Popen] = set()
        self._lock = threading.Lock()
        self.print_lock = threading.Lock()
        self.stopping = threading.Event()

    def run(self, cmd: list[str], log: Path | None) -> int:
        """Run ``cmd`` to its end and return its exit status. Called from the grid's worker
        threads, so a Ctrl-C (which reaches the child too: same process group) never
        interrupts this wait; the main thread notes it (``run_grid``)."""
        if self.stopping.is_set():
            return 130
        out = open(log, "a") if log is not None else None  # noqa: SIM115 (closed below)
        proc = None
        try:
            with self._lock:
                proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT if out else None)
                self._live.add(proc)
            return proc.wait()
        finally:
            if proc is not None:
                with self._lock:
                    self._live.discard(proc)
            if out is not None:
                out.close()

    def terminate(self, signum=None, frame=None) -> None:
        """Stop: no new command starts, and each running one gets SIGTERM (it saves)."""
        self.stopping.set()
        with self._lock:
            for proc in self._live:
                proc.send_signal(signal.SIGTERM)


CHILDREN = Children()


def load_or_save_study(out: Path, docs: Path, asked: Study | None) -> Study:
    """The study of ``out`` (or of ``docs``), checked against the one asked for."""
    for where in (out / "study.json", docs / "study.json"):
        if where.is_file():
            data = json.loads(where.read_text())
            saved = Study(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})
            if asked is not None and asked != saved:
                fail(f"{where} holds another grid ({saved}); use another --out/--docs")
            break
    else:
        if asked is None:
            fail(f"{out}: no study.json; start the study with its grid options")
        saved = asked
    for where in (out, docs):
        where.mkdir(parents=True, exist_ok=True)
        (where / "study.json").write_text(json.dumps(dataclasses.asdict(saved), indent=1) + "\n")
    return saved


def modumorph(*args: str, log: Path | None = None) -> int:
    """Run one modumorph command in this Python (its output to ``log`` when given); its exit
    status."""
    cmd = [sys.executable, "-m", "modumorph", *args]
    with CHILDREN.print_lock:  # whole lines, also when runs start side by side
        print("+", " ".join(cmd), flush=True)
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
    return CHILDREN.run(cmd, log)


def is_recorded(docs: Path, name: str) -> bool:
    returns = docs / "runs" / name / "evaluation" / EVAL_NAME / "returns.json"
    if not returns.is_file():
        return False
    return bool(json.loads(returns.read_text()).get("complete"))


def run_one(study: Study, out: Path, docs: Path, name: str, method: str, seed: int,
            slots: Slots = Slots()) -> None:  # fmt: skip
    """Train (or resume) one run, evaluate it, and record it in ``docs``."""
    run = out / "runs" / name
    log = out / "logs" / f"{name}.log" if slots.parallel > 1 else None
    share = slots.train_overrides(study)
    trained = run / "study_trained"
    if not trained.is_file():
        if (run / "checkpoint.pt").is_file():
            code = modumorph("train", "--resume", str(run), "--no-progress", *share, log=log)
        else:
            code = modumorph(
                "train", "--preset", study.preset, "--task", study.task, "--method", method,
                "--robots", study.robots, "--steps", str(study.steps), "--seed", str(seed),
                "--out", str(run), "--force", "--no-eval", "--no-progress", *study.overrides,
                *share, log=log,
            )  # fmt: skip
        if code != 0:
            raise RunStopped(f"training {name} stopped (exit {code}); rerun the same command "
                             "to continue")  # fmt: skip
        trained.write_text("ok\n")
    code = modumorph(
        "evaluate", str(run), "--robots", study.test_robots, "--episodes", str(study.episodes),
        "--out", EVAL_NAME, "--no-progress", *slots.eval_options(study), log=log,
    )  # fmt: skip
    if code != 0:
        raise RunStopped(f"evaluating {name} stopped (exit {code}); rerun the same command to "
                         "continue")  # fmt: skip
    record(run, docs / "runs" / name)


def run_grid(study: Study, out: Path, docs: Path, slots: Slots) -> None:
    """Every run not yet recorded, ``slots.parallel`` at a time in grid order; the records
    in ``docs`` are rebuilt after each finished run. The first stopped run stops the grid:
    no new run starts, the running ones go on to their end, then the driver fails."""
    todo = []
    for name, method, seed in study.runs():
        if is_recorded(docs, name):
            print(f"{name}: done (recorded in {docs})")
        else:
            todo.append((name, method, seed))
    errors: list[str] = []
    with futures.ThreadPoolExecutor(max_workers=slots.parallel) as pool:
        queue = iter(todo)
        running: dict[futures.Future, str] = {}

        def start_next() -> None:
            nxt = next(queue, None)
            if nxt is not None and not CHILDREN.stopping.is_set():
                running[pool.submit(run_one, study, out, docs, *nxt, slots)] = nxt[0]

        for _ in range(slots.parallel):
            start_next()
        while running:
            try:
                finished, _ = futures.wait(running, return_when=futures.FIRST_COMPLETED)
            except KeyboardInterrupt:  # the trainings got it too; wait while they save
                CHILDREN.stopping.set()
                continue
            for fut in finished:
                running.pop(fut)
                try:
                    fut.result()
                except RunStopped as stop:
                    errors.append(str(stop))
                    CHILDREN.stopping.set()
                    continue
                collect(study, docs)
                start_next()
    if errors:
        fail("; ".join(errors))


def in_progress(run: Path, steps: int) -> str:
    """How far a started run is, from its logged curve (the checkpoint may be up to one
    checkpoint interval behind it)."""
    from modumorph.errors import ModumorphError
    from modumorph.evaluation import figures

    try:
        logged = figures.read_curve(run).env_steps
    except ModumorphError:  # no config or metrics yet: the checkpoint alone says it started
        logged = ()
    if not len(logged):
        return "in progress (resumes from its checkpoint)"

    def amount(n: int) -> str:
        return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n:,}"

    return (f"in progress: {amount(int(logged[-1]))} of {amount(steps)} env steps logged "
            "(resumes from its checkpoint)")  # fmt: skip


def record(run: Path, dest: Path) -> None:
    """The light copy of a finished run that compare/figures read: no checkpoint."""
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "evaluation" / EVAL_NAME).mkdir(parents=True)
    for f in RECORD_FILES:
        shutil.copy2(run / f, tmp / f)
    for f in EVAL_FILES:
        src = run / "evaluation" / EVAL_NAME / f
        if src.is_file():
            shutil.copy2(src, tmp / "evaluation" / EVAL_NAME / f)
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)


def collect(study: Study, docs: Path) -> None:
    """Rebuild summary.json, the tables and the curves from the records in ``docs``."""
    from modumorph.evaluation import compare, figures

    done = [(n, m, s) for n, m, s in study.runs() if is_recorded(docs, n)]
    summary = []
    for name, method, seed in done:
        rec = docs / "runs" / name
        curve = figures.read_curve(rec)
        # mean training return over the last 10 % of iterations: per robot (each robot's
        # last 10 episodes, then the mean over robots) where logged, as the paper's curves
        final = curve.final_level()
        steps = int(curve.env_steps[-1]) if curve.env_steps.size else 0
        ev = json.loads((rec / "evaluation" / EVAL_NAME / "returns.json").read_text())
        summary.append({
            "run": name, "method": method, "seed": seed, "task": study.task,
            "env_steps": steps, "train_return_final": final,
            "train_return_final_of": "robots" if curve.per_robot else "episodes",
            "train_return_final_per_episode": figures.last_fraction_mean(curve.mean_return),
            "train_length_final": figures.last_fraction_mean(curve.training_length),
            "train_fall_fraction_final": figures.last_fraction_mean(curve.training_falls),
            "zero_shot_mean": ev["suite_mean"], "zero_shot_robots": ev["num_robots"],
            "episodes_per_robot": study.episodes,
        })  # fmt: skip
    (docs / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()  # fmt: skip
    lines = [f"# Study status (commit {commit or 'unknown'})", ""]
    for name, _, _ in study.runs():
        lines.append(f"- {name}: {'done' if is_recorded(docs, name) else 'to do'}")
    (docs / "status.md").write_text("\n".join(lines) + "\n")
    if not done:
        return
    recs = [docs / "runs" / n for n, _, _ in done]
    table = compare.compare_runs(recs, by="method", evaluation=EVAL_NAME)
    (docs / "table.md").write_text(
        compare.to_markdown(table, transpose=True) + paper_rows(study, table)
        + welch_note(summary)
    )  # fmt: skip
    (docs / "table.tex").write_text(compare.to_latex(table, transpose=True))
    figures.plot_training_curves([figures.read_curve(r) for r in recs], docs / "curves",
                                 title=f"{study.task}: {study.steps:,} steps per run")  # fmt: skip


def paper_rows(study: Study, table) -> str:
    from modumorph.evaluation import compare

    if study.task != "ft":
        return ""
    cols = table.groups
    head = "| | " + " | ".join(compare.label("method", g) for g in cols) + " |"
    row = "| FT, paper (100M steps) | " + " | ".join(
        "{} ± {}".format(*PAPER_FT[g]) if g in PAPER_FT else "–" for g in cols
    ) + " |"  # fmt: skip
    return f"\nThe paper's numbers (Table 1, same protocol, 100M steps):\n\n{head}\n" \
        f"|---{'|---:' * len(cols)}|\n{row}\n"  # fmt: skip


def welch_note(summary: list[dict]) -> str:
    from modumorph.evaluation import stats

    a = [r["zero_shot_mean"] for r in summary if r["method"] == "modumorph"]
    b = [r["zero_shot_mean"] for r in summary if r["method"] == "metamorph-star"]
    if len(a) < 2 or len(b) < 2:
        return ""
    w = stats.welch(a, b)
    return (f"\nModuMorph vs MetaMorph*: {np.mean(a):.1f} vs {np.mean(b):.1f} "
            f"(Welch's t-test p = {w.p:.3g}, {len(a)} and {len(b)} seeds).\n")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("action", choices=["run", "status", "collect"])
    ap.add_argument("--out", type=Path, required=True, help="where the runs go (checkpoints)")
    ap.add_argument("--docs", type=Path, default=Path("docs/reproduction"),
                    help="where the small result files go (committed)")  # fmt: skip
    grid = ap.add_argument_group("the grid (only when the study starts)")
    grid.add_argument("--task")
    grid.add_argument("--methods", nargs="+")
    grid.add_argument("--seeds", nargs="+", type=int)
    grid.add_argument("--steps", type=int)
    grid.add_argument("--robots")
    grid.add_argument("--test-robots")
    grid.add_argument("--episodes", type=int)
    grid.add_argument("--preset")
    ap.add_argument("--parallel", type=int, default=1, metavar="K",
                    help="runs trained at once (run), each with 1/K of the CPUs as env "
                         "workers and torch threads unless the grid sets them")  # fmt: skip
    # KEY=VALUE may stand anywhere, even after a list (--seeds 1 2 ppo.epochs=1), which
    # argparse would otherwise take as one more seed or method
    argv = sys.argv[1:] if argv is None else list(argv)
    overrides = [a for a in argv if OVERRIDE.match(a)]
    args, unknown = ap.parse_known_args([a for a in argv if not OVERRIDE.match(a)])
    bad = [o for o in unknown if "=" not in o or o.startswith("-")]
    overrides += [o for o in unknown if o not in bad]
    if bad:
        fail(f"unrecognised arguments: {' '.join(bad)} (overrides are KEY=VALUE)")
    given = {k: getattr(args, k) for k in ("task", "methods", "seeds", "steps", "robots",
                                          "test_robots", "episodes", "preset")}  # fmt: skip
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items() if v is not None}
    if overrides:
        given["overrides"] = tuple(overrides)
    asked = Study(**given) if given else None
    if args.parallel < 1:
        fail(f"--parallel: expected a number of runs >= 1, got {args.parallel}")
    study = load_or_save_study(args.out, args.docs, asked)
    if args.action == "run":
        previous = signal.signal(signal.SIGTERM, CHILDREN.terminate)
        try:
            from modumorph.envs.vector import usable_cpus

            slots = Slots(args.parallel, max(1, usable_cpus() // args.parallel))
            run_grid(study, args.out, args.docs, slots)
        finally:
            signal.signal(signal.SIGTERM, previous)
            CHILDREN.stopping.clear()
        collect(study, args.docs)
    elif args.action == "collect":
        collect(study, args.docs)
    for name, _, _ in study.runs():
        run = args.out / "runs" / name
        state = ("done" if is_recorded(args.docs, name) else
                 "trained, not evaluated" if (run / "study_trained").is_file() else
                 in_progress(run, study.steps) if (run / "checkpoint.pt").is_file()
                 else "to do")  # fmt: skip
        print(f"{name}: {state}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
