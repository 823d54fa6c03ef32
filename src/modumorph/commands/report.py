"""``modumorph render`` and ``modumorph report``: videos, filmstrips and the HTML run report.

:func:`register` adds both subcommands to the main CLI's subparsers. Nothing heavy is imported
until a handler runs (``--help`` stays instant), and each handler sets ``MUJOCO_GL=egl`` (unless
the user chose a backend) before anything imports mujoco, so rendering works headless.
"""

from __future__ import annotations

import os
from pathlib import Path


def _headless() -> None:
    # Must happen before the first `import mujoco` of the process; a user's choice wins.
    os.environ.setdefault("MUJOCO_GL", "egl")


def _render(args) -> int:
    _headless()
    from modumorph.evaluation.analysis import load_run, training_robot_paths
    from modumorph.evaluation.video import render
    from modumorph.robots.suites import resolve_robot

    run = load_run(args.run_dir)
    # a file, or a robot of a named suite (unimal-100/test/floor-1409-7-12-01-11-47-40)
    robot = resolve_robot(args.robot) if args.robot else training_robot_paths(run)[0]
    result = render(
        run, robot, video=args.out, filmstrip=args.filmstrip, filmstrip_frames=args.frames,
        steps=args.steps, task=args.task, seed=args.seed, deterministic=args.deterministic,
        width=args.width, height=args.height, fps=args.fps,
    )  # fmt: skip
    ro = result.trajectory
    mode = "mean" if args.deterministic else "sampled"
    print(f"{ro.robot} ({run.method} on {ro.task}): {ro.steps} steps, {mode} actions, "
          f"return {ro.rewards.sum():.1f}")  # fmt: skip
    if result.video is not None:
        print(f"wrote {result.video} ({result.frames} frames)")
    if result.filmstrip is not None:
        print(f"wrote {result.filmstrip} ({args.frames} frames)")
    return 0


def _report(args) -> int:
    _headless()
    import math

    from modumorph.errors import ModumorphError
    from modumorph.evaluation.report import ReportOptions, build_report
    from modumorph.fileio import make_folder

    if not args.out:  # checked here, not by argparse: one line, as every other input error
        raise ModumorphError("report: pass --out DIR, the folder for index.html and its images")
    # checked before any run is loaded or rendered
    make_folder(args.out, f"--out {args.out}", "the report")
    opts = ReportOptions(
        robots=tuple(Path(p) for p in args.robots or ()),
        frames=args.frames, steps=args.steps, seed=args.seed, deterministic=args.deterministic,
        gif=args.gif, sr_fair=tuple(Path(p) for p in args.sr_fair or ()),
        sr_10m=tuple(Path(p) for p in args.sr_10m or ()),
        variants=Path(args.variants) if args.variants else None, smooth=args.smooth,
        synergy=tuple(args.synergy or ()),
    )  # fmt: skip
    result = build_report(args.run_dirs, args.out, opts)
    for section in result.runs:
        syn = section.synergy
        if syn is not None:
            value = f"{syn.mean:.3f}" if math.isfinite(syn.mean) else "n/a"
            print(f"{section.name}: synergy (mean |off-diagonal action correlation|) over "
                  f"{len(syn.per_robot)} robot(s): {value}")  # fmt: skip
    for note in result.notes:
        print(f"note: {note}")
    print(f"wrote {result.index}")
    return 0


def register(subparsers) -> None:
    """Add ``render`` and ``report`` to the ``modumorph`` subcommands."""
    ren = subparsers.add_parser(
        "render",
        help="video / filmstrip of a trained policy on one robot (headless)",
        description="Roll a trained policy out on one robot and record it with the env's "
        "tracking camera (MUJOCO_GL=egl by default; Debian: libegl1 libegl-mesa0 libgl1). "
        "GIF needs nothing extra; MP4 needs ffmpeg (imageio-ffmpeg or on PATH).",
    )
    ren.add_argument("run_dir", help="run directory (config.yaml, checkpoint.pt) or "
                     "pretrained:NAME")  # fmt: skip
    ren.add_argument("--robot", help="robot .xml or SUITE/NAME, e.g. unimal-100/test/NAME "
                     "(default: the first training robot)")  # fmt: skip
    ren.add_argument("--task", help="task to roll out in (default: the run's)")
    ren.add_argument("--out", help="video file, .gif or .mp4")
    ren.add_argument("--filmstrip", metavar="FILE.png", help="also/instead: N frames in one PNG")
    ren.add_argument("--frames", type=int, default=6, help="filmstrip frames (default 6)")
    ren.add_argument("--steps", type=int, default=200, help="env steps = video frames (200)")
    ren.add_argument("--seed", type=int, default=0)
    ren.add_argument("--deterministic", action="store_true", help="mean actions, no sampling")
    ren.add_argument("--width", type=int, default=320)
    ren.add_argument("--height", type=int, default=240)
    ren.add_argument("--fps", type=float, help="frame rate (default: real time, 50)")
    ren.set_defaults(handler=_render)

    rep = subparsers.add_parser(
        "report",
        help="static HTML report of runs (curves, evaluation, attention, gait)",
        description="Write OUT/index.html with images next to it (no network, no JavaScript): "
        "per run its config, training curve, evaluation results, attention maps, action "
        "correlation and a filmstrip for the selected robots. Single-robot runs among the "
        "runs, or given with --sr-fair/--sr-10m, become SR levels in the combined curves.",
    )
    rep.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                     help="run directories or pretrained:NAME")  # fmt: skip
    rep.add_argument("--out", help="report folder (index.html); required")
    rep.add_argument("--robots", nargs="+", metavar="PATH",
                     help="robot .xml files of the per-robot sections (default: each run's "
                     "first training robot)")  # fmt: skip
    rep.add_argument("--frames", type=int, default=6, help="filmstrip frames (default 6)")
    rep.add_argument("--steps", type=int, default=200, help="rollout steps per robot (200)")
    rep.add_argument("--seed", type=int, default=0)
    rep.add_argument("--deterministic", action="store_true", help="mean actions, no sampling")
    rep.add_argument("--gif", action="store_true", help="also an animated GIF per robot")
    rep.add_argument("--sr-fair", nargs="+", metavar="RUN", help="runs drawn as the SR-fair level")
    rep.add_argument("--sr-10m", nargs="+", metavar="RUN", help="runs drawn as the SR-10M level")
    rep.add_argument("--variants", metavar="FILE.json",
                     help="variant scores {method: {parameter: [seed scores]}} for the grid")  # fmt: skip
    rep.add_argument("--smooth", type=int, default=1, help="curve moving average (iterations)")
    rep.add_argument("--synergy", nargs="+", metavar="ROBOTS",
                     help="compute the synergy number over these robots: 'train' (the run's "
                     "training suite), suite dirs or .xml files (no figures, one rollout each)")  # fmt: skip
    rep.set_defaults(handler=_report)
