"""Multi-robot PPO training: collect, estimate advantages, update, log, checkpoint.

``train(cfg, run_dir)`` is the whole run. Each iteration collects ``num_envs x rollout_steps``
transitions from the vector env (robots drawn per episode by the sampler), normalises the
proprioceptive observations over real limbs, scales rewards by the discounted-return std,
bootstraps truncated episodes from their true final observation, runs the PPO update with KL
early stopping, logs one row and checkpoints every ``checkpoint_every`` iterations.

Interruptions: Ctrl-C or SIGTERM finishes nothing half-way; the state after the last completed
update is saved and the run exits cleanly; ``resume=True`` continues from the latest
checkpoint. With ``deterministic=True`` (one in-process worker) every env starts a fresh
episode at each checkpoint, so a resumed run ends with exactly the parameters of an
uninterrupted one.

Distributed (``torchrun``, see :mod:`modumorph.training.distributed`): each rank trains on its
shard of the robots with its own vector env and seed stream; gradients, the KL decision, the
advantage statistics, the normaliser and return statistics and the sampler's episode
statistics are merged every iteration, so all ranks hold the same model and statistics.
Rank 0 alone logs, checkpoints and evaluates. A checkpoint holds only state that is the same
on every rank, so it resumes on any number of ranks (per-rank random streams are re-derived
from the seed, the rank and the iteration).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import astuple, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from modumorph.config import to_dict
from modumorph.envs.factory import suite_env_factory
from modumorph.envs.sampling import make_sampler
from modumorph.envs.unimal_env import EnvConfig
from modumorph.envs.vector import MultiRobotVectorEnv, usable_cpus
from modumorph.errors import ModumorphError
from modumorph.fileio import os_error_text
from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.inputs import torch_observation
from modumorph.policies.normalize import UNSTABLE_LOOKBACK, ObsNormalizer, with_normalizer
from modumorph.policies.rollout import RolloutStepper
from modumorph.robots.morphology import load_morphology
from modumorph.robots.suites import Suite
from modumorph.runs.allocator import keep_freed_memory
from modumorph.runs.checkpoint import (
    CheckpointWriteError,
    first_non_finite,
    host_copy,
    weights_problem,
)
from modumorph.runs.config import TrainConfig
from modumorph.runs.run_dir import CONFIG, RunDir
from modumorph.training.distributed import DistContext, RankLostError, rank_seed
from modumorph.training.normalize import RewardScaler, sync_statistics
from modumorph.training.placement import check_bf16, check_layout, single_process
from modumorph.training.ppo import (
    NonFiniteError,
    UpdateStats,
    keep_fused,
    learning_rate,
    make_optimizer,
    ppo_update,
)
from modumorph.training.shards import ShardSampler, robot_cost, shard_robots
from modumorph.training.stop import StopSignal
from modumorph.training.storage import Batch, RolloutStorage


@dataclass
class TrainResult:
    iterations: int
    env_steps: int
    interrupted: bool
    mean_returns: list[float] = field(default_factory=list)
    # robot -> (episodes that ended unstable, episodes), for robots that went unstable
    unstable: dict[str, tuple[int, int]] = field(default_factory=dict)


# Episodes per robot behind the per-robot training curve (as the paper's training curves:
# each robot's mean over its last 10 episodes, then the mean over robots).
ROBOT_WINDOW = 10


class Episode(NamedTuple):
    """One finished training episode, as logged."""

    ret: float
    length: int
    unstable: bool  # ended by a physics blow-up (kept out of the normaliser)
    fell: bool  # ended by the task's fall rule (not the time limit)


def robot_curve(windows) -> dict[str, float]:
    """The per-robot training statistics: each robot's mean return, episode length and fall
    share over its last ``ROBOT_WINDOW`` episodes, averaged over the robots met so far.

    The per-episode means (``mean_return``) weight a robot by how many episodes it finished
    in the iteration: robots that fall early finish many short ones (and the balanced
    sampler draws them more often), while a robot that walks finishes one per 1000 steps.
    So the per-episode mean follows the fallers; this one gives every robot the same weight,
    like the zero-shot score and the paper's training curves."""
    windows = [w for w in windows if len(w)]
    if not windows:
        nan = float("nan")
        return {"robot_return": nan, "robot_length": nan, "robot_fall_fraction": nan,
                "robots_seen": 0}  # fmt: skip
    per = np.array([[np.mean([e.ret for e in w]), np.mean([e.length for e in w]),
                     np.mean([e.fell for e in w])] for w in windows])  # fmt: skip
    ret, length, fell = per.mean(axis=0)
    return {"robot_return": float(ret), "robot_length": float(length),
            "robot_fall_fraction": float(fell), "robots_seen": len(windows)}  # fmt: skip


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


