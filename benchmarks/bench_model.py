"""Controller speed benchmark; see ``modumorph.commands.bench.model``.

Usage: ``PYTHONPATH=src python benchmarks/bench_model.py [--json] [--quick] [--record]``.

Every figure is against MetaMorph* measured in the same run (the presets are interleaved);
``--record`` appends the run to ``benchmarks/results/controller_speed.jsonl``, with the cached
ModuMorph rollout over MetaMorph*'s as its ratio.
"""

import argparse
import sys

from _common import json_lines_of, record, split_record_flag

from modumorph.commands.bench.model import main


def run(argv: list[str] | None = None) -> int:
    argv, want = split_record_flag(argv)
    if not want:
        return main(argv)
    rc, rows = json_lines_of(main, argv)
    by = {f"{r['preset']}/{r['what']}": r for r in rows}
    ratio = (by.get("modumorph/rollout") or {}).get("ratio_to_metamorph_star")
    numbers = {k: {f: r.get(f) for f in ("seconds", "median_seconds", "ratio_to_metamorph_star",
                                         "speedup_vs_fp32", "loss_rel_diff", "met")
                   if r.get(f) is not None}
               for k, r in by.items()}  # fmt: skip
    if rows:
        numbers["setup"] = {k: rows[0].get(k) for k in ("size", "task", "minibatch", "num_envs")}
    record(argparse.Namespace(record=True), "controller_speed", numbers, ratio=ratio,
           precision="fp32 (bf16 update beside it)",
           baseline="MetaMorph* in the same run (cached ModuMorph rollout / MetaMorph*'s)")  # fmt: skip
    return rc


if __name__ == "__main__":
    sys.exit(run())
