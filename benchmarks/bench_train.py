"""Training speed benchmark: end-to-end PPO steps/s, split into simulation, inference, update.

Usage (from the repository root)::

    python benchmarks/bench_train.py [--json] [--iterations 1] [--cpu-iterations 2]
        [--configs paper cpu] [--methods modumorph metamorph-star] [--bf16-epochs 1] [--quick]

Configurations (task ft, the embedded default train suite of 100 robots, seed 1409, the
``Trainer`` itself, no evaluation):

* ``paper``: the paper's model size (``--preset paper``) and PPO batch shape: 32 envs,
  minibatch 5120, 8 epochs, but ``rollout_steps`` reduced from 2560 to 320 so that one
  iteration fits in minutes on 2 cores: 32 x 320 = 10240 samples = 2 minibatches per epoch
  (16 minibatch steps per update instead of the paper's 128). ``workers=2`` (one env worker
  per core of this machine, instead of the preset's 16).
* ``cpu``: ``--preset cpu`` unchanged (16 envs x 256 steps, minibatch 1024, 3 epochs, the
  small model, 2 workers; bf16 as the preset resolves it: on where the CPU has native bf16).
  ``--cpu-bf16 on|off`` pins it instead.

Every robot is compiled in every worker (``envs.preload()``) before the clock starts, so the
figures are the steady state, not the first-use compile cost. Per configuration the trainer's
own per-iteration timers are summed: ``time_sim`` (waiting for the env workers to step),
``time_inference`` (the actor's forward and sampling, observation normalisation, buffer
writes, and the critic's one batched pass over the rollout after it) and
``time_update`` (the PPO update, KL early stopping on as in training); "other" is the rest of
the iteration's wall time (GAE, advantage normalisation). ``steps/s`` = samples / iteration
wall time. ``setup`` (worker start + preload) and ``train_wall`` (``Trainer.train()``,
including the per-iteration state snapshot and the final checkpoint) are given apart.

bf16 vs fp32 update (every configuration; the paper one is the question): the batch of the trainer's last iteration is kept
(the trainer's ``ppo_update`` is wrapped to record its arguments, nothing else), and after the
run the same update is timed on fresh copies of the trained policy, once under
``torch.autocast('cpu', dtype=torch.bfloat16)`` and once in fp32, with ``--bf16-epochs``
epochs and KL early stopping off, so both do the same number of minibatch steps; the
reported figure is seconds per minibatch step and the bf16 / fp32 ratio.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch
from _common import add_record_flag, record

PAPER_PPO = {"num_envs": 32, "rollout_steps": 320, "epochs": 8, "minibatch_size": 5120}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="one JSON object per configuration")
    p.add_argument("--configs", nargs="+", default=["paper", "cpu"], choices=["paper", "cpu"])
    p.add_argument("--methods", nargs="+", default=["modumorph", "metamorph-star"])
    p.add_argument("--iterations", type=int, default=1, help="iterations of the paper config")
    p.add_argument("--cpu-iterations", type=int, default=2, help="iterations of the cpu preset")
    p.add_argument("--bf16-epochs", type=int, default=1,
                   help="epochs of each timed bf16 / fp32 update (0: skip)")  # fmt: skip
    p.add_argument("--cpu-bf16", choices=["preset", "on", "off"], default="preset",
                   help="bf16 of the cpu configuration (default: as the preset resolves it)")  # fmt: skip
    p.add_argument("--robots", default="default", help="training suite (default: embedded)")
    p.add_argument("--seed", type=int, default=1409)
    p.add_argument("--runs-dir", default=str(Path(tempfile.gettempdir()) / "modumorph-bench-train"))
    p.add_argument("--physics-seconds", type=float, default=0.0,
                   help="after each configuration, this long of raw MuJoCo on the same robots "
                   "with the same envs and workers: the physics limit the training is a "
                   "fraction of (0: skip)")  # fmt: skip
    p.add_argument("--cpu-ppo", nargs="+", default=[], metavar="KEY=VALUE",
                   help="PPO sizes of the cpu configuration instead of the preset's (e.g. "
                   "num_envs=32 rollout_steps=512 minibatch_size=2048)")  # fmt: skip
    p.add_argument("--quick", action="store_true",
                   help="tiny shapes to check the script (not a measurement)")  # fmt: skip
    add_record_flag(p)
    return p.parse_args(argv)


def record_row(args, r: dict, first: dict) -> None:
    """The row's ratio against what the same run measured beside it: the physics limit
    (``--physics-seconds``), else the fp32 replay of the same update (bf16 / fp32 time), else
    the first method of the same configuration (env steps/s)."""
    precision = "bf16" if r["bf16"] else "fp32"
    if "physics" in r:
        ratio, baseline = (
            r["physics"]["train_fraction_of_physics"],
            ("raw mj_step on the same robots, envs and workers, right after, same run"),
        )
        what = "train_fraction_of_physics"
    elif "bf16_update" in r:
        ratio = r["bf16_update"]["ratio_bf16_over_fp32"]
        baseline, what = "the same update replayed in fp32, same run (time ratio)", "train_speed"
    else:
        ratio = r["steps_per_s"] / first["steps_per_s"]
        baseline, what = f"{first['method']} in the same run (env steps/s)", "train_speed"
    record(args, what, r, ratio=ratio, baseline=baseline, precision=precision)


def make_config(args, preset: str, method: str):
    from modumorph.runs.train_config import resolve_train_config

    layer: dict = {"method": method, "task": "ft", "robots": args.robots, "seed": args.seed,
                   "eval_robots": None, "checkpoint_every": 10_000}  # fmt: skip
    if preset == "paper":
        ppo = dict(PAPER_PPO)
        if args.quick:
            ppo.update(rollout_steps=32, minibatch_size=512, epochs=1)
        layer.update(workers=2, ppo=ppo)
        iterations = args.iterations
    else:
        layer["ppo"] = {k: int(v) for k, v in (kv.split("=", 1) for kv in args.cpu_ppo)}
        if args.quick:
            layer["ppo"].update(rollout_steps=32, minibatch_size=256, epochs=1)
        if args.cpu_bf16 != "preset":
            layer["bf16"] = args.cpu_bf16 == "on"
        iterations = args.cpu_iterations
    cfg = resolve_train_config(preset, layer)
    return resolve_train_config(preset, layer, {"total_steps": iterations * cfg.ppo.batch_size})


class _Capture:
    """Wraps the trainer's ``ppo_update`` to keep the arguments of its last call."""

    def __init__(self, fn):
        self.fn = fn
        self.last: tuple | None = None

    def __call__(self, policy, optimizer, batch, cfg, generator, bf16=False, **kw):
        self.last = (batch, cfg, generator)
        return self.fn(policy, optimizer, batch, cfg, generator, bf16, **kw)


