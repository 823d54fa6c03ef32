"""Running the plan: train, evaluate, record, one run after another (or K side by side).

Each run is ``modumorph train --no-eval`` on the plan's training robots, then ``modumorph
evaluate`` zero-shot on its test robots, then, for cells that ask for it, ``modumorph
evaluate --variants`` on the variant robots while the checkpoint is at hand. Every command
is a child process of this Python, so a run's code is the code of the day. After each
finished run a light record (config, metrics, evaluations, machine and commit; never a
checkpoint) is copied into the results folder and the tables are rebuilt: the folder is what
gets committed, and on another machine the driver skips every run recorded there.

Stopping: a Ctrl-C or SIGTERM of the driver reaches every training it started; each saves its
checkpoint and exits, and the driver waits for them (it never kills one). The next ``run``
with the same ``--out`` resumes each from its checkpoint.
"""

from __future__ import annotations

import concurrent.futures as futures
import json
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.fileio import write_text_atomic
from modumorph.runs.run_dir import STUDY_COMMITS

from .machine import machine_info
from .plan import Plan, StudyRun

ZERO_SHOT = "study_test"
VARIANTS = "study_variants"
RECORD_FILES = ("config.yaml", "metrics.csv")
EVAL_FILES = ("returns.json", "returns.csv", "robots.csv")
VARIANT_FILES = ("variants.json", "variants.csv")
TRAINED = "study_trained"
INFO = "run_info.json"


class RunStopped(ModumorphError):
    """A command of the grid exited before it finished (the message says which)."""


@dataclass(frozen=True)
class Slots:
    """How the runs share the machine: ``parallel`` runs at once, ``cpus`` CPUs each."""

    parallel: int = 1
    cpus: int = 1

    def train_overrides(self, plan: Plan) -> tuple[str, ...]:
        """workers and torch_threads for one run's share, where the plan leaves them."""
        if self.parallel == 1:
            return ()
        given = {o.split("=", 1)[0] for o in plan.overrides}
        return tuple(f"{k}={self.cpus}" for k in ("workers", "torch_threads") if k not in given)

    def eval_options(self, plan: Plan) -> tuple[str, ...]:
        given = {o.split("=", 1)[0] for o in plan.overrides}
        if self.parallel == 1 or "workers" in given:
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
        """Run ``cmd`` to its end; its exit status. Called from worker threads, so a Ctrl-C
        (which reaches the child too: same process group) never interrupts this wait."""
        if self.stopping.is_set():
            return 130
        with self.print_lock:  # whole lines, also when runs start side by side
            print("+", " ".join(cmd), flush=True)
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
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


def modumorph(*args: str, log: Path | None = None) -> int:
    return CHILDREN.run([sys.executable, "-m", "modumorph", *args], log)


@dataclass(frozen=True)
class Places:
    """Where a study's runs (checkpoints, machine-local) and records (committed) live."""

    out: Path
    docs: Path

    def run(self, r: StudyRun) -> Path:
        return self.out / r.cell.folder / "runs" / r.name

    def record(self, r: StudyRun) -> Path:
        return self.docs / r.cell.folder / "runs" / r.name

    @property
    def variants(self) -> Path:
        return self.out / "variants"


def _complete(path: Path) -> bool:
    if not path.is_file():
        return False
    try:
        return bool(json.loads(path.read_text()).get("complete"))
    except ValueError:
        return False


def is_recorded(places: Places, r: StudyRun) -> bool:
    """Trained and evaluated zero-shot, recorded in the results folder."""
    return _complete(places.record(r) / "evaluation" / ZERO_SHOT / "returns.json")


def has_variants(places: Places, r: StudyRun) -> bool:
    return (places.record(r) / "evaluation" / VARIANTS / "variants.json").is_file()


def variants_pending(plan: Plan, places: Places, r: StudyRun) -> bool:
    """Variants asked for, not recorded, and the checkpoint to make them is here."""
    return (plan.variants is not None and r.cell.variants and not has_variants(places, r)
            and (places.run(r) / "checkpoint.pt").is_file())  # fmt: skip


def _commit() -> str:
    out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                         cwd=Path(__file__).parent)  # fmt: skip
    return out.stdout.strip() or "unknown"


def train_args(plan: Plan, r: StudyRun, out: Path) -> list[str]:
    """The ``modumorph`` arguments that start run ``r`` in ``out`` (its share of the machine
    is added by the caller)."""
    return ["train", "--preset", plan.preset, "--task", r.cell.task, "--method", r.arm.method,
            "--robots", plan.robots, "--steps", str(r.cell.steps), "--seed", str(r.seed),
            "--out", str(out), "--force", "--no-eval", "--no-progress", *plan.overrides,
            *r.arm.overrides]  # fmt: skip


def train(plan: Plan, places: Places, r: StudyRun, slots: Slots, log: Path | None) -> None:
    run = places.run(r)
    if (run / TRAINED).is_file():
        return
    run.mkdir(parents=True, exist_ok=True)
    share = slots.train_overrides(plan)
    # each stretch of training: the code it ran on and its share of the machine (a resume's
    # workers and threads are not written into config.yaml)
    with open(run / STUDY_COMMITS, "a") as f:
        f.write(" ".join([_commit(), *share]) + "\n")
    if (run / "checkpoint.pt").is_file():
        code = modumorph("train", "--resume", str(run), "--no-progress", *share, log=log)
    else:
        code = modumorph(*train_args(plan, r, run), *share, log=log)
    if code != 0:
        raise RunStopped(f"training {r.key} stopped (exit {code}); rerun the same command "
                         "to continue")  # fmt: skip
    (run / TRAINED).write_text("ok\n")


