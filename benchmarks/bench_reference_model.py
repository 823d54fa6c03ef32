"""The paper-size learner against the published model code, measured in one run.

One PPO minibatch step (actor and critic forward, the clipped PPO loss, backward, gradient-norm
clipping at 0.5 and an Adam step) on 5120 samples, for the published ``ActorCritic`` (imported
at run time from a checkout of github.com/MasterXiong/ModuMorph) and for ours
(``modumorph.policies``), both at paper size on flat terrain, as MetaMorph* and as ModuMorph,
in fp32 and under bf16 autocast. Rounds alternate which of the two goes first, and each
round's ratio is taken between the two steps run back to back, so a loaded machine slows both
sides of a ratio alike.

Before timing, our model gets the published model's weights (its initialisation plus a little
noise, so that the hypernetworks give every robot its own layers), and the two must give the
same log-probabilities and values on the same inputs, and the same fp32 loss on the first full
minibatch; the trainable parameter counts that receive a gradient must be equal.

Usage (needs a checkout of the published repository; nothing to install beyond this project)::

    git clone https://github.com/MasterXiong/ModuMorph /tmp/ModuMorph
    PYTHONPATH=src python benchmarks/bench_reference_model.py --reference-dir /tmp/ModuMorph
    PYTHONPATH=src python benchmarks/bench_reference_model.py --reference-dir /tmp/ModuMorph \
        --quick                        # minibatch 512, 2 rounds: checks the harness in ~1 min
    ... --json                         # one JSON object per line
    ... --profile                      # a torch.profiler table of our MetaMorph* step
    ... --keep-freed-memory --methods metamorph-star   # malloc keeps freed memory (allocator.py)
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import add_record_flag, record  # noqa: E402
from _reference_harness import (  # noqa: E402
    CONTEXT_DIM,
    METHODS,
    NUM_TOKENS,
    Reference,
    copy_weights,
    load_reference,
    perturb_,
    reference_obs,
    reference_outputs,
    token_counts,
)

from modumorph.allocator import keep_freed_memory  # noqa: E402
from modumorph.errors import ModumorphError  # noqa: E402
from modumorph.policies import SyntheticRobots, make_policy, random_robots  # noqa: E402
from modumorph.runs.train_config import cpu_supports_bf16  # noqa: E402

PRECISIONS = ("fp32", "bf16")
# The learner speed goals: ours / published samples/s at paper size on a 2-core CPU.
GOALS = {"fp32": 1.5, "bf16": 5.0}
CHECK_BATCH = 256
CHECK_RTOL, CHECK_ATOL = 1e-5, 1e-4  # fp32, two code paths (log-probs are sums of ~20 terms)


def ppo_loss(logp: Tensor, value: Tensor, batch: dict[str, Tensor]) -> Tensor:
    """The published PPO loss: clipped surrogate plus 0.5 x the clipped value loss (which
    itself carries 0.5), no entropy term."""
    ratio = torch.exp(logp.float() - batch["old_log_prob"])
    adv = batch["advantages"]
    pg = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
    value = value.float()
    v_clip = batch["old_value"] + (value - batch["old_value"]).clamp(-0.2, 0.2)
    ret = batch["returns"]
    v_loss = 0.5 * torch.max((value - ret) ** 2, (v_clip - ret) ** 2).mean()
    return 0.5 * v_loss + pg


class Side:
    """One model of one method: its step closure and the bookkeeping the report needs."""

    def __init__(
        self,
        name: str,
        model: nn.Module,
        forward: Callable[[], tuple[Tensor, Tensor]],
        batch: dict[str, Tensor],
        step: bool,
    ):
        self.name = name
        self.model = model
        self.forward = forward
        self.batch = batch
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=3e-4, eps=1e-5) if step else None

    def run(self, bf16: bool) -> float:
        """One minibatch step; returns the (fp32) loss."""
        self.model.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            logp, value = self.forward()
        loss = ppo_loss(logp, value, self.batch)
        loss.backward()
        if self.optimizer is not None:
            nn.utils.clip_grad_norm_(self.params, 0.5)
            self.optimizer.step()
        return float(loss.detach())

    def counts(self) -> tuple[int, int]:
        """Trainable parameters, and those that got a gradient in the last step."""
        total = sum(p.numel() for p in self.params)
        used = sum(p.numel() for p in self.params if p.grad is not None)
        return total, used


def _suite_robots(counts: list[int], g: torch.Generator) -> SyntheticRobots:
    """Synthetic robots with the given token counts: a torso without joints, then limbs
    with both joint slots (the slots do not change the compute)."""
    n = torch.tensor(counts)
    limb_mask = torch.arange(NUM_TOKENS)[None, :] < n[:, None]
    action_mask = limb_mask.unsqueeze(-1).expand(-1, -1, 2).clone()
    action_mask[:, 0] = False
    context = (torch.rand(len(counts), NUM_TOKENS, CONTEXT_DIM, generator=g) * 2 - 1) * (
        limb_mask.unsqueeze(-1)
    )
    return SyntheticRobots(context, limb_mask, action_mask)


def _setup(
    ref: Reference,
    method: str,
    minibatch: int,
    seed: int,
    step: bool,
    check_bf16: bool,
    counts: list[int] | None = None,
) -> dict:
    """Both models of ``method`` with the same weights, the same batch, and the checks.

    The batch: synthetic observations of 100 robots of 3-11 tokens, or with the token counts
    ``counts`` of a real suite (each sample one of them, as in a minibatch drawn from a
    multi-robot rollout), actions sampled from the policy,
    old log-probabilities and values near the policy's own, random advantages and returns.
    """
    g = torch.Generator().manual_seed(seed)
    robots = random_robots(100, generator=g)
    if counts is not None:  # the padding pattern of a real suite
        robots = _suite_robots(counts, g)
    ids = torch.randint(0, robots.num_robots, (minibatch,), generator=g)
    obs = robots.observe(ids, g)
    published = ref.build(method, minibatch, seed)
    perturb_(published, 0.02, seed + 1)
    ours = make_policy(method, "ft", size="paper")
    unused = copy_weights(published, ours)
    published.train()
    ours.train()
    with torch.no_grad():
        actions, log_prob, value = ours.act(obs, ids)
    batch = {
        "old_log_prob": log_prob + 0.05 * torch.randn(minibatch, generator=g),
        "old_value": value + 0.1 * torch.randn(minibatch, generator=g),
        "advantages": torch.randn(minibatch, generator=g),
        "returns": torch.randn(minibatch, generator=g),
    }
    robs = reference_obs(obs)

    # Same function: log-probabilities and values on the first CHECK_BATCH samples.
    n = min(CHECK_BATCH, minibatch)
    sub = {k: v[:n] for k, v in obs.items()}
    rsub = {k: v[:n] for k, v in robs.items()}
    check: dict[str, float | bool] = {}
    with torch.no_grad():
        for prec in PRECISIONS if check_bf16 else ("fp32",):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
                lp, _, v = ours.evaluate_actions(sub, actions[:n], ids[:n])
                rlp, rv = reference_outputs(ref, published, method, rsub, actions[:n])
            lp, v, rlp, rv = lp.float(), v.float(), rlp.float(), rv.float()
            check[f"{prec}_max_abs_diff_log_prob"] = float((lp - rlp).abs().max())
            check[f"{prec}_max_abs_diff_value"] = float((v - rv).abs().max())
            if prec == "fp32":
                check["fp32_close"] = bool(
                    torch.allclose(lp, rlp, rtol=CHECK_RTOL, atol=CHECK_ATOL)
                    and torch.allclose(v, rv, rtol=CHECK_RTOL, atol=CHECK_ATOL)
                )
                ref32 = (rlp, rv)
            else:  # bf16 against fp32 (where the two models agree to ~1e-5)
                check["bf16_vs_fp32_max_abs_diff_log_prob_ours"] = float(
                    (lp - ref32[0]).abs().max()
                )
                check["bf16_vs_fp32_max_abs_diff_log_prob_published"] = float(
                    (rlp - ref32[0]).abs().max()
                )
    ref.activate(method, minibatch)
    if not check["fp32_close"]:
        raise ModumorphError(
            f"{method}: our model and the published one disagree in fp32 (max |d log-prob| "
            f"{check['fp32_max_abs_diff_log_prob']:.2e}, max |d value| "
            f"{check['fp32_max_abs_diff_value']:.2e}); the comparison would not be fair"
        )
    act_flat = actions.reshape(minibatch, -1)

    def fwd_pub():
        val, _, logp, _, _, _ = published(robs, act=act_flat)
        return logp.reshape(-1), val.reshape(-1)

    def fwd_ours():
        lp, _, v = ours.evaluate_actions(obs, actions, ids)
        return lp, v

    sides = {
        "published": Side("published", published, fwd_pub, batch, step),
        "ours": Side("ours", ours, fwd_ours, batch, step),
    }
    return {
        "sides": sides,
        "check": check,
        "unused_published": unused,
        "mean_tokens": float((obs["limb_mask"] != 0).sum(1).float().mean()),
    }


def _rel(a: float | None, b: float | None) -> float | None:
    if a is None or b is None:
        return None
    return abs(a - b) / max(abs(b), 1e-12)


def _spread(xs: list[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs)}


def run(args: argparse.Namespace, log: Callable[[str], None]) -> list[dict]:
    counts = token_counts(args.robots_dir) if args.robots_dir else None  # inputs first
    ref = load_reference(args.reference_dir)
    # As the trainer's keep_freed_memory=true (allocator.py); process-wide: both models.
    args.kept_freed_memory = getattr(args, "keep_freed_memory", False) and keep_freed_memory()
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    asked = [p.strip() for p in args.precisions.split(",") if p.strip()]
    for m in methods:
        if m not in METHODS:
            raise ModumorphError(f"--methods: unknown method {m!r} (valid: {', '.join(METHODS)})")
    for p in asked:
        if p not in PRECISIONS:
            raise ModumorphError(
                f"--precisions: unknown precision {p!r} (valid: {', '.join(PRECISIONS)})"
            )
    # fp32 first, so that the first fp32 steps of both models run on the same weights.
    precisions = [p for p in PRECISIONS if p in asked]
    args.precisions = ",".join(precisions)
    mb = args.minibatch
    setups = {}
    for m in methods:
        log(f"{m}: building both models, copying weights, checking outputs")
        setups[m] = _setup(ref, m, mb, args.seed, not args.no_step, "bf16" in precisions, counts)

    # Warm-up, fp32 first on both sides, so the first fp32 losses are on identical weights
    # (the first timed round plays that part with --warmup 0).
    first_loss: dict[tuple[str, str, str], float] = {}
    for _ in range(args.warmup):
        for m in methods:
            for prec in precisions:
                for side in ("published", "ours"):
                    if side == "published":
                        ref.activate(m, mb)
                    t0 = time.perf_counter()
                    loss = setups[m]["sides"][side].run(prec == "bf16")
                    first_loss.setdefault((m, side, prec), loss)
                    log(f"warm-up {m} {prec} {side}: {time.perf_counter() - t0:.1f} s")

    times: dict[tuple[str, str, str], list[float]] = {}
    for r in range(args.rounds):
        for m in methods:
            for prec in precisions:
                order = ("published", "ours") if r % 2 == 0 else ("ours", "published")
                for side in order:
                    if side == "published":
                        ref.activate(m, mb)
                    s = setups[m]["sides"][side]
                    t0 = time.perf_counter()
                    loss = s.run(prec == "bf16")
                    first_loss.setdefault((m, side, prec), loss)
                    times.setdefault((m, side, prec), []).append(time.perf_counter() - t0)
        log(
            f"round {r + 1}/{args.rounds}: "
            + ", ".join(
                f"{m} {p} {times[(m, 'published', p)][-1] / times[(m, 'ours', p)][-1]:.2f}x"
                for m in methods
                for p in precisions
            )
        )

    common = {
        "minibatch": mb,
        "threads": torch.get_num_threads(),
        "rounds": args.rounds,
        "warmup_rounds": args.warmup,
        "optimizer_step": not args.no_step,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "native_bf16": cpu_supports_bf16(),
        "torch": torch.__version__,
        "robots": args.robots_dir or "synthetic 3-11 tokens",
        "kept_freed_memory": args.kept_freed_memory,
    }
    rows: list[dict] = []
    for m in methods:
        st = setups[m]
        pub_total, pub_used = st["sides"]["published"].counts()
        our_total, our_used = st["sides"]["ours"].counts()
        rows.append(
            {
                "kind": "setup",
                "method": m,
                "params_published": pub_total,
                "params_published_with_grad": pub_used,
                "params_ours": our_total,
                "params_ours_with_grad": our_used,
                "params_match": pub_used == our_total == our_used,
                "unused_published": st["unused_published"],
                "mean_real_tokens": st["mean_tokens"],
                "fp32_first_loss_published": first_loss.get((m, "published", "fp32")),
                "fp32_first_loss_ours": first_loss.get((m, "ours", "fp32")),
                "fp32_first_loss_rel_diff": _rel(
                    first_loss.get((m, "ours", "fp32")), first_loss.get((m, "published", "fp32"))
                ),
                **st["check"],
                **common,
            }
        )
        for prec in precisions:
            tp, to = times[(m, "published", prec)], times[(m, "ours", prec)]
            ratios = [a / b for a, b in zip(tp, to, strict=True)]
            for side, ts in (("published", tp), ("ours", to)):
                rows.append(
                    {
                        "kind": "time",
                        "method": m,
                        "model": side,
                        "precision": prec,
                        "seconds": _spread(ts),
                        "samples_per_s": _spread([mb / t for t in ts]),
                        **common,
                    }
                )
            ratio = _spread(ratios)
            rows.append(
                {
                    "kind": "ratio",
                    "method": m,
                    "precision": prec,
                    "ours_over_published": ratio,
                    "goal": GOALS[prec],
                    "goal_met": ratio["median"] >= GOALS[prec],
                    **common,
                }
            )
    rows.append(
        {
            "kind": "memory",
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            **common,
        }
    )
    if args.profile:
        rows.append(_profile(setups, args, log))
    return rows


def _profile(setups: dict, args: argparse.Namespace, log) -> dict:
    """torch.profiler over one step of our MetaMorph* model per precision: phase split and
    the top operators by self CPU time."""
    from torch.profiler import ProfilerActivity, profile, record_function

    if "metamorph-star" not in setups:
        raise ModumorphError("--profile needs metamorph-star in --methods")
    side = setups["metamorph-star"]["sides"]["ours"]
    out: dict = {"kind": "profile", "method": "metamorph-star", "model": "ours"}
    for prec in args.precisions.split(","):
        bf16 = prec.strip() == "bf16"
        side.run(bf16)  # warm
        log(f"profiling ours metamorph-star {prec}")
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            side.model.zero_grad(set_to_none=True)
            with record_function("phase:forward"):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    logp, value = side.forward()
                loss = ppo_loss(logp, value, side.batch)
            with record_function("phase:backward"):
                loss.backward()
            if side.optimizer is not None:
                with record_function("phase:clip+adam"):
                    nn.utils.clip_grad_norm_(side.params, 0.5)
                    side.optimizer.step()
        events = prof.key_averages()
        total = sum(e.self_cpu_time_total for e in events)
        phases = {e.key[6:]: e.cpu_time_total / 1e6 for e in events if e.key.startswith("phase:")}
        ops = sorted(
            (e for e in events if not e.key.startswith("phase:")),
            key=lambda e: e.self_cpu_time_total,
            reverse=True,
        )[: args.profile_rows]
        out[prec] = {
            "total_s": total / 1e6,
            "phases_s": phases,
            "top_ops": [
                {
                    "op": e.key,
                    "self_s": e.self_cpu_time_total / 1e6,
                    "share": e.self_cpu_time_total / total,
                    "calls": e.count,
                }
                for e in ops
            ],
        }
    return out


def _table(rows: list[dict]) -> str:
    lines = []
    setup = [r for r in rows if r["kind"] == "setup"]
    if setup:
        c = setup[0]
        lines.append(
            f"minibatch {c['minibatch']}, {c['threads']} threads, {c['rounds']} rounds, "
            f"{'with' if c['optimizer_step'] else 'without'} clip+Adam step; torch {c['torch']}, "
            f"CPU {c['cpu_capability']}, native bf16: {'yes' if c['native_bf16'] else 'no'}"
        )
        lines.append(
            f"robots: {c['robots']}, {c['mean_real_tokens']:.2f} real tokens of "
            f"{NUM_TOKENS} per sample on average"
        )
    lines.append("")
    lines.append(
        f"{'method':15s} {'published params':>17s} {'(with grad)':>12s} {'ours':>10s} "
        f"{'match':>5s}  {'fp32 |d logp|':>13s} {'|d value|':>9s} {'d loss':>8s}  "
        f"{'bf16-fp32 |d logp| ours/published':>33s}"
    )
    for r in setup:
        rel = r["fp32_first_loss_rel_diff"]
        b16 = (
            f"{r['bf16_vs_fp32_max_abs_diff_log_prob_ours']:.1e}/"
            f"{r['bf16_vs_fp32_max_abs_diff_log_prob_published']:.1e}"
            if "bf16_vs_fp32_max_abs_diff_log_prob_ours" in r
            else "-"
        )
        lines.append(
            f"{r['method']:15s} {r['params_published']:17,d} {r['params_published_with_grad']:12,d}"
            f" {r['params_ours']:10,d} {'yes' if r['params_match'] else 'NO':>5s}  "
            f"{r['fp32_max_abs_diff_log_prob']:13.1e} {r['fp32_max_abs_diff_value']:9.1e} "
            f"{'-' if rel is None else f'{rel:.1e}':>8s}  {b16:>33s}"
        )
    lines.append(
        f"(|d logp|, |d value|: max over the first {min(CHECK_BATCH, c['minibatch'])} samples, "
        "same weights; d loss: relative difference of the first fp32 minibatch loss)"
    )
    lines.append("")
    lines.append(
        f"{'method':15s} {'prec':5s} {'published samples/s':>26s} {'ours samples/s':>26s} "
        f"{'ours/published':>22s}  goal"
    )
    times = {(r["method"], r["model"], r["precision"]): r for r in rows if r["kind"] == "time"}

    def num(x: float) -> str:
        return f"{x:.0f}" if x >= 100 else f"{x:.3g}"

    def fmt(s: dict) -> str:
        return f"{num(s['median']):>7s} [{num(s['min']):>6s}-{num(s['max']):>6s}]"

    for r in rows:
        if r["kind"] != "ratio":
            continue
        m, p = r["method"], r["precision"]
        q = r["ours_over_published"]
        lines.append(
            f"{m:15s} {p:5s} {fmt(times[(m, 'published', p)]['samples_per_s']):>26s} "
            f"{fmt(times[(m, 'ours', p)]['samples_per_s']):>26s} "
            f"{q['median']:6.2f}x [{q['min']:.2f}-{q['max']:.2f}]  "
            f">= {r['goal']:g}x {'met' if r['goal_met'] else 'NOT met'}"
        )
    lines.append("(median over rounds [min-max]; the ratio is taken per round, back to back)")
    for r in rows:
        if r["kind"] == "memory":
            lines.append(f"peak RSS {r['peak_rss_gib']:.1f} GiB")
        if r["kind"] == "profile":
            for prec in PRECISIONS:
                if prec not in r:
                    continue
                pr = r[prec]
                ph = ", ".join(f"{k} {v:.2f} s" for k, v in pr["phases_s"].items())
                lines.append("")
                lines.append(
                    f"profile: ours metamorph-star {prec}, {pr['total_s']:.2f} s self CPU; {ph}"
                )
                for o in pr["top_ops"]:
                    lines.append(
                        f"  {o['op'][:44]:44s} {o['self_s']:7.3f} s {100 * o['share']:5.1f}% "
                        f"{o['calls']:6d} calls"
                    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="bench_reference_model", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--reference-dir",
        required=True,
        help="a checkout of github.com/MasterXiong/ModuMorph (only its model code is imported)",
    )
    parser.add_argument(
        "--robots-dir",
        default=None,
        help="a suite folder (e.g. unimals_100/train): take the robots' token counts from its "
        "metadata/*.json instead of the synthetic 3-11 uniform ones",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    add_record_flag(parser)
    parser.add_argument("--quick", action="store_true", help="minibatch 512 and 2 rounds")
    parser.add_argument("--rounds", type=int, default=None, help="timed rounds (default 5)")
    parser.add_argument("--minibatch", type=int, default=None, help="default 5120 (quick 512)")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--precisions", default=",".join(PRECISIONS))
    parser.add_argument(
        "--warmup", type=int, default=1, help="untimed rounds before timing (default 1)"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--no-step", action="store_true", help="forward + backward only (no clip, no Adam step)"
    )
    parser.add_argument(
        "--profile", action="store_true", help="profile one step of our MetaMorph* after timing"
    )
    parser.add_argument("--profile-rows", type=int, default=15)
    parser.add_argument(
        "--keep-freed-memory",
        action="store_true",
        help="glibc's malloc keeps freed memory, as the trainer's keep_freed_memory=true "
        "(process-wide: both models run with it; needs far more memory, one method at a time)",
    )
    args = parser.parse_args(argv)
    args.minibatch = args.minibatch or (512 if args.quick else 5120)
    args.rounds = args.rounds or (2 if args.quick else 5)
    if args.minibatch < 1:
        parser.error("--minibatch must be >= 1")
    if args.warmup < 0:
        parser.error("--warmup must be >= 0")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    torch.set_num_threads(max(1, args.threads))

    def log(msg: str) -> None:
        print(f"[bench reference] {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        rows = run(args, log)
    except ModumorphError as exc:
        print(f"bench_reference_model: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        for r in rows:
            print(json.dumps(r))
    else:
        print(_table(rows))
        print(f"{time.perf_counter() - t0:.0f} s")
    times = [r for r in rows if r["kind"] == "time"]
    for r in (r for r in rows if r["kind"] == "ratio"):
        sides = {t["model"]: t["samples_per_s"] for t in times
                 if (t["method"], t["precision"]) == (r["method"], r["precision"])}  # fmt: skip
        numbers = {"method": r["method"], "samples_per_s": sides, "ratio_spread":
                   r["ours_over_published"], "goal": r["goal"], "goal_met": r["goal_met"],
                   "minibatch": r.get("minibatch"), "rounds": r.get("rounds")}  # fmt: skip
        record(args, "reference_model_learner", numbers, precision=r["precision"],
               ratio=r["ours_over_published"]["median"],
               baseline="the published model.py, same weights and batch, alternating in the "
               "same run (ours / published samples/s, median over rounds)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
