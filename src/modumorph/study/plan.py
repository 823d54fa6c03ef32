"""The study's plan: which runs it trains, in which order, and how each is evaluated.

A plan is a list of cells in priority order. A cell is one task and a few *arms* (a method,
or a method with extra config overrides such as a widened model), trained at every seed of
the plan. The driver trains the cells in order, seed-major inside a cell, so a study stopped
at any point has the most important comparisons first and every arm of a cell at the same
number of seeds. The plan is saved as ``study.json`` beside the results; a later ``run``
with a different plan in the same place is refused, so a grid never changes mid-way.

``default_plan()`` is the paper's evidence at CPU scale: the capacity control, the rest of
the FT row, the four other environments, a rerun of the first FT cell (checkpoints are not
kept in git, and its variants need one), and last FA and HN on the four other environments.

Only the order of a study may change once it has begun: a ``--plan`` that holds the saved
plan's cells in another order is taken (every run and its config stay as they are; what runs
next changes), anything else is refused.
"""

from __future__ import annotations

import dataclasses
import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from modumorph.errors import ConfigError
from modumorph.fileio import write_text_atomic
from modumorph.policies.presets import METHODS, resolve_method

PLAN_FILE = "study.json"
FORMAT = "modumorph-study/2"

# MetaMorph* widened to the small ModuMorph's parameter count (622,211 with the cpu preset's
# 2 layers on Unimal-100): d_model 64 -> 128 and the feedforward 128 -> 336 give 626,115
# (1.006x; MetaMorph* itself has 140,867).
WIDE_OVERRIDES = ("policy.d_model=128", "policy.ff_dim=336")


@dataclass(frozen=True)
class Arm:
    """A column of the tables: a method, possibly with config overrides of its own. An arm
    named other than its method is a variant of that method: tables and figures show it as
    ``label`` (else its name), right after the method, in the method's colour made lighter."""

    name: str
    method: str
    overrides: tuple[str, ...] = ()
    label: str = ""


BUILTIN_ARMS = {
    "metamorph-star-wide": Arm(
        "metamorph-star-wide", "metamorph-star", WIDE_OVERRIDES, "MetaMorph* wide"
    ),
}


@dataclass(frozen=True)
class Cell:
    """One task and its arms. ``group`` names the results folder (default: the task); cells
    of one group form one table. ``variants``: evaluate each run on the variant robots."""

    task: str
    arms: tuple[str, ...]
    steps: int = 5_000_000
    group: str = ""
    variants: bool = False

    @property
    def folder(self) -> str:
        return self.group or self.task


@dataclass(frozen=True)
class Variants:
    """The variant robots the FT runs are evaluated on: ``per_parameter`` variants of each
    of ``robots`` training robots chosen with ``seed`` (``modumorph robots vary``), each run
    with ``episodes`` episodes of at most ``episode_steps`` steps per robot (1000: the
    paper's episode; fewer for a quick check)."""

    robots: int = 20
    seed: int = 0
    per_parameter: int = 4
    episodes: int = 2
    episode_steps: int = 1000


@dataclass(frozen=True)
class Plan:
    """Everything the runs share, and the cells in priority order."""

    cells: tuple[Cell, ...]
    seeds: tuple[int, ...] = (1409, 1410, 1411)
    robots: str = "unimal-100/train"
    test_robots: str = "unimal-100/test"
    episodes: int = 8
    preset: str = "cpu"
    overrides: tuple[str, ...] = ()
    variants: Variants | None = None
    arms: tuple[Arm, ...] = field(default_factory=tuple)  # beside the built-in ones

    def arm(self, name: str) -> Arm:
        for arm in self.arms:
            if arm.name == name:
                return arm
        if name in BUILTIN_ARMS:
            return BUILTIN_ARMS[name]
        return Arm(name, resolve_method(name))

    def runs(self) -> list[StudyRun]:
        """Every run of the plan, in the order the driver trains them."""
        out = []
        for cell in self.cells:
            for seed in self.seeds:
                for arm in cell.arms:
                    out.append(StudyRun(cell, self.arm(arm), seed))
        return out


@dataclass(frozen=True)
class StudyRun:
    cell: Cell
    arm: Arm
    seed: int

    @property
    def name(self) -> str:
        return f"{self.arm.name}-s{self.seed}"

    @property
    def key(self) -> str:
        """Unique in a study: ``<folder>/<name>``, also its path under ``runs/``."""
        return f"{self.cell.folder}/{self.name}"


