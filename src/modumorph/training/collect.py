"""The environment side of training: the vector env, its observations and one rollout.

:class:`Collector` turns the vector env's numpy observations into the policy's tensors (the
observation normaliser's statistics updated on the way), maps the env's shard-local robot ids
to suite-wide ones, notes finished episodes and runs the loop of one rollout, in which
:class:`~.ppo.PPO` acts and stores each step.

The observation after a rollout's last step enters the normaliser's statistics only when the
next rollout starts: an episode that goes unstable right after the iteration's end (its rows
committed, then merged and saved) can still take it back.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from modumorph.envs.vector import MultiRobotVectorEnv
from modumorph.policies.inputs import torch_observation
from modumorph.policies.normalize import ObsNormalizer
from modumorph.policies.threads import inference_threads
from modumorph.training.metrics import EpisodeLog
from modumorph.training.ppo import PPO
from modumorph.training.storage import RolloutStorage


@dataclass
class Collected:
    """One rollout: its storage, the values that bootstrap its returns, and the observation
    that the next rollout goes on from."""

    storage: RolloutStorage
    last_values: np.ndarray  # V(obs) of the observation after the last step
    obs: dict[str, torch.Tensor]
    robot_ids: torch.Tensor
    time_sim: float
    time_inference: float


class Collector:
    """Rollouts of ``envs`` for the suite-wide robot ids ``shard`` (local id -> global)."""

    def __init__(
        self,
        envs: MultiRobotVectorEnv,
        obs_norm: ObsNormalizer,
        shard: np.ndarray,
        episodes: EpisodeLog,
        device: torch.device,
    ):
        self.envs, self.obs_norm, self.episodes, self.device = envs, obs_norm, episodes, device
        self.shard = shard
        self._global_ids = torch.as_tensor(shard, dtype=torch.long, device=device)
        self._staging: dict[tuple, torch.Tensor] = {}
        # The raw observation of the last step of the previous rollout, not yet counted in
        # the observation statistics.
        self._pending_obs: dict[str, np.ndarray] | None = None

    # -- observations ---------------------------------------------------------------------------
    def torch_obs(self, obs: dict[str, np.ndarray], update: bool) -> dict[str, torch.Tensor]:
        """The policy's input on the learner's device (``update``: counted in the
        normaliser's statistics)."""
        return self._to_device(torch_observation(obs, self.obs_norm, update))

    def _to_device(self, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """CPU tensors to the learner's device through reused pinned host buffers (CUDA)."""
        if self.device.type == "cpu":
            return tensors
        out = {}
        for key, value in tensors.items():
            slot = (key, tuple(value.shape))  # full batches and final-observation subsets
            staging = self._staging.get(slot)
            if staging is None:
                staging = self._staging[slot] = torch.empty_like(value).pin_memory()
            staging.copy_(value)
            # Safe to reuse next step: the action read-back synchronises the stream first.
            out[key] = staging.to(self.device, non_blocking=True)
        return out

    def robot_ids(self, local: np.ndarray) -> torch.Tensor:
        """Suite-wide ids of the vector env's (shard-local) robot ids."""
        return self._global_ids[torch.as_tensor(local, dtype=torch.long, device=self.device)]

    def reset(self, seed: int | None) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Fresh episodes in every env (``seed``: reseeded, None: the streams go on)."""
        obs, info = self.envs.reset(seed=seed)
        self._pending_obs = None  # fresh episodes: the last rollout's observation is gone
        return self.torch_obs(obs, update=True), self.robot_ids(info["robot_id"])

    def _final_inputs(self, infos: dict, rows: np.ndarray):
        """The true final observations and robot ids of the envs ``rows`` whose episode
        just ended."""
        idx = np.flatnonzero(rows)
        final = {k: v[idx] for k, v in infos["final_obs"].items()}
        ids = self.robot_ids(infos["episode"]["robot_id"][idx])
        return self.torch_obs(final, update=False), ids

    # -- one rollout ----------------------------------------------------------------------------
    def collect(
        self, alg: PPO, obs, robot_ids, on_stop: Callable[[], object] | None = None
    ) -> Collected:
        """One rollout of ``rollout_steps`` vector env steps from ``obs``, into
        ``alg``'s storage; ``on_stop`` is called at each step after a stop signal."""
        if self._pending_obs is not None:  # the last rollout's final observation
            obs, self._pending_obs = self.torch_obs(self._pending_obs, update=True), None
        alg.start_rollout(obs)
        with inference_threads(1):
            obs, robot_ids, t_sim, t_inf = self._steps(alg, obs, robot_ids, on_stop)
            t0 = time.perf_counter()
            last_values = alg.bootstrap_values(obs, robot_ids)
        alg.end_rollout()  # every step's value, on the update's threads
        t_inf += time.perf_counter() - t0
        self.obs_norm.commit()  # before the statistics are merged across ranks and saved
        return Collected(alg.storage, last_values, obs, robot_ids, t_sim, t_inf)

    def _steps(self, alg: PPO, obs, robot_ids, on_stop) -> tuple:
        """The rollout's env steps: the last observation and robot ids, the seconds spent
        waiting for the envs and acting."""
        steps = alg.cfg.rollout_steps
        t_sim = t_inf = 0.0
        for t in range(steps):
            if on_stop is not None:
                on_stop()
            t0 = time.perf_counter()
            action = alg.act(obs, robot_ids)
            t1 = time.perf_counter()
            next_obs, reward, terminated, truncated, infos = self.envs.step(action.cpu().numpy())
            t2 = time.perf_counter()
            bootstrap = alg.process_env_step(reward, terminated, truncated)
            if bootstrap.any():
                alg.set_final_values(bootstrap, *self._final_inputs(infos, bootstrap))
            unstable = self.episodes.record(infos, terminated)
            if unstable is not None:  # its episode's observations leave the statistics
                self.obs_norm.forget(np.where(unstable, infos["episode"]["l"], 0))
            if t == steps - 1:  # counted when the next rollout starts (see the module)
                self._pending_obs = {k: np.array(v) for k, v in next_obs.items()}
            obs = self.torch_obs(next_obs, update=t < steps - 1)
            robot_ids = self.robot_ids(infos["robot_id"])
            t_sim += t2 - t1
            t_inf += t1 - t0 + (time.perf_counter() - t2)
        return obs, robot_ids, t_sim, t_inf
