"""The ``modumorph`` command: one CLI with subcommands, ``--help`` on every level.

Input errors (``ModumorphError``) are printed as one line and exit with status 2, and so are
files the system refuses (``OSError``: a read-only or full output location); nothing the user
can cause ends in a traceback. Heavy modules are imported inside the handlers so that
``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import sys

from modumorph.commands import robots as robots_cmd
from modumorph.errors import ModumorphError
from modumorph.fileio import os_error_text


def _rollout(args) -> int:
    from modumorph.commands.random_rollout import run_random_rollout

    return run_random_rollout(args)


def _train(args) -> int:
    from modumorph.commands.train import run_train

    return run_train(args)


def _bench(args) -> int:
    if args.what == "env":
        from modumorph.commands.bench.env import main
    else:
        from modumorph.commands.bench.model import main
    return int(main(args.rest) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="modumorph", description="Universal morphology control on UNIMAL robots."
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    robots = sub.add_parser("robots", help="generate, vary, inspect and download UNIMAL robots")
    rsub = robots.add_subparsers(dest="robots_command", required=True, metavar="ACTION")
    gen = rsub.add_parser("generate", help="generate new robots from the UNIMAL design space")
    gen.add_argument("--count", type=int, required=True, help="number of robots")
    gen.add_argument("--seed", type=int, default=0, help="random seed (same seed, same files)")
    gen.add_argument("--out", required=True, help="output suite directory (xml/, metadata/)")
    gen.add_argument("--prefix", default="gen", help="robot name prefix")
    gen.add_argument("--force", action="store_true", help="write into an existing suite")
    gen.set_defaults(handler=robots_cmd.generate)

    robots_cmd.register_vary(rsub)

    robots_cmd.register_inspect(rsub)

    down = rsub.add_parser(
        "download",
        help="install the official Unimal-100 benchmark into the cache",
        description="Install the Unimal-100 robots (train, test, kinematics and dynamics "
        "variants) into $MODUMORPH_CACHE or ~/.cache/modumorph, checked before anything is "
        "installed. Afterwards unimal-100/train, unimal-100/test, unimal-100/kinematics and "
        "unimal-100/dynamics work wherever a robots folder does. Fetched from Google Drive "
        "(with gdown if installed: pip install 'modumorph[download]') unless --from is given.",
    )
    down.add_argument("name", choices=["unimal-100"], help="the benchmark")
    down.add_argument(
        "--from", dest="source", metavar="PATH_OR_URL",
        help="a local copy (unimals_100.zip, or the folder it was unpacked into) or a mirror URL",
    )  # fmt: skip
    down.add_argument("--force", action="store_true", help="reinstall over an installed copy")
    down.add_argument("--no-progress", action="store_true", help="no download progress")
    down.set_defaults(handler=robots_cmd.download)

    roll = sub.add_parser("rollout", help="run random-action episodes on a suite (smoke job)")
    roll.add_argument("--robots", default=None, help="suite dir (default: embedded suite)")
    roll.add_argument("--task", default="ft", help="ft, incline, exploration, vt, obstacles")
    roll.add_argument("--num-envs", type=int, default=8)
    roll.add_argument("--workers", type=int, default=2)
    roll.add_argument("--steps", type=int, default=2000, help="vector steps to run")
    roll.add_argument("--seed", type=int, default=0)
    roll.set_defaults(handler=_rollout)

    tr = sub.add_parser(
        "train",
        help="train a controller with multi-robot PPO",
        description="Train a controller. Settings resolve as: --preset, then --config FILE, "
        "then the flags below, then dotted KEY=VALUE overrides (e.g. ppo.kl_threshold=0.03).",
    )
    tr.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted config overrides")
    tr.add_argument("--task", help="ft, incline, exploration, vt or obstacles")
    tr.add_argument("--method", help="metamorph, metamorph-star, fa, hn, modumorph or mlp")
    tr.add_argument("--robots", help="training suite dir (default: the embedded suite)")
    tr.add_argument("--steps", type=int, help="total environment steps")
    tr.add_argument("--out", help="run directory")
    tr.add_argument("--seed", type=int)
    tr.add_argument("--config", help="YAML config file")
    tr.add_argument("--preset",
                    help="paper, reference (paper with the published code's behaviour), cpu "
                    "(default) or smoke")  # fmt: skip
    tr.add_argument("--single-robot", choices=["sr-fair", "sr-10m"], help="single-robot budget")
    tr.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR")
    tr.add_argument("--force", action="store_true", help="overwrite a run in --out")
    tr.add_argument("--deterministic", action="store_true", help="one worker, exact resume")
    tr.add_argument("--no-eval", action="store_true", help="skip the zero-shot evaluation")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.add_argument("--dry-run", action="store_true", help="print the resolved config and exit")
    tr.set_defaults(handler=_train)

    from modumorph.commands.evaluate import register as register_evaluation
    from modumorph.commands.pretrained import register as register_pretrained
    from modumorph.commands.report import register as register_report
    from modumorph.commands.study import register as register_study

    register_evaluation(sub)
    register_report(sub)
    register_study(sub)
    register_pretrained(sub)

    bench = sub.add_parser("bench", help="throughput benchmarks (pass --help after the name)")
    bench.add_argument("what", choices=["env", "model"], help="which benchmark")
    bench.add_argument("rest", nargs=argparse.REMAINDER, help="arguments of the benchmark")
    bench.set_defaults(handler=_bench)
    return parser


def _version() -> str:
    from modumorph import __version__

    return f"modumorph {__version__}"


def _parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse ``argv``; ``train``'s KEY=VALUE overrides may come before, between or after its
    flags (argparse alone takes only the first run of positionals)."""
    args, extra = parser.parse_known_args(argv)
    if extra and getattr(args, "command", None) == "train":
        overrides = [x for x in extra if "=" in x and not x.startswith("-")]
        args.overrides = [*args.overrides, *overrides]
        extra = [x for x in extra if x not in overrides]
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def _os_error(exc: OSError) -> str:
    """One line for a file the system refused (read-only, full disk, not a directory)."""
    reason = os_error_text(exc)
    files = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
    return f"{files}: {reason}" if files else reason


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = _parse(parser, argv)
    try:
        return int(args.handler(args) or 0)
    except ModumorphError as exc:
        print(f"modumorph: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `modumorph robots inspect DIR | head`
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as exc:  # where files go is the user's choice: a one-line error too
        print(f"modumorph: error: {_os_error(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("modumorph: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
