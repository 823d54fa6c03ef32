"""Rollout inference benchmark: the plain per-batch forward against the per-env-slot fast path.

Usage (from the repository root)::

    python benchmarks/bench_inference.py [--parts policy trainer] [--rounds 7] [--json]

Both paths are timed in the same run, in alternating rounds (old, new, old, new, ...), and the
medians and their ratio are printed, so a noisy or shared machine still gives a fair comparison.

* ``policy``: the cpu preset's policy (``--method``, default modumorph) alone on synthetic
  robots (100 robots of 3-11 limbs), ``--envs`` env slots for ``--steps`` steps, where each slot
  ends its episode with probability 1/``--episode`` per step and then draws a new robot (the
  default suite's episodes are ~50 steps long). ``old``: ``policy.act(obs, robot_ids)`` (the
  plain forward, batch grouping by robot); ``new``: ``RolloutStepper(policy).act``; ``plain``
  (``per_robot_cache=False``, the reference per-sample path) is timed too and is the
  yardstick of the max |difference|.
* ``trainer``: ``Trainer.collect`` of the cpu preset (default suite, its 2 env workers, every
  robot compiled first), once with the stepper and once with the trainer's ``RolloutStepper``
  replaced by the plain ``policy.act`` path; the trainer's own ``time_inference`` and
  ``time_sim`` timers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import torch
from _common import add_record_flag, record


class OldPath:
    """The rollout stepper's interface over the plain ``policy.act``."""

    def __init__(self, policy):
        self.policy = policy

    def act(self, obs, robot_ids=None, deterministic=False, dropout_seeds=None, **kw):
        return self.policy.act(obs, robot_ids, deterministic, dropout_seeds=dropout_seeds, **kw)

    def value(self, obs, robot_ids=None, dropout_seeds=None):
        return self.policy.value(obs, robot_ids, dropout_seeds=dropout_seeds)


def _config(method: str, robots: str = "default"):
    """The cpu preset of ``method`` on ``robots`` (also bench_update.py's)."""
    from modumorph.runs.train_config import resolve_train_config

    layer = {"method": method, "eval_robots": None, "total_steps": 10**9, "robots": robots}
    return resolve_train_config("cpu", layer)


def bench_policy(args) -> dict:
    from modumorph.policies import random_robots
    from modumorph.policies.actor_critic import ActorCritic
    from modumorph.policies.stepper import RolloutStepper

    torch.set_num_threads(1)  # as the trainer's rollout
    g = torch.Generator().manual_seed(args.seed)
    robots = random_robots(100, generator=g)
    torch.manual_seed(args.seed)
    policy = ActorCritic(_config(args.method).policy)
    per_sample = ActorCritic(dataclasses.replace(policy.cfg, per_robot_cache=False))
    per_sample.load_state_dict(policy.state_dict())
    ids = torch.randint(0, robots.num_robots, (args.envs,), generator=g)
    steps = []
    for _ in range(args.steps):
        steps.append((robots.observe(ids, g), ids))
        ends = torch.rand(args.envs, generator=g) < 1.0 / args.episode
        ids = torch.where(ends, torch.randint(0, robots.num_robots, ids.shape, generator=g), ids)
    changes = sum(int((a[1] != b[1]).sum()) for a, b in zip(steps, steps[1:], strict=False))

    def rollout(make) -> tuple[float, list]:
        out = []
        t0 = time.perf_counter()
        with torch.inference_mode():
            stepper = make()
            for obs, rid in steps:
                out.append(stepper.act(obs, rid, deterministic=True))
        return time.perf_counter() - t0, out

    paths = {
        "old": lambda: OldPath(policy),
        "new": lambda: RolloutStepper(policy),
        "plain": lambda: OldPath(per_sample),
    }
    times: dict[str, list[float]] = {k: [] for k in paths}
    outputs = {}
    for name, make in paths.items():  # warm-up
        outputs[name] = rollout(make)[1]
    for _ in range(args.rounds):
        for name, make in paths.items():
            times[name].append(rollout(make)[0])
    diff = {
        name: max(
            float((a - b).abs().max())
            for got, want in zip(outputs[name], outputs["plain"], strict=True)
            for a, b in zip(got, want, strict=True)
        )
        for name in ("old", "new")
    }
    ms = {k: 1e3 * statistics.median(v) / args.steps for k, v in times.items()}
    return {
        "part": "policy",
        "method": args.method,
        "envs": args.envs,
        "steps": args.steps,
        "slot_changes": changes,
        "rounds": args.rounds,
        "ms_per_step": ms,
        "ratio_new_old": ms["new"] / ms["old"],
        "max_abs_diff_to_plain": diff,
    }


