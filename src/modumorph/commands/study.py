"""``modumorph study run|status|collect``: the paper's comparisons as one resumable grid.

    modumorph study run --out runs/study --docs docs/reproduction [--parallel 2]
    modumorph study status --out runs/study --docs docs/reproduction
    modumorph study collect --out runs/study --docs docs/reproduction

``--out`` holds the runs (checkpoints: keep them on the machine), ``--docs`` the small files
that are committed. Without ``--plan`` a new study takes the built-in plan (the paper's Table
1 at CPU scale, ``modumorph.study.plan.default_plan``); a study that exists continues with
the plan saved in ``study.json``.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from modumorph.errors import ConfigError

EPILOG = """The built-in plan trains, in this order: ModuMorph and MetaMorph* on FT, the capacity
control (MetaMorph* widened to ModuMorph's parameter count), MetaMorph, FA and HN on FT,
then MetaMorph* and ModuMorph on vt and incline, then on FT again (group ft-rerun), then on
obstacles and exploration, then FA and HN on the four other environments, 3 seeds
each at 5M steps; each FT run, once trained, is also evaluated on kinematics and dynamics
variants of 20 training robots (a recorded FT run whose checkpoint is gone gets them from its
rerun in ft-rerun). Stop it at any time; the same command resumes. --plan with the saved plan's
cells in another order reorders a study that has begun."""


def register(sub) -> None:
    st = sub.add_parser(
        "study", help="run the paper's comparisons as one resumable grid",
        description="Train, evaluate and tabulate the study's grid of runs.", epilog=EPILOG,
    )  # fmt: skip
    ssub = st.add_subparsers(dest="study_command", required=True, metavar="ACTION")
    for name, text in (("run", "train and evaluate every run not yet recorded"),
                       ("status", "which runs are done, in progress or to do"),
                       ("collect", "rebuild the tables and figures from the records")):  # fmt: skip
        p = ssub.add_parser(name, help=text, description=text)
        p.add_argument("--out", type=Path, required=True,
                       help="where the runs go (checkpoints; machine-local)")  # fmt: skip
        p.add_argument("--docs", type=Path,
                       help="where the small result files go (default OUT/results)")  # fmt: skip
        if name == "run":
            p.add_argument("--plan", type=Path,
                           help="a study.json plan for a new study, or the saved plan "
                                "reordered (default: the built-in one)")  # fmt: skip
            p.add_argument("--parallel", type=int, default=1, metavar="K",
                           help="runs trained at once, each with 1/K of the CPUs")  # fmt: skip
        p.set_defaults(handler=run_study)


def run_study(args) -> int:
    from modumorph.study import driver, plan, results

    docs = args.docs if args.docs is not None else args.out / "results"
    places = driver.Places(args.out, docs)
    asked = None
    if args.study_command == "run":
        if args.parallel < 1:
            raise ConfigError(f"--parallel: expected a number of runs >= 1, got {args.parallel}")
        exists = any((p / plan.PLAN_FILE).is_file() for p in (args.out, docs))
        if args.plan is not None:
            asked = plan.read_plan(args.plan)
        elif not exists:
            asked = plan.default_plan()
    study = plan.load_or_save(args.out, docs, asked, save=args.study_command != "status")
    if args.study_command == "run":
        from modumorph.envs.vector import usable_cpus

        slots = driver.Slots(args.parallel, max(1, usable_cpus() // args.parallel))
        previous = signal.signal(signal.SIGTERM, driver.CHILDREN.terminate)
        try:
            driver.run_grid(study, places, slots, lambda: results.collect(study, places))
        finally:
            signal.signal(signal.SIGTERM, previous)
            driver.CHILDREN.stopping.clear()
        results.collect(study, places)
    elif args.study_command == "collect":
        results.collect(study, places)
    for r in study.runs():
        print(f"{r.key}: {state(study, places, r)}")
    print(remaining(study, places))
    if not (docs / plan.PLAN_FILE).is_file():
        print(f"note: {docs} holds no records of this study; pass --docs where `modumorph "
              "study run` writes them", file=sys.stderr)  # fmt: skip
    return 0


def remaining(study, places) -> str:
    """How much of the grid is left: runs recorded, env steps still to train, and the run-hours
    that takes at the median pace (env steps/s) of the recorded runs."""
    import numpy as np

    from modumorph.errors import ModumorphError
    from modumorph.evaluation import figures
    from modumorph.study import driver, results

    runs = study.runs()
    done = [r for r in runs if driver.is_recorded(places, r)]
    left = 0
    for r in runs:
        run = places.run(r)
        if r in done or (run / driver.TRAINED).is_file():
            continue
        try:
            logged = figures.read_curve(run).env_steps if (run / "checkpoint.pt").is_file() else ()
        except ModumorphError:
            logged = ()
        left += max(0, r.cell.steps - (int(logged[-1]) if len(logged) else 0))
    paces = []
    for r in done:
        speed = results.metrics_column(places.record(r) / "metrics.csv", "steps_per_s")
        speed = speed[np.isfinite(speed)]
        if speed.size:
            paces.append(float(np.median(speed)))
    steps = f"{left / 1e6:,.1f}M" if left >= 1e6 else f"{left:,}"
    text = f"{len(done)} of {len(runs)} runs recorded; {steps} env steps left to train"
    if left and paces:
        pace = float(np.median(paces))
        text += (f", about {_duration(left / pace)} of training for one run at a time at the "
                 f"recorded runs' median pace of {pace:,.0f} env steps/s (evaluations not "
                 "counted)")  # fmt: skip
    return text


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:,.0f} hours"


def state(study, places, r) -> str:
    from modumorph.study import driver, results

    if driver.is_recorded(places, r):
        if driver.variants_pending(study, places, r):
            return "done, variants to do"
        if study.variants is not None and r.cell.variants and not driver.has_variants(places, r):
            again = results.rerun_for_variants(study, r)
            return ("done (variants need the checkpoint, which is not on this machine"
                    + (f"; {again} trains it again for them)" if again else ")"))  # fmt: skip
        return "done"
    run = places.run(r)
    if (run / driver.TRAINED).is_file():
        return "trained, not evaluated"
    if (run / "checkpoint.pt").is_file():
        return in_progress(run, r.cell.steps)
    return "to do"


def in_progress(run: Path, steps: int) -> str:
    """How far a started run is, from its logged curve (the checkpoint may be up to one
    checkpoint interval behind it)."""
    from modumorph.errors import ModumorphError
    from modumorph.evaluation import figures

    try:
        logged = figures.read_curve(run).env_steps
    except ModumorphError:
        logged = ()
    if not len(logged):
        return "in progress (resumes from its checkpoint)"

    def amount(n: int) -> str:
        return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n:,}"

    return (f"in progress: {amount(int(logged[-1]))} of {amount(steps)} env steps logged "
            "(resumes from its checkpoint)")  # fmt: skip
