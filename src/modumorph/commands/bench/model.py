"""Controller speed benchmark: rollout inference, deployment export and the PPO update.

Everything is measured in one run on the same synthetic inputs (100 robots of 3-11 limbs), and
every figure is also given as a ratio to MetaMorph* measured in the same run, so numbers from a
noisy or shared machine can still be compared. Measurements of all presets are interleaved
(round-robin over repeats) and the reported time is the best of the repeats (the least disturbed
run); the median is given as well.

What is timed:

* ``rollout``: ``policy.act`` (actor + critic + sampling) under ``torch.no_grad`` for 32 envs
  holding 32 distinct robots, with the per-robot cache warm (the steady state of a rollout:
  the same robots step after step), ``rollout-cold`` (cache emptied before every call, so only
  per-batch deduplication helps), ``rollout-nocache`` (plain per-sample computation, as the
  reference does) and ``rollout-slots`` (the trainer's fast path, ``RolloutStepper(policy)``,
  which keeps each env slot's per-robot work between steps; ``benchmarks/bench_inference.py``
  times it against the memo path with robots changing at episode ends).
* ``export-bN`` vs ``actor-nocache-bN``: the exported one-robot module against the uncached actor
  forward on the same N observations of that robot.
* ``update-fp32`` / ``update-bf16``: forward + backward of actor and critic with a PPO-style
  clipped loss on one minibatch (5120, or 512 with ``--quick``) drawn from the 100 robots, in
  fp32 and under ``torch.autocast('cpu', dtype=torch.bfloat16)``; the bf16 rows also give the
  relative loss difference to fp32 on the same batch.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch

from modumorph.policies import METHODS, export_policy, make_policy, random_robots
from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.stepper import RolloutStepper

_PER_SAMPLE: dict[int, ActorCritic] = {}


def per_sample(policy: ActorCritic) -> ActorCritic:
    """A copy of ``policy`` that computes every sample's per-robot part on its own (the
    published code's way, ``per_robot_cache=False``), made once per policy."""
    twin = _PER_SAMPLE.get(id(policy))
    if twin is None:
        twin = _PER_SAMPLE[id(policy)] = ActorCritic(replace(policy.cfg, per_robot_cache=False))
        twin.load_state_dict(policy.state_dict())
        twin.train(policy.training)
    return twin


BASELINE = "metamorph-star"


@dataclass
class Timer:
    """Round-robin timing of named closures; keeps every sample."""

    samples: dict[tuple[str, str], list[float]] = field(default_factory=dict)
    extras: dict[tuple[str, str], dict] = field(default_factory=dict)

    def run(
        self, jobs: list[tuple[str, str, Callable[[], object]]], repeats: int, warmup: int = 1
    ) -> None:
        for _, _, fn in jobs:
            for _ in range(warmup):
                fn()
        for _ in range(repeats):
            for preset, what, fn in jobs:
                t0 = time.perf_counter()
                fn()
                self.samples.setdefault((preset, what), []).append(time.perf_counter() - t0)

    def rows(self) -> list[dict]:
        out = []
        for (preset, what), ts in self.samples.items():
            base = self.samples.get((BASELINE, what))
            best = min(ts)
            out.append(
                {
                    "preset": preset,
                    "what": what,
                    "seconds": best,
                    "median_seconds": statistics.median(ts),
                    "repeats": len(ts),
                    "ratio_to_metamorph_star": best / min(base) if base else None,
                    **self.extras.get((preset, what), {}),
                }
            )
        return out


def _ppo_loss(policy: ActorCritic, batch: dict) -> torch.Tensor:
    log_prob, _, value = policy.evaluate_actions(batch["obs"], batch["actions"], batch["robot_ids"])
    ratio = torch.exp(log_prob - batch["old_log_prob"])
    adv = batch["advantages"]
    pg = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
    v_clip = batch["old_value"] + (value - batch["old_value"]).clamp(-0.2, 0.2)
    ret = batch["returns"]
    v_loss = 0.5 * torch.max((value - ret) ** 2, (v_clip - ret) ** 2).mean()
    return pg + 0.5 * v_loss


