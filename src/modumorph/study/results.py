"""The study's results folder, rebuilt from the run records alone (``collect``).

- ``summary.json``: one record per recorded run (training level, zero-shot on the published
  split and on the distinct unseen robots, the KL early stops, parameters, precision).
- ``table.md``: the paper's Table 1 layout (environments x methods), mean ± std over seeds,
  best in bold, methods not significantly different from the best (Welch's t-test, p >= 0.05)
  underlined, the paper's numbers and budget beside it, every cell that has not run shown as
  ``not run``; once for all the test files and once for the distinct robots no training robot
  duplicates.
- ``<group>/table.md`` and ``<group>/curves.png``: per group, each run and the training curves
  (mean ± std over seeds per arm).
- ``<task>/variants.md`` and ``<task>/variants.png``: for a task whose runs are evaluated on
  the kinematics and dynamics variants, the per-parameter table (mean ± std over seeds per
  method, best and Welch's-test ties, ModuMorph against MetaMorph*; as scores and as ratios to
  the same robots unvaried) and the figure in the paper's layout (methods x parameters).
- ``status.md``: which runs are done.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from modumorph.envs.tasks import TASKS
from modumorph.evaluation import figures
from modumorph.evaluation.legend import Legend
from modumorph.evaluation.stats import fmt_number, mark_best, mean_std, welch
from modumorph.evaluation.unseen import overlap_phrase
from modumorph.evaluation.variants import (
    TABLE_METHOD_ORDER,
    VariantRun,
    plot_variant_table,
    table_markdown,
    variant_table,
)
from modumorph.fileio import write_text_atomic

from .driver import INFO, VARIANTS, ZERO_SHOT, Places, has_variants, is_recorded
from .plan import Plan, StudyRun
from .reruns import rerun_table

TASK_ORDER = tuple(TASKS)  # the paper's row order
TASK_LABELS = {name: spec.label for name, spec in TASKS.items()}
# Table 1's column headings; an arm that varies a method (the capacity control) is headed by
# its label in the plan.
TABLE_HEADINGS = {"metamorph": "MetaMorph", "metamorph-star": "MetaMorph*", "fa": "FA",
                  "hn": "HN", "modumorph": "FA+HN (ModuMorph)"}  # fmt: skip
# The paper's Table 1 (zero-shot on the test robots, 3 seeds; 100M steps, 200M for vt and
# obstacles): task -> method -> (mean, std).
PAPER = {
    "ft": {"metamorph": (1384, 62), "metamorph-star": (1266, 105), "fa": (1439, 27),
           "hn": (1259, 112), "modumorph": (1490, 59)},
    "incline": {"metamorph": (27, 32), "metamorph-star": (312, 136), "fa": (468, 58),
                "hn": (312, 97), "modumorph": (403, 66)},
    "exploration": {"metamorph": (19, 1), "metamorph-star": (19, 1), "fa": (22, 2),
                    "hn": (16, 3), "modumorph": (23, 3)},
    "vt": {"metamorph": (752, 62), "metamorph-star": (767, 23), "fa": (860, 112),
           "hn": (900, 24), "modumorph": (971, 122)},
    "obstacles": {"metamorph": (866, 30), "metamorph-star": (829, 50), "fa": (937, 46),
                  "hn": (969, 47), "modumorph": (1133, 12)},
}  # fmt: skip
PAPER_STEPS = {name: spec.paper_steps for name, spec in TASKS.items()}
PAPER_EPISODES = 64
SCORES = ("zero_shot_mean", "zero_shot_distinct_unseen")
"""The two zero-shot scores of every table, side by side: the published split's files (the
paper's, comparable with its numbers) and the distinct test robots no training robot is."""


def metrics_column(path: Path, name: str) -> np.ndarray:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for row in rows:
        try:
            out.append(float(row.get(name, "nan")))
        except (TypeError, ValueError):
            out.append(math.nan)
    return np.asarray(out, dtype=np.float64)


