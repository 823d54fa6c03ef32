"""Comparing runs: methods x tasks, mean ± std over seeds, best and ties by Welch's t-test.

This is the paper's ``table:generalization``: each cell is the mean ± std over training seeds
of the per-seed suite mean return; the best method per task is bold, and the methods not
significantly different from it (Welch's t-test, p >= 0.05) are underlined in LaTeX and marked
† in Markdown. Each run contributes the suite mean of one of its evaluations
(``evaluation/<name>/returns.json``; or the ``zero_shot.json`` that ``modumorph train``
writes): the one named by ``--eval``, else the one on the run's own test split, and the notes
under the table say which one each column used. Runs of one task must have been evaluated the
same way (same protocol and robots): mixing them is refused, because it would compare
different things.

Every task gets two columns side by side: the suite mean over **all** files (the published
split, comparable with the paper's numbers) and over the **distinct unseen** robots (files of
one robot averaged, the run's training robots left out; :mod:`modumorph.evaluation.unseen`),
each with its own best and ties. The published Unimal-100 test split holds 102 files of 90
robots, and 5 of the files are training robots, so the two differ there (``docs/unimal100.md``).

The table as Markdown, LaTeX or CSV: :mod:`modumorph.evaluation.compare_formats`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from modumorph.envs.tasks import TASK_NAMES, TASKS
from modumorph.errors import ModumorphError
from modumorph.evaluation.evaluate import list_evaluations, read_evaluation
from modumorph.evaluation.legend import Legend
from modumorph.evaluation.stats import Marks, mark_best, mean_std
from modumorph.evaluation.unseen import overlap_phrase
from modumorph.policies.presets import METHODS
from modumorph.robots.suites import suite_label
from modumorph.runs.run_dir import RunDir
from modumorph.typed_config import to_dict

# Table 1's headings: the methods' labels, ModuMorph as the paper's column names it.
COLUMNS = Legend(labels={"modumorph": "FA+HN"})
TASK_LABELS = {name: spec.label for name, spec in TASKS.items()}
LEGACY = "zero_shot"  # evaluation/zero_shot.json written by `modumorph train`


@dataclass(frozen=True)
class RunScore:
    """One run's score: its group (e.g. method), task, seed and suite mean."""

    run: Path
    group: str
    task: str
    seed: int
    evaluation: str
    score: float
    signature: str  # protocol and robots: equal for runs that may be compared
    distinct_unseen: float | None = None  # the mean over the distinct unseen robots
    n_all: int | None = None  # files scored
    n_distinct_unseen: int | None = None  # distinct unseen robots scored
    n_in_training: int | None = None  # files that are training robots of the run
    n_distinct: int | None = None  # distinct robots among the files


def _group_value(cfg, key: str) -> str:
    value = to_dict(cfg)
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise ModumorphError(f"--by {key}: no such config key (e.g. method, ppo.kl_threshold)")
        value = value[part]
    return str(value)


def _candidates(run_dir: Path) -> dict[str, Path]:
    found = list_evaluations(run_dir)
    legacy = run_dir / "evaluation" / f"{LEGACY}.json"
    if legacy.is_file() and LEGACY not in found:
        found[LEGACY] = legacy
    return found


def _load(path: Path, name: str) -> tuple[float, str, bool, str, str]:
    """(suite mean, signature, complete, status, suite path) of one evaluation file or folder."""
    if path.suffix == ".json":  # the training command's summary
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            return float(data["mean"]), f"{data['protocol']} on {Path(data['suite']).name} " \
                f"({len(data['returns'])} robots)", True, "", str(data["suite"])  # fmt: skip
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ModumorphError(f"{path}: unreadable evaluation ({exc})") from None
    data = read_evaluation(path)
    protocol = _protocol_words(data["protocol"], data.get("task"))
    signature = f"{protocol} on {data.get('suite_name')} ({data['num_robots']} robots)"
    status = f"{data['num_evaluated']} of {data['num_robots']} robots"
    mean = data["suite_mean"]
    mean = float("nan") if mean is None else float(mean)
    return mean, signature, data["complete"], status, str(data.get("suite", ""))


def _protocol_words(recorded: dict, task: str | None) -> str:
    """The recorded protocol described by its fields in today's words, so that two
    evaluations under the same protocol compare equal whatever words their files were
    written with."""
    from modumorph.evaluation.zero_shot import EvalProtocol

    try:
        protocol = EvalProtocol.from_dict(recorded)
    except (TypeError, ValueError):
        return str(recorded.get("description", recorded))
    return protocol.describe(task if "ends_on_fall" in recorded else None)


