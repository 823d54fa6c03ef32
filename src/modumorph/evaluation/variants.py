"""Zero-shot scores on kinematics and dynamics variants, one per varied parameter.

The paper's ``fig:eval_variation`` has one column per context parameter (armature, density,
damping, gear, limb_params, joint_angle). A variants folder (``modumorph robots vary``, or the
benchmark's own files) holds ``kinematics/`` and ``dynamics/`` suites of robots named
``<robot>_<parameter>_<k>``. Each suite is evaluated like any other (resumable, in
``RUN_DIR/evaluation/<name>/kinematics`` and ``.../dynamics``), and so are the unvaried
originals (``.../originals``), so that every score also comes as a ratio to the same robots
unvaried: how much of its performance a policy keeps under the variation.

Across runs, :func:`variant_table` builds the paper's per-parameter comparison (mean ± std over
seeds per method, best and Welch's-test ties, ModuMorph against MetaMorph*), rendered by
:func:`table_markdown` / :func:`table_latex` and drawn by :func:`plot_variant_table`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from modumorph.errors import ModumorphError
from modumorph.evaluation.evaluate import (
    Evaluation,
    Progress,
    evaluate_run,
    suite_robot_meta,
)
from modumorph.evaluation.legend import Legend
from modumorph.evaluation.stats import (
    ParameterScore,
    WelchResult,
    fmt_number,
    mark_best,
    mean_std,
    variant_scores,
    welch,
)
from modumorph.evaluation.zero_shot import EvalProtocol, check_tokens
from modumorph.fileio import write_text_atomic
from modumorph.robots.suites import (
    Suite,
    benchmark_variants_dir,
    open_suite,
    resolve_suite,
    suite_label,
    variants_label,
)
from modumorph.robots.variant_suites import read_manifest
from modumorph.robots.variations import GROUPS, NAME_ALIASES, PARAMETERS, parse_variant_name

FORMAT = "modumorph-variants/1"
VARIANTS_JSON = "variants.json"
NOT_RUN = "not run"  # a method of the plan without a variants evaluation yet
VARIANTS_CSV = "variants.csv"


@dataclass(frozen=True)
class VariantSuites:
    """The two variant suites of a folder and, per variant, (original, parameter)."""

    root: Path
    suites: dict[str, Suite]  # "kinematics" / "dynamics" -> suite
    info: dict[str, tuple[str, str]]  # variant robot -> (variant_of, parameter)

    @property
    def originals(self) -> list[str]:
        return sorted({orig for orig, _ in self.info.values()})


def open_variants(path: str | Path) -> VariantSuites:
    """Open a variants folder (or ``unimal-100``: the benchmark's official variants); a
    one-line error when a subfolder is missing."""
    root = benchmark_variants_dir(path).expanduser()
    if not root.is_dir():
        raise ModumorphError(f"{root}: variants directory does not exist")
    missing = [g for g in GROUPS if not (root / g / "xml").is_dir()]
    if missing:
        raise ModumorphError(
            f"{root}: not a variants directory (no {' or '.join(f'{g}/xml' for g in missing)} "
            "folder; make one with: modumorph robots vary SUITE --out DIR)"
        )
    suites = {g: open_suite(root / g) for g in GROUPS}
    info: dict[str, tuple[str, str]] = {}
    for suite in suites.values():
        meta = suite_robot_meta(suite)
        for name in suite.names:
            info[name] = _variant_info(suite, name, meta.get(name))
    return VariantSuites(root, suites, info)


def _variant_info(suite: Suite, name: str, meta: dict[str, str] | None) -> tuple[str, str]:
    if meta is not None:
        return meta["variant_of"], NAME_ALIASES.get(meta["parameter"], meta["parameter"])
    parsed = parse_variant_name(name)
    if parsed is None:
        raise ModumorphError(
            f"{suite.xml_path(name)}: cannot tell the original robot and the parameter (no "
            "'variant_of'/'parameter' in its metadata, name not <robot>_<parameter>_<k>)"
        )
    return parsed[0], parsed[1]


def originals_suite(variants: VariantSuites, robots: str | None, training: str | None) -> Suite:
    """The unvaried robots: from ``robots`` (a suite), else the run's training suite."""
    wanted = variants.originals
    if robots is not None:
        suite, where = resolve_suite(robots), "--robots"
    elif training is not None:
        try:
            suite, where = resolve_suite(training), "the run's training suite"
        except ModumorphError as exc:
            raise ModumorphError(f"{exc}; pass --robots DIR with the unvaried robots") from None
    else:
        raise ModumorphError("pass --robots DIR with the unvaried robots of the variants")
    absent = [n for n in wanted if n not in suite.names]
    if absent:
        raise ModumorphError(
            f"{suite.root}: {where} has no robot {absent[0]} (the original of "
            f"{len(absent)} variant robot group(s)); pass --robots DIR with the unvaried robots"
        )
    return Suite(suite.root, tuple(wanted))


@dataclass
class VariantReport:
    """Scores per parameter plus the three evaluations they come from."""

    path: Path
    scores: dict[str, ParameterScore]
    evaluations: dict[str, Evaluation]  # kinematics, dynamics, originals
    header: dict

    def to_json(self) -> dict:
        originals = self.evaluations["originals"]
        return {
            "format": FORMAT,
            **self.header,
            "complete": all(ev.complete for ev in self.evaluations.values()),
            "original_score": originals.suite_mean,
            "parameters": {
                p: {
                    "group": _group(p),
                    "score": s.score,
                    "std_over_robots": s.std,
                    "robots": s.robots,
                    "originals": s.originals,
                    "original_score": s.original_score,
                    "ratio": None if math.isnan(s.ratio) else s.ratio,
                }
                for p, s in self.scores.items()
            },
            "evaluations": {k: ev.header["name"] for k, ev in self.evaluations.items()},
        }


def _group(parameter: str) -> str:
    return next(g for g, members in GROUPS.items() if parameter in members)


def evaluate_variants(
    loaded,
    variants_dir: str | Path,
    protocol: EvalProtocol,
    workers: int = 2,
    robots: str | None = None,
    name: str | None = None,
    progress: Progress | None = None,
) -> VariantReport:
    """Evaluate both variant suites and the originals; write ``variants.json``/``.csv``."""
    variants = open_variants(variants_dir)
    originals = originals_suite(variants, robots, loaded.config.robots)
    name = name or f"{variants.root.name}_{protocol.tag}"
    out = loaded.evaluations / name
    evaluations = {}
    jobs = [*((g, s, None) for g, s in variants.suites.items()), ("originals", originals, {})]
    for _, suite, _ in jobs:  # every suite checked before the first worker starts
        check_tokens(suite, loaded.config.num_tokens)
    for group, suite, meta in jobs:
        evaluations[group] = evaluate_run(
            loaded, suite, protocol, workers, name=f"{name}/{group}", robot_meta=meta,
            progress=progress, identity=False,  # variants and originals: training robots by design
        )  # fmt: skip
    means: dict[str, float] = {}
    for group in GROUPS:
        means.update(evaluations[group].robot_means)
    scores = variant_scores(
        means, variants.info, evaluations["originals"].robot_means, parameters=PARAMETERS
    )
    header = {
        "name": name,
        "method": loaded.method,
        "task": loaded.task,
        "train_seed": loaded.seed,
        "checkpoint": loaded.checkpoint,
        "protocol": protocol.to_dict(),
        "variants": variants_label(variants.root),
        "originals": suite_label(originals.root),
    }
    record = read_manifest(variants.root)  # robots vary's vary.json; none for official folders
    if record is not None:
        header["skipped_variants"] = record.get("skipped", [])
    report = VariantReport(out, scores, evaluations, header)
    write_report(report)
    return report


def write_report(report: VariantReport) -> None:
    write_text_atomic(report.path / VARIANTS_JSON, json.dumps(report.to_json(), indent=1) + "\n")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["parameter", "group", "score", "std_over_robots", "robots", "originals",
                     "original_score", "ratio"])  # fmt: skip
    for p, s in report.scores.items():
        writer.writerow([p, _group(p), repr(s.score), repr(s.std), s.robots, s.originals,
                         repr(s.original_score), "" if math.isnan(s.ratio) else repr(s.ratio)])  # fmt: skip
    write_text_atomic(report.path / VARIANTS_CSV, buf.getvalue())