@dataclass
class UpdateSums:
    """One rank's sums for the logged statistics, summed over the ranks by name (each field
    is one element of a single all-reduce, in field order)."""

    samples: float
    return_sum: float
    return_sq: float
    error_sum: float  # of returns - values
    error_sq: float
    policy_loss: float
    value_loss: float
    entropy: float
    clip_fraction: float
    grad_norm: float
    stop: float  # 1 where a stop signal has arrived

    @staticmethod
    def of(batch: Batch, stats: UpdateStats, stop: bool) -> UpdateSums:
        values, returns = batch["values"].double(), batch["returns"].double()
        err = returns - values
        return UpdateSums(
            returns.numel(), float(returns.sum()), float((returns**2).sum()),
            float(err.sum()), float((err**2).sum()), stats.policy_loss, stats.value_loss,
            stats.entropy, stats.clip_fraction, stats.grad_norm, float(stop),
        )  # fmt: skip

    def merged(self, dist: DistContext, what: str) -> UpdateSums:
        """The sums over every rank (the same object on a single process)."""
        total = dist.sum_array(np.array(astuple(self), dtype=np.float64), what)
        return UpdateSums(*(float(x) for x in total))

    def explained_variance(self) -> float:
        """1 - Var(returns - values) / Var(returns) over the merged samples (0 if constant)."""
        n = self.samples
        var = self.return_sq / n - (self.return_sum / n) ** 2
        var_err = self.error_sq / n - (self.error_sum / n) ** 2
        return float(1 - var_err / var) if var > 0 else 0.0


def resume_config(cfg: TrainConfig) -> dict:
    """The part of a config that a resumed run must share with its checkpoint: all of it
    except where and how fast it runs (the overrides ``--resume`` accepts)."""
    from modumorph.runs.config import RESUME_OVERRIDES

    return {k: v for k, v in to_dict(cfg).items() if k not in RESUME_OVERRIDES}


def _changes(old: dict, new: dict, where: str = "") -> list[str]:
    """Dotted keys whose values differ, as ``key: old -> new``. Only keys both sides have:
    a setting added (or removed) by a newer version of the code is not an edit."""
    out = []
    for key in sorted(set(old) & set(new)):
        a, b = old[key], new[key]
        if isinstance(a, dict) and isinstance(b, dict):
            out += _changes(a, b, f"{where}{key}.")
        elif a != b:
            out.append(f"{where}{key}: {a!r} -> {b!r}")
    return out