def time_update(policy, batch, ppo_cfg, epochs: int, bf16: bool, seed: int) -> dict:
    """Seconds per minibatch step of a PPO update on ``batch`` with a copy of ``policy``."""
    from modumorph.training.update import make_optimizer, ppo_update

    pol = copy.deepcopy(policy)
    opt = make_optimizer(pol, ppo_cfg, next(pol.parameters()).device)  # the trainer's Adam
    cfg = dataclasses.replace(ppo_cfg, epochs=epochs, kl_early_stop=False)
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    stats = ppo_update(pol, opt, batch, cfg, gen, bf16)
    dt = time.perf_counter() - t0
    return {"seconds": dt, "minibatches": stats.minibatches,
            "s_per_minibatch": dt / max(stats.minibatches, 1),
            "policy_loss": stats.policy_loss, "value_loss": stats.value_loss}  # fmt: skip


def bench_one(args, preset: str, method: str) -> dict:
    import modumorph.training.ppo as ppo_mod
    import modumorph.training.trainer as trainer_mod
    from modumorph.runs.resolve import open_training_suite
    from modumorph.runs.run_dir import RunDir

    cfg = make_config(args, preset, method)
    suite = open_training_suite(cfg.robots, cfg.num_tokens)
    run = RunDir.create(Path(args.runs_dir) / f"{preset}-{method}", cfg, force=True)
    capture = _Capture(ppo_mod.ppo_update)
    t0 = time.perf_counter()
    trainer = trainer_mod.Trainer(cfg, suite, run, progress=False)
    trainer.envs.preload()
    setup = time.perf_counter() - t0
    ppo_mod.ppo_update = capture
    try:
        t0 = time.perf_counter()
        result = trainer.train()
        train_wall = time.perf_counter() - t0
    finally:
        ppo_mod.ppo_update = capture.fn
    if result.interrupted:
        raise SystemExit(f"{preset}/{method}: interrupted")
    rows = [json.loads(line) for line in (run.path / "metrics.jsonl").read_text().splitlines()]
    batch = cfg.ppo.batch_size
    wall = sum(batch / r["steps_per_s"] for r in rows)
    parts = {k: sum(r[f"time_{k}"] for r in rows) for k in ("sim", "inference", "update")}
    parts["other"] = wall - sum(parts.values())
    minibatches = sum(int(r["minibatches"]) for r in rows)
    params = sum(p.numel() for p in trainer.policy.parameters())
    out = {
        "config": preset,
        "method": method,
        "policy_size": cfg.policy_size,
        "parameters": params,
        "num_envs": cfg.ppo.num_envs,
        "rollout_steps": cfg.ppo.rollout_steps,
        "minibatch_size": cfg.ppo.minibatch_size,
        "epochs": cfg.ppo.epochs,
        "workers": cfg.workers,
        "bf16": cfg.bf16,
        "torch_threads": torch.get_num_threads(),
        "robots": len(suite),
        "iterations": len(rows),
        "samples": len(rows) * batch,
        "steps_per_s": len(rows) * batch / wall,
        "iteration_wall_s": wall / len(rows),
        "time_s": parts,
        "time_s_per_iteration": {k: v / len(rows) for k, v in parts.items()},
        "fraction": {k: v / wall for k, v in parts.items()},
        "minibatch_steps": minibatches,
        "update_s_per_minibatch": parts["update"] / max(minibatches, 1),
        "early_stops": sum(int(r["early_stop_epoch"]) >= 0 for r in rows),
        "sim_steps_per_s": len(rows) * batch / parts["sim"],
        "setup_s": setup,
        "train_wall_s": train_wall,
        "quick": args.quick,
    }
    if args.physics_seconds > 0:
        episodes = sum(int(r["episodes"]) for r in rows)
        out["physics"] = physics_limit(cfg, args.physics_seconds, out, episodes)
    if args.bf16_epochs > 0 and capture.last is not None:
        batch_data, ppo_cfg, _ = capture.last
        fp32 = time_update(trainer.policy, batch_data, ppo_cfg, args.bf16_epochs, False, args.seed)
        bf16 = time_update(trainer.policy, batch_data, ppo_cfg, args.bf16_epochs, True, args.seed)
        out["bf16_update"] = {
            "epochs": args.bf16_epochs,
            "minibatches": fp32["minibatches"],
            "fp32_s_per_minibatch": fp32["s_per_minibatch"],
            "bf16_s_per_minibatch": bf16["s_per_minibatch"],
            "ratio_bf16_over_fp32": bf16["s_per_minibatch"] / fp32["s_per_minibatch"],
            "fp32_policy_loss": fp32["policy_loss"],
            "bf16_policy_loss": bf16["policy_loss"],
            "fp32_value_loss": fp32["value_loss"],
            "bf16_value_loss": bf16["value_loss"],
        }
    return out