def own_test_suites(cfg) -> list[Path]:
    """Where the run's own held-out robots are: its ``eval_robots``, where ``auto`` is the
    training suite's test split (:func:`~modumorph.robots.suites.held_out_split`, the rule
    training's own evaluation uses). Resolved without building anything (the embedded
    default suite is not generated just to compare)."""
    from modumorph.robots.suites import default_suite_dir, held_out_split, resolve_suite

    spec = held_out_split(cfg.robots) if cfg.eval_robots == "auto" else cfg.eval_robots
    if not spec:
        return []
    spec = str(spec)
    if spec == "default" or spec.startswith("default:"):
        split = spec.split(":", 1)[1] if ":" in spec else "train"
        return [(default_suite_dir() / split).resolve()]
    try:
        return [resolve_suite(spec).root.resolve()]
    except ModumorphError:
        return []  # gone, renamed or not installed: no evaluation can be on it


def _default_evaluation(run: Path, cfg, found: dict[str, Path]) -> str:
    """The evaluation ``compare`` uses without ``--eval``: the one complete evaluation on the
    run's own test split (or the run's only complete evaluation when it has no test split);
    anything ambiguous is refused with the names to choose from, never picked silently."""
    loaded = {n: _load(p, n) for n, p in found.items()}
    complete = sorted(n for n, info in loaded.items() if info[2])
    names = ", ".join(sorted(found))
    if not complete:
        raise ModumorphError(f"{run}: no complete evaluation (has: {names})")
    own = own_test_suites(cfg)
    if own:
        labels = {suite_label(p) for p in own}
        mine = [n for n in complete if loaded[n][4] and suite_label(loaded[n][4]) in labels]
        where = f"its test split {own[0]}"
    else:
        mine, where = complete, "it"
    if len(mine) == 1:
        return mine[0]
    if not mine:
        raise ModumorphError(
            f"{run}: no complete evaluation on {where} (has: {names}); choose one with "
            "--eval NAME or run: modumorph evaluate"
        )
    raise ModumorphError(
        f"{run}: {len(mine)} complete evaluations on {where} ({', '.join(mine)}); choose one "
        "with --eval NAME"
    )


def run_score(run_dir: str | Path, evaluation: str | None = None, by: str = "method") -> RunScore:
    """The score of one run from its chosen evaluation (default: see
    :func:`_default_evaluation`)."""
    run, cfg = RunDir.open(run_dir, with_logger=False)
    found = _candidates(run.path)
    if not found:
        raise ModumorphError(
            f"{run.path}: no evaluation; run: modumorph evaluate {run.path} --robots DIR"
        )
    if evaluation is not None:
        if evaluation not in found:
            raise ModumorphError(
                f"{run.path}: no evaluation named {evaluation!r} (has: {', '.join(sorted(found))})"
            )
        name = evaluation
    else:  # the parts of a variants evaluation are not zero-shot scores of the run
        zero_shot = {n: p for n, p in found.items() if not (p.parent / "variants.json").is_file()}
        name = _default_evaluation(run.path, cfg, zero_shot or found)
    score, signature, complete_flag, status, _ = _load(found[name], name)
    if not complete_flag:
        raise ModumorphError(
            f"{run.path}: evaluation {name!r} is incomplete ({status}); rerun the same "
            "modumorph evaluate command to finish it"
        )
    split = _split(found[name], cfg)
    return RunScore(run.path, _group_value(cfg, by), cfg.task, cfg.seed, name, score, signature,
                    **split._asdict())  # fmt: skip


class _Split(NamedTuple):
    """How an evaluation's files divide: :class:`RunScore`'s fields of the same names."""

    distinct_unseen: float | None
    n_all: int
    n_distinct_unseen: int | None
    n_in_training: int | None
    n_distinct: int | None


def _split(path: Path, cfg) -> _Split:
    """The split of an evaluation: as recorded, or computed from its robot files and the
    run's training suite; Nones when neither can be (the training command's summary, robot
    files that are not here)."""
    import numpy as np

    from modumorph.evaluation.unseen import recorded_identity, split_means

    if path.suffix == ".json":  # the training command's summary: {robot: [returns]}
        data = json.loads(path.read_text(encoding="utf-8"))
        means = {n: float(np.mean(v)) for n, v in data.get("returns", {}).items() if len(v)}
        identity = None
    else:
        data = read_evaluation(path)
        means = {n: float(r["mean"]) for n, r in data["robots"].items()}
        identity = recorded_identity(data)
    if identity is None:
        identity = _identity(data.get("suite"), cfg.robots)
        if identity is None:
            return _Split(None, len(means), None, None, None)
    split = split_means(means, identity)
    unseen = split["distinct_unseen"] if split["n_distinct_unseen"] else None
    return _Split(unseen, split["n_all"], split["n_distinct_unseen"], split["n_in_training"],
                  split["n_distinct"])  # fmt: skip


