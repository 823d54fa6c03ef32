"""A static HTML report of one or more runs: config, curves, evaluations, attention, gait.

The page is meant to be mailed, archived or opened from a USB stick: ``DIR/index.html`` with
every image and copied evaluation file under ``DIR`` at relative paths, inline CSS, no
JavaScript and no network resources, so the folder can be moved as a whole. Sections per run: a summary table, the resolved config (collapsible), the training
curve, the evaluation results found in ``RUN_DIR/evaluation/`` (omitted when there are none),
and for each selected robot (default: the first robot of the run's training suite) the
attention maps, the action-correlation matrix with its synergy number and a filmstrip (and,
on request, an animated GIF) of one rollout.

Evaluation results are read only through their file formats: ``evaluation/zero_shot.json``
(``{"protocol", "suite", "mean", "returns": {robot: [episode returns]}}``, docs/ppo.md) gets
a table and a per-robot bar chart; every other ``evaluation/<name>/`` folder gets its CSV files
as tables, its PNGs as images and all its files copied next to the page and linked, so new
evaluation outputs show up without changes here.
"""

from __future__ import annotations

import csv
import html
import json
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import numpy as np

from modumorph.errors import ModumorphError

from . import figures
from .analysis import (
    LoadedRun,
    SuiteSynergy,
    action_correlation,
    attention_maps,
    evenly_spaced,
    has_attention,
    load_run,
    mean_synergy,
    record_trajectory,
    suite_synergy,
    training_robot_paths,
)
from .unseen import overlap_phrase
from .video import write_filmstrip, write_gif

CSV_ROWS = 40  # rows of an evaluation CSV shown in the page (the file itself is linked)
COPY_LIMIT = 8 << 20  # evaluation files up to this size are copied next to the page
BAR_CHART_ROBOTS = 120  # per-robot bar charts only for evaluations up to this many robots
EVAL_FORMAT = "modumorph-evaluation/1"  # RUN_DIR/evaluation/<name>/returns.json
VARIANTS_FORMAT = "modumorph-variants/1"  # RUN_DIR/evaluation/<name>/variants.json


@dataclass(frozen=True)
class ReportOptions:
    """What goes into the report; the defaults keep a report of one run to a few seconds."""

    robots: tuple[Path, ...] = ()  # robots of the per-robot sections (default: see module doc)
    frames: int = 6  # filmstrip frames
    steps: int = 200  # rollout length behind the filmstrip, correlation and synergy
    seed: int = 0
    deterministic: bool = False  # sampled actions, as the evaluation protocol
    gif: bool = False  # also an animated GIF of each rollout (renders every step)
    width: int = 320
    height: int = 240
    sr_fair: tuple[Path, ...] = ()  # runs drawn as the SR-fair level in the curves
    sr_10m: tuple[Path, ...] = ()
    variants: Path | None = None  # JSON {method: {parameter: [seed scores]}} (figures.py)
    synergy: tuple[str, ...] = ()  # robots of the synergy number: "train", suite dirs, files
    smooth: int = 1  # moving-average window of the curves, in iterations


@dataclass
class RunSection:
    name: str
    synergy: SuiteSynergy | None = None
    notes: list[str] = field(default_factory=list)


@dataclass
class ReportResult:
    index: Path
    runs: list[RunSection]

    @property
    def notes(self) -> list[str]:
        return [f"{r.name}: {n}" for r in self.runs for n in r.notes]


# -- helpers ------------------------------------------------------------------------------------
def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._") or "run"


def _unique(name: str, taken: set[str]) -> str:
    out, i = name, 2
    while out in taken:
        out, i = f"{name}-{i}", i + 1
    taken.add(out)
    return out


def _href(path: Path, root: Path) -> str:
    return quote(path.relative_to(root).as_posix())


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _img(fig: figures.FigurePaths | Path, root: Path, alt: str) -> str:
    png = fig.png if isinstance(fig, figures.FigurePaths) else fig
    tag = f'<img src="{_href(png, root)}" alt="{_e(alt)}">'
    if isinstance(fig, figures.FigurePaths):
        tag += f' <a class="pdf" href="{_href(fig.pdf, root)}">PDF</a>'
    return f"<figure>{tag}</figure>"


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "n/a"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"


CSS = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1200px; padding: 0 1em;
       color: #222; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; }
