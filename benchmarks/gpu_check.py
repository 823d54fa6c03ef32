"""GPU check of the training path: one short script to run when a GPU machine is lent.

Usage (from the repository root)::

    python benchmarks/gpu_check.py [--device cuda] [--iterations 3]

No test depends on a GPU; this script checks, on the device given, what the CPU-only tests
cannot, and prints one JSON object with ``"ok"`` true only when every check passed:

1. ``update``: the same fixed PPO update on the CPU and on the device moves the parameters
   the same way (relative difference of the parameter change: fp32 below 1e-3, bf16
   autocast below 0.05) for ModuMorph, MetaMorph (dropout replayed by seed) and the MLP:
   device placement, autocast device type, index tensors, the seeded dropout kernel;
2. ``run``: a short training run with the learner on the device (env workers on the CPU,
   pinned staging buffers) has finite losses, writes a checkpoint that holds only CPU
   tensors, resumes from it, and the trained policy evaluates on the CPU;
3. ``collectives``: a one-rank process group on the device's backend (NCCL on a GPU) with
   every collective of :class:`~modumorph.training.distributed.DistContext` forced on, then
   a short training run through the whole distributed trainer path on that group. (One GPU
   cannot hold two NCCL ranks; a multi-GPU machine runs the real thing with ``torchrun``.)
4. ``speed``: steps/s of the CPU preset with the learner on the device against the CPU, in
   the same run (the ratio is printed, with the bf16 setting each used).

With ``--device cpu`` it runs everything on the CPU (gloo), a dry run of the script itself.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import torch
from _common import add_record_flag, record

from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.synthetic import random_robots
from modumorph.robots.generate import generate_suite
from modumorph.robots.suites import open_suite
from modumorph.runs.run_dir import RunDir
from modumorph.runs.train_config import resolve_train_config
from modumorph.training.distributed import DistContext
from modumorph.training.ppo import ppo_update
from modumorph.training.trainer import Trainer

METHODS = ("modumorph", "metamorph", "mlp")


def fixed_update(method: str, device: torch.device, bf16: bool) -> dict[str, torch.Tensor]:
    """One PPO update of a fresh policy on a synthetic batch: how far it moved each tensor."""
    cfg = resolve_train_config("smoke", {"method": method, "ppo": {"epochs": 1}})
    torch.manual_seed(0)
    policy = ActorCritic(cfg.policy)
    before = {k: v.detach().clone() for k, v in policy.state_dict().items()}
    gen = torch.Generator().manual_seed(0)
    robots = random_robots(8, num_tokens=cfg.num_tokens, generator=gen)
    robot_ids = torch.randint(0, 8, (128,), generator=gen)
    obs = robots.observe(robot_ids, generator=gen)
    seeds = torch.randint(0, 2**31 - 1, (128,), generator=gen)
    dropout = cfg.policy.embed_dropout > 0
    policy.train(dropout)
    with torch.no_grad():
        action, log_prob, value = policy.act(obs, robot_ids, dropout_seeds=seeds)
    batch = {
        "obs": {k: v.to(device) for k, v in obs.items()},
        "actions": action.to(device),
        "log_probs": log_prob.to(device),
        "values": value.to(device),
        "advantages": torch.randn(128, generator=gen).to(device),
        "returns": torch.randn(128, generator=gen).to(device),
        "robot_ids": robot_ids.to(device),
    }
    if dropout:
        batch["dropout_seeds"] = seeds.to(device)
    policy = policy.to(device)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-4, eps=1e-5)
    ppo_update(policy, opt, batch, cfg.ppo, torch.Generator().manual_seed(1), bf16)
    return {k: v.detach().cpu().float() - before[k].float() for k, v in policy.state_dict().items()}


def check_updates(device: torch.device) -> dict:
    """The device's update against the CPU's, relative to the size of the update itself (an
    absolute tolerance would be loose: Adam moves each weight by about lr whatever the
    gradient), NaN-safe."""
    out = {}
    for method in METHODS:
        for bf16, tol in ((False, 1e-3), (True, 0.05)):
            cpu, dev = (fixed_update(method, d, bf16) for d in (torch.device("cpu"), device))
            cpu_flat = torch.cat([v.flatten() for v in cpu.values()])
            dev_flat = torch.cat([dev[k].flatten() for k in cpu])
            rel = float((dev_flat - cpu_flat).norm() / cpu_flat.norm().clamp_min(1e-12))
            ok = math.isfinite(rel) and bool(torch.isfinite(dev_flat).all()) and rel < tol
            out[f"{method}{'_bf16' if bf16 else ''}"] = {"relative_diff": rel, "ok": ok}
    return out


def short_run(cfg_layer: dict, suite: Path, out: Path, preset: str, iterations: int, dist=None):
    layer = {"robots": str(suite), "eval_robots": None, **cfg_layer}
    cfg = resolve_train_config(preset, layer)
    layer["total_steps"] = iterations * cfg.ppo.batch_size
    cfg = resolve_train_config(preset, layer)
    run = RunDir.create(out, cfg, force=True)
    trainer = Trainer(cfg, open_suite(suite), run, False, dist=dist)
    start = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - start
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {"rows": rows, "wall_s": wall, "cfg": cfg}


def finite(rows: list[dict]) -> bool:
    return all(math.isfinite(r[k]) for r in rows for k in ("policy_loss", "value_loss"))


def check_run(device: str, suite: Path, tmp: Path, iterations: int) -> dict:
    from modumorph.evaluation.evaluate import evaluate_run
    from modumorph.evaluation.loading import load_run_policy
    from modumorph.evaluation.zero_shot import make_protocol

    run = short_run({"device": device}, suite, tmp / "run", "smoke", iterations)
    raw = torch.load(tmp / "run" / "checkpoint.pt", weights_only=True)  # devices as saved
    saved_devices = {t.device.type for t in _tensors(raw)}
    run_dir, cfg = RunDir.open(tmp / "run")
    resumed = Trainer(cfg, open_suite(suite), run_dir, False)
    resumed.load_state_dict(run_dir.latest_checkpoint())
    resumed.envs.close()
    protocol = make_protocol("paper", episodes=1, seed=1)
    result = evaluate_run(load_run_policy(tmp / "run"), open_suite(suite), protocol, workers=0)
    returns = list(result.robot_means.values())
    report = {
        "losses_finite": finite(run["rows"]),
        "checkpoint_tensor_devices": sorted(saved_devices),
        "resumed_iteration": resumed.iteration,
        "cpu_eval_mean_return": float(sum(returns) / len(returns)),
    }
    report["ok"] = (
        report["losses_finite"]
        and report["checkpoint_tensor_devices"] == ["cpu"]
        and resumed.iteration == iterations
        and all(math.isfinite(r) for r in returns)
    )
    return report


def _tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _tensors(v)


class _ForcedGroup(DistContext):
    """A one-rank group whose collectives all run (``enabled`` is normally world_size > 1)."""

    @property
    def enabled(self) -> bool:
        return True


def check_collectives(device: torch.device, suite: Path, tmp: Path) -> dict:
    import numpy as np
    import torch.distributed as dist

    backend = "nccl" if device.type == "cuda" else "gloo"
    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    os.environ.setdefault("MASTER_PORT", "29517")
    dist.init_process_group(backend, rank=0, world_size=1)
    ctx = _ForcedGroup(device=device, backend=backend, timeout_s=60)
    try:
        report = {
            "mean": float(ctx.mean(torch.tensor(2.5, device=device))) == 2.5,
            "sum_array": ctx.sum_array(np.array([1.0, 2.0]), "x").tolist() == [1.0, 2.0],
            "gather": ctx.gather({"a": [1, 2]}, "x") == [{"a": [1, 2]}],
            "broadcast": ctx.broadcast(("x", 3), "x") == ("x", 3),
        }
        lin = torch.nn.Linear(3, 2).to(device)
        lin(torch.ones(4, 3, device=device)).sum().backward()
        grad = lin.weight.grad.clone()
        ctx.average_gradients(list(lin.parameters()))
        ctx.broadcast_module(lin)
        report["average_gradients"] = torch.equal(lin.weight.grad, grad)
        run = short_run({"device": str(device)}, suite, tmp / "dist", "smoke", 2, dist=ctx)
        report["trainer_losses_finite"] = finite(run["rows"]) and len(run["rows"]) == 2
        report["backend"] = backend
        report["ok"] = all(v for k, v in report.items() if k != "backend")
        return report
    finally:
        dist.destroy_process_group()


def check_speed(device: str, suite: Path, tmp: Path, iterations: int) -> dict:
    timing = {}
    for where in ("cpu", device):
        r = short_run({"device": where}, suite, tmp / f"speed_{where}", "cpu", iterations)
        rows = r["rows"][1:] or r["rows"]
        timing[where] = {"steps_per_s": max(row["steps_per_s"] for row in rows),
                         "bf16": r["cfg"].bf16}  # fmt: skip
    ratio = timing[device]["steps_per_s"] / timing["cpu"]["steps_per_s"]
    return {"cpu_preset": timing, "ratio_device_over_cpu": ratio}


def guarded(check, *args) -> dict:
    """A check's report, or its error: one failing check must not lose the others' figures
    (device time is scarce)."""
    try:
        return check(*args)
    except Exception as exc:  # report everything, then let the verdict say it failed
        return {"error": f"{type(exc).__name__}: {str(exc)[:500]}", "ok": False}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--iterations", type=int, default=3)
    add_record_flag(p)
    a = p.parse_args(argv)
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print(json.dumps({"error": "CUDA is not available"}))
        return 2
    dev = torch.device(a.device)
    report: dict = {"device": str(dev), "torch": torch.__version__}
    if dev.type == "cuda":
        report["gpu"] = torch.cuda.get_device_name(dev)
        report["gpu_bf16"] = torch.cuda.is_bf16_supported()
    report["update"] = guarded(check_updates, dev)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        suite = tmp / "suite"
        generate_suite(suite, count=8, seed=11)
        report["run"] = guarded(check_run, a.device, suite, tmp, a.iterations)
        report["collectives"] = guarded(check_collectives, dev, suite, tmp)
        report["speed"] = guarded(check_speed, a.device, suite, tmp, a.iterations)
    updates = report["update"]
    report["ok"] = (
        "error" not in updates
        and all(v["ok"] for v in updates.values())
        and report["run"]["ok"]
        and report["collectives"]["ok"]
    )
    print(json.dumps(report))
    speed = report["speed"]
    record(a, "gpu_check", report, ratio=speed.get("ratio_device_over_cpu"),
           precision="bf16" if ((speed.get("cpu_preset") or {}).get(a.device) or {}).get("bf16")
           else "fp32",
           baseline="the cpu preset with the learner on the CPU, same run (env steps/s)")  # fmt: skip
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
