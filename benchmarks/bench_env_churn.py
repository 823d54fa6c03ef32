"""An env worker's compile churn: its memory and time with and without the heap trimmer.

Usage (from the repository root)::

    python benchmarks/bench_env_churn.py [--robots unimal-100/train] [--cycles 12000]
        [--slots 8] [--record]

A worker's bounded env pool (``envs/vector_worker._EnvPool``) compiles a robot again when
the robot runs in two of its slots at once, and closes the extra copy afterwards: about a
thousand compiles an hour per worker on the study's settings. This script drives the real
pool the way a worker does, ``--slots`` slots over the suite's robots drawn uniformly, an
episode of a few random steps per slot, then release and draw again, for ``--cycles``
episodes, in two processes at once (so both see the same load): one with the pool's
:class:`~modumorph.allocator.HeapTrimmer`, one with it switched off (glibc's heap as it is).
Each reports its resident memory every 5 % of the cycles, its compiles and its seconds.

Printed: the memory of each at the end and at its highest after the first 10 % (the pool
fills), and the ratio of their times (trimmer / without): the price of the bounded memory
in a loop that does little but compile.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from _common import add_record_flag, record

SHARED_TRAIN = Path("/work/shared/unimals_100/train")

_CHILD = """
import json, random, sys, time
from modumorph.allocator import HeapTrimmer, resident_bytes
from modumorph.envs.factory import suite_env_factory
from modumorph.envs.vector_shared import _obs_spec
from modumorph.envs.vector_worker import _EnvPool
from modumorph.robots.suites import resolve_suite

robots, cycles, slots, trim = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
if trim == "off":
    HeapTrimmer.after_free = lambda self: False
make_env, n = suite_env_factory(resolve_suite(robots), "ft")
probe = make_env(0)
pool = _EnvPool(make_env, _obs_spec(probe.observation_space), None)
probe.close()
rng = random.Random(0)
held = []
for k in range(slots):
    r = rng.randrange(n)
    env = pool.take(r, k)
    env.reset(seed=k)
    held.append((r, env))
curve, start = [], time.perf_counter()
for i in range(cycles):
    k = rng.randrange(slots)
    r, env = held[k]
    for _ in range(5):
        env.step(env.action_space.sample())
    pool.give(r, env)
    r = rng.randrange(n)
    env = pool.take(r, k)
    env.reset(seed=i)
    held[k] = (r, env)
    if i % max(1, cycles // 20) == 0:
        curve.append([i, pool.built, round(resident_bytes() / 2**20, 1)])
seconds = time.perf_counter() - start
curve.append([cycles, pool.built, round(resident_bytes() / 2**20, 1)])
print(json.dumps({"seconds": seconds, "built": pool.built, "trims": pool.trimmer.trims,
                  "curve": curve}))
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    default_robots = str(SHARED_TRAIN) if SHARED_TRAIN.is_dir() else "unimal-100/train"
    p.add_argument("--robots", default=default_robots)
    p.add_argument("--cycles", type=int, default=12000, help="episodes over all slots")
    p.add_argument("--slots", type=int, default=8, help="envs a worker steps (8: the cpu preset)")
    add_record_flag(p)
    args = p.parse_args(argv)
    cmd = [sys.executable, "-c", _CHILD, args.robots, str(args.cycles), str(args.slots)]
    procs = {m: subprocess.Popen([*cmd, m], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True) for m in ("on", "off")}  # fmt: skip
    out = {}
    for mode, proc in procs.items():
        stdout, stderr = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"the {mode} side failed:\n{stderr[-2000:]}")
        out[mode] = json.loads(stdout.strip().splitlines()[-1])
    numbers = {}
    for mode, res in out.items():
        after_fill = [mb for i, _, mb in res["curve"] if i >= args.cycles // 10]
        numbers[mode] = {"seconds": round(res["seconds"], 1), "compiles": res["built"],
                         "trims": res["trims"], "end_mb": res["curve"][-1][2],
                         "max_mb_after_fill": max(after_fill), "curve": res["curve"]}  # fmt: skip
        print(f"trimmer {mode:>3}: {res['built']} compiles, {res['trims']} trims, "
              f"{res['seconds']:.0f} s, {res['curve'][-1][2]:.0f} MB at the end, "
              f"{max(after_fill):.0f} MB at most after the fill")  # fmt: skip
    ratio = out["on"]["seconds"] / out["off"]["seconds"]
    memory = numbers["on"]["end_mb"] / numbers["off"]["end_mb"]
    print(f"time with the trimmer / without: {ratio:.3f}; memory at the end: {memory:.3f}")
    record(args, "env_pool_churn",
           {**numbers, "cycles": args.cycles, "slots": args.slots, "robots": args.robots,
            "memory_ratio_end": round(memory, 3)},
           baseline="the same churn without the heap trimmer, in a process beside it",
           ratio=ratio, precision=None)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
