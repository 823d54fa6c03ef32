"""Vector-env throughput beside the physics-only limit; see ``modumorph.commands.bench.env``.

PYTHONPATH=src python benchmarks/bench_env.py [--robots DIR] [--task ft] [--num-envs 32]
    [--workers 2] [--seconds 20] [--json] [--record]

The ratio is the vector env's env steps/s over raw ``mj_step`` on the same models in the same
run; ``--record`` appends it to ``benchmarks/results/vector_env_vs_physics.jsonl``.
"""

import argparse
import sys

from _common import json_lines_of, record, split_record_flag

from modumorph.commands.bench.env import main
from modumorph.errors import ModumorphError


def run(argv: list[str] | None = None) -> int:
    argv, want = split_record_flag(argv)
    if not want or "--profile" in argv:
        return main(argv)
    rc, (result,) = json_lines_of(main, argv)
    record(argparse.Namespace(record=True), "vector_env_vs_physics", result,
           ratio=result["ratio"], precision="fp64 physics",
           baseline="raw mj_step x frame_skip on the same models and robot-switch rate, same run")  # fmt: skip
    return rc


if __name__ == "__main__":
    try:
        sys.exit(run())
    except ModumorphError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
