"""Does a suite stand and fall like Unimal-100? Both side by side on flat terrain.

PYTHONPATH=src python benchmarks/bench_suite_stats.py [--suite default] [--reference SPEC]
    [--split train] [--episodes 2] [--limit N] [--json]

For each robot (``modumorph.envs.stability.measure_robot``, the env's own fall rule): one
zero-action episode (does it fall within 200 / 1000 steps?) and ``--episodes`` uniform
random-action episodes (their lengths, pooled over the suite). Then the limb-count and dof
histograms, and whether the suite meets the default suite's target: each fall fraction within
10 points of the reference, the median random-action episode within 20 %.

The reference is Unimal-100's train split: ``unimal-100/train`` when downloaded
(``modumorph robots download unimal-100``), else ``../shared/unimals_100/train``. Single
process, about a minute per 100 robots on one core.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from _common import add_record_flag, record

from modumorph.envs.stability import measure_robot, summarise, target_misses
from modumorph.errors import ModumorphError
from modumorph.robots.morphology import load_morphology
from modumorph.robots.suites import benchmark_manifest, resolve_suite

REPO = Path(__file__).resolve().parents[1]


def default_reference(split: str) -> str:
    if benchmark_manifest() is not None:
        return f"unimal-100/{split}"
    shared = REPO.parent / "shared" / "unimals_100" / split
    if (shared / "xml").is_dir():
        return str(shared)
    raise ModumorphError(
        "no Unimal-100 robots to compare with: run `modumorph robots download unimal-100` "
        "or pass --reference DIR"
    )


def measure(spec: str, split: str, episodes: int, limit: int | None):
    suite = resolve_suite(spec, split)
    paths = suite.paths[:limit] if limit else suite.paths
    start = time.perf_counter()
    records = [measure_robot(load_morphology(p), random_episodes=episodes) for p in paths]
    return suite, summarise(records), time.perf_counter() - start


def _hist(counts: dict[int, int]) -> str:
    return " ".join(f"{k}:{v}" for k, v in counts.items())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="default", help="suite to check (default: embedded)")
    parser.add_argument("--reference", help="Unimal-100 split to compare with")
    parser.add_argument("--split", default="train", help="split of the named suites")
    parser.add_argument("--episodes", type=int, default=2, help="random-action episodes/robot")
    parser.add_argument("--limit", type=int, help="only the first N robots of each suite")
    parser.add_argument("--json", action="store_true", help="one JSON object")
    add_record_flag(parser)
    args = parser.parse_args(argv)
    reference = args.reference or default_reference(args.split)
    ours_suite, ours, t_ours = measure(args.suite, args.split, args.episodes, args.limit)
    ref_suite, ref, t_ref = measure(reference, args.split, args.episodes, args.limit)
    misses = target_misses(ours, ref)
    ratio = ours.random_quartiles[1] / ref.random_quartiles[1]
    record(args, "default_suite_vs_unimal100",
           {"suite": ours_suite.root.name, "reference": ref_suite.root.name,
            "ours": ours.to_dict(), "unimal_100": ref.to_dict(), "target_met": not misses},
           ratio=ratio, precision="fp64 physics",
           baseline="Unimal-100's robots in the same run (ratio: median random-action "
           "episode length, this suite / Unimal-100)")  # fmt: skip
    if args.json:
        out = {
            "suite": str(ours_suite.root),
            "reference": str(ref_suite.root),
            "ours": ours.to_dict(),
            "unimal_100": ref.to_dict(),
            "target_met": not misses,
            "misses": misses,
        }
        print(json.dumps(out, indent=1))
        return 0
    rows = [
        ("robots", f"{ours.robots}", f"{ref.robots}"),
        ("zero actions: fall within 200 steps", f"{ours.fall_200:.0%}", f"{ref.fall_200:.0%}"),
        ("zero actions: fall within 1000 steps", f"{ours.fall_1000:.0%}", f"{ref.fall_1000:.0%}"),
        ("random actions: episode length q25", *(f"{s.random_quartiles[0]:g}" for s in (ours, ref))),
        ("random actions: episode length median", *(f"{s.random_quartiles[1]:g}" for s in (ours, ref))),
        ("random actions: episode length q75", *(f"{s.random_quartiles[2]:g}" for s in (ours, ref))),
    ]  # fmt: skip
    print(f"{'':<40}{'this suite':>12}{'Unimal-100':>12}")
    for label, a, b in rows:
        print(f"{label:<40}{a:>12}{b:>12}")
    print(f"limbs  this suite: {_hist(ours.limbs)}")
    print(f"limbs  Unimal-100: {_hist(ref.limbs)}")
    print(f"dof    this suite: {_hist(ours.dof)}")
    print(f"dof    Unimal-100: {_hist(ref.dof)}")
    print(f"suite {ours_suite.root} ({t_ours:.0f} s), reference {ref_suite.root} ({t_ref:.0f} s)")
    print("target met" if not misses else "target missed: " + "; ".join(misses))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except ModumorphError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
