"""The paper's figures from run directories and plain data, as PNG and PDF.

Each ``plot_*`` function takes data (never a live training process), writes ``STEM.png`` and
``STEM.pdf`` and returns their paths. Figures are built on :class:`matplotlib.figure.Figure`
directly, not through ``pyplot``: no global figure registry, no backend switch, safe to call
from tests, threads and headless machines alike (rendering is Agg's).

Inputs:

* training curves: :func:`read_curve` on each run directory (``config.yaml`` + ``metrics.csv``,
  columns ``env_steps`` and ``robot_return`` where logged, else ``mean_return``), grouped by
  the ``method`` of their config;
* the variants grid: ``{method: {parameter: [score of each seed]}}``, optionally keyed by task
  first (``{task: {method: {parameter: [...]}}}``, one row per task), as in ``fig:eval_variation``;
* attention / action correlation: :mod:`.analysis` results;
* per-robot returns: ``{robot: mean return}``.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.figure import Figure

from modumorph.errors import ModumorphError
from modumorph.evaluation.legend import Legend

if TYPE_CHECKING:  # only types: plotting must not import torch or mujoco
    from .analysis import ActionCorrelation, AttentionMaps

VARIANT_PARAMETERS = ("armature", "density", "damping", "gear", "limb_params", "joint_angle")
"""The six context parameters of ``fig:eval_variation``, in the paper's column order."""

SINGLE_ROBOT_10M = 10_000_000  # total steps from which a single-robot run counts as SR-10M


@dataclass(frozen=True)
class FigurePaths:
    """The files of one figure and how many heat-map/plot panels it has."""

    png: Path
    pdf: Path
    panels: int


def method_label(method: str) -> str:
    return Legend().label(method)


def method_color(method: str, index: int = 0) -> str:
    return Legend().color(method, index)


def ordered_methods(methods: Sequence[str]) -> list[str]:
    """Known methods in the paper's order, then any others alphabetically."""
    return Legend().ordered(methods)


def save_figure(fig: Figure, stem: str | Path, panels: int = 1, dpi: int = 120) -> FigurePaths:
    """Write ``stem.png`` and ``stem.pdf`` (any suffix on ``stem`` is replaced)."""
    stem = Path(stem)
    if stem.suffix.lower() in (".png", ".pdf"):
        stem = stem.with_suffix("")
    stem.parent.mkdir(parents=True, exist_ok=True)
    png, pdf = stem.with_name(stem.name + ".png"), stem.with_name(stem.name + ".pdf")
    fig.savefig(png, dpi=dpi)
    fig.savefig(pdf, metadata={"CreationDate": None})  # the same figure, the same bytes
    return FigurePaths(png, pdf, panels)


# -- training curves ----------------------------------------------------------------------------
@dataclass(frozen=True)
class RunCurve:
    """One run's learning curve and what the figure needs to know about the run."""

    name: str
    method: str
    task: str
    total_steps: int
    single_robot: bool
    env_steps: np.ndarray
    mean_return: np.ndarray  # NaN where no episode ended in an iteration
    # Per iteration as logged, NaN where the column is absent from metrics.csv or empty:
    mean_length: np.ndarray | None = None
    fall_fraction: np.ndarray | None = None  # of the episodes that ended, those that fell
    wall_s: np.ndarray | None = None  # training wall-clock at the end of the iteration
    # The per-robot statistics (each robot's last 10 episodes, then the mean over robots;
    # see ``training.trainer.robot_curve``), NaN throughout for a metrics.csv without them:
    robot_return: np.ndarray | None = None
    robot_length: np.ndarray | None = None
    robot_fall_fraction: np.ndarray | None = None

    @property
    def sr_kind(self) -> str | None:
        """``sr-fair`` / ``sr-10m`` for a single-robot run (by its step budget), else None."""
        if not self.single_robot:
            return None
        return "sr-10m" if self.total_steps >= SINGLE_ROBOT_10M else "sr-fair"

    @property
    def per_robot(self) -> bool:
        """Whether the run logged the per-robot statistics."""
        return self.robot_return is not None and bool(np.isfinite(self.robot_return).any())

    @property
    def training_return(self) -> np.ndarray:
        """What a training curve shows: the per-robot mean return (every robot weighted
        alike, as in the paper's curves) where logged, else the per-episode mean."""
        return self.robot_return if self.per_robot else self.mean_return

    @property
    def training_length(self) -> np.ndarray | None:
        return self.robot_length if self.per_robot else self.mean_length

    @property
    def training_falls(self) -> np.ndarray | None:
        return self.robot_fall_fraction if self.per_robot else self.fall_fraction

    def final_level(self, fraction: float = 0.1) -> float:
        """Mean training return (:attr:`training_return`) over the last ``fraction`` of the
        iterations that have one."""
        return last_fraction_mean(self.training_return, fraction)