def bench_trainer(args) -> dict:
    import modumorph.training.ppo as ppo_module
    from modumorph.robots.suites import resolve_suite
    from modumorph.training.trainer import Trainer

    cfg = _config(args.method)
    trainer = Trainer(cfg, resolve_suite(cfg.robots), None, progress=False)
    try:
        trainer.envs.preload()
        fast = ppo_module.RolloutStepper
        obs, robot_ids = trainer.reset_envs()
        warm = trainer.collect(obs, robot_ids)  # warm-up
        obs, robot_ids = warm.obs, warm.robot_ids
        samples: dict[str, dict[str, list[float]]] = {}
        for _ in range(args.rounds):
            for name in ("old", "new"):
                ppo_module.RolloutStepper = fast if name == "new" else OldPath
                t0 = time.perf_counter()
                got = trainer.collect(obs, robot_ids)
                obs, robot_ids, t_sim, t_inf = (
                    got.obs,
                    got.robot_ids,
                    got.time_sim,
                    got.time_inference,
                )
                wall = time.perf_counter() - t0
                row = samples.setdefault(name, {"inference": [], "sim": [], "wall": []})
                row["inference"].append(t_inf)
                row["sim"].append(t_sim)
                row["wall"].append(wall)
        ppo_module.RolloutStepper = fast
    finally:
        trainer.envs.close()
    steps = cfg.ppo.rollout_steps
    med = {n: {k: statistics.median(v) for k, v in s.items()} for n, s in samples.items()}
    return {
        "part": "trainer",
        "method": args.method,
        "envs": cfg.ppo.num_envs,
        "steps": steps,
        "rounds": args.rounds,
        "seconds_per_collect": med,
        "inference_ms_per_step": {n: 1e3 * m["inference"] / steps for n, m in med.items()},
        "ratio_new_old_inference": med["new"]["inference"] / med["old"]["inference"],
        "ratio_new_old_collect_wall": med["new"]["wall"] / med["old"]["wall"],
    }


def _print(row: dict) -> None:
    if row["part"] == "policy":
        ms = row["ms_per_step"]
        print(
            f"policy  {row['method']}: {row['envs']} envs x {row['steps']} steps, "
            f"{row['slot_changes']} slot changes, median of {row['rounds']} rounds"
        )
        for name in ("old", "new", "plain"):
            extra = ""
            if name in row["max_abs_diff_to_plain"]:
                extra = f"   max |diff| to plain {row['max_abs_diff_to_plain'][name]:.1e}"
            print(f"  {name:6s} {ms[name]:7.3f} ms/step{extra}")
        print(f"  new / old = {row['ratio_new_old']:.3f}")
    else:
        med, inf = row["seconds_per_collect"], row["inference_ms_per_step"]
        print(
            f"trainer {row['method']}: cpu preset collect ({row['envs']} envs x "
            f"{row['steps']} steps), median of {row['rounds']} rounds"
        )
        for name in ("old", "new"):
            m = med[name]
            print(
                f"  {name:6s} inference {m['inference']:.3f} s ({inf[name]:.3f} ms/step)  "
                f"sim {m['sim']:.3f} s  collect wall {m['wall']:.3f} s"
            )
        print(
            f"  new / old: inference {row['ratio_new_old_inference']:.3f}, "
            f"collect wall {row['ratio_new_old_collect_wall']:.3f}"
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--parts", nargs="+", default=["policy", "trainer"],
                   choices=["policy", "trainer"])  # fmt: skip
    p.add_argument("--method", default="modumorph")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--envs", type=int, default=16, help="policy part (the trainer's: preset)")
    p.add_argument("--steps", type=int, default=256, help="policy part")
    p.add_argument("--episode", type=float, default=50.0, help="policy part: mean episode")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="one JSON object per part")
    add_record_flag(p)
    args = p.parse_args(argv)
    for part in args.parts:
        row = bench_policy(args) if part == "policy" else bench_trainer(args)
        print(json.dumps(row)) if args.json else _print(row)
        sys.stdout.flush()
        ratio = row.get("ratio_new_old", row.get("ratio_new_old_inference"))
        record(args, f"rollout_inference_{part}", row, ratio=ratio, precision="fp32",
               baseline="the per-batch memo path of the same code, alternating rounds")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