def default_plan() -> Plan:
    """The paper's Table 1 at CPU scale (5M steps a run, 3 seeds), in priority order."""
    base = ("modumorph", "metamorph-star")
    return Plan(
        cells=(
            Cell("ft", base, variants=True),  # the first result
            Cell("ft", ("metamorph-star-wide",), variants=True),  # the capacity control
            Cell("ft", ("metamorph", "fa", "hn"), variants=True),  # the rest of the FT row
            Cell("vt", base),
            Cell("incline", base),
            # the first cell again: checkpoints are not kept in git, and its variants (ModuMorph
            # against MetaMorph*, the variants' first comparison) need one; the rerun also
            # shows whether the first result reproduces. It comes once two more environments
            # are complete, before the last two
            Cell("ft", base, group="ft-rerun", variants=True),
            Cell("obstacles", base),
            Cell("exploration", base),
            Cell("vt", ("fa", "hn")),
            Cell("incline", ("fa", "hn")),
            Cell("obstacles", ("fa", "hn")),
            Cell("exploration", ("fa", "hn")),
        ),
        overrides=(
            "ppo.num_envs=32",
            "ppo.rollout_steps=512",
            "ppo.minibatch_size=2048",
            "ppo.epochs=3",
        ),  # fmt: skip
        variants=Variants(),
    )


def check(plan: Plan) -> Plan:
    """One-line errors for a plan that cannot run."""
    from modumorph.envs.tasks import resolve_task

    if not plan.cells:
        raise ConfigError("study plan: no cells")
    if not plan.seeds or len(set(plan.seeds)) != len(plan.seeds):
        raise ConfigError(f"study plan seeds: expected distinct seeds, got {list(plan.seeds)}")
    for cell in plan.cells:
        resolve_task(cell.task)
        if not cell.arms:
            raise ConfigError(f"study plan cell {cell.task}: no arms")
        if cell.steps < 1:
            raise ConfigError(f"study plan cell {cell.task}: steps must be >= 1")
        for arm in cell.arms:
            if plan.arm(arm).method not in METHODS:
                raise ConfigError(f"study plan arm {arm}: unknown method")
    keys = [r.key for r in plan.runs()]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ConfigError(f"study plan: runs listed twice: {', '.join(dup)} (use a group)")
    if plan.episodes < 1:
        raise ConfigError(f"study plan episodes: expected >= 1, got {plan.episodes}")
    if plan.variants is not None:
        for name in ("robots", "per_parameter", "episodes", "episode_steps"):
            value = getattr(plan.variants, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"study plan variants.{name}: expected an integer >= 1, "
                                  f"got {value!r}")  # fmt: skip
    return plan


def to_json(plan: Plan) -> dict[str, Any]:
    return {"format": FORMAT, **dataclasses.asdict(plan)}


def from_json(data: dict[str, Any], where: str) -> Plan:
    """A plan from ``study.json``'s data (lists become tuples), or a one-line error."""
    try:
        data = {k: v for k, v in data.items() if k != "format"}
        cells = tuple(
            Cell(**{**c, "arms": tuple(c["arms"])}) for c in data.pop("cells")
        )  # fmt: skip
        arms = tuple(
            Arm(**{**a, "overrides": tuple(a.get("overrides", ()))}) for a in data.pop("arms", ())
        )  # fmt: skip
        variants = data.pop("variants", None)
        plan = Plan(
            cells=cells, arms=arms, variants=Variants(**variants) if variants else None,
            **{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()},
        )  # fmt: skip
    except (KeyError, TypeError, AttributeError) as err:
        raise ConfigError(f"{where}: not a study plan ({err})") from None
    return check(plan)


def read_plan(path: Path) -> Plan:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: cannot read the study plan ({err})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: not a study plan (expected a JSON object)")
    return from_json(data, str(path))


def write_plan(plan: Plan, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(to_json(plan), indent=1) + "\n")


def reordered(a: Plan, b: Plan) -> bool:
    """Whether two plans hold the same cells (so the same runs and configs), in any order."""
    same_rest = dataclasses.replace(a, cells=()) == dataclasses.replace(b, cells=())
    return same_rest and Counter(a.cells) == Counter(b.cells)


def load_or_save(out: Path, docs: Path, asked: Plan | None, save: bool = True) -> Plan:
    """The plan of ``out`` (or of ``docs``), checked against the one asked for; saved in
    both unless not ``save`` (a status only reads). An asked plan that only reorders the
    saved one's cells replaces it."""
    saved = None
    for where in (out / PLAN_FILE, docs / PLAN_FILE):
        if where.is_file():
            saved = read_plan(where)
            if asked is not None and not reordered(asked, saved):
                raise ConfigError(
                    f"{where} holds another plan; use another --out/--docs (or the same plan)"
                )
            break
    plan = asked or saved
    if plan is None:
        raise ConfigError(f"{out}: no {PLAN_FILE}; start the study with `modumorph study run`")
    for where in (out, docs) if save else ():
        write_plan(plan, where / PLAN_FILE)
    return plan