def run_summary(plan: Plan, places: Places, r: StudyRun) -> dict[str, Any]:
    """One run's figures, from its record."""
    import yaml

    rec = places.record(r)
    curve = figures.read_curve(rec)
    ev = json.loads((rec / "evaluation" / ZERO_SHOT / "returns.json").read_text())
    info = json.loads((rec / INFO).read_text()) if (rec / INFO).is_file() else {}
    cfg = yaml.safe_load((rec / "config.yaml").read_text())
    kl = metrics_column(rec / "metrics.csv", "approx_kl")
    stops = metrics_column(rec / "metrics.csv", "early_stop_epoch")
    return {
        "run": r.key, "group": r.cell.folder, "arm": r.arm.name, "method": r.arm.method,
        "task": r.cell.task, "seed": r.seed,
        "env_steps": int(curve.env_steps[-1]) if curve.env_steps.size else 0,
        "train_return_final": curve.final_level(),
        "train_return_final_of": "robots" if curve.per_robot else "episodes",
        "train_length_final": figures.last_fraction_mean(curve.training_length),
        "train_fall_fraction_final": figures.last_fraction_mean(curve.training_falls),
        "zero_shot_mean": ev["suite_mean"], "zero_shot_robots": ev["num_robots"],
        "zero_shot_episode_se": episode_se(ev),
        **split_counts(rec / "evaluation" / ZERO_SHOT / "returns.json", plan),
        "episodes_per_robot": plan.episodes,
        "kl_threshold": (cfg.get("ppo") or {}).get("kl_threshold"),
        "kl_early_stops": int(np.sum(np.isfinite(stops) & (stops >= 0))),
        "iterations": int(kl.size),
        "approx_kl_max": float(np.nanmax(kl)) if np.isfinite(kl).any() else None,
        "variants": has_variants(places, r),
        **{k: info.get(k) for k in ("parameters", "precision", "cpu_model", "cpu_flags",
                                    "commits")},
    }  # fmt: skip


def episode_se(evaluation: dict) -> float | None:
    """The standard error of a suite mean that comes from sampling few episodes per robot:
    sqrt(sum over robots of var_i / n_i) / robots, var_i each robot's sample variance over
    its n_i episodes: about how far more episodes (the paper's 64) could move the score.
    The seeds' spread is another matter. None with fewer than 2 episodes of a robot."""
    robots = [r.get("returns") or [] for r in (evaluation.get("robots") or {}).values()]
    if not robots or min(len(r) for r in robots) < 2:
        return None
    total = sum(float(np.var(r, ddof=1)) / len(r) for r in robots)
    return math.sqrt(total) / len(robots)


def split_counts(returns_json: Path, plan: Plan) -> dict[str, Any]:
    """The suite mean over the distinct test robots that no training robot duplicates (files
    of one body averaged first) and the split's counts: from the identity the evaluation
    recorded, else by comparing the robot files (when the suites are on this machine); Nones
    when neither is possible."""
    from modumorph.errors import ModumorphError
    from modumorph.evaluation.unseen import zero_shot_means

    for training in (None, plan.robots):
        try:
            m = zero_shot_means(returns_json, training)
        except ModumorphError:
            continue
        return {"zero_shot_distinct_unseen": float(m["distinct_unseen"]),
                "zero_shot_num_distinct_unseen": m["n_distinct_unseen"],
                "zero_shot_num_distinct": m["n_distinct"],
                "zero_shot_files_in_training": m["n_in_training"]}  # fmt: skip
    return {"zero_shot_distinct_unseen": None, "zero_shot_num_distinct_unseen": None,
            "zero_shot_num_distinct": None, "zero_shot_files_in_training": None}  # fmt: skip


def _fmt(x: float | None, decimals: int = 0) -> str:
    return "–" if x is None or not math.isfinite(x) else fmt_number(x, decimals)