def last_fraction_mean(y: np.ndarray | None, fraction: float = 0.1) -> float:
    """Mean of the last ``fraction`` (at least one) of the finite values of ``y``; NaN if none."""
    y = np.empty(0) if y is None else y[np.isfinite(y)]
    if y.size == 0:
        return float("nan")
    k = max(1, int(math.ceil(fraction * y.size)))
    return float(y[-k:].mean())


def read_curve(run_dir: str | Path) -> RunCurve:
    """The curve of a run directory (its config and ``metrics.csv``); one-line errors."""
    from modumorph.runs.run_dir import RunDir

    run, cfg = RunDir.open(run_dir, with_logger=False)
    path = run.path / "metrics.csv"
    if not path.is_file():
        raise ModumorphError(f"{run.path}: no metrics.csv (the run has not logged an iteration)")
    columns: dict[str, list[float]] = {k: [] for k in _CURVE_COLUMNS}
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = {"env_steps", "mean_return"} - set(reader.fieldnames or ())
        if missing:
            raise ModumorphError(f"{path}: missing column(s) {', '.join(sorted(missing))}")
        for row in reader:
            try:
                values = {k: _number(row.get(k)) for k in _CURVE_COLUMNS}
            except ValueError:
                continue  # a torn last line of a killed run
            if math.isnan(values["env_steps"]):
                continue
            for k, v in values.items():
                columns[k].append(v)
    steps = np.asarray(columns["env_steps"], dtype=np.float64)
    rate = np.asarray(columns["steps_per_s"], dtype=np.float64)
    batch = np.diff(steps, prepend=0.0)  # samples of each iteration
    return RunCurve(
        name=run.path.name,
        method=cfg.method,
        task=cfg.task,
        total_steps=int(cfg.total_steps),
        single_robot=str(cfg.robots).endswith(".xml"),
        env_steps=steps,
        mean_return=np.asarray(columns["mean_return"], dtype=np.float64),
        mean_length=np.asarray(columns["mean_length"], dtype=np.float64),
        fall_fraction=np.asarray(columns["fall_fraction"], dtype=np.float64),
        robot_return=np.asarray(columns["robot_return"], dtype=np.float64),
        robot_length=np.asarray(columns["robot_length"], dtype=np.float64),
        robot_fall_fraction=np.asarray(columns["robot_fall_fraction"], dtype=np.float64),
        wall_s=np.cumsum(np.where(rate > 0, batch / np.where(rate > 0, rate, 1.0), np.nan)),
    )


_CURVE_COLUMNS = ("env_steps", "mean_return", "mean_length", "fall_fraction", "steps_per_s",
                  "robot_return", "robot_length", "robot_fall_fraction")  # fmt: skip


def _number(text: str | None) -> float:
    """A CSV cell as a float; empty or absent is NaN, anything else unreadable raises."""
    if text is None or text == "":
        return math.nan
    return float(text)


