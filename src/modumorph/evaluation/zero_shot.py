"""Zero-shot returns of a trained policy on every robot of a suite, with frozen normalisers.

Each robot gets ``episodes`` env slots; every slot records the raw return of its first
episode (the published script's protocol, generalised from 32 slots to any count). Slots are
filled ``num_envs`` at a time in the vector env, each episode starting from its own random
initial state, and the env seeds derive from ``seed``, so a run is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from modumorph.envs.factory import suite_env_factory
from modumorph.envs.unimal_env import EnvConfig
from modumorph.envs.vector import MultiRobotVectorEnv
from modumorph.robots.suites import Suite
from modumorph.training.normalize import ObsNormalizer


@dataclass(frozen=True)
class EvalProtocol:
    episodes: int = 32
    deterministic: bool = False  # the published script sampled actions
    terminate_on_fall: bool = False  # ... and did not end episodes on falls (ft/vt)
    seed: int = 1409

    def describe(self) -> str:
        return (
            f"{self.episodes} episodes per robot, "
            f"{'deterministic (mean) actions' if self.deterministic else 'sampled actions'}, "
            f"{'episodes end on falls' if self.terminate_on_fall else 'no fall termination'}"
        )


def evaluate_suite(
    policy,
    obs_norm: ObsNormalizer,
    suite: Suite,
    task: str,
    protocol: EvalProtocol,
    num_tokens: int = 12,
    num_envs: int = 16,
    workers: int = 2,
) -> dict[str, list[float]]:
    """{robot name: [return of each episode]} for every robot of ``suite``."""
    env_cfg = EnvConfig(num_tokens=num_tokens, terminate_on_fall=protocol.terminate_on_fall)
    make_env, num_robots = suite_env_factory(suite, task, env_cfg)
    slots = [r for r in range(num_robots) for _ in range(protocol.episodes)]
    num_envs = max(1, min(num_envs, len(slots)))
    results: dict[int, list[float]] = {r: [] for r in range(num_robots)}
    envs = MultiRobotVectorEnv(
        make_env, num_robots, num_envs, "uniform", num_workers=workers, seed=protocol.seed
    )
    policy.eval()
    policy.clear_cache()  # robot ids of this suite are not those seen in training
    gen = torch.Generator().manual_seed(protocol.seed)
    try:
        for start in range(0, len(slots), num_envs):
            chunk = slots[start : start + num_envs]
            ids = chunk + [chunk[-1]] * (num_envs - len(chunk))
            obs, info = envs.reset(seed=protocol.seed + start, options={"robot_ids": ids})
            done = np.zeros(num_envs, bool)
            done[len(chunk) :] = True
            while not done.all():
                action = _act(policy, obs_norm, obs, info["robot_id"], protocol, gen)
                obs, _, _, _, info = envs.step(action)
                if "_episode" in info:
                    for i in np.flatnonzero(info["_episode"] & ~done):
                        results[ids[i]].append(float(info["episode"]["r"][i]))
                        done[i] = True
    finally:
        envs.close()
        policy.clear_cache()
    return {suite.names[r]: rs for r, rs in results.items()}


def _act(policy, obs_norm, obs, robot_ids, protocol: EvalProtocol, gen) -> np.ndarray:
    tobs = {
        "proprioceptive": torch.from_numpy(
            obs_norm.normalize(obs["proprioceptive"], obs["limb_mask"])
        )
    }
    for key in ("context", "limb_mask", "action_mask", "height_map"):
        if key in obs:
            tobs[key] = torch.from_numpy(np.ascontiguousarray(obs[key]))
    with torch.no_grad():
        mean, _, _ = policy.act(tobs, torch.as_tensor(robot_ids), deterministic=True)
        if protocol.deterministic:
            return mean.numpy()
        std = torch.exp(policy.log_std.float())
        noise = torch.randn(mean.shape, generator=gen) * std
        return (mean + noise).numpy()