h3 { margin-top: 1.5em; }
img { max-width: 100%; height: auto; border: 1px solid #eee; }
figure { margin: .8em 0; }
table { border-collapse: collapse; margin: .6em 0; font-size: .9em; }
td, th { border: 1px solid #ccc; padding: .2em .6em; text-align: left; }
th { background: #f3f3f3; }
pre { background: #f7f7f7; padding: .8em; overflow-x: auto; font-size: .85em; }
.note { color: #8a5a00; } a.pdf { font-size: .8em; }
.row { display: flex; flex-wrap: wrap; gap: 1em; align-items: flex-start; }
"""


# -- sections -----------------------------------------------------------------------------------
def _summary(run: LoadedRun, curve: figures.RunCurve | None) -> str:
    cfg = run.config
    last = curve.final_level() if curve is not None else float("nan")
    rows = [
        ("method", figures.method_label(cfg.method)),
        ("task", cfg.task),
        ("training robots", cfg.robots),
        ("robots in checkpoint", len(run.robots)),
        ("total steps (config)", f"{cfg.total_steps:,}"),
        ("env steps done", f"{run.env_steps:,}"),
        ("iterations done", run.iteration),
        ("seed", cfg.seed),
        ("mean return, last 10 % of iterations", _fmt(last) if np.isfinite(last) else "n/a"),
    ]
    return _table(("", ""), rows)


def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _copy(path: Path, ev_root: Path, out: Path, root: Path) -> str:
    """Copy an evaluation file next to the page and link it (too large: named, not linked)."""
    rel = path.relative_to(ev_root)
    if path.stat().st_size > COPY_LIMIT:
        return f"{_e(rel.as_posix())} (not copied: over {COPY_LIMIT >> 20} MiB)"
    copy = out / "evaluation" / rel
    copy.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(path, copy)
    return f'<a href="{_href(copy, root)}">{_e(rel.as_posix())}</a>'


def _num(value: object) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def _zero_shot(path: Path, out: Path, root: Path) -> str:
    """``evaluation/zero_shot.json`` of ``modumorph train`` (docs/ppo.md)."""
    data = _read_json(path)
    try:
        returns = {str(k): [float(x) for x in v] for k, v in data["returns"].items()}  # type: ignore[index]
    except (KeyError, TypeError, AttributeError, ValueError):
        return f'<p class="note">{_e(path.name)}: not a zero-shot summary; skipped</p>'
    means = {k: float(np.mean(v)) for k, v in returns.items() if v}
    overall = float(np.mean(list(means.values()))) if means else float("nan")
    parts = [
        "<h4>zero-shot (after training)</h4>",
        _table(("robots", "mean return", "protocol", "suite"),
               [(len(means), _fmt(overall), data.get("protocol", ""), data.get("suite", ""))]),
    ]  # fmt: skip
    if 0 < len(means) <= BAR_CHART_ROBOTS:
        fig = figures.plot_robot_returns(means, out / "zero_shot_returns",
                                         title="zero-shot return per robot")  # fmt: skip
        parts.append(_img(fig, root, "zero-shot returns per robot"))
    return "".join(parts)


def _evaluations(ev: Path, out: Path, root: Path) -> str:
    """Every ``returns.json`` (format ``modumorph-evaluation/1``) below ``evaluation/``."""
    rows, charts, links, warnings = [], [], [], []
    for path in sorted(ev.rglob("returns.json")):
        data = _read_json(path)
        name = path.parent.relative_to(ev).as_posix()
        if data is None or data.get("format") != EVAL_FORMAT:
            rows.append((name, "", "", "unknown format", "", "", ""))
            continue
        robots = data.get("robots") if isinstance(data.get("robots"), dict) else {}
        means = {str(k): _num(v.get("mean")) for k, v in robots.items() if isinstance(v, dict)}
        means = {k: v for k, v in means.items() if np.isfinite(v)}
        mean, std = _num(data.get("suite_mean")), _num(data.get("suite_std_over_robots"))
        proto = data.get("protocol")
        desc = proto.get("description", "") if isinstance(proto, dict) else str(proto or "")
        score = f"{_fmt(mean)} ± {_fmt(std)}" if np.isfinite(mean) else "n/a"
        done = f"{data.get('num_evaluated', len(means))} / {data.get('num_robots', '?')}"
        unseen = _num(data.get("suite_mean_distinct_unseen"))
        n_unseen = data.get("num_distinct_unseen")
        distinct = (f"{_fmt(unseen)} ({n_unseen} robot{'' if n_unseen == 1 else 's'})"
                    if np.isfinite(unseen) else "n/a")  # fmt: skip
        rows.append((name, data.get("suite_name", ""), done, score, distinct,
                     "yes" if data.get("complete") else "no", desc))  # fmt: skip
        warning = _overlap_note(name, data.get("identity"))
        if warning:
            warnings.append(warning)
        if 0 < len(means) <= BAR_CHART_ROBOTS:
            fig = figures.plot_robot_returns(
                means, out / f"eval_{_slug(name)}", title=f"{name}: mean return per robot"
            )
            charts.append(_img(fig, root, f"{name}: returns per robot"))
        for extra in (path, path.parent / "robots.csv"):
            if extra.is_file():
                links.append(_copy(extra, ev, out, root))
    if not rows:
        return ""
    header = ("evaluation", "suite", "robots", "suite mean ± std over robots",
              "distinct unseen robots", "complete", "protocol")  # fmt: skip
    files = f"<p>files: {' · '.join(links)}</p>" if links else ""
    notes = "".join(f'<p class="note">{_e(w)}</p>' for w in warnings)
    return "<h4>evaluations</h4>" + _table(header, rows) + notes + "".join(charts) + files


def _overlap_note(name: str, identity) -> str | None:
    """The warning of an evaluation whose robots include training robots (its recorded
    ``identity``), else None."""
    if not isinstance(identity, dict) or not identity.get("n_files_in_training"):
        return None
    files, distinct = identity.get("n_files"), identity.get("n_distinct")
    what = overlap_phrase(
        identity["n_files_in_training"],
        files if isinstance(files, int) else None,
        distinct if isinstance(distinct, int) else None,
    )
    return (
        f"warning: {name}: {what}; its suite mean is not a zero-shot score, the distinct "
        "unseen column leaves them out"
    )


def _variant_tables(ev: Path, out: Path, root: Path) -> str:
    """Every ``variants.json`` (format ``modumorph-variants/1``): one score per parameter."""
    parts = []
    for path in sorted(ev.rglob("variants.json")):
        data = _read_json(path)
        params = data.get("parameters") if data and data.get("format") == VARIANTS_FORMAT else None
        if not isinstance(params, dict):
            continue
        name = path.parent.relative_to(ev).as_posix()
        rows = []
        for p, s in params.items():
            s = s if isinstance(s, dict) else {}
            ratio = _num(s.get("ratio"))
            rows.append((p, s.get("group", ""), _fmt(_num(s.get("score"))),
                         _fmt(_num(s.get("std_over_robots"))), s.get("robots", ""),
                         f"{ratio:.2f}" if np.isfinite(ratio) else "n/a"))  # fmt: skip
        orig = _num(data.get("original_score"))
        status = "" if data.get("complete", True) else " (incomplete)"
        parts.append(f"<h4>variants: {_e(name)}{status}</h4>")
        parts.append(_table(("parameter", "group", "score", "std over robots", "robots",
                             "ratio to unvaried"), rows))  # fmt: skip
        parts.append(f"<p>unvaried robots: {_fmt(orig) if np.isfinite(orig) else 'n/a'}; "
                     f"file {_copy(path, ev, out, root)}</p>")  # fmt: skip
    return "".join(parts)


def _other_outputs(ev: Path, out: Path, root: Path) -> str:
    """Folders of ``evaluation/`` holding neither format: CSVs as tables, PNGs, links."""
    parts = []
    for sub in sorted(p for p in ev.iterdir() if p.is_dir()):
        files = sorted(p for p in sub.rglob("*") if p.is_file())
        if not files or any(f.name in ("returns.json", "variants.json") for f in files):
            continue
        parts.append(f"<h4>{_e(sub.name)}</h4>")
        links = []
        for f in files:
            if f.suffix.lower() == ".csv":
                parts.append(_csv_table(f))
            link = _copy(f, ev, out, root)
            if f.suffix.lower() == ".png" and link.startswith("<a"):
                parts.append(_img(out / "evaluation" / f.relative_to(ev), root, f.name))
            links.append(link)
        parts.append(f"<p>files: {' · '.join(links)}</p>")
    return "".join(parts)


def _evaluation(run: LoadedRun, out: Path, root: Path) -> str:
    """HTML for everything in RUN_DIR/evaluation/ ('' when there is nothing)."""
    ev = run.path / "evaluation"
    if not ev.is_dir():
        return ""
    parts = []
    if (ev / "zero_shot.json").is_file():
        parts.append(_zero_shot(ev / "zero_shot.json", out, root))
    parts += [_evaluations(ev, out, root), _variant_tables(ev, out, root),
              _other_outputs(ev, out, root)]  # fmt: skip
    body = "".join(parts)
    return f"<h3>evaluation</h3>{body}" if body else ""


def _csv_table(path: Path) -> str:
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, csv.Error, UnicodeDecodeError) as exc:
        return f'<p class="note">{_e(path.name)}: unreadable ({_e(type(exc).__name__)})</p>'
    if not rows:
        return ""
    header, body = rows[0], rows[1:]
    more = (
        f'<p class="note">first {CSV_ROWS} of {len(body)} rows</p>' if len(body) > CSV_ROWS else ""
    )
    return f"<p><b>{_e(path.name)}</b></p>" + _table(header, body[:CSV_ROWS]) + more


def _robot_section(
    run: LoadedRun, robot: Path, opts: ReportOptions, out: Path, root: Path
) -> tuple[str, float]:
    strip_steps = evenly_spaced(opts.steps, opts.frames)
    ro = record_trajectory(
        run, robot, steps=opts.steps, seed=opts.seed, deterministic=opts.deterministic,
        render=True if opts.gif else strip_steps, width=opts.width, height=opts.height,
    )  # fmt: skip
    stem = _slug(ro.robot)
    parts = [f"<h3>robot {_e(ro.robot)}</h3>"]
    mode = "mean (deterministic)" if opts.deterministic else "sampled"
    done = ", ".join(_fmt(r) for r in ro.episode_returns) or "none finished"
    parts.append(
        f"<p>{ro.steps} steps, {mode} actions, seed {opts.seed}; return over the rollout "
        f"{_fmt(float(ro.rewards.sum()))} (episodes: {done}); file {_e(robot)}</p>"
    )
    row = []
    if has_attention(run) and ro.attention is not None:
        fig = figures.plot_attention(attention_maps(ro), out / f"attention_{stem}")
        row.append(_img(fig, root, f"attention maps of {ro.robot}"))
    else:
        parts.append(f'<p class="note">{_e(run.method)} has no attention to show.</p>')
    syn = float("nan")
    if len(ro.joint_names) >= 1:
        corr = action_correlation(ro)
        syn = corr.synergy
        fig = figures.plot_action_correlation(corr, out / f"correlation_{stem}")
        row.append(_img(fig, root, f"action correlation of {ro.robot}"))
    parts.append(f'<div class="row">{"".join(row)}</div>')
    if len(ro.joint_names) >= 1:
        value = f"{syn:.3f}" if np.isfinite(syn) else "n/a (one joint)"
        parts.append(f"<p>synergy (mean |off-diagonal action correlation|): {value}</p>")
    index = {s: i for i, s in enumerate(ro.frame_steps)}
    picked = [ro.frames[index[s]] for s in strip_steps if s in index]
    if picked:
        strip = write_filmstrip(picked, out / f"filmstrip_{stem}.png")
        steps_txt = ", ".join(str(s + 1) for s in strip_steps)
        parts.append(f"<p>filmstrip after steps {steps_txt}:</p>")
        parts.append(_img(strip, root, f"filmstrip of {ro.robot}"))
    if opts.gif and ro.frames:
        gif = write_gif(ro.frames, out / f"rollout_{stem}.gif")
        parts.append(_img(gif, root, f"rollout of {ro.robot}"))
    return "".join(parts), syn


def _synergy_paths(run: LoadedRun, specs: Sequence[str]) -> list[Path]:
    """Robot files of ``specs``: ``train`` (the run's training suite), suite dirs, files."""
    from modumorph.robots.suites import robot_files

    paths: list[Path] = []
    for spec in specs:
        paths += training_robot_paths(run) if spec == "train" else robot_files([spec])
    return paths


def _run_section(
    run: LoadedRun, curve: figures.RunCurve | None, opts: ReportOptions, out: Path, root: Path,
    section: RunSection,
) -> str:  # fmt: skip
    parts = [f'<h2 id="{_e(section.name)}">{_e(section.name)}</h2>', _summary(run, curve)]
    cfg_text = (run.path / "config.yaml").read_text()
    parts.append(f"<details><summary>config.yaml</summary><pre>{_e(cfg_text)}</pre></details>")
    if curve is not None and np.isfinite(curve.mean_return).any():
        fig = figures.plot_training_curves(
            [curve], out / "curve", smooth=opts.smooth, title=f"{section.name}: training curve"
        )
        parts.append(_img(fig, root, f"training curve of {section.name}"))
    else:
        section.notes.append("no training curve (metrics.csv missing or without returns)")
    parts.append(_evaluation(run, out, root))
    robots = list(opts.robots)
    if not robots:
        try:
            robots = training_robot_paths(run)[:1]
        except ModumorphError as exc:
            section.notes.append(str(exc))
    values: dict[str, float] = {}
    for robot in robots:
        try:
            html_part, syn = _robot_section(run, Path(robot), opts, out, root)
        except ModumorphError as exc:
            section.notes.append(f"{robot}: {exc}")
            continue
        parts.append(html_part)
        values[Path(robot).stem] = syn
    if values:
        section.synergy = SuiteSynergy(values, mean_synergy(values.values()))
    if opts.synergy:
        try:
            paths = _synergy_paths(run, opts.synergy)
            section.synergy = suite_synergy(
                run, paths, steps=opts.steps, seed=opts.seed, deterministic=opts.deterministic
            )
        except ModumorphError as exc:
            section.notes.append(f"synergy: {exc}")
    if section.synergy is not None and len(section.synergy.per_robot) > 1:
        syn = section.synergy
        rows = [(k, f"{v:.3f}" if np.isfinite(v) else "n/a") for k, v in syn.per_robot.items()]
        parts.append(
            f"<p><b>synergy over {len(rows)} robots: {_fmt(syn.mean)}</b> (mean over robots of "
            f"the mean |off-diagonal action correlation| of one {opts.steps}-step rollout)</p>"
            f"<details><summary>per robot</summary>{_table(('robot', 'synergy'), rows)}</details>"
        )
    for note in section.notes:
        parts.append(f'<p class="note">{_e(note)}</p>')
    return "".join(parts)


# -- the report ---------------------------------------------------------------------------------
def build_report(
    run_dirs: Sequence[str | Path], out_dir: str | Path, options: ReportOptions | None = None
) -> ReportResult:
    """Write ``out_dir/index.html`` (and its images) for ``run_dirs``.

    Every run is opened first, so a bad run (no config, no checkpoint, a checkpoint that does
    not fit) stops the report with a one-line error before anything is written.
    """
    opts = options or ReportOptions()
    if not run_dirs:
        raise ModumorphError("report: give at least one run directory")
    if opts.frames < 1 or opts.steps < 1:
        raise ModumorphError("report: --frames and --steps must be at least 1")
    for robot in opts.robots:
        if not Path(robot).is_file():
            raise ModumorphError(f"{robot}: no such robot file")
    for spec in opts.synergy:
        if spec != "train" and not Path(spec).exists():
            raise ModumorphError(f"{spec}: no such robot file or suite directory (--synergy)")
    runs = [load_run(d) for d in run_dirs]
    curves = [_maybe_curve(r.path) for r in runs]
    sr_fair = [figures.read_curve(p) for p in opts.sr_fair]
    sr_10m = [figures.read_curve(p) for p in opts.sr_10m]
    variants = None
    if opts.variants is not None:
        try:
            variants = json.loads(Path(opts.variants).read_text())
        except (OSError, ValueError) as exc:
            raise ModumorphError(f"{opts.variants}: not a readable JSON file ({exc})") from None
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    taken: set[str] = {"index.html", "curves", "variants"}
    body: list[str] = []
    sections: list[RunSection] = []
    top: list[str] = []
    have = [c for c in curves if c is not None and np.isfinite(c.mean_return).any()]
    if len(have) + len(sr_fair) + len(sr_10m) > 1 or (have and (sr_fair or sr_10m)):
        fig = figures.plot_training_curves(
            have, root / "curves", sr_fair=sr_fair, sr_10m=sr_10m, smooth=opts.smooth,
            title="training curves (mean ± std across seeds)",
        )  # fmt: skip
        top.append("<h2>training curves</h2>" + _img(fig, root, "training curves"))
    if variants is None:
        variants = figures.variant_scores_from_runs([r.path for r in runs]) or None
    if variants is not None:
        fig = figures.plot_variants_grid(
            variants, root / "variants", title="zero-shot returns on kinematics/dynamics variants"
        )
        top.append("<h2>variants</h2>" + _img(fig, root, "variants grid"))
    for run, curve in zip(runs, curves, strict=True):
        name = _unique(_slug(run.path.name), taken)
        section = RunSection(name)
        out = root / name
        out.mkdir(parents=True, exist_ok=True)
        body.append(_run_section(run, curve, opts, out, root, section))
        sections.append(section)
    toc = "".join(
        f'<li><a href="#{_e(s.name)}">{_e(s.name)}</a> ({_e(figures.method_label(r.method))}, '
        f"{_e(r.task)})</li>"
        for s, r in zip(sections, runs, strict=True)
    )
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>modumorph report</title><style>{CSS}</style></head><body>"
        f"<h1>modumorph report</h1><ul>{toc}</ul>{''.join(top)}{''.join(body)}</body></html>\n"
    )
    index = root / "index.html"
    index.write_text(page, encoding="utf-8")
    return ReportResult(index, sections)


def _maybe_curve(path: Path) -> figures.RunCurve | None:
    try:
        return figures.read_curve(path)
    except ModumorphError:
        return None