def arm_legend(plan: Plan, headings: dict[str, str] | None = None) -> Legend:
    """How the plan's arms are named, coloured and ordered: an arm that varies a method
    (``Arm.overrides``) is that method's variant, labelled by ``Arm.label`` (else its name);
    ``headings`` relabel methods."""
    arms = [plan.arm(name) for name in dict.fromkeys(a for c in plan.cells for a in c.arms)]
    variants = {a.name: a.method for a in arms if a.name != a.method}
    labels = {**(headings or {}), **{a.name: a.label or a.name for a in arms
                                     if a.name in variants}}  # fmt: skip
    return Legend(variants, labels)


def _only(values) -> Any:
    """The one value of ``values`` (None when there are none or they differ)."""
    found = {v for v in values if v is not None}
    return found.pop() if len(found) == 1 else None


def score_words(score: str, rows: Sequence[dict]) -> str:
    """What a score is, with the counts of the runs' test split when they agree."""
    if score == "zero_shot_mean":
        n = _only(r.get("zero_shot_robots") for r in rows)
        return f"all {n} test files" if n else "all test files"
    if score == "zero_shot_distinct_unseen":
        n = _only(r.get("zero_shot_num_distinct_unseen") for r in rows)
        return f"{n} distinct unseen test robots" if n else "distinct unseen test robots"
    return ""


def paper_table(plan: Plan, summary: Sequence[dict], scores: Sequence[str] = SCORES) -> str:
    """The paper's Table 1 layout of the main (non-rerun) groups: per environment a row per
    score, side by side, then the paper's row."""
    legend = arm_legend(plan, TABLE_HEADINGS)
    arms = legend.ordered(a for c in plan.cells for a in c.arms)
    planned = {(c.task, a): c for c in plan.cells if c.folder == c.task for a in c.arms}
    head = "| Environment (budget): test robots | " + \
        " | ".join(legend.label(a) for a in arms) + " |"  # fmt: skip
    lines = [head, "|---" + "|---:" * len(arms) + "|"]
    for task in [t for t in TASK_ORDER if any(c.task == t for c in plan.cells)]:
        rows = [r for r in summary if r["task"] == task and r["group"] == task]
        steps = max((c.steps for c in plan.cells if c.task == task), default=0)
        budget = f"{steps / 1e6:g}M" if steps >= 1e6 else f"{steps:,} steps"
        name = TASK_LABELS.get(task, task)
        for i, score in enumerate(scores):
            words = score_words(score, rows)
            label = f"{name} ({budget} of the paper's {PAPER_STEPS[task] / 1e6:g}M)" \
                if i == 0 else name  # fmt: skip
            label += f": {words}" if words else ""
            cells = _score_cells(plan, rows, task, arms, score, planned)
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        paper = [("{} ± {}".format(*PAPER[task][a]) if a in PAPER.get(task, {}) else "–")
                 for a in arms]  # fmt: skip
        lines.append(f"| {name}, paper | " + " | ".join(paper) + " |")
    lines += _parameter_rows(summary, arms, planned)
    return "\n".join(lines) + "\n"


def _parameter_rows(summary: Sequence[dict], arms: Sequence[str], planned: dict) -> list[str]:
    """Every arm's parameter count, a row per environment with runs (FT always): the
    height-map branch of vt and obstacles changes the counts. Environments of the same counts
    share a row."""
    rows: dict[tuple[str, ...], list[str]] = {}
    for task in TASK_ORDER:
        recorded = [r for r in summary if r["task"] == task and r.get("parameters")]
        if task != "ft" and not recorded:
            continue
        cells = []
        for a in arms:
            counts = sorted({r["parameters"] for r in recorded if r["arm"] == a})
            cells.append(" / ".join(f"{c:,}" for c in counts) if counts else
                         "not run" if (task, a) in planned else "–")  # fmt: skip
        rows.setdefault(tuple(cells), []).append(TASK_LABELS.get(task, task))
    return [f"| parameters ({', '.join(tasks)}) | " + " | ".join(cells) + " |"
            for cells, tasks in rows.items()]  # fmt: skip