_IDENTITIES: dict[tuple[str, str], object] = {}  # one fingerprinting per suite pair and process


def _identity(suite_dir: str | None, training: str | None):
    from modumorph.evaluation.unseen import evaluation_identity, training_suite
    from modumorph.robots.suites import open_recorded_suite

    key = (str(suite_dir), str(training))
    if key not in _IDENTITIES:
        train = training_suite(training)
        ident = None
        suite = open_recorded_suite(suite_dir)
        if suite is not None and train is not None:
            try:
                ident = evaluation_identity(suite, train, str(training))
            except ModumorphError:
                ident = None
        _IDENTITIES[key] = ident
    return _IDENTITIES[key]


@dataclass
class Cell:
    group: str
    task: str
    scores: list[RunScore]
    mean: float
    std: float
    best: bool = False
    not_different: bool = False  # not significantly different from the best (tie)
    p_value: float | None = None  # Welch's test against the best (None: best or untestable)
    test_note: str = ""  # why no test was possible
    value: Callable[[RunScore], float] = field(default=lambda s: s.score, repr=False)

    @property
    def values(self) -> list[float]:
        return [self.value(s) for s in self.scores]

    @property
    def seeds(self) -> list[int]:
        return [s.seed for s in self.scores]


@dataclass
class Table:
    by: str
    groups: list[str]
    tasks: list[str]
    cells: dict[tuple[str, str], Cell]
    alpha: float
    ddof: int
    signatures: dict[str, str]  # task -> how its runs were evaluated
    notes: list[str] = field(default_factory=list)
    # the same cells over the distinct unseen robots (a cell is absent when no run of it
    # records that mean)
    unseen: dict[tuple[str, str], Cell] = field(default_factory=dict)

    def view(self, split: str) -> dict[tuple[str, str], Cell]:
        """The cells of one split: ``all`` (the published split) or ``unseen``."""
        return self.cells if split == ALL else self.unseen

    def robots(self, task: str, split: str) -> str:
        """How many files (``all``) or distinct unseen robots a task's column scores."""
        scores = [s for c in self.cells.values() if c.task == task for s in c.scores]
        counts = {s.n_all if split == ALL else s.n_distinct_unseen for s in scores} - {None}
        return "/".join(str(n) for n in sorted(counts))


ALL, UNSEEN = "all", "unseen"
SPLITS = (ALL, UNSEEN)


def build_table(scores: Sequence[RunScore], by: str = "method", alpha: float = 0.05,
                ddof: int = 0) -> Table:  # fmt: skip
    """Cells per (group, task), best per task and the Welch's-test ties."""
    if not scores:
        raise ModumorphError("compare: no runs")
    seen: dict[tuple[str, str, int], Path] = {}
    for s in scores:
        key = (s.group, s.task, s.seed)
        if key in seen:
            raise ModumorphError(
                f"compare: {seen[key]} and {s.run} are both {by} {s.group} on {s.task} with "
                f"seed {s.seed}; compare them apart, or group by the setting in which they "
                "differ (e.g. --by policy.d_model)"
            )
        seen[key] = s.run
    signatures: dict[str, str] = {}
    for s in scores:
        if signatures.setdefault(s.task, s.signature) != s.signature:
            first = next(x for x in scores if x.task == s.task)
            raise ModumorphError(
                f"compare: runs of task {s.task} were evaluated differently ({first.run}: "
                f"{first.signature}; {s.run}: {s.signature}); choose one with --eval NAME"
            )
    groups = _order({s.group for s in scores}, METHODS if by == "method" else ())
    tasks = _order({s.task for s in scores}, TASK_NAMES)
    cells = _cells(scores, lambda s: s.score, ddof)
    unseen = _cells([s for s in scores if s.distinct_unseen is not None],
                    lambda s: s.distinct_unseen, ddof)  # fmt: skip
    table = Table(by, groups, tasks, cells, alpha, ddof, signatures, unseen=unseen)
    untested: list[str] = []
    for task in tasks:
        untested += _mark(cells, groups, task, alpha, by)
        _mark(unseen, groups, task, alpha, by)
    table.notes = _notes(table, untested)
    return table


