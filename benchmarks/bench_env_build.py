"""How long a robot's env takes to build, per task: reading the robot and compiling its arena.

Usage (from the repository root)::

    PYTHONPATH=src python benchmarks/bench_env_build.py [--robots unimal-100/train]
        [--count 20] [--repeats 3] [--tasks ft vt obstacles incline exploration] [--json]
        [--record]

An env is built whenever a worker's pool meets a robot it holds no free env of: at the start
of training, about a thousand times an hour per worker under the study's robot churn, and
once per robot and episode slot in an evaluation. For each task this times, over ``--count``
robots of the suite (best of ``--repeats``), ``load_morphology`` of the robot file and
``UnimalEnv`` on the result, in milliseconds per env. The baseline of the same run is
compiling each robot file as it is (``mujoco.MjModel.from_xml_string``, the template's
textures included). ``--json`` prints one line per task (``part``, ``ms_load``, ``ms_env``,
``ms_total``, ``ms_file_compile``), which ``bench_commits.py`` compares between commits::

    python benchmarks/bench_commits.py --base BASE --rounds 3 --key ms_total \\
        -- $PWD/benchmarks/bench_env_build.py --json

(an absolute path, so that the base commit's library runs this checkout's script).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from _common import add_record_flag, record

TASKS = ("ft", "vt", "obstacles", "incline", "exploration")


def best_ms(fn, items, repeats: int) -> float:
    """The best over ``repeats`` of the mean milliseconds of ``fn(item)`` over ``items``."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for item in items:
            fn(item)
        best = min(best, (time.perf_counter() - start) / len(items) * 1e3)
    return best


def measure(paths: list, tasks: list[str], repeats: int) -> list[dict]:
    import mujoco

    from modumorph.envs.unimal_env import UnimalEnv
    from modumorph.robots.morphology import load_morphology

    texts = [p.read_text() for p in paths]
    file_ms = best_ms(mujoco.MjModel.from_xml_string, texts, repeats)
    load_ms = best_ms(load_morphology, paths, repeats)
    morphs = [load_morphology(p) for p in paths]
    rows = []
    for task in tasks:
        env_ms = best_ms(lambda m, task=task: UnimalEnv(m, task).close(), morphs, repeats)
        rows.append({"part": task, "ms_load": load_ms, "ms_env": env_ms,
                     "ms_total": load_ms + env_ms, "ms_file_compile": file_ms})  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", default=None, help="suite folder or name (default: "
                   "unimal-100/train when installed, else the embedded suite)")  # fmt: skip
    p.add_argument("--count", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--json", action="store_true")
    add_record_flag(p)
    args = p.parse_args(argv)
    from modumorph.errors import ModumorphError
    from modumorph.robots.suites import resolve_suite

    name = args.robots
    if name is None:
        try:
            suite = resolve_suite("unimal-100/train")
            name = "unimal-100/train"
        except ModumorphError:  # not installed
            suite, name = resolve_suite("default"), "default"
    else:
        suite = resolve_suite(name)
    paths = list(suite.paths[: args.count])
    rows = measure(paths, args.tasks, args.repeats)
    for row in rows:
        if args.json:
            print(json.dumps(row))
        else:
            print(f"{row['part']:<12} load {row['ms_load']:6.1f} ms + env {row['ms_env']:6.1f} ms"
                  f" = {row['ms_total']:6.1f} ms per env (the robot file compiled as it is: "
                  f"{row['ms_file_compile']:.1f} ms)")  # fmt: skip
    ft = next((r for r in rows if r["part"] == "ft"), rows[0])
    record(args, "env_build", {"robots": name, "count": len(paths), "repeats": args.repeats,
                               "tasks": rows},
           baseline="compiling the robot file as it is (mujoco.MjModel.from_xml_string)",
           ratio=ft["ms_total"] / ft["ms_file_compile"], precision=None)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