class Trainer:
    def __init__(
        self,
        cfg: TrainConfig,
        suite: Suite,
        run: RunDir | None,
        progress: bool = True,
        dist: DistContext | None = None,
    ):
        """``run`` is the run directory on rank 0 and None on the other ranks."""
        self.dist = dist if dist is not None else single_process(cfg)
        self.cfg, self.suite, self.run, self.progress = cfg, suite, run, progress
        self.device = self.dist.device
        check_bf16(cfg, self.device)
        self.ppo = ppo = check_layout(cfg, self.dist.world_size)
        self.global_batch_size = ppo.batch_size * self.dist.world_size
        if cfg.keep_freed_memory and self.device.type == "cpu":
            keep_freed_memory()  # the update's large tensors reuse memory (runs/allocator.py)
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        elif self.dist.enabled:  # ranks on one node share its cores
            torch.set_num_threads(max(1, usable_cpus() // self.dist.local_world_size))
        # Same initial parameters on every rank; then per-rank streams.
        torch.manual_seed(cfg.seed)
        obs_norm = ObsNormalizer(
            cfg.num_tokens, cfg.policy.obs_dim, clip=ppo.obs_clip,
            padded_tokens=ppo.norm_padded_tokens, lookback=UNSTABLE_LOOKBACK,
        )  # fmt: skip
        self.policy = ActorCritic(cfg.policy, obs_norm).to(self.device)
        self.obs_norm = self.policy.obs_norm  # the trainer updates the policy's statistics
        self.dist.broadcast_module(self.policy)
        self.seed = cfg.seed
        if self.dist.enabled:  # action noise, dropout masks and minibatches differ per rank
            self.seed = rank_seed(cfg.seed, self.dist.rank)
            torch.manual_seed(self.seed)
        self.generator = torch.Generator().manual_seed(self.seed)
        self.optimizer = make_optimizer(self.policy, ppo, self.device)
        self.reward_scaler = RewardScaler(ppo.num_envs, ppo.gamma, clip=ppo.reward_clip)
        for rms in (self.obs_norm.rms, self.reward_scaler.rms):
            rms.track_delta = self.dist.enabled  # merged across ranks every iteration
        self.shard, local_suite, sampler = self._shard(suite)
        # Policies see suite-wide robot ids (node-wise parameters are rows per robot).
        self._global_ids = torch.as_tensor(self.shard, dtype=torch.long, device=self.device)
        env_cfg = EnvConfig(num_tokens=cfg.num_tokens, torso_start_pose=cfg.torso_start_pose)
        make_env, num_robots = suite_env_factory(local_suite, cfg.task, env_cfg)
        self.envs = MultiRobotVectorEnv(
            make_env,
            num_robots,
            ppo.num_envs,
            sampler,
            num_workers=0 if cfg.deterministic else cfg.workers,
            seed=self.seed,
            # Ranks sharing a machine would each keep a CPU busy polling (measured: one
            # polling worker per process pays on 2 cores, every worker polling does not).
            **({"spin_wait_s": 0.0} if self.dist.local_world_size > 1 else {}),
        )
        self.iteration = 0
        self.env_steps = 0
        self.episode_returns: list[float] = []
        self.episode_lengths: list[int] = []
        self._robot_iter: dict[int, list[Episode]] = {}
        # suite-wide robot id -> its last ROBOT_WINDOW finished episodes (the per-robot curve)
        self._robot_window: dict[int, deque[Episode]] = {}
        self.unstable: dict[str, list[int]] = {}  # robot -> [unstable episodes, episodes]
        # The raw observation of the last step of the previous iteration, not yet counted in
        # the observation statistics (see _collect).
        self._pending_obs: dict[str, np.ndarray] | None = None
        self._saved_iteration: int | None = None  # iteration of the checkpoint on disk
        self._doing = 1  # the iteration under way
        self._staging: dict[tuple, torch.Tensor] = {}
        self._stop = StopSignal()
        self._latest: dict = {}  # the snapshot after the last completed update (train())
        self._saved_for_stop = False
        self._reset_seed: int | None = self.seed  # seed of the next env reset (None: go on)

    @property
    def total_iterations(self) -> int:
        """Iterations done plus those the step budget leaves for this layout's global batch
        (a run resumed on another number of ranks keeps its step budget)."""
        left = (self.cfg.total_steps - self.env_steps) // self.global_batch_size
        return max(1, self.iteration + max(0, left))

    def _shard(self, suite: Suite):
        """This rank's robots (global ids), their suite, and the sampler over them."""
        if not self.dist.enabled:
            return np.arange(len(suite)), suite, self.cfg.sampler
        costs = [robot_cost(load_morphology(p, require_metadata=False).dof) for p in suite.paths]
        shards = shard_robots(costs, self.dist.world_size)
        shard = shards[self.dist.rank]
        local = Suite(root=suite.root, names=tuple(suite.names[i] for i in shard))
        base = make_sampler(self.cfg.sampler, len(suite))
        rng = np.random.SeedSequence(self.seed, spawn_key=(1,))
        sampler = ShardSampler(base, shards, self.dist, rng)
        return np.asarray(shard), local, sampler

    # -- state ----------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "method": self.cfg.method,
            "task": self.cfg.task,
            "robots": list(self.suite.names),
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "reward_scaler": self.reward_scaler.state_dict(),
            "sampler": self.envs.sampler.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "generator": self.generator.get_state(),
            "episode_returns": list(self.episode_returns[-1000:]),
            "robot_window": {rid: [tuple(e) for e in w] for rid, w in self._robot_window.items()},
            "world_size": self.dist.world_size,
            "config": resume_config(self.cfg),  # a hand-edited config.yaml is refused on resume
            **(
                {"cuda_rng": torch.cuda.get_rng_state(self.device)}
                if self.device.type == "cuda"
                else {}
            ),
        }

    def load_state_dict(self, state: dict) -> None:
        for key, expected in (("method", self.cfg.method), ("task", self.cfg.task)):
            if state.get(key) != expected:
                raise ModumorphError(
                    f"checkpoint is for {key} '{state.get(key)}', this run is '{expected}'"
                )
        if list(state.get("robots", [])) != list(self.suite.names):
            raise ModumorphError("checkpoint was trained on a different robot suite")
        saved = state.get("config")  # absent in checkpoints of older versions
        if isinstance(saved, dict):
            changed = _changes(saved, resume_config(self.cfg))
            if changed:
                where = self.run.path / CONFIG if self.run is not None else CONFIG
                more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
                raise ModumorphError(
                    f"{where}: changed since the checkpoint was written ({changed[0]}{more}); "
                    "restore it to resume, or start a new run with the new settings"
                )
        # Checkpoints of older versions keep the normaliser beside the model: map them.
        model = with_normalizer(state["model"], state.get("obs_norm"), "checkpoint")
        problem = weights_problem(self.policy.state_dict(), model)
        if problem is not None:
            raise ModumorphError(f"checkpoint does not fit this model ({problem})")
        bad = first_non_finite({"model": model})
        if bad is not None:
            raise ModumorphError(
                f"checkpoint holds NaN or infinite values ({bad}): the run diverged"
            )
        try:
            self.policy.load_state_dict(model)  # the normaliser's statistics included
        except RuntimeError as exc:
            first = " ".join(str(exc).split())
            raise ModumorphError(f"checkpoint does not fit this model ({first})") from None
        self.optimizer.load_state_dict(state["optimizer"])
        keep_fused(self.optimizer, self.device)  # a saved group's flags would replace ours
        self.reward_scaler.load_state_dict(state["reward_scaler"])
        self.envs.sampler.load_state_dict(state["sampler"])
        self.iteration = int(state["iteration"])
        same_layout = int(state.get("world_size", 1)) == 1 and not self.dist.enabled
        if same_layout and len(self.reward_scaler.returns) == self.ppo.num_envs:
            torch.set_rng_state(state["torch_rng"])
            if self.device.type == "cuda" and "cuda_rng" in state:
                torch.cuda.set_rng_state(state["cuda_rng"], self.device)
            self.generator.set_state(state["generator"])
            self._reset_seed = None  # the env streams go on from the constructor's seed
        else:  # per-rank streams of another layout: fresh ones for this rank and iteration
            seed = rank_seed(self.cfg.seed, self.dist.rank, self.iteration)
            torch.manual_seed(seed)
            self.generator.manual_seed(seed)
            self.reward_scaler.returns = np.zeros(self.ppo.num_envs)
            self._reset_seed = seed  # reseeds the env streams and this rank's sampler draws
        self.env_steps = int(state["env_steps"])
        self.episode_returns = list(state.get("episode_returns", []))
        self._robot_window = {  # absent in checkpoints of older versions: starts afresh
            int(rid): deque((Episode(*e) for e in eps), maxlen=ROBOT_WINDOW)
            for rid, eps in state.get("robot_window", {}).items()
        }
        self._saved_iteration = self.iteration

    def save(self) -> Path | None:
        if self.run is None:
            return None
        path = self.run.save_checkpoint(self.state_dict())
        self._saved_iteration = self.iteration
        return path

    # -- observations ---------------------------------------------------------------------------
    def _torch_obs(self, obs: dict[str, np.ndarray], update: bool) -> dict[str, torch.Tensor]:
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

    def _reset_envs(self) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        seed = self.cfg.seed + 7919 * self.iteration if self.cfg.deterministic else None
        if seed is None:
            seed, self._reset_seed = self._reset_seed, None
        obs, info = self.envs.reset(seed=seed)
        self._pending_obs = None  # fresh episodes: the last iteration's observation is gone
        self.reward_scaler.returns[:] = 0.0
        return self._torch_obs(obs, update=True), self._robot_ids(info["robot_id"])

    def _robot_ids(self, local: np.ndarray) -> torch.Tensor:
        """Suite-wide ids of the vector env's (shard-local) robot ids."""
        return self._global_ids[torch.as_tensor(local, dtype=torch.long, device=self.device)]

    # -- one iteration --------------------------------------------------------------------------
    def _collect(self, obs, robot_ids) -> Collected:
        """One rollout of ``rollout_steps`` vector env steps from ``obs``, into a storage."""
        cfg, ppo, dev = self.cfg, self.ppo, self.device
        if self._pending_obs is not None:  # the last iteration's final observation
            obs, self._pending_obs = self._torch_obs(self._pending_obs, update=True), None
        T, N = ppo.rollout_steps, ppo.num_envs
        # Act in the same mode as the update: with dropout, sample the rollout through it
        # (and, by default, replay each sample's mask in the update via its seed).
        dropout = cfg.policy.embed_dropout > 0
        seeded = dropout and ppo.consistent_dropout
        storage = RolloutStorage(T, N, cfg.num_tokens, obs, dev, dropout_seeds=seeded)
        t_sim = t_inf = 0.0
        self.policy.train(dropout)
        # Rollout batches are tiny: one inference thread is faster than several (thread
        # start-up dominates) and leaves the other cores to the env workers.
        update_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        # Keeps each env slot's per-robot work (FA attention, HN weights) between steps.
        stepper = RolloutStepper(self.policy)
        for t in range(T):
            if self._stop.requested:
                self._stop_requested()  # several ranks: save now, stop at the iteration end
            t0 = time.perf_counter()
            step_seeds = None
            if seeded:
                step_seeds = torch.randint(0, 2**31 - 1, (N,), generator=self.generator).to(dev)
            with torch.inference_mode():  # the values come after the loop, in one batch
                action, log_prob = stepper.sample(obs, robot_ids, dropout_seeds=step_seeds)
            t1 = time.perf_counter()
            next_obs, reward, terminated, truncated, infos = self.envs.step(action.cpu().numpy())
            t2 = time.perf_counter()
            storage.add(t, obs, action, log_prob, robot_ids, step_seeds)
            scaled = self.reward_scaler(reward.astype(np.float64), terminated | truncated)
            storage.add_outcome(t, scaled, terminated, truncated)
            if storage.truncated[t].any() and ppo.bootstrap_truncated:
                storage.final_values[t] = self._final_values(infos, storage.truncated[t])
            unstable = self._record_episodes(infos, terminated)
            if unstable is not None:  # its episode's observations leave the statistics
                self.obs_norm.forget(np.where(unstable, infos["episode"]["l"], 0))
            if t == T - 1:
                # Its rows enter the statistics when the next iteration starts, so that an
                # episode that goes unstable right after the iteration's end (its rows
                # committed, then merged and saved) can still take it back.
                self._pending_obs = {k: np.array(v) for k, v in next_obs.items()}
            obs = self._torch_obs(next_obs, update=t < T - 1)
            robot_ids = self._robot_ids(infos["robot_id"])
            t_sim += t2 - t1
            t_inf += t1 - t0 + (time.perf_counter() - t2)
        t0 = time.perf_counter()
        self.policy.eval()  # bootstrap values without dropout noise
        with torch.inference_mode():
            last_values = stepper.value(obs, robot_ids).cpu().numpy()
        torch.set_num_threads(update_threads)
        self.policy.train(dropout)  # the values as the actions were taken
        with torch.inference_mode():
            self._rollout_values(storage)
        self.policy.eval()
        t_inf += time.perf_counter() - t0
        self.obs_norm.commit()  # before the statistics are merged across ranks and saved
        return Collected(storage, last_values, obs, robot_ids, t_sim, t_inf)

    def _rollout_values(self, storage: RolloutStorage) -> None:
        """V(obs) of every step of the rollout, in chunks of a minibatch, into ``storage``.

        Why after the loop and not at each step: nothing needs a value before the returns,
        and one critic pass over the whole rollout on the update's threads costs about a
        third of 256 passes over 16 envs on one thread (whose time is mostly per-call
        overhead). The numbers are the per-step ones to float rounding: same inputs, same
        weights, same precision (fp32, like the actor's rollout), the stored dropout seeds."""
        obs, ids, seeds = storage.inputs()
        out = storage.values.view(-1)
        size = max(1, self.ppo.minibatch_size)
        for lo in range(0, out.numel(), size):
            part = slice(lo, lo + size)
            chunk = {k: v[part] for k, v in obs.items()}
            out[part] = self.policy.value(chunk, ids[part], None if seeds is None else seeds[part])

    def _returns(self, rollout: Collected) -> Batch:
        """GAE returns of ``rollout`` (truncated episodes bootstrapped), as one batch."""
        ppo = self.ppo
        rollout.storage.compute_returns(rollout.last_values, ppo.gamma, ppo.gae_lambda,
                                        ppo.bootstrap_truncated)  # fmt: skip
        return rollout.storage.batch()

    def _final_values(self, infos: dict, rows: np.ndarray) -> np.ndarray:
        """V(true final observation) of the envs whose episode was truncated this step."""
        idx = np.flatnonzero(rows)
        final = {k: v[idx] for k, v in infos["final_obs"].items()}
        tobs = self._torch_obs(final, update=False)
        finished_robot = self._robot_ids(infos["episode"]["robot_id"][idx])
        out = np.zeros(len(rows), np.float32)
        training = self.policy.training
        self.policy.eval()  # bootstrap values without dropout noise
        with torch.inference_mode():
            out[idx] = self.policy.value(tobs, finished_robot).cpu().numpy()
        self.policy.train(training)
        return out

    def _record_episodes(self, infos: dict, terminated: np.ndarray) -> np.ndarray | None:
        """Note the finished episodes; returns which envs' episodes ended with unstable
        physics (None if none did)."""
        if "_episode" not in infos:
            return None
        ep = infos["episode"]
        unstable = None
        if "_unstable" in infos:  # an info entry of the finished steps that had it
            unstable = infos["_unstable"] & infos["unstable"].astype(bool)
        for i in np.flatnonzero(infos["_episode"]):
            r, length = float(ep["r"][i]), int(ep["l"][i])
            rid = int(self.shard[int(ep["robot_id"][i])])  # suite-wide id
            bad = bool(unstable is not None and unstable[i])
            fell = bool(terminated[i]) and not bad  # the task's termination: a fall
            self._robot_iter.setdefault(rid, []).append(Episode(r, length, bad, fell))
        return unstable if unstable is not None and unstable.any() else None

    def _gather_episodes(self) -> tuple[list[Episode], dict, dict]:
        """This iteration's finished episodes of every rank (in robot order), the mean
        return and length per robot, and how many episodes of each robot that went unstable
        ended so."""
        mine = self._robot_iter
        self._robot_iter = {}
        merged: dict[int, list[Episode]] = {}
        for part in self.dist.gather(mine, "the episode statistics gather"):
            for rid, eps in part.items():
                merged.setdefault(rid, []).extend(Episode(*e) for e in eps)
        episodes = [e for rid in sorted(merged) for e in merged[rid]]
        for rid, eps in merged.items():
            self._robot_window.setdefault(rid, deque(maxlen=ROBOT_WINDOW)).extend(eps)
        names = self.suite.names
        robots = {
            names[rid]: [
                float(np.mean([e.ret for e in eps])),
                float(np.mean([e.length for e in eps])),
            ]
            for rid, eps in sorted(merged.items())
        }
        unstable = {}
        for rid, eps in sorted(merged.items()):
            bad = sum(e.unstable for e in eps)
            total = self.unstable.setdefault(names[rid], [0, 0])
            total[0] += bad
            total[1] += len(eps)
            if bad:
                unstable[names[rid]] = bad
        return episodes, robots, unstable

    # -- the run --------------------------------------------------------------------------------
    def train(self) -> TrainResult:
        total = self.total_iterations
        interrupted = False
        bar = _progress(total, self.iteration, enabled=self.progress and self.dist.is_main)
        curve: list[float] = []
        # The state after the last completed update; an interruption or a failure saves this,
        # never a half-collected or half-updated state. Only rank 0 writes, so only it keeps one.
        self._latest = self._snapshot()
        self._stop = StopSignal(cooperative=self.dist.enabled)
        # A collective still waiting some seconds after a stop signal gives up (a lost peer).
        self.dist.interrupted = self._stop_requested
        try:
            with self._stop:
                self._learn(total, bar, curve)
        except KeyboardInterrupt:
            interrupted = True
            self._save_snapshot(self._latest)
        except RankLostError as exc:
            path = self._save_snapshot(self._latest)
            if path is not None:
                raise RankLostError(
                    f"{exc}; the state after iteration {self._latest['iteration']} is saved in "
                    f"{path} (continue with: modumorph train --resume {self.run.path})"
                ) from None
            raise
        except (ModumorphError, OSError) as exc:
            # Input or environment (a diverged update, a full disk, a broken robot): one line
            # naming the iteration and saying what of the completed work is on disk.
            if isinstance(exc, CheckpointWriteError):
                text = f"cannot write {exc.path} ({exc.reason})"
            else:
                text = str(exc) if isinstance(exc, ModumorphError) else _os_error_line(exc)
            if isinstance(exc, NonFiniteError):
                text += "; the training diverged (lower ppo.lr, check the ppo settings)"
            note = self._after_failure(retry_save=not isinstance(exc, CheckpointWriteError))
            raise ModumorphError(f"iteration {self._doing}: {text}{note}") from None
        except Exception:
            try:  # whatever failed, the completed work is kept
                self._save_snapshot(self._latest)
            except ModumorphError:
                pass  # the failure itself is what the traceback must show
            raise
        finally:
            if bar is not None:
                bar.close()
            self.envs.close()
            if self.run is not None:
                self.run.close()  # the logs, and the lock: the run is free for another writer
        if self.unstable and self.dist.is_main:
            counts = ", ".join(
                f"{name} in {bad} of {n} episodes"
                for name, (bad, n) in sorted(self.unstable.items())
                if bad
            )
            if counts:
                print(f"unstable physics: {counts} (their observations were kept out of the "
                      "normaliser; see 'unstable' in metrics.jsonl)")  # fmt: skip
        unstable = {k: (v[0], v[1]) for k, v in self.unstable.items() if v[0]}
        return TrainResult(self.iteration, self.env_steps, interrupted, curve, unstable)

    def _learn(self, total: int, bar, curve: list[float]) -> None:
        """The loop, as rsl_rl's ``learn``: collect, returns, update, log, save. Every way
        out of it (a stop, a lost rank, a failure) is handled by :meth:`train`."""
        cfg = self.cfg
        obs = robot_ids = None
        while self.iteration < total:
            self._doing = self.iteration + 1  # named by a failure, its save included
            boundary = cfg.deterministic and self.iteration % cfg.checkpoint_every == 0
            if obs is None or boundary:
                obs, robot_ids = self._reset_envs()
            lr = self._schedule_learning_rate()
            start = time.perf_counter()
            rollout = self._collect(obs, robot_ids)
            batch = self._returns(rollout)
            t0 = time.perf_counter()
            stats = self._update(batch)
            t_update = time.perf_counter() - t0
            self.iteration += 1
            self.env_steps += self.global_batch_size
            row, stop = self._log(rollout, batch, stats, lr, time.perf_counter() - start, t_update)
            self._latest = self._snapshot()
            obs, robot_ids = rollout.obs, rollout.robot_ids
            curve.append(row["mean_return"])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    steps_s=f"{row['steps_per_s']:.0f}", ret=f"{row['mean_return']:.1f}"
                )
            if self.iteration % cfg.checkpoint_every == 0 or self.iteration == total:
                self.save()
            if stop:  # a rank was asked to stop: all stop here
                raise KeyboardInterrupt

    def _after_failure(self, retry_save: bool) -> str:
        """Save the state after the last completed update, if possible; returns what is on
        disk now, as the end of a one-line error ("" on ranks that do not write)."""
        if self.run is None:
            return ""
        done = self._latest["iteration"]
        resume = f"modumorph train --resume {self.run.path}"
        if retry_save:
            try:
                path = self._save_snapshot(self._latest)
                return f"; the state after iteration {done} is saved in {path} (continue with: {resume})"
            except CheckpointWriteError as exc:
                reason = f"; saving the state after iteration {done} failed too ({exc.reason})"
        else:
            self.iteration, self.env_steps = done, self._latest["env_steps"]
            reason = ""
        if self._saved_iteration is None:
            return f"{reason}; no checkpoint was written"
        return (
            f"{reason}; the checkpoint of iteration {self._saved_iteration} in {self.run.path} "
            f"is kept (free space if the disk is full, then continue with: {resume})"
        )

    def _stop_requested(self) -> bool:
        """Whether a stop signal has arrived. With several ranks the stop waits for the end of
        the iteration, but torchrun kills the ranks 30 s after its SIGTERM (SLURM after its
        ``--signal`` lead time), maybe before that: so on the first look after the signal,
        rank 0 writes the state after the last completed update at once."""
        if self._stop.requested and not self._saved_for_stop:
            self._saved_for_stop = True
            if self.run is not None:
                self.run.save_checkpoint(self._latest)
                self._saved_iteration = self._latest["iteration"]
        return self._stop.requested

    def _snapshot(self) -> dict:
        """A host copy of the state: saving it after a failure touches no device, so it
        works even when the GPU itself failed or a collective kernel is stuck on it."""
        if self.run is None:
            return {"iteration": self.iteration, "env_steps": self.env_steps}
        return host_copy(self.state_dict())

    def _save_snapshot(self, snapshot: dict) -> Path | None:
        self.iteration, self.env_steps = snapshot["iteration"], snapshot["env_steps"]
        if self.run is None:
            return None
        path = self.run.save_checkpoint(snapshot)
        self._saved_iteration = snapshot["iteration"]
        return path

    def _check_finite_parameters(self) -> None:
        """Every parameter still finite after the update (one device sync for all); a huge
        step can overflow a weight even where every gradient was finite."""
        params = [p for p in self.policy.parameters() if p.requires_grad]
        if bool(torch.stack([torch.isfinite(p).all() for p in params]).all()):
            return
        for name, p in self.policy.named_parameters():
            if not bool(torch.isfinite(p).all()):
                raise NonFiniteError(f"parameter {name} is not finite after the PPO update")

    def _normalise_advantages(self, batch: dict) -> None:
        """Buffer-wide, as the reference; over all ranks' buffers in a distributed run."""
        adv = batch["advantages"].double()
        sums = self.dist.sum_array(
            np.array([adv.numel(), float(adv.sum()), float((adv**2).sum())]),
            "the advantage statistics",
        )
        mean = sums[1] / sums[0]
        std = float(np.sqrt(max(sums[2] / sums[0] - mean**2, 0.0)))
        batch["advantages"] = ((adv - mean) / (std + 1e-5)).float()

    def _schedule_learning_rate(self) -> float:
        """Set this iteration's learning rate, scheduled by the fraction of the step budget
        spent (= iteration / total as long as the global batch never changed)."""
        done = self.env_steps / self.global_batch_size
        lr = learning_rate(self.ppo, done, max(1, self.cfg.total_steps // self.global_batch_size))
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        return lr

    def _update(self, batch: Batch) -> UpdateStats:
        """PPO's update on this rank's batch (gradients averaged over the ranks), then the
        normalisers' statistics merged over the ranks: all of them are the model's state."""
        dist = self.dist
        self._normalise_advantages(batch)
        stats = ppo_update(
            self.policy, self.optimizer, batch, self.ppo, self.generator, self.cfg.bf16, dist=dist
        )
        self._check_finite_parameters()
        sync_statistics(self.obs_norm.rms, dist, "the observation statistics merge")
        sync_statistics(self.reward_scaler.rms, dist, "the return statistics merge")
        return stats

    def _log(
        self, rollout: Collected, batch: Batch, stats: UpdateStats, lr: float, elapsed: float,
        t_update: float,
    ) -> tuple[dict, bool]:  # fmt: skip
        """Merge the episode and update statistics of every rank and log one row; returns
        the row and whether some rank was asked to stop (then every rank stops now)."""
        dist = self.dist
        self.envs.end_iteration()  # with shards: merges the sampler's episode statistics
        episodes, robots, unstable = self._gather_episodes()
        recent = [e.ret for e in episodes]
        lengths = [e.length for e in episodes]
        self.episode_returns.extend(recent)
        self.episode_lengths.extend(lengths)
        sums = UpdateSums.of(batch, stats, self._stop.requested).merged(
            dist, "the update statistics"
        )
        k = dist.world_size
        stats.policy_loss, stats.value_loss = sums.policy_loss / k, sums.value_loss / k
        stats.entropy, stats.clip_fraction = sums.entropy / k, sums.clip_fraction / k
        stats.grad_norm = sums.grad_norm / k
        row = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "mean_return": float(np.mean(recent)) if recent else float("nan"),
            "mean_length": float(np.mean(lengths)) if lengths else float("nan"),
            # of the episodes that ended this iteration, those that the task ended (a fall)
            "fall_fraction": float(np.mean([e.fell for e in episodes]))
            if episodes
            else float("nan"),
            "episodes": len(recent),
            **robot_curve(self._robot_window.values()),
            "unstable_episodes": sum(unstable.values()),
            "lr": lr,
            "explained_variance": sums.explained_variance(),
            **stats.as_row(),
            "steps_per_s": self.global_batch_size / elapsed,
            "time_sim": rollout.time_sim,
            "time_inference": rollout.time_inference,
            "time_update": t_update,
        }
        if self.run is not None:
            extras = {"ratio_hist": stats.ratio_hist, "robots": robots, "unstable": unstable,
                      "sampler_p": self.envs.sampler.probabilities()}  # fmt: skip
            self.run.logger.log(row, extras)
        # Keep the episode history bounded (the checkpoint stores the last 1000 returns).
        del self.episode_returns[: max(0, len(self.episode_returns) - 1000)]
        del self.episode_lengths[: max(0, len(self.episode_lengths) - 1000)]
        return row, sums.stop > 0


def _os_error_line(exc: OSError) -> str:
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{os_error_text(exc)}"


def _progress(total: int, done: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="it", desc="train", dynamic_ncols=True)


def train(
    cfg: TrainConfig,
    run: RunDir | None,
    suite: Suite,
    resume: bool = False,
    progress: bool = True,
    dist: DistContext | None = None,
) -> TrainResult:
    """Train (or resume from ``run``'s checkpoint) one run; returns when done or interrupted
    (checkpoint saved). The checkpoint is read before any env worker starts.

    Distributed: every rank calls this; ``run`` is None except on rank 0, which reads the
    checkpoint and sends it to the others.
    """
    dist = dist if dist is not None else single_process(cfg)
    state, problem = None, None
    if resume and dist.is_main:
        try:
            state = run.latest_checkpoint()
            if state is None:
                problem = f"{run.path}: no checkpoint to resume from"
        except ModumorphError as exc:
            problem = str(exc)
    if resume:
        problem, state = dist.broadcast((problem, state), "the checkpoint broadcast")
        if problem is not None:
            raise ModumorphError(problem)
    trainer = Trainer(cfg, suite, run, progress=progress, dist=dist)
    if state is not None:
        try:
            trainer.load_state_dict(state)
            if run is not None and run.logger is not None:  # rows past the checkpoint are redone
                for note in run.logger.truncate_after(trainer.iteration, trainer.env_steps):
                    print(f"note: {note}")
        except BaseException:
            trainer.envs.close()  # a checkpoint that does not fit must not leave workers behind
            raise
    return trainer.train()