def _score_cells(plan: Plan, rows: Sequence[dict], task: str, arms: Sequence[str], score: str,
                 planned: dict) -> list[str]:  # fmt: skip
    """One row of the table: mean ± std over seeds per arm, best in bold, Welch ties
    underlined among arms of 2 or more seeds, "not run" where a planned cell has no run."""
    samples = {a: [r[score] for r in rows if r["arm"] == a and r.get(score) is not None]
               for a in arms}  # fmt: skip
    full = {a: v for a, v in samples.items() if len(v) >= 2}
    marks = mark_best(full) if full else None
    cells = []
    for a in arms:
        v = samples[a]
        if (task, a) not in planned:
            cells.append("–")
            continue
        if not v:
            cells.append("not run")
            continue
        m, s = mean_std(v)
        text = f"{fmt_number(m)} ± {fmt_number(s)}" if len(v) > 1 else fmt_number(m)  # one seed
        if marks is not None and a == marks.best:
            text = f"**{text}**"
        elif marks is not None and marks.not_different(a):
            text = f"<ins>{text}</ins>"
        if len(v) < len(plan.seeds):
            text += f" ({len(v)} of {len(plan.seeds)} seeds)"
        cells.append(text)
    return cells


def overlap_note(summary: Sequence[dict]) -> str:
    """The one-line warning under a table whose test split overlaps training, from the
    runs' records; empty when no run's test robots are training robots."""
    shared = [r for r in summary if r.get("zero_shot_files_in_training")]
    if not shared:
        return ""
    seen = _only(r["zero_shot_files_in_training"] for r in shared)
    files = _only(r.get("zero_shot_robots") for r in shared)
    distinct = _only(r.get("zero_shot_num_distinct") for r in shared)
    if seen is None or files is None:
        return ("Warning: the test robots of some runs are training robots; the distinct "
                "unseen rows leave them out.")  # fmt: skip
    return (
        f"Warning: the test split overlaps training: {overlap_phrase(seen, files, distinct)} "
        "([../unimal100.md](../unimal100.md)); the distinct unseen rows leave the training "
        "robots out and count each robot once."
    )


def noise_note(summary: Sequence[dict]) -> str:
    """How much of a run's score is episode sampling: the range of the runs' standard errors."""
    se = [r["zero_shot_episode_se"] for r in summary if r.get("zero_shot_episode_se") is not None]
    if not se:
        return ""
    spread = f"{min(se):.1f}-{max(se):.1f}" if len(se) > 1 else f"{se[0]:.1f}"
    return (
        f"; sampling that few episodes puts a standard error of {spread} on a run's "
        "score, about how far more episodes could move it"
    )


def comparisons(plan: Plan, summary: Sequence[dict], score: str) -> list[str]:
    """ModuMorph against each other arm per task (MetaMorph* and its variants first),
    Welch's t-test, on the test robots ``score`` names."""
    legend = arm_legend(plan, TABLE_HEADINGS)
    out = []
    for task in TASK_ORDER:
        rows = [r for r in summary if r["task"] == task and r["group"] == task
                and r[score] is not None]  # fmt: skip
        a = [r[score] for r in rows if r["arm"] == "modumorph"]
        others = legend.ordered({r["arm"] for r in rows} - {"modumorph"}, TABLE_METHOD_ORDER)
        for other in others:
            b = [r[score] for r in rows if r["arm"] == other]
            if len(a) < 2 or len(b) < 2:
                continue
            w = welch(a, b)
            words = score_words(score, rows)
            out.append(f"- {TASK_LABELS[task]}{', ' + words if words else ''}: ModuMorph "
                       f"{np.mean(a):,.1f} vs "
                       f"{legend.label(other)} {np.mean(b):,.1f}, Welch's t-test "
                       f"p = {w.p:.3g} ({len(a)} and {len(b)} seeds)")  # fmt: skip
    return out


