"""Helpers shared by the evaluation tests: a dummy env with known returns, a scripted policy
and fake run directories (a config and an untrained checkpoint, no training needed).

They live here, not in a test module, so that env workers can import the dummy env.
"""

from __future__ import annotations

import functools
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from modumorph.envs.unimal_env import action_space, observation_space

S = 12  # tokens


class DummyEnv(gym.Env):
    """Episodes of ``length`` steps; reward ``robot_id + 1 + jitter * u + a[1, 0]`` per step.

    ``u`` is drawn from the env's seeded generator at reset, so with ``jitter > 0`` every
    episode's return depends on its reset seed; the action term makes it depend on the
    action noise. With ``jitter=0`` and a zero-mean deterministic policy the return of robot
    ``r`` is exactly ``length * (r + 1)``.
    """

    def __init__(self, robot_id: int, length: int = 4, jitter: float = 0.0):
        self.robot_id, self.length, self.jitter = robot_id, length, jitter
        self.observation_space = observation_space(S)
        self.action_space = action_space(S)
        self.t, self.u = 0, 0.0

    def _obs(self) -> dict[str, np.ndarray]:
        limb_mask = np.zeros(S, np.int8)
        limb_mask[:3] = 1
        action_mask = np.zeros((S, 2), np.int8)
        action_mask[1:3] = 1
        return {
            "proprioceptive": np.zeros((S, 52), np.float32),
            "context": np.zeros((S, 35), np.float32),
            "limb_mask": limb_mask,
            "action_mask": action_mask,
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.u = 0, float(self.np_random.random())
        return self._obs(), {"robot_id": self.robot_id}

    def step(self, action):
        self.t += 1
        reward = self.robot_id + 1 + self.jitter * self.u + float(action[1, 0])
        return self._obs(), reward, False, self.t >= self.length, {"robot_id": self.robot_id}


def make_dummy(robot_id: int, length: int = 4, jitter: float = 0.0) -> DummyEnv:
    return DummyEnv(robot_id, length, jitter)


def dummy_factory(length: int = 4, jitter: float = 0.0):
    return functools.partial(make_dummy, length=length, jitter=jitter)


class ScriptedPolicy:
    """ActorCritic's evaluation interface with a constant action mean."""

    def __init__(self, mean: float = 0.0, std: float = 0.5):
        self.mean = mean
        self.log_std = torch.full((S, 2), float(np.log(std)))

    def eval(self):
        return self

    def act(self, obs, robot_ids=None, deterministic=False, *, with_value=True, record=None):
        """ActorCritic.act with a constant mean: the evaluation takes the mean, masked."""
        assert deterministic and not with_value and record is None
        mean = torch.full((obs["proprioceptive"].shape[0], S, 2), self.mean)
        mask = obs["action_mask"] != 0
        return torch.where(mask, mean, torch.zeros_like(mean)), torch.zeros(len(mean)), None


def identity_normalizer():
    from modumorph.policies.normalize import ObsNormalizer

    return ObsNormalizer(S, 52)


def fake_run(path: Path, suite: Path | str = "default", checkpoint: bool = True, **config):
    """A run directory with an untrained checkpoint of the smoke-size model."""
    from modumorph.policies.actor_critic import ActorCritic
    from modumorph.policies.normalize import ObsNormalizer
    from modumorph.runs.checkpoint import save_checkpoint
    from modumorph.runs.run_dir import RunDir
    from modumorph.runs.train_config import resolve_train_config

    cfg = resolve_train_config("smoke", {"robots": str(suite), "eval_robots": None, **config})
    run = RunDir.create(path, cfg)
    run.logger.close()
    if checkpoint:
        torch.manual_seed(0)
        policy = ActorCritic(cfg.policy)
        norm = ObsNormalizer(cfg.num_tokens, cfg.policy.obs_dim)
        state = {"iteration": 1, "env_steps": 128, "method": cfg.method, "task": cfg.task,
                 "robots": [], "model": policy.state_dict(), "obs_norm": norm.state_dict()}  # fmt: skip
        save_checkpoint(state, path / "checkpoint.pt")
    return path