def format_report(report: VariantReport) -> str:
    """Six columns (one per parameter): score, unvaried score, ratio."""
    params = [p for p in PARAMETERS if p in report.scores]
    width = max(11, *(len(p) for p in params))
    head = f"{'':<9}" + "".join(f"{p:>{width + 2}}" for p in params)
    rows = [head]
    for label, get in (
        ("score", lambda s: f"{s.score:.2f}"),
        ("unvaried", lambda s: f"{s.original_score:.2f}"),
        ("ratio", lambda s: "n/a" if math.isnan(s.ratio) else f"{s.ratio:.3f}"),
        ("robots", lambda s: str(s.robots)),
    ):
        rows.append(
            f"{label:<9}" + "".join(f"{get(report.scores[p]):>{width + 2}}" for p in params)
        )
    originals = report.evaluations["originals"]
    rows.append(
        f"unvaried robots: {len(originals.names)}, mean {originals.suite_mean:.2f}; "
        f"files: {report.path / VARIANTS_JSON}"
    )
    return "\n".join(rows)


# -- several runs: the per-parameter table and figure -------------------------------------------
# ModuMorph and MetaMorph* first (the paper's comparison), then the other methods; a variant
# of a method (the study's capacity control) right after its method.
TABLE_METHOD_ORDER = ("modumorph", "metamorph-star", "metamorph", "fa", "hn", "mlp")


