"""``modumorph robots generate|vary|inspect|download``: the handlers of the robots subcommands.

Each takes the parsed command line, calls the typed functions of :mod:`modumorph.robots` and
prints; heavy modules are imported inside the handlers so that ``--help`` stays instant.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from modumorph.errors import ModumorphError


def generate(args) -> int:
    from modumorph.robots.generate import generate_suite

    existing = sorted((Path(args.out) / "xml").glob("*.xml"))
    if existing and not args.force:
        raise ModumorphError(
            f"{args.out}: already holds a suite ({len(existing)} robots); choose another --out, "
            "or add --force to write into it (robots of the same name are replaced)"
        )
    paths = generate_suite(Path(args.out), count=args.count, seed=args.seed, prefix=args.prefix)
    print(f"wrote {len(paths)} robots to {args.out}")
    return 0


def register_vary(rsub) -> None:
    parser = rsub.add_parser(
        "vary",
        help="write kinematics and dynamics variants of a suite",
        description="Write OUT/kinematics and OUT/dynamics (robots <robot>_<parameter>_<k>) "
        "and OUT/vary.json, whole or not at all: a previous OUT is replaced only once the new "
        "one is complete. A robot without a valid variant of a parameter is skipped with a "
        "warning and recorded in vary.json. Generated variants are a reconstruction of the "
        "benchmark's; --official copies the installed benchmark's own files instead.",
    )
    parser.add_argument("dir", help="suite to vary: a folder or a named suite (unimal-100/train)")
    parser.add_argument("--out", required=True, help="output folder (replaced whole)")
    parser.add_argument("--seed", type=int, default=0, help="seeds the variants and the subset")
    parser.add_argument("--variants", type=int, default=None, metavar="K",
                      help="variants per robot and parameter (default 4; with --official, "
                      "all the files there are)")  # fmt: skip
    parser.add_argument("--robots-count", "--count", dest="robots_count", type=int,
                        default=None, metavar="N",
                        help="vary N robots of the suite chosen by --seed (default: all)")  # fmt: skip
    parser.add_argument("--parameters", nargs="+", default=None, metavar="P",
                      help="armature density damping gear limb_params joint_angle (default all)")  # fmt: skip
    parser.add_argument("--official", action="store_true",
                      help="take the installed unimal-100/kinematics and unimal-100/dynamics "
                      "files of the chosen robots instead of generating variants")  # fmt: skip
    parser.set_defaults(handler=vary)


def vary(args) -> int:
    from modumorph.robots.variant_suites import MANIFEST, vary_suite
    from modumorph.robots.variations import PARAMETERS

    def warn(skipped) -> None:
        print(f"modumorph: warning: {skipped.line()}", file=sys.stderr, flush=True)

    done = vary_suite(
        args.dir, Path(args.out), seed=args.seed, variants=args.variants,
        parameters=args.parameters or PARAMETERS, robots_count=args.robots_count,
        official=args.official, on_skip=warn,
    )  # fmt: skip
    chosen = len(done.robots)
    of = f" of {done.manifest['suite_robots']}" if args.robots_count is not None else ""
    what = "official variants" if args.official else "variants"
    print(f"{what} of {chosen}{of} robots of {args.dir} (seed {args.seed}):")
    for group, paths in done.written.items():
        print(f"{group}: {len(paths)} robots in {done.out_dir / group}")
    if done.skipped:
        print(f"{len(done.skipped)} (robot, parameter) pairs skipped, listed in "
              f"{done.out_dir / MANIFEST}")  # fmt: skip
    return 0


def register_inspect(rsub) -> None:
    parser = rsub.add_parser(
        "inspect",
        help="one record per robot: limbs, dof, tokens, checks, duplicates",
        description="One record per robot file, then the files that hold the same robot as "
        "another (by content: the same MJCF after normalisation, docs/unimal100.md) and, with "
        "--against, the files whose robot is also in that suite.",
    )
    parser.add_argument(
        "paths", nargs="+", help="robot files, suite dirs, or named suites (default[:test], "
        "unimal-100/train, ...)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument("--tokens", type=int, default=12, help="token count S to check against")
    parser.add_argument("--against", metavar="SUITE",
                        help="also report the robots that appear in SUITE (e.g. the training "
                        "suite of a test split)")  # fmt: skip
    parser.set_defaults(handler=inspect)


def inspect(args) -> int:
    """Every robot is reported: a table (or JSON lines) of the good ones, then their identity
    (duplicates, overlap with --against), then one error line per robot that does not load,
    and exit status 2 if there was any."""
    from modumorph.errors import RobotFileError
    from modumorph.robots.design_space import check
    from modumorph.robots.identity import fingerprint_files, suite_identity
    from modumorph.robots.morphology import load_morphology
    from modumorph.robots.suites import robot_files

    paths = robot_files(args.paths)
    against = robot_files([args.against]) if args.against else []
    records, bad, good = [], [], []
    for path in paths:
        try:
            morph = load_morphology(path)
        except RobotFileError as exc:
            bad.append(str(exc))
            continue
        good.append(path)
        records.append(
            {
                "name": morph.name,
                "path": str(path),
                "num_limbs": morph.num_limbs,
                "dof": morph.dof,
                "tokens": morph.num_tokens,
                "fits_tokens": morph.num_tokens <= args.tokens,
                "outside_design_space": check(morph),
            }
        )
    prints = fingerprint_files(good)
    identity = suite_identity(prints, fingerprint_files(against), args.against)
    for rec, fp in zip(records, prints, strict=True):
        rec["fingerprint"] = fp.fingerprint
        rec["duplicate_of"] = identity.duplicate_of[fp.name]
        if args.against:
            rec["in_against"] = list(identity.in_training[fp.name])
    if args.json:
        for rec in records:
            print(json.dumps(rec))
    elif records:
        print(f"{'robot':<36} {'limbs':>5} {'dof':>4} {'tokens':>6}  design space")
        for rec in records:
            issues = "; ".join(rec["outside_design_space"]) or "inside"
            fits = "" if rec["fits_tokens"] else f" (exceeds S={args.tokens})"
            print(
                f"{rec['name']:<36} {rec['num_limbs']:>5} {rec['dof']:>4} {rec['tokens']:>6}"
                f"{fits}  {issues}"
            )
        print()
        print("\n".join(identity_lines(identity, len(against))))
    sys.stdout.flush()
    for line in bad:
        print(f"modumorph: error: {line}", file=sys.stderr)
    return 2 if bad else 0


def identity_lines(identity, against_files: int) -> list[str]:
    """The identity report of ``robots inspect``: counts, duplicate groups, overlap."""
    bodies = identity.bodies
    groups = [files for files in bodies.values() if len(files) > 1]
    lines = [
        f"{len(identity.names)} files, {len(bodies)} distinct robots (same robot = same MJCF "
        "after normalisation; docs/unimal100.md)"
    ]
    if groups:
        extra = sum(len(g) - 1 for g in groups)
        lines.append(f"{len(groups)} robots appear in more than one file ({extra} extra files):")
        for files in groups:
            lines.append(f"  {' = '.join(files)}  ({identity.kinds[files[0]]})")
    if identity.training is not None:
        seen = identity.overlaps_training
        lines.append(
            f"against {identity.training} ({against_files} files): {len(seen)} files hold a "
            f"robot of it; {len(identity.distinct_unseen)} distinct robots are not in it"
        )
        for name in seen:
            others = ", ".join(f"{identity.training}/{o}" for o in identity.in_training[name])
            lines.append(f"  {name} = {others}  ({identity.kinds[name]})")
    return lines


def download(args) -> int:
    from modumorph.robots.download import ARCHIVE_NAME, ProgressPrinter, install

    printer = None if args.no_progress else ProgressPrinter(f"downloading {ARCHIVE_NAME}")
    try:
        done = install(args.source, force=args.force, progress=printer)
    finally:
        if printer is not None:
            printer.close()
    counts = ", ".join(f"{split} {n}" for split, n in done.splits.items())
    if done.already:
        print(f"{args.name} is already installed in {done.root} ({counts} robots); "
              "--force reinstalls it")  # fmt: skip
        return 0
    print(f"installed {args.name} in {done.root}: {counts} robots")
    print(f"archive sha256 {done.sha256 or '(unpacked folder, no archive)'}")
    for note in done.notes:
        print(f"note: {note}")
    names = ", ".join(f"{args.name}/{split}" for split in done.splits)
    print(f"use the named suites {names} wherever a robots folder is accepted")
    return 0