def _smoothed(y: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or y.size < 2:
        return y
    window = min(window, y.size)
    kernel = np.ones(window) / window
    pad = np.concatenate([np.full(window - 1, y[0]), y])  # causal: no look-ahead at the end
    return np.convolve(pad, kernel, mode="valid")


def seed_band(
    curves: Sequence[RunCurve], smooth: int = 1, points: int = 200
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std across seeds on a common step grid (the steps every seed covers).

    Each seed is interpolated onto the grid after dropping iterations without a return; the
    std is 0 with a single seed.
    """
    series = []
    for c in curves:
        y = c.training_return
        ok = np.isfinite(y)
        if ok.sum() >= 1:
            series.append((c.env_steps[ok], _smoothed(y[ok], smooth)))
    if not series:
        return np.empty(0), np.empty(0), np.empty(0)
    lo = max(x[0] for x, _ in series)
    hi = min(x[-1] for x, _ in series)
    if len(series) == 1:
        grid = series[0][0]
    elif hi > lo:
        grid = np.linspace(lo, hi, points)
    else:
        grid = np.asarray([hi])
    ys = np.stack([np.interp(grid, x, y) for x, y in series])
    return grid, ys.mean(axis=0), ys.std(axis=0)


def plot_training_curves(
    curves: Sequence[RunCurve],
    stem: str | Path,
    *,
    sr_fair: Sequence[RunCurve] = (),
    sr_10m: Sequence[RunCurve] = (),
    smooth: int = 1,
    title: str | None = None,
    legend: Legend | None = None,
) -> FigurePaths:
    """``fig:training_curves``: mean return vs env steps, one line (mean ± std band across
    seeds) per method, one panel per task, written to ``stem.png`` and ``stem.pdf``. The
    arguments are :func:`training_curves_figure`'s."""
    fig = training_curves_figure(
        curves, sr_fair=sr_fair, sr_10m=sr_10m, smooth=smooth, title=title, legend=legend
    )
    return save_figure(fig, stem, panels=len(fig.axes))


def training_curves_figure(
    curves: Sequence[RunCurve],
    *,
    sr_fair: Sequence[RunCurve] = (),
    sr_10m: Sequence[RunCurve] = (),
    smooth: int = 1,
    title: str | None = None,
    legend: Legend | None = None,
) -> Figure:
    """The figure of :func:`plot_training_curves`. ``legend`` names, colours and orders the
    lines (a curve's ``method`` may name a variant of a method there).

    Single-robot runs among ``curves`` (config ``robots`` is one ``.xml``) become horizontal
    SR-fair / SR-10M reference levels (by their step budget, < or >= 10M); runs passed via
    ``sr_fair`` / ``sr_10m`` are those levels whatever their config says. A level is the mean
    over its runs of each run's mean return over its last 10 % of iterations.

    Each panel is titled by its task; a figure of one panel with a ``title`` has that one
    line instead of two, with the task added where the title does not name it.
    """
    legend = legend or Legend()
    multi = [c for c in curves if c.sr_kind is None]
    levels: dict[str, list[RunCurve]] = {"SR-fair": list(sr_fair), "SR-10M": list(sr_10m)}
    for c in curves:
        if c.sr_kind == "sr-fair":
            levels["SR-fair"].append(c)
        elif c.sr_kind == "sr-10m":
            levels["SR-10M"].append(c)
    every = [*multi, *levels["SR-fair"], *levels["SR-10M"]]
    if not every:
        raise ModumorphError("training curves: no runs given")
    tasks = sorted({c.task for c in every})
    fig = Figure(figsize=(5.0 * len(tasks), 3.8), layout="constrained")
    axes = fig.subplots(1, len(tasks), squeeze=False)[0]
    for ax, task in zip(axes, tasks, strict=True):
        here = [c for c in multi if c.task == task]
        methods = legend.ordered({c.method for c in here})
        for i, method in enumerate(methods):
            seeds = [c for c in here if c.method == method]
            x, mean, std = seed_band(seeds, smooth)
            if x.size == 0:
                continue
            color = legend.color(method, i)
            label = f"{legend.label(method)} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})"
            x = x / 1e6
            ax.plot(x, mean, color=color, label=label, lw=1.6, marker="o" if x.size == 1 else None)
            if len(seeds) > 1:
                ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, lw=0)
        for (name, runs), style in zip(levels.items(), ("--", ":"), strict=True):
            vals = [c.final_level() for c in runs if c.task == task]
            vals = [v for v in vals if np.isfinite(v)]
            if vals:
                ax.axhline(
                    float(np.mean(vals)), color="black", ls=style, lw=1.2,
                    label=f"{name} ({len(vals)} run{'s' if len(vals) > 1 else ''})",
                )  # fmt: skip
        if len(tasks) > 1 or not title:
            ax.set_title(task)
        ax.set_xlabel("environment steps (millions)")
        # say which return: per robot (as the paper's curves) or over the episodes that ended
        per_robot = bool(here) and all(c.per_robot for c in here)
        ax.set_ylabel("training return per robot" if per_robot else "mean episode return")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    if title and len(tasks) == 1 and tasks[0] not in re.findall(r"\w+", title):
        title = f"{title} ({tasks[0]})"
    if title:
        fig.suptitle(title)
    return fig


# -- variants grid ------------------------------------------------------------------------------
VariantScores = Mapping[str, Mapping[str, Sequence[float]]]


def _variant_rows(scores: Mapping) -> dict[str, VariantScores]:
    """Normalise the two accepted input shapes to {row (task or ''): {method: {param: [..]}}}."""
    if not isinstance(scores, Mapping) or not scores:
        raise ModumorphError("variants grid: expected a non-empty {method: {parameter: [scores]}}")

    def is_leaf(v) -> bool:
        if isinstance(v, int | float):
            return True
        return isinstance(v, Sequence) and not isinstance(v, str)

    first = next(iter(scores.values()))
    if not isinstance(first, Mapping):
        raise ModumorphError("variants grid: expected {method: {parameter: [scores]}}")
    inner = next(iter(first.values()), None)
    rows = {"": scores} if inner is None or is_leaf(inner) else dict(scores)
    for row, by_method in rows.items():
        for method, by_param in by_method.items():
            if not isinstance(by_param, Mapping):
                raise ModumorphError(
                    f"variants grid: {row or method}: expected {{parameter: [scores]}}"
                )
            for param, vals in by_param.items():
                if not is_leaf(vals):
                    raise ModumorphError(
                        f"variants grid: {method}.{param}: expected a list of seed scores"
                    )
    return rows


def variant_scores_from_runs(run_dirs: Sequence[str | Path]) -> dict:
    """{task: {method: {parameter: [score of each run]}}} from the runs' variant evaluations.

    Reads ``RUN_DIR/evaluation/**/variants.json`` (format ``modumorph-variants/1``, a
    ``parameters`` map with a ``score`` each); a run with several takes its newest. Runs
    without one are skipped, so the result may be empty.
    """
    import json

    from modumorph.runs.run_dir import RunDir

    out: dict[str, dict[str, dict[str, list[float]]]] = {}
    for run_dir in run_dirs:
        run, cfg = RunDir.open(run_dir, with_logger=False)
        found = sorted((run.path / "evaluation").rglob("variants.json"),
                       key=lambda p: p.stat().st_mtime)  # fmt: skip
        for path in reversed(found):
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
                params = (
                    data["parameters"] if data.get("format") == "modumorph-variants/1" else None
                )
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                params = None
            if not isinstance(params, Mapping):
                continue
            row = out.setdefault(cfg.task, {}).setdefault(cfg.method, {})
            for param, rec in params.items():
                score = rec.get("score") if isinstance(rec, Mapping) else None
                if isinstance(score, int | float) and math.isfinite(score):
                    row.setdefault(str(param), []).append(score)
            break
    return out


def plot_learning_progress(
    curves: Mapping[str, RunCurve], stem: str | Path, *, smooth: int = 5, title: str | None = None
) -> FigurePaths:
    """How runs learn to walk: mean return, mean episode length and the fraction of episodes
    that end in a fall (rows), against env steps and against training wall-clock hours
    (columns); one line per run, labelled by the keys of ``curves``. Per robot (each robot's
    last 10 episodes, then the mean over robots) where the run logged it, else per episode
    (:attr:`RunCurve.training_return`). Iterations without a finished episode are left out;
    ``smooth`` is a causal moving average over iterations."""
    if not curves:
        raise ModumorphError("no runs to plot")
    rows = (("robot_return", "mean_return", "mean return"),
            ("robot_length", "mean_length", "mean episode length"),
            ("robot_fall_fraction", "fall_fraction", "episodes ending in a fall"))  # fmt: skip
    fig = Figure(figsize=(11, 9), layout="constrained")
    axes = fig.subplots(3, 2, sharex="col", squeeze=False)
    for i, (label, curve) in enumerate(curves.items()):
        color = f"C{i % 10}"
        for r, (robot_field, episode_field, name) in enumerate(rows):
            # per robot solid where logged; per episode dashed beside it (solid if alone)
            lines = [(getattr(curve, episode_field), "--" if curve.per_robot else "-", 0.9)]
            if curve.per_robot:
                lines.append((getattr(curve, robot_field), "-", 1.6))
            for y, style, lw in lines:
                if y is None:
                    continue
                for c, x in enumerate((curve.env_steps / 1e6, curve.wall_s / 3600.0)):
                    if x is None:
                        continue
                    ok = np.isfinite(y) & np.isfinite(x)
                    if ok.sum() == 0:
                        continue
                    axes[r][c].plot(x[ok], _smoothed(y[ok], smooth), style, color=color, lw=lw,
                                    label=label if style == "-" and c == 0 and r == 0 else None)  # fmt: skip
                    axes[r][c].set_ylabel(name)
    if any(c.per_robot for c in curves.values()):
        axes[2][1].text(0.02, 0.04, "solid: per robot (last 10 episodes each, mean over robots)\n"
                        "dashed: per episode (the episodes that ended)", va="bottom",
                        transform=axes[2][1].transAxes, fontsize=8)  # fmt: skip
    axes[2][0].set_xlabel("env steps (millions)")
    axes[2][1].set_xlabel("training wall-clock (hours)")
    for ax in axes[2]:
        ax.set_ylim(-0.02, 1.02)
    for row in axes:
        for ax in row:
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, stem, panels=6)


