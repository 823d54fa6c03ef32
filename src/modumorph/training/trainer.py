"""The training runner: the loop of a run, its checkpoints, logs, signals and failures.

``train(cfg, run_dir)`` is the whole run. Each iteration, as rsl_rl's ``OnPolicyRunner``:
collect ``num_envs x rollout_steps`` transitions from the vector env (:mod:`.collect`, robots
drawn per episode by the sampler, proprioceptive observations normalised over real limbs),
compute the returns and take the update (:class:`~.ppo.PPO`: rewards scaled by the
discounted-return std, truncated episodes bootstrapped from their true final observation, KL
early stopping), log one row (:mod:`.metrics`) and checkpoint every ``checkpoint_every``
iterations.

Interruptions: Ctrl-C or SIGTERM finishes nothing half-way; the state after the last completed
update is saved and the run exits cleanly (:mod:`.safekeeping`); ``resume=True`` continues
from the latest checkpoint. With ``deterministic=True`` (one in-process worker) every env
starts a fresh episode at each checkpoint, so a resumed run ends with exactly the parameters
of an uninterrupted one.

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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from modumorph.allocator import keep_freed_memory
from modumorph.envs.factory import suite_env_factory
from modumorph.envs.unimal_env import EnvConfig
from modumorph.envs.vector import MultiRobotVectorEnv, usable_cpus
from modumorph.errors import ModumorphError
from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.normalize import UNSTABLE_LOOKBACK, ObsNormalizer
from modumorph.robots.suites import Suite
from modumorph.runs.run_dir import CONFIG, RunDir
from modumorph.runs.train_config import TrainConfig
from modumorph.training.collect import Collected, Collector
from modumorph.training.distributed import DistContext, rank_seed
from modumorph.training.metrics import EpisodeLog, UpdateSums, episode_row, robot_curve
from modumorph.training.placement import check_bf16, check_layout, single_process
from modumorph.training.ppo import PPO
from modumorph.training.resume import checked_model, load_model, resume_config
from modumorph.training.safekeeping import Safekeeping
from modumorph.training.shards import local_shard
from modumorph.training.storage import Batch
from modumorph.training.update import UpdateStats


@dataclass
class TrainResult:
    iterations: int
    env_steps: int
    interrupted: bool
    mean_returns: list[float] = field(default_factory=list)
    # robot -> (episodes that ended unstable, episodes), for robots that went unstable
    unstable: dict[str, tuple[int, int]] = field(default_factory=dict)


class Trainer:
    """The runner of one run on this rank: owns the loop, the env side (:attr:`collector`)
    and the algorithm (:attr:`alg`)."""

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
        self.ppo_cfg = ppo = check_layout(cfg, self.dist.world_size)
        self.global_batch_size = ppo.batch_size * self.dist.world_size
        if cfg.keep_freed_memory and self.device.type == "cpu":
            keep_freed_memory()  # the update's large tensors reuse memory (allocator.py)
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
        self.dist.broadcast_module(self.policy)
        self.seed = cfg.seed
        if self.dist.enabled:  # action noise, dropout masks and minibatches differ per rank
            self.seed = rank_seed(cfg.seed, self.dist.rank)
            torch.manual_seed(self.seed)
        self.alg = PPO(self.policy, ppo, self.dist, self.seed, cfg.bf16)
        shard, local_suite, sampler = local_shard(suite, cfg.sampler, self.dist, self.seed)
        env_cfg = EnvConfig(num_tokens=cfg.num_tokens, torso_start_pose=cfg.torso_start_pose)
        make_env, num_robots = suite_env_factory(local_suite, cfg.task, env_cfg)
        envs = MultiRobotVectorEnv(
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
        self.episodes = EpisodeLog(shard, suite.names)
        # The policy's statistics are updated as the env side converts its observations.
        self.collector = Collector(envs, self.policy.obs_norm, shard, self.episodes, self.device)
        self.envs = envs
        self.iteration = 0
        self.env_steps = 0
        self.safe = Safekeeping(self)
        self._reset_seed: int | None = self.seed  # seed of the next env reset (None: go on)

    @property
    def total_iterations(self) -> int:
        """Iterations done plus those the step budget leaves for this layout's global batch
        (a run resumed on another number of ranks keeps its step budget)."""
        left = (self.cfg.total_steps - self.env_steps) // self.global_batch_size
        return max(1, self.iteration + max(0, left))

    # -- state ----------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        alg = self.alg
        return {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "method": self.cfg.method,
            "task": self.cfg.task,
            "robots": list(self.suite.names),
            "model": self.policy.state_dict(),
            "optimizer": alg.optimizer.state_dict(),
            "reward_scaler": alg.reward_scaler.state_dict(),
            "sampler": self.envs.sampler.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "generator": alg.generator.get_state(),
            **self.episodes.state_dict(),
            "world_size": self.dist.world_size,
            "config": resume_config(self.cfg),  # a hand-edited config.yaml is refused on resume
            **(
                {"cuda_rng": torch.cuda.get_rng_state(self.device)}
                if self.device.type == "cuda"
                else {}
            ),
        }

    def load_state_dict(self, state: dict) -> None:
        where = self.run.path / CONFIG if self.run is not None else Path(CONFIG)
        model = checked_model(state, self.cfg, self.suite.names, self.policy, where)
        load_model(self.policy, model)
        alg = self.alg
        alg.load_optimizer_state(state["optimizer"])
        alg.reward_scaler.load_state_dict(state["reward_scaler"])
        self.envs.sampler.load_state_dict(state["sampler"])
        self.iteration = int(state["iteration"])
        same_layout = int(state.get("world_size", 1)) == 1 and not self.dist.enabled
        if same_layout and len(alg.reward_scaler.returns) == self.ppo_cfg.num_envs:
            torch.set_rng_state(state["torch_rng"])
            if self.device.type == "cuda" and "cuda_rng" in state:
                torch.cuda.set_rng_state(state["cuda_rng"], self.device)
            alg.generator.set_state(state["generator"])
            self._reset_seed = None  # the env streams go on from the constructor's seed
        else:  # per-rank streams of another layout: fresh ones for this rank and iteration
            seed = rank_seed(self.cfg.seed, self.dist.rank, self.iteration)
            torch.manual_seed(seed)
            alg.generator.manual_seed(seed)
            alg.reward_scaler.returns = np.zeros(self.ppo_cfg.num_envs)
            self._reset_seed = seed  # reseeds the env streams and this rank's sampler draws
        self.env_steps = int(state["env_steps"])
        self.episodes.load_state_dict(state)
        self.safe.saved_iteration = self.iteration

    def save(self) -> Path | None:
        if self.run is None:
            return None
        path = self.run.save_checkpoint(self.state_dict())
        self.safe.saved_iteration = self.iteration
        return path

    # -- one iteration --------------------------------------------------------------------------
    def reset_envs(self) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Fresh episodes in every env: the observations and suite-wide robot ids."""
        seed = self.cfg.seed + 7919 * self.iteration if self.cfg.deterministic else None
        if seed is None:
            seed, self._reset_seed = self._reset_seed, None
        out = self.collector.reset(seed)
        self.alg.reward_scaler.returns[:] = 0.0
        return out

    def collect(self, obs, robot_ids) -> Collected:
        """One rollout from ``obs`` (a stop signal is looked at every step)."""
        return self.collector.collect(self.alg, obs, robot_ids, self.safe.check_stop)

    def returns(self, rollout: Collected) -> Batch:
        """GAE returns of ``rollout``, as one batch for the update."""
        return self.alg.compute_returns(rollout.storage, rollout.last_values)

    def schedule_learning_rate(self) -> float:
        """Set this iteration's learning rate, scheduled by the fraction of the step budget
        spent (= iteration / total as long as the global batch never changed)."""
        done = self.env_steps / self.global_batch_size
        return self.alg.set_learning_rate(
            done, max(1, self.cfg.total_steps // self.global_batch_size)
        )

    # -- the run --------------------------------------------------------------------------------
    def train(self) -> TrainResult:
        """The run until its step budget is spent or it is stopped; every way out of the
        loop (a stop, a lost rank, a failure) is handled by :class:`.Safekeeping`."""
        total = self.total_iterations
        bar = _progress(total, self.iteration, enabled=self.progress and self.dist.is_main)
        curve: list[float] = []
        try:
            interrupted = self.safe.run(lambda: self.learn(total, bar, curve))
        finally:
            if bar is not None:
                bar.close()
            self.envs.close()
            if self.run is not None:
                self.run.close()  # the logs, and the lock: the run is free for another writer
        unstable = self.episodes.unstable
        if any(bad for bad, _ in unstable.values()) and self.dist.is_main:
            counts = ", ".join(
                f"{name} in {bad} of {n} episodes" for name, (bad, n) in sorted(unstable.items())
                if bad
            )  # fmt: skip
            print(f"unstable physics: {counts} (their observations were kept out of the "
                  "normaliser; see 'unstable' in metrics.jsonl)")  # fmt: skip
        unstable = {k: (v[0], v[1]) for k, v in unstable.items() if v[0]}
        return TrainResult(self.iteration, self.env_steps, interrupted, curve, unstable)

    def learn(self, total: int, bar=None, curve: list[float] | None = None) -> None:
        """The loop, as rsl_rl's ``learn``: collect, returns, update, log, save."""
        cfg, safe = self.cfg, self.safe
        obs = robot_ids = None
        while self.iteration < total:
            safe.doing = self.iteration + 1  # named by a failure, its save included
            boundary = cfg.deterministic and self.iteration % cfg.checkpoint_every == 0
            if obs is None or boundary:
                obs, robot_ids = self.reset_envs()
            lr = self.schedule_learning_rate()
            start = time.perf_counter()
            rollout = self.collect(obs, robot_ids)
            batch = self.returns(rollout)
            t0 = time.perf_counter()
            stats = self.alg.update(batch)
            t_update = time.perf_counter() - t0
            self.iteration += 1
            self.env_steps += self.global_batch_size
            row, stop = self.log(rollout, batch, stats, lr, time.perf_counter() - start, t_update)
            safe.keep()
            obs, robot_ids = rollout.obs, rollout.robot_ids
            if curve is not None:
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

    def log(
        self, rollout: Collected, batch: Batch, stats: UpdateStats, lr: float, elapsed: float,
        t_update: float,
    ) -> tuple[dict, bool]:  # fmt: skip
        """Merge the episode and update statistics of every rank and log one row; returns
        the row and whether some rank was asked to stop (then every rank stops now)."""
        dist = self.dist
        self.envs.end_iteration()  # with shards: merges the sampler's episode statistics
        episodes, robots, unstable = self.episodes.gather(dist)
        sums = UpdateSums.of(batch, stats, self.safe.stop_requested).merged(
            dist, "the update statistics"
        )
        sums.mean_into(stats, dist.world_size)
        row = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            **episode_row(episodes),
            **robot_curve(self.episodes.windows.values()),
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
        return row, sums.stop > 0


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