@dataclass(frozen=True)
class VariantRun:
    """One run evaluated on a variant suite: its method, training seed and run directory;
    ``evaluation`` names the folder under ``RUN_DIR/evaluation`` (None: its only one)."""

    method: str
    seed: int
    run_dir: Path
    evaluation: str | None = None


@dataclass
class ParameterCell:
    """One (method, parameter) entry: the per-seed values and how they compare with the best."""

    method: str
    parameter: str
    seeds: list[int]
    values: list[float]
    mean: float = 0.0
    std: float = 0.0
    best: bool = False
    not_different: bool = False  # Welch's test against the best, p >= alpha
    p_vs_best: float | None = None


@dataclass
class VariantTable:
    """Per parameter, mean ± std over seeds per method, the best and its ties, and ModuMorph
    against MetaMorph* (Welch's test over seeds)."""

    methods: list[str]
    parameters: list[str]
    cells: dict[tuple[str, str], ParameterCell]
    modumorph_vs_star: dict[str, WelchResult]
    value: str
    alpha: float
    ddof: int
    sources: dict[tuple[str, int], Path]  # (method, seed) -> the variants.json read
    legend: Legend = field(default_factory=Legend)  # how the methods are named and coloured


def variant_table(
    runs: Sequence[VariantRun | tuple],
    value: str = "score",
    alpha: float = 0.05,
    ddof: int = 0,
    legend: Legend | None = None,
    expected: Sequence[str] = (),
) -> VariantTable:
    """The per-parameter table of ``runs`` (``VariantRun`` or (method, seed, run_dir[, name])).
    A run's method may name a variant of a method in ``legend``: its rows sort after that
    method's and carry its label. A method of ``expected`` without a run gets a row of
    ``not run``, so that a table of a study under way never hides a method by leaving it out.

    ``value``: ``score`` (mean return over the variant robots, the paper's figure) or ``ratio``
    (that score over the same robots unvaried). The best per parameter is the highest mean;
    entries not significantly different from it are Welch's-test ties at ``alpha``
    (:func:`~modumorph.evaluation.stats.mark_best`). Entries of one seed take part only
    where no entry has more (a mean without a spread can be neither best nor tied). A run with no complete variants
    evaluation, or two runs of one (method, seed), is a one-line error.
    """
    if value not in ("score", "ratio"):
        raise ModumorphError(f"variant table: value must be 'score' or 'ratio', got {value!r}")
    runs = [r if isinstance(r, VariantRun) else VariantRun(r[0], int(r[1]), Path(r[2]), *r[3:])
            for r in runs]  # fmt: skip
    if not runs:
        raise ModumorphError("variant table: no runs")
    per_run: dict[tuple[str, int], dict[str, float]] = {}
    sources: dict[tuple[str, int], Path] = {}
    for run in runs:
        key = (run.method, run.seed)
        if key in per_run:
            raise ModumorphError(f"variant table: {sources[key].parents[3]} and {run.run_dir} "
                                 f"are both {run.method} with seed {run.seed}")  # fmt: skip
        sources[key] = _variants_json(run)
        per_run[key] = _parameter_values(sources[key], value)
    legend = legend or Legend()
    methods = legend.ordered({k[0] for k in per_run} | set(expected), TABLE_METHOD_ORDER)
    found = {p for values in per_run.values() for p in values}
    parameters = [p for p in PARAMETERS if p in found] + sorted(found - set(PARAMETERS))
    cells: dict[tuple[str, str], ParameterCell] = {}
    for (method, seed), values in sorted(per_run.items()):
        for parameter, v in values.items():
            cell = cells.setdefault((method, parameter), ParameterCell(method, parameter, [], []))
            cell.seeds.append(seed)
            cell.values.append(v)
    for cell in cells.values():
        cell.mean, cell.std = mean_std(cell.values, ddof=ddof)
    star: dict[str, WelchResult] = {}
    for parameter in parameters:
        column = {m: cells[(m, parameter)].values for m in methods if (m, parameter) in cells}
        # a one-seed entry has no spread to test: while others have seeds, it is not ranked
        ranked = {m: v for m, v in column.items() if len(v) >= 2} or column
        marks = mark_best(ranked, alpha)
        for m in column:
            cell = cells[(m, parameter)]
            cell.best = m == marks.best
            cell.not_different = marks.not_different(m)
            test = marks.tests.get(m)
            cell.p_vs_best = None if test is None else test.p
        if "modumorph" in column and "metamorph-star" in column:
            star[parameter] = welch(column["modumorph"], column["metamorph-star"])
    return VariantTable(methods, parameters, cells, star, value, alpha, ddof, sources, legend)