def _cells(scores: Sequence[RunScore], value: Callable[[RunScore], float],
           ddof: int) -> dict[tuple[str, str], Cell]:  # fmt: skip
    """Cells per (group, task); ``value`` picks the score (all files or distinct unseen)."""
    cells: dict[tuple[str, str], Cell] = {}
    for s in scores:
        cells.setdefault((s.group, s.task), Cell(s.group, s.task, [], 0.0, 0.0)).scores.append(s)
    for cell in cells.values():
        cell.scores.sort(key=lambda s: s.seed)
        cell.value = value
        cell.mean, cell.std = mean_std(cell.values, ddof=ddof)
    return cells


def _mark(cells, groups, task: str, alpha: float, by: str) -> list[str]:
    """Best and Welch's-test ties of one column; the entries that could not be tested."""
    column = {g: cells[(g, task)].values for g in groups if (g, task) in cells}
    if not column:
        return []
    # a one-seed entry has no spread to test: while others have seeds, it is not ranked
    ranked = {g: v for g, v in column.items() if len(v) >= 2} or column
    marks: Marks = mark_best(ranked, alpha)
    untested = []
    for g in column:
        cell = cells[(g, task)]
        cell.best = g == marks.best
        test = marks.tests.get(g)
        if test is not None:
            cell.p_value = test.p
            cell.not_different = marks.not_different(g)
            cell.test_note = test.reason
        elif g not in ranked:
            cell.test_note = "fewer than 2 seeds"
        if g != marks.best and (test is None or not test.testable):
            untested.append(f"{label(by, g)} on {TASK_LABELS.get(task, task)}")
    return untested


def _order(values: set[str], preferred: Sequence[str]) -> list[str]:
    first = [v for v in preferred if v in values]
    return first + sorted(values - set(first))


def label(by: str, group: str) -> str:
    return COLUMNS.label(group) if by == "method" else f"{by}={group}"


def _notes(table: Table, untested: list[str]) -> list[str]:
    counts = sorted({len(c.scores) for c in table.cells.values()})
    seeds = "/".join(str(n) for n in counts)
    notes = [
        f"Mean ± std (ddof={table.ddof}) over {seeds} training seed(s) of each run's mean "
        "return over the evaluation robots.",
        "all: every file of the evaluation suite (the published split); distinct unseen: each "
        "robot once (its files averaged), the run's training robots left out; n/a where an "
        "evaluation's robots could not be compared (robot files not here).",
    ]
    if counts == [1]:
        notes.append(
            "Single seed per cell: no significance test is possible; only the best is marked."
        )
    elif untested:
        notes.append(f"No significance test (fewer than 2 seeds) for: {', '.join(untested)}.")
    for task in table.tasks:
        scores = [s for c in table.cells.values() if c.task == task for s in c.scores]
        used = sorted({s.evaluation for s in scores})
        if len(used) == 1:
            which = f"evaluation {used[0]}"
        else:
            which = "evaluations " + ", ".join(f"{s.run.name}: {s.evaluation}" for s in scores)
        notes.append(f"{TASK_LABELS.get(task, task)}: {which}, {table.signatures[task]}.")
        warning = _overlap(TASK_LABELS.get(task, task), scores)
        if warning:
            notes.append(warning)
    return notes


def _overlap(task: str, scores: Sequence[RunScore]) -> str | None:
    """The one-line warning of a task whose evaluation robots include training robots."""
    shared = [s for s in scores if s.n_in_training]
    if not shared:
        return None
    seen = {s.n_in_training for s in shared}
    files = {s.n_all for s in shared}
    distinct = {s.n_distinct for s in shared}
    if len(seen) == 1 and len(files) == 1 and len(distinct) == 1 and None not in distinct:
        what = overlap_phrase(seen.pop(), files.pop(), distinct.pop())
    else:
        what = "the evaluation files include training robots"
    return (
        f"Warning ({task}): {what}; the all column is not a zero-shot score there, "
        "the distinct unseen column leaves them out."
    )


def compare_runs(run_dirs: Sequence[str | Path], by: str = "method", evaluation: str | None = None,
                 alpha: float = 0.05, ddof: int = 0) -> Table:  # fmt: skip
    """Read every run's score and build the table."""
    return build_table([run_score(r, evaluation, by) for r in run_dirs], by, alpha, ddof)