def evaluate(plan: Plan, places: Places, r: StudyRun, slots: Slots, log: Path | None) -> None:
    code = modumorph(
        "evaluate", str(places.run(r)), "--robots", plan.test_robots, "--episodes",
        str(plan.episodes), "--out", ZERO_SHOT, "--no-progress", *slots.eval_options(plan),
        log=log,
    )  # fmt: skip
    if code != 0:
        raise RunStopped(f"evaluating {r.key} stopped (exit {code}); rerun to continue")


def make_variants(plan: Plan, places: Places) -> Path:
    """The variant robots of the plan, made once (``modumorph robots vary``)."""
    v = plan.variants
    assert v is not None
    done = places.variants / "kinematics"
    if not done.is_dir():
        code = modumorph(
            "robots", "vary", plan.robots, "--out", str(places.variants), "--seed", str(v.seed),
            "--variants", str(v.per_parameter), "--count", str(v.robots),
        )  # fmt: skip
        if code != 0:
            raise RunStopped(f"making the variant robots stopped (exit {code})")
    describe_variants(places)
    return places.variants


def describe_variants(places: Places) -> None:
    """``variants.json`` in the results: which robots were varied and how (the folder's own
    ``vary.json`` less its machine path), and a digest of every variant file, so that another
    machine can tell whether its variants are the same robots."""
    import hashlib

    vary = places.variants / "vary.json"
    data = json.loads(vary.read_text()) if vary.is_file() else {}
    data.pop("source_dir", None)
    digest = hashlib.sha256()
    for path in sorted(places.variants.glob("*/xml/*.xml")):
        digest.update(path.relative_to(places.variants).as_posix().encode())
        digest.update(path.read_bytes())
    data["xml_sha256"] = digest.hexdigest()
    places.docs.mkdir(parents=True, exist_ok=True)
    write_text_atomic(places.docs / "variants.json", json.dumps(data, indent=1) + "\n")


def evaluate_variants(plan: Plan, places: Places, r: StudyRun, slots: Slots,
                      log: Path | None) -> None:  # fmt: skip
    folder = make_variants(plan, places)
    assert plan.variants is not None
    code = modumorph(
        "evaluate", str(places.run(r)), "--variants", str(folder), "--episodes",
        str(plan.variants.episodes), "--episode-steps", str(plan.variants.episode_steps),
        "--out", VARIANTS, "--no-progress", *slots.eval_options(plan), log=log,
    )  # fmt: skip
    if code != 0:
        raise RunStopped(f"evaluating {r.key} on the variants stopped (exit {code})")


def record(places: Places, r: StudyRun) -> None:
    """The light copy of a finished run: no checkpoint. Written beside, then renamed."""
    run, dest = places.run(r), places.record(r)
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in RECORD_FILES:
        shutil.copy2(run / f, tmp / f)
    for name, files in ((ZERO_SHOT, EVAL_FILES), (VARIANTS, VARIANT_FILES)):
        src = run / "evaluation" / name
        for f in files:
            if (src / f).is_file():
                (tmp / "evaluation" / name).mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / f, tmp / "evaluation" / name / f)
    commits = run / STUDY_COMMITS
    stretches = commits.read_text().splitlines() if commits.is_file() else []
    info = {"run": r.key, "arm": r.arm.name, "method": r.arm.method, "task": r.cell.task,
            "seed": r.seed, "overrides": [*r.arm.overrides],
            "commits": [line.split()[0] for line in stretches if line.strip()],
            "stretches": stretches,
            **machine_info(run / "config.yaml")}  # fmt: skip
    write_text_atomic(tmp / INFO, json.dumps(info, indent=1) + "\n")
    old = dest.with_name(dest.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if dest.exists():
        dest.rename(old)
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)


def run_one(plan: Plan, places: Places, r: StudyRun, slots: Slots) -> None:
    """Train (or resume) one run, evaluate it, and record it; then its variants, when its
    cell asks for them. A failed variants evaluation is a warning, not a stop: the run
    stays recorded, its checkpoint stays, and the next ``run`` tries again."""
    log = places.out / "logs" / f"{r.cell.folder}-{r.name}.log" if slots.parallel > 1 else None
    if not is_recorded(places, r):
        train(plan, places, r, slots, log)
        evaluate(plan, places, r, slots, log)
        record(places, r)
    if plan.variants is not None and r.cell.variants and not has_variants(places, r):
        try:
            evaluate_variants(plan, places, r, slots, log)
        except RunStopped as err:
            if CHILDREN.stopping.is_set():
                raise
            with CHILDREN.print_lock:
                print(f"warning: {err}; {r.key} stays recorded without them", flush=True)
            return
        record(places, r)


def todo(plan: Plan, places: Places) -> list[StudyRun]:
    """The runs still to train or to evaluate on the variants, in plan order."""
    return [r for r in plan.runs()
            if not is_recorded(places, r) or variants_pending(plan, places, r)]  # fmt: skip


def run_grid(plan: Plan, places: Places, slots: Slots,
             on_done: Callable[[], None]) -> None:  # fmt: skip
    """Every run not yet recorded, ``slots.parallel`` at a time in plan order; ``on_done``
    after each finished run. The first stopped run stops the grid: no new run starts, the
    running ones go on to their end, then the driver fails."""
    errors: list[str] = []
    with futures.ThreadPoolExecutor(max_workers=slots.parallel) as pool:
        queue = iter(todo(plan, places))
        running: dict[futures.Future, str] = {}

        def start_next() -> None:
            nxt = next(queue, None)
            if nxt is not None and not CHILDREN.stopping.is_set():
                running[pool.submit(run_one, plan, places, nxt, slots)] = nxt.key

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
                on_done()
                start_next()
    if errors:
        raise RunStopped("; ".join(errors))