def _update_step(policy: ActorCritic, batch: dict, bf16: bool) -> float:
    policy.zero_grad(set_to_none=True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        loss = _ppo_loss(policy, batch)
    loss.backward()
    return float(loss.detach())


def _make_update_batch(
    policy: ActorCritic, robots, size: int, task_hm: bool, g: torch.Generator
) -> dict:
    ids = torch.randint(0, robots.num_robots, (size,), generator=g)
    obs = robots.observe(ids, g, height_map=task_hm)
    with torch.no_grad():
        actions, log_prob, value = policy.act(obs, ids)
    return {
        "obs": obs,
        "actions": actions,
        "robot_ids": ids,
        "old_log_prob": log_prob + 0.05 * torch.randn(size, generator=g),
        "old_value": value + 0.1 * torch.randn(size, generator=g),
        "advantages": torch.randn(size, generator=g),
        "returns": torch.randn(size, generator=g),
    }


def run(
    presets: list[str],
    task: str,
    size: str,
    num_envs: int,
    minibatch: int,
    rollout_repeats: int,
    update_repeats: int,
    seed: int = 0,
    log: Callable[[str], None] = lambda s: None,
) -> list[dict]:
    g = torch.Generator().manual_seed(seed)
    robots = random_robots(100, generator=g)
    hm = task in ("vt", "obstacles")
    policies = {p: make_policy(p, task, size=size) for p in presets}
    timer = Timer()

    # Rollout inference: 32 envs, 32 distinct robots.
    env_ids = torch.randperm(robots.num_robots, generator=g)[:num_envs]
    obs = robots.observe(env_ids, g, height_map=hm)
    jobs = []
    for name, pol in policies.items():

        def warm(pol=pol):
            with torch.no_grad():
                pol.act(obs, env_ids)

        def cold(pol=pol):
            with torch.no_grad():
                pol.act(obs, env_ids)

        def plain(pol=pol):
            with torch.no_grad():
                per_sample(pol).act(obs, env_ids)

        stepper = RolloutStepper(pol)

        def slots(stepper=stepper):
            with torch.no_grad():
                stepper.act(obs, env_ids)

        jobs += [
            (name, "rollout", warm),
            (name, "rollout-cold", cold),
            (name, "rollout-nocache", plain),
            (name, "rollout-slots", slots),
        ]
    log(f"rollout: {len(jobs)} jobs x {rollout_repeats}")
    timer.run(jobs, rollout_repeats, warmup=2)

    # Export vs the uncached actor on observations of one robot.
    jobs = []
    robot = int(env_ids[0])
    for n in (1, num_envs):
        one = robots.observe(torch.full((n,), robot), g, height_map=hm)
        args = (one["proprioceptive"],) + ((one["height_map"],) if hm else ())
        for name, pol in policies.items():
            deployed = export_policy(pol.eval(), one)

            def exported(deployed=deployed, args=args):
                with torch.no_grad():
                    deployed(*args)

            def actor(pol=pol, one=one):
                with torch.no_grad():
                    per_sample(pol).action_mean(per_sample(pol).prepare(one, None))

            jobs += [(name, f"export-b{n}", exported), (name, f"actor-nocache-b{n}", actor)]
    log(f"export: {len(jobs)} jobs x {rollout_repeats}")
    timer.run(jobs, rollout_repeats, warmup=2)
    for pol in policies.values():
        pol.train()

    # PPO update: fp32 and bf16 autocast on the same minibatch.
    jobs = []
    for name, pol in policies.items():
        batch = _make_update_batch(pol, robots, minibatch, hm, g)
        torch.manual_seed(seed)  # same dropout masks for both precisions (MetaMorph)
        with torch.no_grad():
            l32 = float(_ppo_loss(pol, batch))
        torch.manual_seed(seed)
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            l16 = float(_ppo_loss(pol, batch))
        timer.extras[(name, "update-bf16")] = {
            "loss_fp32": l32,
            "loss_bf16": l16,
            "loss_rel_diff": abs(l16 - l32) / max(abs(l32), 1e-12),
        }
        timer.extras[(name, "update-fp32")] = {"loss_fp32": l32}
        jobs += [
            (name, "update-fp32", lambda pol=pol, b=batch: _update_step(pol, b, False)),
            (name, "update-bf16", lambda pol=pol, b=batch: _update_step(pol, b, True)),
        ]
    log(f"update: {len(jobs)} jobs x {update_repeats} (minibatch {minibatch})")
    timer.run(jobs, update_repeats, warmup=1)

    rows = timer.rows()
    by = {(r["preset"], r["what"]): r for r in rows}
    for name in presets:
        f32, b16 = by.get((name, "update-fp32")), by.get((name, "update-bf16"))
        if f32 and b16:
            b16["speedup_vs_fp32"] = f32["seconds"] / b16["seconds"]
    common = {
        "task": task,
        "size": size,
        "threads": torch.get_num_threads(),
        "num_envs": num_envs,
        "minibatch": minibatch,
    }
    for r in rows:
        r.update(common)
    return rows + _targets(by, common)


def _targets(by: dict, common: dict) -> list[dict]:
    """The controller speed targets, evaluated on this run's numbers."""
    out = []

    def add(what: str, value: float | None, limit: str, met: bool | None, **extra) -> None:
        out.append(
            {
                "preset": "modumorph",
                "what": f"target:{what}",
                "seconds": None,
                "ratio_to_metamorph_star": value,
                "target": limit,
                "met": met,
                **extra,
                **common,
            }
        )

    for work, what, limit in (("rollout", "cached rollout <= 1.3x metamorph-star", 1.3),
                              ("update-fp32", "update <= 2x metamorph-star", 2.0)):  # fmt: skip
        ratio = (by.get(("modumorph", work)) or {}).get("ratio_to_metamorph_star")
        if ratio is not None:
            add(what, ratio, f"<= {limit:.1f}", ratio <= limit)
    for n in sorted({int(w.split("-b")[1]) for (_, w) in by if w.startswith("export-b")}):
        e, a = by.get(("modumorph", f"export-b{n}")), by.get(("modumorph", f"actor-nocache-b{n}"))
        if e and a:
            add(
                f"export faster than uncached forward (B={n})",
                e["seconds"] / a["seconds"],
                "< 1.0 (export / uncached actor)",
                e["seconds"] < a["seconds"],
            )
    for name in METHODS:
        b16 = by.get((name, "update-bf16"))
        if b16 and "speedup_vs_fp32" in b16:
            ok = b16["speedup_vs_fp32"] >= 1.5 and b16["loss_rel_diff"] <= 0.01
            out.append(
                {
                    "preset": name,
                    "what": "target:bf16 update >= 1.5x fp32, loss within 1%",
                    "seconds": None,
                    "ratio_to_metamorph_star": None,
                    "speedup_vs_fp32": b16["speedup_vs_fp32"],
                    "loss_rel_diff": b16["loss_rel_diff"],
                    "met": ok,
                    **common,
                }
            )
    return out


def _table(rows: list[dict]) -> str:
    lines = [
        f"{'preset':15s} {'what':18s} {'best ms':>10s} {'median ms':>10s} {'x m-star':>8s}  extra"
    ]
    for r in rows:
        if r["what"].startswith("target:"):
            continue
        ratio = r["ratio_to_metamorph_star"]
        extra = ""
        if "speedup_vs_fp32" in r:
            extra = (
                f"bf16 speed-up {r['speedup_vs_fp32']:.2f}x, loss diff "
                f"{100 * r['loss_rel_diff']:.3f}%"
            )
        lines.append(
            f"{r['preset']:15s} {r['what']:18s} {1e3 * r['seconds']:10.2f} "
            f"{1e3 * r['median_seconds']:10.2f} "
            f"{'' if ratio is None else f'{ratio:8.2f}'}  {extra}"
        )
    lines.append("")
    for r in rows:
        if not r["what"].startswith("target:"):
            continue
        if r["ratio_to_metamorph_star"] is not None:
            val = f"{r['ratio_to_metamorph_star']:.2f}"
        else:
            val = f"speed-up {r['speedup_vs_fp32']:.2f}x, loss diff {100 * r['loss_rel_diff']:.3f}%"
        lines.append(f"{'MET ' if r['met'] else 'MISS'} {r['preset']:15s} {r['what'][7:]}: {val}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="modumorph bench model", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="minibatch 512 and fewer repeats (a few minutes on 2 cores)",
    )
    parser.add_argument("--size", choices=("paper", "small"), default="paper")
    parser.add_argument("--task", default="ft", help="ft, incline, exploration, vt, obstacles")
    parser.add_argument(
        "--presets", default=",".join(METHODS), help=f"comma-separated; always includes {BASELINE}"
    )
    parser.add_argument("--minibatch", type=int, default=None, help="default 5120 (quick 512)")
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repeats of the rollout/export jobs (default 20, quick 10)",
    )
    parser.add_argument(
        "--update-repeats",
        type=int,
        default=None,
        help="timed repeats of the update jobs (default 3, quick 3)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (default 1, as the reference trainer)",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    if BASELINE not in presets:
        presets.insert(0, BASELINE)
    minibatch = args.minibatch or (512 if args.quick else 5120)
    repeats = args.repeats or (10 if args.quick else 20)
    update_repeats = args.update_repeats or 3

    def log(msg: str) -> None:
        if not args.json:
            print(f"[bench model] {msg}", flush=True)

    t0 = time.perf_counter()
    rows = run(
        presets,
        args.task,
        args.size,
        args.num_envs,
        minibatch,
        repeats,
        update_repeats,
        args.seed,
        log,
    )
    if args.json:
        for r in rows:
            print(json.dumps(r))
    else:
        print(_table(rows))
        print(
            f"\n{args.size} size, task {args.task}, {torch.get_num_threads()} thread(s), "
            f"{args.num_envs} envs, minibatch {minibatch}; {time.perf_counter() - t0:.0f} s"
        )
    return 0
