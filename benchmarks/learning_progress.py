"""Learning-to-walk progress of training runs: one figure and one table.

Usage (from the repository root)::

    python benchmarks/learning_progress.py RUN_DIR[=LABEL] ... --out docs/learning/exploration/progress

For each run (a training run directory, or a light record holding its ``config.yaml`` and
``metrics.csv``): mean return, mean episode length and the fraction of finished episodes that
ended in a fall, against env steps and against training wall-clock (``STEM.png``/``.pdf``, see
:func:`modumorph.evaluation.figures.plot_learning_progress`), and a Markdown table
(``STEM.md``, also printed) of where each run is: env steps and hours so far, the mean over
its last 10 % of iterations of return, length and fall fraction, and the first env step at
which the mean return reached 300 and 500.

"Per robot" (every robot weighted alike: each robot's last 10 episodes, then the mean over
robots, as the paper's training curves) where the run logged it; runs of older versions
have only the per-episode means, which weight the robots that fall early (they finish many
short episodes) and are marked "per episode". The per-episode return is given beside it.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from modumorph.errors import ModumorphError
from modumorph.evaluation import figures
from modumorph.fileio import write_text_atomic


def first_step_at(curve: figures.RunCurve, level: float) -> float:
    y = curve.training_return
    ok = np.isfinite(y) & (y >= level)
    return float(curve.env_steps[ok][0]) if ok.any() else math.nan


def table(curves: dict[str, figures.RunCurve]) -> str:
    head = ("| run | env steps | hours | mean of | return (last 10 %) | length | falls | "
            "per-episode return | first return >= 300 | >= 500 |\n"
            "|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip
    lines = [head]
    for label, c in curves.items():
        hours = c.wall_s[-1] / 3600 if c.wall_s is not None and c.wall_s.size else math.nan

        def steps(x: float) -> str:
            return "not yet" if math.isnan(x) else f"{x / 1e6:.2f}M"

        lines.append(
            f"| {label} | {c.env_steps[-1] / 1e6:.2f}M | {hours:.2f} | "
            f"{'robots' if c.per_robot else 'episodes'} | {c.final_level():.1f} | "
            f"{figures.last_fraction_mean(c.training_length):.0f} | "
            f"{figures.last_fraction_mean(c.training_falls):.2f} | "
            f"{figures.last_fraction_mean(c.mean_return):.1f} | {steps(first_step_at(c, 300))} | "
            f"{steps(first_step_at(c, 500))} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", metavar="RUN_DIR[=LABEL]")
    p.add_argument("--out", required=True, help="output stem (STEM.png, STEM.pdf, STEM.md)")
    p.add_argument("--smooth", type=int, default=5, help="moving average over iterations")
    p.add_argument("--title")
    args = p.parse_args(argv)
    curves = {}
    for spec in args.runs:
        path, _, label = spec.partition("=")
        try:
            curves[label or Path(path).name] = figures.read_curve(path)
        except ModumorphError as exc:
            print(f"learning_progress: error: {exc}", file=sys.stderr)
            return 2
    fig = figures.plot_learning_progress(curves, args.out, smooth=args.smooth, title=args.title)
    text = table(curves)
    write_text_atomic(Path(f"{args.out}.md"), text)
    print(text, end="")
    print(f"wrote {fig.png}, {fig.pdf}, {args.out}.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