def physics_limit(cfg, seconds: float, out: dict, episodes: int) -> dict:
    """Raw ``mj_step`` x frame skip on the same robots, envs and worker processes as the
    training (``modumorph bench env``'s physics loop, robots switched as often as the
    training's episodes end): the training's env steps/s as a fraction of it, and the
    iteration's time split against what physics alone would take."""
    from modumorph.commands.bench.env import BenchOptions, PhysicsRunner, real_env_factory

    factory, num_robots = real_env_factory(cfg.robots, cfg.task)
    opts = BenchOptions(robots=str(cfg.robots), num_envs=cfg.ppo.num_envs,
                        workers=max(1, cfg.workers), seed=cfg.seed)  # fmt: skip
    per_episode = max(1, round(out["samples"] / max(episodes, 1)))
    runner = PhysicsRunner(factory, num_robots, opts)
    try:
        runner.run(min(2.0, seconds / 4), per_episode)  # warm-up
        rate = runner.run(seconds, per_episode)
    finally:
        runner.close()
    physics_s = out["samples"] / rate
    t = out["time_s"]
    wall = sum(t.values())
    return {
        "physics_steps_per_s": rate,
        "train_fraction_of_physics": out["steps_per_s"] / rate,
        "steps_per_reset": per_episode,
        # of the training's wall time: the physics itself, the env stack around it (the
        # rest of the simulation wait), inference, update and the rest
        "share": {
            "physics": physics_s / wall,
            "env_overhead": (t["sim"] - physics_s) / wall,
            "inference": t["inference"] / wall,
            "update": t["update"] / wall,
            "other": t["other"] / wall,
        },  # fmt: skip
    }