def group_table(rows: Sequence[dict]) -> str:
    head = ("| run | env steps | training return (per robot, last 10 %) | episode length | "
            "falls | zero-shot, all files | zero-shot, distinct unseen | KL early stops | "
            "max approx_kl (threshold) | parameters | precision |")  # fmt: skip
    lines = [head, "|---" * 11 + "|"]
    for r in rows:
        lines.append(
            f"| {r['arm']}-s{r['seed']} | {r['env_steps'] / 1e6:.2f}M | "
            f"{_fmt(r['train_return_final'])} | {_fmt(r['train_length_final'])} | "
            f"{_fmt(r['train_fall_fraction_final'], 2)} | {_fmt(r['zero_shot_mean'])} | "
            f"{_fmt(r['zero_shot_distinct_unseen'])} | {r['kl_early_stops']} of "
            f"{r['iterations']} | {_fmt(r['approx_kl_max'], 3)} ({r['kl_threshold']}) | "
            f"{_fmt(r.get('parameters'))} | {r.get('precision') or '–'} |"
        )  # fmt: skip
    return "\n".join(lines) + "\n"


def _run_state(plan: Plan, places: Places, r: StudyRun) -> str:
    """A run's line in status.md; a run without its variants names the rerun that gives them."""
    if not is_recorded(places, r):
        return "to do"
    if plan.variants is None or not r.cell.variants:
        return "done"
    if has_variants(places, r):
        return "done, variants done"
    again = rerun_for_variants(plan, r)
    return "done, variants not done" + (f" ({again} trains it again for them)" if again else "")


def rerun_for_variants(plan: Plan, r: StudyRun) -> str | None:
    """The key of the later run of the same task, arm and seed (a rerun group) that is
    evaluated on the variants, where the plan has one: a recorded run whose checkpoint is gone
    gets its variants from it."""
    again = [x for x in plan.runs() if x.cell.folder != r.cell.folder and x.cell.variants
             and (x.cell.task, x.arm.name, x.seed) == (r.cell.task, r.arm.name, r.seed)]  # fmt: skip
    return again[0].key if again else None


def collect(plan: Plan, places: Places) -> list[dict]:
    """Rebuild every results file of ``places.docs`` from the records."""
    docs = places.docs
    done = [r for r in plan.runs() if is_recorded(places, r)]
    summary = [run_summary(plan, places, r) for r in done]
    write_text_atomic(docs / "summary.json", json.dumps(summary, indent=1) + "\n")
    status = ["# Study status", "",
              f"{len(done)} of {len(plan.runs())} runs recorded, listed in the order the "
              "driver trains them.", ""]  # fmt: skip
    for r in plan.runs():
        status.append(f"- {r.key}: {_run_state(plan, places, r)}")
    write_text_atomic(docs / "status.md", "\n".join(status) + "\n")
    parts = [f"# The study's table ({len(done)} of {len(plan.runs())} runs recorded)", "",
             f"Zero-shot return on the test robots, mean ± std over seeds (ddof 0); "
             f"{plan.episodes} episodes per robot (the paper: {PAPER_EPISODES}){noise_note(summary)}"
             ". Per environment, the scores on all test files (the published split, "
             "comparable with the paper) and on the distinct test robots that no training "
             "robot is, side by side. Bold: best in its row; underlined: not significantly "
             "different from the best (Welch's t-test, p >= 0.05, at least 2 seeds each); "
             "–: not in the study's plan.", ""]  # fmt: skip
    parts += ["## Zero-shot on the test robots", "", paper_table(plan, summary)]
    warning = overlap_note(summary)
    parts += [warning, ""] if warning else []
    for score in SCORES:
        parts += comparisons(plan, summary, score)
    parts += [""]
    reruns = [r for r in summary if r["group"] != r["task"]]
    if reruns:
        parts += [
            "## Reruns",
            "",
            group_table(reruns),
            rerun_table(summary, arm_legend(plan, TABLE_HEADINGS).label),
        ]
    for task, runs in variant_runs(plan, places).items():
        parts += [f"## {TASK_LABELS.get(task, task)}: zero-shot on the variants", "",
                  f"{len(runs)} runs evaluated; the table and figure: [{task}/variants.md]"
                  f"({task}/variants.md).", ""]  # fmt: skip
        write_variants(plan, places, task, runs)
    write_text_atomic(docs / "table.md", "\n".join(parts) + "\n")
    for folder in sorted({r.cell.folder for r in done}):
        rows = [s for s in summary if s["group"] == folder]
        write_text_atomic(docs / folder / "table.md", group_table(rows))
        curves = []
        for r in done:
            if r.cell.folder == folder:
                c = figures.read_curve(places.record(r))
                curves.append(dataclasses.replace(c, method=r.arm.name))
        figures.plot_training_curves(
            curves, docs / folder / "curves",
            title=f"{folder}: {max(r.cell.steps for r in done if r.cell.folder == folder):,} "
            "steps per run", legend=arm_legend(plan),
        )  # fmt: skip
    return summary


