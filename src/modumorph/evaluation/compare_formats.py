"""A comparison :class:`~modumorph.evaluation.compare.Table` as Markdown, LaTeX or CSV.

Markdown marks the best **bold** and the Welch's-test ties with †, LaTeX with ``\\bf`` and
``\\underline`` (the paper's table), CSV has one row per cell with every seed's value. A task
is two columns side by side: all files (the published split) and the distinct unseen robots.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable

from modumorph.errors import ModumorphError
from modumorph.evaluation.compare import ALL, SPLITS, TASK_LABELS, UNSEEN, Cell, Table, label
from modumorph.evaluation.stats import fmt_number


def _decimals(table: Table, decimals: int | None) -> int:
    if decimals is not None:
        return decimals
    biggest = max((abs(c.mean) for c in table.cells.values() if math.isfinite(c.mean)), default=0)
    return 0 if biggest >= 100 else 1 if biggest >= 10 else 2


def _grid(table: Table, transpose: bool) -> tuple[list, list, Callable[..., Cell | None]]:
    """Row keys, column keys and a lookup (row, col) -> cell, in the requested orientation.
    A task is two keys, ``(task, "all")`` and ``(task, "unseen")``, side by side."""
    tasks = [(t, split) for t in table.tasks for split in SPLITS]
    if transpose:  # the paper's orientation: environments as rows, methods as columns
        return tasks, table.groups, lambda r, c: table.view(r[1]).get((c, r[0]))
    return table.groups, tasks, lambda r, c: table.view(c[1]).get((r, c[0]))


def _task_label(table: Table, key: tuple[str, str]) -> str:
    task, split = key
    n = table.robots(task, split)
    what = "all" if split == ALL else "distinct unseen"
    return f"{TASK_LABELS.get(task, task)} ({what}{' ' + n if n else ''})"


def _row_label(table: Table, key, transpose: bool) -> str:
    return _task_label(table, key) if transpose else label(table.by, key)


def _col_label(table: Table, key, transpose: bool) -> str:
    return label(table.by, key) if transpose else _task_label(table, key)


def _number(cell: Cell, decimals: int, pm: str) -> str:
    """``mean ± std``; a single seed has no spread to show, so just the mean."""
    mean = fmt_number(cell.mean, decimals, grouping=False)
    if len(cell.scores) == 1:
        return mean
    return f"{mean}{pm}{fmt_number(cell.std, decimals, grouping=False)}"


def _missing(table: Table, r, c, transpose: bool, dash: str) -> str:
    """A dash where the group has no run of the task; n/a where its runs have no
    distinct-unseen mean."""
    group, (task, _) = (c, r) if transpose else (r, c)
    return "n/a" if (group, task) in table.cells else dash


def to_markdown(table: Table, decimals: int | None = None, transpose: bool = False) -> str:
    d = _decimals(table, decimals)
    rows, cols, get = _grid(table, transpose)
    corner = "Environment" if transpose else ("Method" if table.by == "method" else table.by)
    lines = [
        "| " + " | ".join([corner, *(_col_label(table, c, transpose) for c in cols)]) + " |",
        "|---" + "|---:" * len(cols) + "|",
    ]
    for r in rows:
        out = [_row_label(table, r, transpose)]
        for c in cols:
            cell = get(r, c)
            if cell is None:
                out.append(_missing(table, r, c, transpose, "–"))
                continue
            text = _number(cell, d, " ± ")
            out.append(f"**{text}**" if cell.best else f"{text} †" if cell.not_different else text)
        lines.append("| " + " | ".join(out) + " |")
    lines.append("")
    lines.append(
        f"- **Bold**: best per environment. †: not significantly different from the best "
        f"(Welch's t-test, p ≥ {table.alpha:g})."
    )
    lines.extend(f"- {note}" for note in table.notes)
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("&", r"\&"), ("%", r"\%"),
                 ("#", r"\#"), ("$", r"\$")):  # fmt: skip
        text = text.replace(a, b)
    return text


def to_latex(table: Table, decimals: int | None = None, transpose: bool = False) -> str:
    d = _decimals(table, decimals)
    rows, cols, get = _grid(table, transpose)
    corner = "Environment" if transpose else ("Method" if table.by == "method" else table.by)
    lines = [
        f"% Bold: best per environment; underline: not significantly different from the best "
        f"(Welch's t-test, p >= {table.alpha:g}).",
        *(f"% {_tex(n)}" for n in table.notes),
        r"\begin{tabular}{l" + "c" * len(cols) + "}",
        r"\toprule",
        " & ".join([_tex(corner), *(_tex(_col_label(table, c, transpose)) for c in cols)]) + r" \\",
        r"\midrule",
    ]
    for r in rows:
        out = [_tex(_row_label(table, r, transpose))]
        for c in cols:
            cell = get(r, c)
            if cell is None:
                out.append(_missing(table, r, c, transpose, "--"))
                continue
            text = _number(cell, d, r"\pm")
            if cell.best:
                text = rf"\bf{{{text}}}"
            elif cell.not_different:
                text = rf"\underline{{{text}}}"
            out.append(f"${text}$")
        lines.append(" & ".join(out) + r" \\")
    lines.append(r"\bottomrule")
    single = [n for n in table.notes if n.startswith(("Single seed", "No significance"))]
    for note in single:
        lines.append(rf"\multicolumn{{{len(cols) + 1}}}{{l}}{{\footnotesize {_tex(note)}}} \\")
    lines.append(r"\end{tabular}")
    return "\n".join(lines) + "\n"


CSV_COLUMNS = ("task", "mean", "std", "n_seeds", "seeds", "values", "best",
               "not_significantly_different", "p_value_vs_best", "test", "runs", "evaluations",
               "n_robots", "unseen_mean", "unseen_std", "unseen_values", "unseen_best",
               "unseen_not_significantly_different", "unseen_p_value_vs_best",
               "n_distinct_unseen")  # fmt: skip


def to_csv(table: Table) -> str:
    """One row per cell (long format); ``best`` and the tie flag as true/false."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([table.by, *CSV_COLUMNS])
    for g in table.groups:
        for t in table.tasks:
            cell = table.cells.get((g, t))
            if cell is None:
                continue
            if cell.best:
                test = "best"
            elif cell.p_value is None:
                test = cell.test_note or "untested"
            else:
                test = "welch"
            writer.writerow([
                g, t, repr(cell.mean), repr(cell.std), len(cell.scores),
                ";".join(map(str, cell.seeds)), ";".join(repr(v) for v in cell.values),
                str(cell.best).lower(), str(cell.not_different).lower(),
                "" if cell.p_value is None else repr(cell.p_value), test,
                ";".join(str(s.run) for s in cell.scores),
                ";".join(s.evaluation for s in cell.scores),
                table.robots(t, ALL), *_unseen_columns(table, g, t),
            ])  # fmt: skip
    return buf.getvalue()


def _unseen_columns(table: Table, group: str, task: str) -> list[str]:
    cell = table.unseen.get((group, task))
    if cell is None:
        return ["", "", "", "", "", "", table.robots(task, UNSEEN)]
    return [repr(cell.mean), repr(cell.std), ";".join(repr(v) for v in cell.values),
            str(cell.best).lower(), str(cell.not_different).lower(),
            "" if cell.p_value is None else repr(cell.p_value), table.robots(task, UNSEEN)]  # fmt: skip


def render(table: Table, fmt: str, decimals: int | None = None, transpose: bool = False) -> str:
    if fmt == "md":
        return to_markdown(table, decimals, transpose)
    if fmt == "latex":
        return to_latex(table, decimals, transpose)
    if fmt == "csv":
        return to_csv(table)
    raise ModumorphError(f"--format: expected md, latex or csv, got {fmt!r}")