def print_table(results: list[dict]) -> None:
    head = (f"{'config':<7}{'method':<16}{'prec.':>6}{'params':>9}{'samples':>9}{'steps/s':>9}{'it. s':>8}"
            f"{'sim s':>8}{'infer s':>9}{'upd s':>8}{'sim':>6}{'infer':>7}{'update':>8}"
            f"{'other':>7}{'s/mb':>7}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for r in results:  # seconds are per iteration
        t, f = r["time_s_per_iteration"], r["fraction"]
        prec = "bf16" if r["bf16"] else "fp32"
        print(f"{r['config']:<7}{r['method']:<16}{prec:>6}{r['parameters']:>9}{r['samples']:>9}"
              f"{r['steps_per_s']:>9.0f}{r['iteration_wall_s']:>8.1f}{t['sim']:>8.1f}"
              f"{t['inference']:>9.1f}{t['update']:>8.1f}{f['sim']:>6.0%}{f['inference']:>7.0%}"
              f"{f['update']:>8.0%}{f['other']:>7.0%}{r['update_s_per_minibatch']:>7.2f}")  # fmt: skip
    print("it. s / sim s / infer s / upd s: seconds per iteration; fractions of the iteration "
          "wall time; s/mb: update seconds per minibatch step")  # fmt: skip
    ph = [r for r in results if "physics" in r]
    if ph:
        print(f"\n{'config':<7}{'method':<16}{'train/s':>9}{'physics/s':>11}{'fraction':>10}"
              f"   wall time: physics / env stack / inference / update / other")  # fmt: skip
        for r in ph:
            p = r["physics"]
            sh = " / ".join(f"{p['share'][k]:.0%}" for k in
                            ("physics", "env_overhead", "inference", "update", "other"))  # fmt: skip
            print(f"{r['config']:<7}{r['method']:<16}{r['steps_per_s']:>9.0f}"
                  f"{p['physics_steps_per_s']:>11.0f}{p['train_fraction_of_physics']:>10.3f}   {sh}")  # fmt: skip
    bf = [r for r in results if "bf16_update" in r]
    if bf:
        print(f"\n{'config':<7}{'method':<16}{'fp32 s/mb':>11}{'bf16 s/mb':>11}{'bf16/fp32':>11}"
              f"{'minibatches':>13}")  # fmt: skip
        for r in bf:
            b = r["bf16_update"]
            print(f"{r['config']:<7}{r['method']:<16}{b['fp32_s_per_minibatch']:>11.2f}"
                  f"{b['bf16_s_per_minibatch']:>11.2f}{b['ratio_bf16_over_fp32']:>11.2f}"
                  f"{b['minibatches']:>13}")  # fmt: skip


def main(argv=None) -> int:
    args = parse_args(argv)
    Path(args.runs_dir).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = []
    for preset in args.configs:
        for method in args.methods:
            r = bench_one(args, preset, method)
            results.append(r)
            record_row(args, r, next(x for x in results if x["config"] == preset))
            if args.json:
                print(json.dumps(r), flush=True)
            print(f"[{preset}/{method}] {r['steps_per_s']:.0f} steps/s "
                  f"({r['iterations']} x {r['samples'] // r['iterations']} samples)",
                  file=sys.stderr, flush=True)  # fmt: skip
    # With --json, stdout carries only the JSON lines; the table goes to stderr.
    out = sys.stderr if args.json else sys.stdout
    with contextlib.redirect_stdout(out):
        print(f"\ntraining speed, task ft, {results[0]['robots']} robots, {os.cpu_count()} CPUs, "
              f"torch {torch.__version__} ({torch.get_num_threads()} threads); "
              f"total {time.perf_counter() - t0:.0f} s")  # fmt: skip
        print_table(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