def variant_runs(plan: Plan, places: Places) -> dict[str, list[VariantRun]]:
    """Per task, the recorded runs with a variants evaluation. A (method, seed) recorded in
    two groups (a rerun of a run whose checkpoint was gone) counts once: the later in the
    plan, the one the variants were evaluated on."""
    by_task: dict[str, dict[tuple[str, int], VariantRun]] = {}
    for r in plan.runs():
        if r.cell.variants and is_recorded(places, r) and has_variants(places, r):
            runs = by_task.setdefault(r.cell.task, {})
            runs[(r.arm.name, r.seed)] = VariantRun(r.arm.name, r.seed, places.record(r),
                                                    VARIANTS)  # fmt: skip
    return {task: list(runs.values()) for task, runs in by_task.items()}


def write_variants(plan: Plan, places: Places, task: str, runs: list[VariantRun]) -> None:
    """``<task>/variants.md`` (score and ratio tables) and ``<task>/variants.png``."""
    v = plan.variants
    label = TASK_LABELS.get(task, task)
    what = ("" if v is None else
            f"{v.per_parameter} variants per parameter of {v.robots} training robots drawn "
            f"with seed {v.seed} (`modumorph robots vary {plan.robots} --out DIR --seed {v.seed} "
            f"--variants {v.per_parameter} --robots-count {v.robots}`; made by the library's "
            f"generator the paper's way, not the official variant files), {v.episodes} "
            f"episodes of at most {v.episode_steps} steps per robot (the paper's zero-shot "
            f"protocol: {PAPER_EPISODES}). ")  # fmt: skip
    planned = list(dict.fromkeys((r.arm.name, r.seed) for r in plan.runs()
                                 if r.cell.variants and r.cell.task == task))  # fmt: skip
    pending = [k for k in planned if k not in {(r.method, r.seed) for r in runs}]
    waiting = ("" if not pending else " Not evaluated yet (rows of `not run`): "
               + ", ".join(f"{m}-s{s}" for m, s in pending) + ".")  # fmt: skip
    parts = [f"# {label}: zero-shot on the kinematics and dynamics variants", "",
             what + "Which robots and their digest: [../variants.json](../variants.json). "
             "Runs: " + ", ".join(f"{r.method}-s{r.seed}" for r in runs) + "." + waiting,
             ""]  # fmt: skip
    tables = {}
    expected = list(dict.fromkeys(m for m, _ in planned))
    for value, heading in (("score", "Mean return over the variant robots"),
                           ("ratio", "Score as a fraction of the same robots unvaried")):  # fmt: skip
        tables[value] = variant_table(runs, value=value, legend=arm_legend(plan),
                                      expected=expected)  # fmt: skip
        parts += [f"## {heading}", "", table_markdown(tables[value], 2 if value == "ratio"
                                                      else 0)]  # fmt: skip
    parts.append("![variants](variants.png)")
    write_text_atomic(places.docs / task / "variants.md", "\n".join(parts) + "\n")
    plot_variant_table(tables["score"], places.docs / task / "variants",
                       title=f"{label}: zero-shot on the variants")  # fmt: skip
