"""GPU check of the training path: one short script to run when a GPU machine is lent.

Usage (from the repository root)::

    python benchmarks/gpu_check.py [--device cuda] [--iterations 3]

No test depends on a GPU; this script checks, on the device given, what the CPU-only tests
cannot:

1. the same fixed PPO update on the CPU and on the device gives the same parameters within
   float tolerance (the learner's device placement, autocast device type, index tensors);
2. a short training run with the learner on the device (``device=cuda``, env workers on the
   CPU, pinned staging buffers) has finite losses, writes a checkpoint, and resumes from it;
3. steps/s of the CPU preset with the learner on the device against the CPU, in the same run
   (the ratio is printed).

It prints one JSON object. With ``--device cpu`` it runs everything on the CPU (a dry run of
the script itself).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.synthetic import random_robots
from modumorph.robots.generate import generate_suite
from modumorph.robots.suites import open_suite
from modumorph.training.config import resolve_train_config
from modumorph.training.ppo import ppo_update
from modumorph.training.run_dir import RunDir
from modumorph.training.trainer import Trainer


def fixed_update(device: torch.device) -> dict[str, torch.Tensor]:
    """One PPO update of a fresh ModuMorph on a synthetic batch, parameters after it."""
    cfg = resolve_train_config("smoke", {"method": "modumorph", "ppo": {"epochs": 1}})
    torch.manual_seed(0)
    policy = ActorCritic(cfg.policy)
    gen = torch.Generator().manual_seed(0)
    robots = random_robots(8, num_tokens=cfg.num_tokens, generator=gen)
    robot_ids = torch.randint(0, 8, (128,), generator=gen)
    obs = robots.observe(robot_ids, generator=gen)
    with torch.no_grad():
        action, log_prob, value = policy.act(obs, robot_ids)
    batch = {
        "obs": {k: v.to(device) for k, v in obs.items()},
        "actions": action.to(device),
        "log_probs": log_prob.to(device),
        "values": value.to(device),
        "advantages": torch.randn(128, generator=gen).to(device),
        "returns": torch.randn(128, generator=gen).to(device),
        "robot_ids": robot_ids.to(device),
    }
    policy = policy.to(device)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-4, eps=1e-5)
    ppo_update(policy, opt, batch, cfg.ppo, torch.Generator().manual_seed(1))
    return {k: v.detach().cpu() for k, v in policy.state_dict().items()}


def short_run(device: str, suite: Path, out: Path, preset: str, iterations: int) -> dict:
    layer = {"robots": str(suite), "eval_robots": None, "device": device}
    cfg = resolve_train_config(preset, layer)
    layer["total_steps"] = iterations * cfg.ppo.batch_size
    cfg = resolve_train_config(preset, layer)
    trainer = Trainer(cfg, open_suite(suite), RunDir.create(out, cfg, force=True), False)
    start = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - start
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return {"rows": rows, "wall_s": wall, "cfg": cfg}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--iterations", type=int, default=3)
    a = p.parse_args(argv)
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print(json.dumps({"error": "CUDA is not available"}))
        return 2
    dev = torch.device(a.device)
    report: dict = {"device": str(dev), "torch": torch.__version__}
    if dev.type == "cuda":
        report["gpu"] = torch.cuda.get_device_name(dev)
    cpu_params, dev_params = fixed_update(torch.device("cpu")), fixed_update(dev)
    report["update_max_abs_diff"] = max(
        float((cpu_params[k] - dev_params[k]).abs().max()) for k in cpu_params
    )
    with tempfile.TemporaryDirectory() as tmp:
        suite = Path(tmp) / "suite"
        generate_suite(suite, count=8, seed=11)
        run = short_run(a.device, suite, Path(tmp) / "run", "smoke", a.iterations)
        losses = [r["policy_loss"] for r in run["rows"]] + [r["value_loss"] for r in run["rows"]]
        report["smoke_losses_finite"] = all(map(lambda x: x == x and abs(x) < 1e9, losses))
        run_dir, cfg = RunDir.open(Path(tmp) / "run")
        resumed = Trainer(cfg, open_suite(suite), run_dir, False)
        resumed.load_state_dict(run_dir.latest_checkpoint())
        report["resumed_iteration"] = resumed.iteration
        resumed.envs.close()
        timing = {}
        for device in ("cpu", a.device):
            r = short_run(device, suite, Path(tmp) / f"cpu_{device}", "cpu", a.iterations)
            timing[device] = max(row["steps_per_s"] for row in r["rows"][1:] or r["rows"])
        report["cpu_preset_steps_per_s"] = timing
        report["ratio_device_over_cpu"] = timing[a.device] / timing["cpu"]
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