def _variants_json(run: VariantRun) -> Path:
    root = Path(run.run_dir) / "evaluation"
    if run.evaluation is not None:
        path = root / run.evaluation / VARIANTS_JSON
        if not path.is_file():
            raise ModumorphError(f"{run.run_dir}: no variants evaluation named "
                                 f"{run.evaluation!r} ({path} missing)")  # fmt: skip
        return path
    found = sorted(root.rglob(VARIANTS_JSON)) if root.is_dir() else []
    if len(found) != 1:
        names = ", ".join(str(p.parent.relative_to(root)) for p in found) or "none"
        raise ModumorphError(f"{run.run_dir}: {len(found)} variants evaluations ({names}); "
                             "name one (VariantRun.evaluation)")  # fmt: skip
    return found[0]


def _parameter_values(path: Path, value: str) -> dict[str, float]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        params = data["parameters"] if data.get("format") == FORMAT else None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ModumorphError(f"{path}: unreadable variants evaluation ({exc})") from None
    if not isinstance(params, dict):
        raise ModumorphError(f"{path}: not a variants evaluation (format {FORMAT} expected)")
    if not data.get("complete", False):
        raise ModumorphError(f"{path}: incomplete variants evaluation; rerun the same "
                             "modumorph evaluate --variants command to finish it")  # fmt: skip
    out = {}
    for parameter, rec in params.items():
        v = rec.get(value) if isinstance(rec, dict) else None
        if isinstance(v, int | float) and math.isfinite(v):
            out[parameter] = float(v)
    return out


def table_markdown(table: VariantTable, decimals: int = 1) -> str:
    """Methods as rows, parameters as columns; **best**, _underlined_ (Markdown ``<u>``) ties,
    and a last row of ModuMorph vs MetaMorph* p-values."""
    head = ["Method", *table.parameters]
    lines = ["| " + " | ".join(head) + " |", "|---" + "|---:" * len(table.parameters) + "|"]
    for m in table.methods:
        row = [table.legend.label(m)]
        for p in table.parameters:
            cell = table.cells.get((m, p))
            row.append(NOT_RUN if not _has_runs(table, m) else
                       _cell_text(cell, decimals, " ± ", "**{}**", "<u>{}</u>"))  # fmt: skip
        lines.append("| " + " | ".join(row) + " |")
    if table.modumorph_vs_star:
        row = ["p (ModuMorph vs MetaMorph*)"]
        row += [_p_text(table.modumorph_vs_star.get(p)) for p in table.parameters]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", _table_note(table)]
    return "\n".join(lines) + "\n"