def plot_variants_grid(
    scores: Mapping, stem: str | Path, *, title: str | None = None
) -> FigurePaths:
    """``fig:eval_variation``: one panel per (task row, parameter); a bar per method at the
    mean over seeds, an error bar of their std and a dot per seed.

    Columns are the six :data:`VARIANT_PARAMETERS` (a parameter without data leaves its panel
    empty), followed by any other parameter found in the input.
    """
    rows = _variant_rows(scores)
    found = {p for by_method in rows.values() for bp in by_method.values() for p in bp}
    params = list(VARIANT_PARAMETERS) + sorted(found - set(VARIANT_PARAMETERS))
    nr, nc = len(rows), len(params)
    fig = Figure(figsize=(2.3 * nc + 1.0, 2.6 * nr + 0.8), layout="constrained")
    axes = fig.subplots(nr, nc, squeeze=False)
    handles = {}
    for r, (row, by_method) in enumerate(rows.items()):
        methods = ordered_methods(list(by_method))
        for c, param in enumerate(params):
            ax = axes[r][c]
            for i, method in enumerate(methods):
                vals = by_method[method].get(param)
                if vals is None:
                    continue
                v = np.atleast_1d(np.asarray(vals, dtype=np.float64))
                v = v[np.isfinite(v)]
                if v.size == 0:
                    continue
                color = method_color(method, i)
                bar = ax.bar(i, v.mean(), yerr=v.std() if v.size > 1 else None, color=color,
                             alpha=0.8, capsize=3, width=0.8)  # fmt: skip
                ax.scatter(np.full(v.size, i), v, s=8, color="black", zorder=3)
                handles.setdefault(method, bar)
            ax.set_xticks([])
            ax.grid(axis="y", alpha=0.3)
            if not ax.has_data():
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes,
                        color="gray")  # fmt: skip
            if r == 0:
                ax.set_title(param)
            if c == 0:
                ax.set_ylabel(f"{row}\nreturn" if row else "return")
    if handles:
        order = ordered_methods(list(handles))
        fig.legend([handles[m] for m in order], [method_label(m) for m in order],
                   loc="outside lower center", ncol=min(6, len(order)), fontsize=8)  # fmt: skip
    if title:
        fig.suptitle(title)
    return save_figure(fig, stem, panels=nr * nc)


