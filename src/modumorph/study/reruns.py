"""Whether a rerun reproduces: each rerun arm beside the first runs of the same method, task
and seeds, on every score, with Welch's test of the two sets of seeds.

A rerun (a group such as ``ft-rerun``) trains the same configs again on the code of its day,
because the first runs' checkpoints are gone. Its runs are not bit-identical to the first
ones (other code, other machines), so the question is statistical: do the seeds of the rerun
score like the seeds of the first runs, and does the comparison between methods hold in the
rerun alone?
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from modumorph.evaluation.stats import fmt_number, mean_std, welch

# score key -> what it is, in the order the table shows them
SCORES = {
    "zero_shot_mean": "zero-shot, all test files",
    "zero_shot_distinct_unseen": "zero-shot, distinct unseen",
    "train_return_final": "training return (last 10 %)",
}


def _value(x) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _seeds(rows: Sequence[dict], score: str) -> dict[int, float]:
    return {r["seed"]: v for r in rows if (v := _value(r.get(score))) is not None}


def _cell(values: dict[int, float]) -> str:
    if not values:
        return "–"
    v = [values[s] for s in sorted(values)]
    spread = " ({} ± {})".format(*map(fmt_number, mean_std(v))) if len(v) >= 2 else ""
    return ", ".join(fmt_number(x) for x in v) + spread


def _p(a: dict[int, float], b: dict[int, float]) -> str:
    w = welch(list(a.values()), list(b.values()))
    return "–" if w.p is None else f"{w.p:.2g}"


def rerun_table(summary: Sequence[dict], label: Callable[[str], str] = str) -> str:
    """Markdown: per rerun group, arm and score, the first runs' seeds, the rerun's seeds
    (each as values in seed order, then mean ± std over seeds, ddof 0) and Welch's p of the
    two; then, per score, the rerun's ModuMorph against each other arm of the rerun. Empty
    when ``summary`` holds no rerun. ``label`` names an arm."""
    reruns = [r for r in summary if r["group"] != r["task"]]
    out: list[str] = []
    for group in dict.fromkeys(r["group"] for r in reruns):
        rows = [r for r in reruns if r["group"] == group]
        task = rows[0]["task"]
        out += [f"{group}: each arm beside its first runs on {task} (the same configs and "
                "seeds); values in seed order, then mean ± std over seeds; Welch's p of the "
                "two sets of seeds (a small p: the rerun does not reproduce).", "",
                "| arm | score | first runs | rerun | p, first vs rerun |",
                "|---|---|---|---|---|"]  # fmt: skip
        arms = list(dict.fromkeys(r["arm"] for r in rows))
        for arm in arms:
            again = [r for r in rows if r["arm"] == arm]
            first = [r for r in summary if r["group"] == task and r["task"] == task
                     and r["arm"] == arm and r["seed"] in {x["seed"] for x in again}]  # fmt: skip
            for score, words in SCORES.items():
                a, b = _seeds(first, score), _seeds(again, score)
                out.append(f"| {label(arm)} | {words} | {_cell(a)} | {_cell(b)} | "
                           f"{_p(a, b)} |")  # fmt: skip
        out.append("")
        if "modumorph" in arms:
            mm = [r for r in rows if r["arm"] == "modumorph"]
            for other in (a for a in arms if a != "modumorph"):
                theirs = [r for r in rows if r["arm"] == other]
                ps = [f"{words} p = {_p(_seeds(mm, s), _seeds(theirs, s))}"
                      for s, words in SCORES.items()]  # fmt: skip
                out.append(f"- {group}, ModuMorph vs {label(other)} in the rerun "
                           "alone (Welch): " + "; ".join(ps))  # fmt: skip
            out.append("")
    return "\n".join(out)
