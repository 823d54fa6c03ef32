"""The trainer's two halves timed apart: the PPO update replayed on a recorded batch, and the
rollout's inference.

Usage (from the repository root)::

    # record one cpu-preset batch per method (the trainer's own rollouts, Unimal-100 robots)
    python benchmarks/bench_update.py record --robots ../shared/unimals_100/train \\
        --methods modumorph metamorph-star --out /tmp/batches
    # time the update on them (one JSON line per batch)
    python benchmarks/bench_update.py update --batches /tmp/batches --json
    # torch.compile (inductor) against eager, alternating in one process
    python benchmarks/bench_update.py update --batches /tmp/batches --compile layers --repeats 4
    # time the rollout (``Trainer.collect``): inference and simulation per collect
    python benchmarks/bench_update.py collect --robots ../shared/unimals_100/train --json

Why: a whole training iteration on a noisy 2-core VM swings by +-30 % from one run to the
next, more than most changes to one half of it. ``update`` takes the trainer's last rollout
batch and policy (``record``) and times the same update on them: the preset's epochs and
minibatches, KL early stopping off (so both sides do every minibatch), bf16 as the preset
resolves it, the trainer's threads; the median and the fastest of ``--repeats`` updates
(the fastest is the least disturbed by other tenants of a shared machine); it also prints a
checksum of the updated parameters,
so two checkouts can be seen to compute the same numbers. ``collect`` times
``Trainer.collect`` after a warm-up collect (every robot compiled first).

Against another commit, run this checkout's script in both (an absolute path: bench_commits
then imports each checkout's library with this script)::

    python benchmarks/bench_commits.py --base <commit> --rounds 8 --key ms_per_minibatch \\
        --key ms_per_minibatch_min -- "$PWD/benchmarks/bench_update.py" update \\
        --batches /tmp/batches --repeats 5 --json
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from _common import add_record_flag
from _common import record as record_result
from bench_inference import _config  # the cpu preset of a method on a suite


def _trainer(method: str, robots: str):
    from modumorph.robots.suites import resolve_suite
    from modumorph.training.trainer import Trainer

    cfg = _config(method, robots)
    trainer = Trainer(cfg, resolve_suite(cfg.robots), None, progress=False)
    trainer.envs.preload()
    return trainer


def record(args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for method in args.methods:
        trainer = _trainer(method, args.robots)
        try:
            got = trainer.collect(*trainer.reset_envs())
            for _ in range(args.collects - 1):
                got = trainer.collect(got.obs, got.robot_ids)
            batch = trainer.returns(got)
            trainer.alg.normalise_advantages(batch)
        finally:
            trainer.envs.close()
        path = out / f"{method}.pt"
        torch.save({"method": method, "robots": args.robots, "batch": batch,
                    "policy": trainer.policy.state_dict()}, path)  # fmt: skip
        print(f"recorded {path}: {batch['actions'].shape[0]} samples")


def _replay(model, state: dict, saved, ppo, cfg, seed: int):
    """One update of ``model`` itself, its weights first reset to ``state``; returns
    (seconds per minibatch, minibatches). Why in place rather than on a fresh copy each
    time: ``deepcopy`` of a module whose ``forward`` was compiled keeps the compiled
    function of the original, which then runs (and takes gradients for) the original's
    parameters."""
    from modumorph.training.update import make_optimizer, ppo_update

    model.load_state_dict(state)
    opt = make_optimizer(model, ppo, torch.device("cpu"))
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    stats = ppo_update(model, opt, saved["batch"], ppo, gen, cfg.bf16)
    return (time.perf_counter() - t0) / stats.minibatches, stats.minibatches


def _compiled(policy, what: str):
    """A copy of ``policy`` with ``torch.compile`` (inductor, dynamic shapes) applied to every
    encoder layer (``layers``) or to the whole ``evaluate_actions`` (``whole``)."""
    from modumorph.policies.transformer import EncoderLayer

    out = copy.deepcopy(policy)
    if what == "whole":
        out.evaluate_actions = torch.compile(out.evaluate_actions, dynamic=True)
    else:
        for m in out.modules():
            if isinstance(m, EncoderLayer):
                m.forward = torch.compile(m.forward, dynamic=True)
    return out


def update(args) -> list[dict]:
    from modumorph.policies.actor_critic import ActorCritic

    rows = []
    paths = sorted(Path(args.batches).glob("*.pt"))
    if not paths:
        raise SystemExit(f"bench_update: no recorded batches (*.pt) in {args.batches}; "
                         "run 'bench_update.py record --out DIR' first")  # fmt: skip
    for path in paths:
        saved = torch.load(path, weights_only=True)
        cfg = _config(saved["method"], saved["robots"])
        policy = ActorCritic(cfg.policy)
        policy.load_state_dict(saved["policy"])
        ppo = dataclasses.replace(cfg.ppo, kl_early_stop=False)
        if getattr(cfg, "keep_freed_memory", False):  # as the trainer (older commits: absent)
            from modumorph.allocator import keep_freed_memory

            keep_freed_memory()
        torch.set_num_threads(cfg.torch_threads or torch.get_num_threads())
        if getattr(args, "compile", None):
            rows.append(_compare_compiled(args, saved, policy, ppo, cfg))
            continue
        state, model = copy.deepcopy(policy.state_dict()), copy.deepcopy(policy)
        times = []
        for k in range(args.repeats + 1):  # the first one warms up
            dt, minibatches = _replay(model, state, saved, ppo, cfg, args.seed)
            if k:
                times.append(dt)
        checksum = float(sum(p.detach().double().sum() for p in model.parameters()))
        rows.append({"part": "update", "method": saved["method"], "bf16": cfg.bf16,
                     "minibatches": minibatches, "repeats": args.repeats,
                     "ms_per_minibatch": 1e3 * statistics.median(times),
                     "ms_per_minibatch_min": 1e3 * min(times),
                     "parameter_checksum": checksum})  # fmt: skip
    return rows


def _compare_compiled(args, saved, policy, ppo, cfg) -> dict:
    """Eager and compiled updates alternated in this process (so that the machine's drift
    and the process's own speed hit both alike); their ratio per pair."""
    state = copy.deepcopy(policy.state_dict())
    eager_model, compiled = copy.deepcopy(policy), _compiled(policy, args.compile)
    t0 = time.perf_counter()
    _replay(compiled, state, saved, ppo, cfg, args.seed)  # compiles (dynamic shapes: once)
    compile_s = time.perf_counter() - t0
    _replay(eager_model, state, saved, ppo, cfg, args.seed)  # warms eager up
    times: dict[int, list[float]] = {id(eager_model): [], id(compiled): []}
    for k in range(args.repeats):
        order = (eager_model, compiled) if k % 2 == 0 else (compiled, eager_model)
        for model in order:
            times[id(model)].append(_replay(model, state, saved, ppo, cfg, args.seed)[0])
    eager, comp = times[id(eager_model)], times[id(compiled)]
    ratios = [c / e for c, e in zip(comp, eager, strict=True)]
    # Both after the same last update; both must update the same parameter tensors (a
    # compiled copy that ran another module's parameters would leave its own unchanged).
    start = list(policy.parameters())
    pe, pc = list(eager_model.parameters()), list(compiled.parameters())
    diff = max(float((x - y).detach().abs().max()) for x, y in zip(pe, pc, strict=True))
    updated = {name: sum(not torch.equal(x, y) for x, y in zip(ps, start, strict=True))
               for name, ps in (("eager", pe), ("compiled", pc))}  # fmt: skip
    return {"part": f"update, compiled ({args.compile})", "method": saved["method"],
            "bf16": cfg.bf16, "pairs": args.repeats, "compile_s": compile_s,
            "ms_per_minibatch_eager": 1e3 * statistics.median(eager),
            "ms_per_minibatch_compiled": 1e3 * statistics.median(comp),
            "ratio_compiled_over_eager": statistics.median(ratios),
            "ratio_min": min(ratios), "ratio_max": max(ratios),
            "max_parameter_difference": diff,
            "parameters_updated": updated}  # fmt: skip


def collect(args) -> list[dict]:
    rows = []
    for method in args.methods:
        trainer = _trainer(method, args.robots)
        try:
            got = trainer.collect(*trainer.reset_envs())  # warm-up
            inf, sim, wall = [], [], []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                got = trainer.collect(got.obs, got.robot_ids)
                wall.append(time.perf_counter() - t0)
                inf.append(got.time_inference)
                sim.append(got.time_sim)
        finally:
            trainer.envs.close()
        rows.append({"part": "collect", "method": method, "repeats": args.repeats,
                     "inference_s": statistics.median(inf), "sim_s": statistics.median(sim),
                     "wall_s": statistics.median(wall)})  # fmt: skip
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    r = sub.add_parser("record", help="record one rollout batch and policy per method")
    r.add_argument("--out", required=True)
    r.add_argument("--collects", type=int, default=2, help="rollouts before the recorded one")
    u = sub.add_parser("update", help="time the PPO update on recorded batches")
    u.add_argument("--batches", required=True, help="folder of record's .pt files")
    u.add_argument("--seed", type=int, default=0)
    u.add_argument("--compile", choices=["layers", "whole"],
                   help="torch.compile the encoder layers or the whole evaluate_actions and "
                        "time it against eager, alternating in this process (--repeats pairs)")  # fmt: skip
    c = sub.add_parser("collect", help="time Trainer.collect")
    for s in (r, c):
        s.add_argument("--robots", default="default")
        s.add_argument("--methods", nargs="+", default=["modumorph", "metamorph-star"])
    for s in (u, c):
        s.add_argument("--repeats", type=int, default=3)
        s.add_argument("--json", action="store_true")
        add_record_flag(s)
    args = p.parse_args(argv)
    if args.what == "record":
        record(args)
        return 0
    rows = update(args) if args.what == "update" else collect(args)
    for row in rows:
        if args.json:
            print(json.dumps(row))
        else:
            print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                            for k, v in row.items()))  # fmt: skip
        # Alone, a replay has no baseline in the run: its ratio comes from bench_commits.py
        # (against another commit) or from --compile (against eager, alternating).
        compiled = "ratio_compiled_over_eager" in row
        record_result(args, f"ppo_update_compile_{args.compile}" if compiled else f"ppo_{args.what}",
               row, ratio=row.get("ratio_compiled_over_eager"),
               baseline="eager, alternating pairs in the same process" if compiled else None,
               precision="bf16" if row.get("bf16") else "fp32")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