# -- attention and action correlation -----------------------------------------------------------
def plot_attention(maps: AttentionMaps, stem: str | Path) -> FigurePaths:
    """One heat map per (layer, head) over the robot's real limb tokens, limb names on both
    axes (rows: the attending limb, columns: the limb attended to)."""
    L, H = maps.layers, maps.heads
    n = len(maps.limb_names)
    size = max(2.6, 0.35 * n + 1.2)
    fig = Figure(figsize=(size * H + 0.8, size * L + 0.6), layout="constrained")
    axes = fig.subplots(L, H, squeeze=False)
    vmax = float(maps.weights.max()) if maps.weights.size else 1.0
    image = None
    for layer in range(L):
        for head in range(H):
            ax = axes[layer][head]
            image = ax.imshow(maps.weights[layer, head], vmin=0.0, vmax=vmax, cmap="viridis")
            ax.set_xticks(range(n), maps.limb_names, rotation=90, fontsize=7)
            ax.set_yticks(range(n), maps.limb_names, fontsize=7)
            ax.set_title(f"layer {layer + 1}, head {head + 1}", fontsize=9)
            if layer == L - 1:
                ax.set_xlabel("attended limb (key)", fontsize=8)
            if head == 0:
                ax.set_ylabel("attending limb (query)", fontsize=8)
    if image is not None:
        fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8, label="attention weight")
    kind = (
        "fixed attention (morphology only)"
        if maps.fixed
        else "attention at the first observation (not FA: it changes every step)"
    )
    fig.suptitle(f"{maps.robot}: {method_label(maps.method)} {kind}", fontsize=10)
    return save_figure(fig, stem, panels=L * H)