def table_latex(table: VariantTable, decimals: int = 1) -> str:
    """The same table in LaTeX (booktabs): ``\\bf`` best, ``\\underline`` ties."""
    lines = [f"% {_table_note(table)}", r"\begin{tabular}{l" + "c" * len(table.parameters) + "}",
             r"\toprule", " & ".join(["Method", *(p.replace("_", r"\_") for p in
                                                  table.parameters)]) + r" \\", r"\midrule"]  # fmt: skip
    for m in table.methods:
        row = [table.legend.label(m).replace("*", "$^*$")]
        for p in table.parameters:
            text = _cell_text(table.cells.get((m, p)), decimals, r"\pm", r"\bf{{{}}}",
                              r"\underline{{{}}}")  # fmt: skip
            text = NOT_RUN if not _has_runs(table, m) else text
            row.append(text if text in ("--", NOT_RUN) else f"${text}$")
        lines.append(" & ".join(row) + r" \\")
    if table.modumorph_vs_star:
        lines.append(r"\midrule")
        cells = [_p_text(table.modumorph_vs_star.get(p)) for p in table.parameters]
        lines.append(" & ".join(["$p$ (ModuMorph vs MetaMorph$^*$)", *cells]) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"


def _has_runs(table: VariantTable, method: str) -> bool:
    return any(k[0] == method for k in table.sources)


def _cell_text(cell: ParameterCell | None, d: int, pm: str, bold: str, under: str) -> str:
    if cell is None:
        return "--"
    text = fmt_number(cell.mean, d, grouping=False)
    if len(cell.values) > 1:
        text += pm + fmt_number(cell.std, d, grouping=False)
    return bold.format(text) if cell.best else under.format(text) if cell.not_different else text


def _p_text(test: WelchResult | None) -> str:
    if test is None or not test.testable:
        return "n/a"
    return f"{test.p:.3f}" if test.p >= 0.001 else f"{test.p:.1e}"


def _table_note(table: VariantTable) -> str:
    counts = sorted({len(c.values) for c in table.cells.values()})
    what = "mean return over the variant robots" if table.value == "score" else \
        "score over the same robots unvaried"  # fmt: skip
    among = " among methods with 2 or more seeds" if len(counts) > 1 and counts[0] == 1 else ""
    seeds = " or ".join(map(str, counts)) + (" training seed" if counts == [1] else
                                              " training seeds")  # fmt: skip
    p = ("p: Welch's t-test of ModuMorph against MetaMorph* over seeds" if
         table.modumorph_vs_star else "the p-value of ModuMorph against MetaMorph* comes "
         "once both have runs")  # fmt: skip
    return (f"Mean ± std (ddof={table.ddof}) over {seeds} of each run's {what}; bold: best "
            f"per parameter{among}; underlined: not significantly different from the best "
            f"(Welch's t-test, p >= {table.alpha:g}); {p}.")  # fmt: skip


def plot_variant_table(table: VariantTable, stem: str | Path, title: str | None = None):
    """The paper's ``fig:eval_variation`` layout for one task: one panel per parameter, a bar
    per method (ModuMorph and MetaMorph* first) at the mean over seeds with its std and a dot
    per seed; each panel's title carries the ModuMorph vs MetaMorph* p-value. Writes
    ``stem.png`` and ``stem.pdf``."""
    from matplotlib.figure import Figure

    from modumorph.evaluation.figures import save_figure

    n = len(table.parameters)
    fig = Figure(figsize=(2.3 * n + 1.0, 3.2), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    handles = {}
    for ax, parameter in zip(axes, table.parameters, strict=True):
        for i, method in enumerate(table.methods):
            cell = table.cells.get((method, parameter))
            if cell is None:
                if not _has_runs(table, method):  # planned, not run: say so in its slot
                    ax.text(i, 0, f" {table.legend.label(method)}: {NOT_RUN}", rotation=90,
                            ha="center", va="bottom", fontsize=7, color="0.4")  # fmt: skip
                continue
            v = np.asarray(cell.values)
            bar = ax.bar(i, cell.mean, yerr=cell.std if v.size > 1 else None, capsize=3,
                         color=table.legend.color(method, i), alpha=0.85, width=0.8,
                         edgecolor="black" if cell.best else "none")  # fmt: skip
            ax.scatter(np.full(v.size, i), v, s=8, color="black", zorder=3)
            handles.setdefault(method, bar)
        test = table.modumorph_vs_star.get(parameter)
        ax.set_title(parameter if test is None else f"{parameter}\np = {_p_text(test)}",
                     fontsize=9)  # fmt: skip
        ax.set_xticks([])
        ax.set_xlim(-0.6, len(table.methods) - 0.4)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("return" if table.value == "score" else "return / unvaried")
    fig.legend([handles[m] for m in table.methods if m in handles],
               [table.legend.label(m) for m in table.methods if m in handles],
               loc="outside lower center", ncol=min(6, len(handles)), fontsize=8)  # fmt: skip
    if title:
        fig.suptitle(title)
    return save_figure(fig, stem, panels=n)