def plot_action_correlation(corr: ActionCorrelation, stem: str | Path) -> FigurePaths:
    """``fig:action_correlation``: the Pearson correlation of the joints' controls."""
    k = len(corr.joint_names)
    size = max(3.5, 0.45 * k + 2.0)
    fig = Figure(figsize=(size + 1.0, size), layout="constrained")
    ax = fig.subplots()
    image = ax.imshow(corr.matrix, vmin=-1.0, vmax=1.0, cmap="RdBu_r")
    ax.set_xticks(range(k), corr.joint_names, rotation=90, fontsize=8)
    ax.set_yticks(range(k), corr.joint_names, fontsize=8)
    if k <= 16:
        for i in range(k):
            for j in range(k):
                v = corr.matrix[i, j]
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=6,
                        color="white" if abs(v) > 0.6 else "black")  # fmt: skip
    fig.colorbar(image, ax=ax, shrink=0.8, label="Pearson correlation")
    syn = corr.synergy
    syn_text = f", synergy {syn:.2f}" if np.isfinite(syn) else ""
    ax.set_title(
        f"{corr.robot}: {method_label(corr.method)}\naction correlation over {corr.steps} "
        f"steps{syn_text}",
        fontsize=9,
    )
    return save_figure(fig, stem)


# -- per-robot returns --------------------------------------------------------------------------
def plot_robot_returns(
    returns: Mapping[str, float], stem: str | Path, *, title: str | None = None
) -> FigurePaths:
    """Per-robot mean returns as horizontal bars, best at the top, with the suite mean."""
    items = sorted(
        ((str(k), float(v)) for k, v in returns.items() if np.isfinite(float(v))),
        key=lambda kv: kv[1],
    )
    if not items:
        raise ModumorphError("per-robot returns: no finite returns to plot")
    names, vals = zip(*items, strict=True)
    fig = Figure(figsize=(6.5, 0.22 * len(items) + 1.4), layout="constrained")
    ax = fig.subplots()
    ax.barh(range(len(vals)), vals, color="#4c72b0")
    ax.set_yticks(range(len(names)), names, fontsize=7 if len(names) > 30 else 8)
    mean = float(np.mean(vals))
    ax.axvline(mean, color="black", ls="--", lw=1, label=f"mean {mean:.1f}")
    ax.set_xlabel("mean episode return")
    ax.set_ylim(-0.6, len(vals) - 0.4)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title or f"returns of {len(vals)} robots", fontsize=10)
    return save_figure(fig, stem)
