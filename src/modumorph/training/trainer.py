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
"""

from __future__ import annotations

import copy
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from modumorph.envs.factory import suite_env_factory
from modumorph.envs.unimal_env import EnvConfig
from modumorph.envs.vector import MultiRobotVectorEnv
from modumorph.errors import ModumorphError
from modumorph.policies.actor_critic import ActorCritic
from modumorph.robots.suites import Suite
from modumorph.training.config import TrainConfig
from modumorph.training.gae import compute_gae
from modumorph.training.normalize import ObsNormalizer, RewardScaler
from modumorph.training.ppo import learning_rate, ppo_update
from modumorph.training.run_dir import RunDir

STATIC_KEYS = ("context", "limb_mask", "action_mask")


@dataclass
class TrainResult:
    iterations: int
    env_steps: int
    interrupted: bool
    mean_returns: list[float] = field(default_factory=list)


class _Stop:
    """Turns SIGTERM into the same clean stop as Ctrl-C."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        def handler(signum, frame):
            self.requested = True
            raise KeyboardInterrupt

        try:
            self._old = signal.signal(signal.SIGTERM, handler)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


class Trainer:
    def __init__(self, cfg: TrainConfig, suite: Suite, run: RunDir, progress: bool = True):
        self.cfg, self.suite, self.run, self.progress = cfg, suite, run, progress
        ppo = cfg.ppo
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.policy = ActorCritic(cfg.policy)
        self.optimizer = torch.optim.Adam(
            [p for p in self.policy.parameters() if p.requires_grad],
            lr=ppo.lr,
            eps=ppo.adam_eps,
            weight_decay=ppo.weight_decay,
        )
        self.obs_norm = ObsNormalizer(cfg.num_tokens, cfg.policy.obs_dim, clip=ppo.obs_clip)
        self.reward_scaler = RewardScaler(ppo.num_envs, ppo.gamma, clip=ppo.reward_clip)
        env_cfg = EnvConfig(num_tokens=cfg.num_tokens)
        make_env, num_robots = suite_env_factory(suite, cfg.task, env_cfg)
        self.envs = MultiRobotVectorEnv(
            make_env,
            num_robots,
            ppo.num_envs,
            cfg.sampler,
            num_workers=0 if cfg.deterministic else cfg.workers,
            seed=cfg.seed,
        )
        self.iteration = 0
        self.env_steps = 0
        self.episode_returns: list[float] = []
        self.episode_lengths: list[int] = []
        self._robot_iter: dict[int, list[tuple[float, int]]] = {}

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
            "obs_norm": self.obs_norm.state_dict(),
            "reward_scaler": self.reward_scaler.state_dict(),
            "sampler": self.envs.sampler.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "generator": self.generator.get_state(),
            "episode_returns": list(self.episode_returns[-1000:]),
        }

    def load_state_dict(self, state: dict) -> None:
        for key, expected in (("method", self.cfg.method), ("task", self.cfg.task)):
            if state.get(key) != expected:
                raise ModumorphError(
                    f"checkpoint is for {key} '{state.get(key)}', this run is '{expected}'"
                )
        if list(state.get("robots", [])) != list(self.suite.names):
            raise ModumorphError("checkpoint was trained on a different robot suite")
        try:
            self.policy.load_state_dict(state["model"])
        except RuntimeError as exc:
            first = str(exc).splitlines()[0]
            raise ModumorphError(f"checkpoint does not fit this model ({first})") from None
        self.optimizer.load_state_dict(state["optimizer"])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.reward_scaler.load_state_dict(state["reward_scaler"])
        self.envs.sampler.load_state_dict(state["sampler"])
        torch.set_rng_state(state["torch_rng"])
        self.generator.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        self.env_steps = int(state["env_steps"])
        self.episode_returns = list(state.get("episode_returns", []))

    def save(self) -> Path:
        return self.run.save_checkpoint(self.state_dict())

    # -- observations ---------------------------------------------------------------------------
    def _torch_obs(self, obs: dict[str, np.ndarray], update: bool) -> dict[str, torch.Tensor]:
        proprio, mask = obs["proprioceptive"], obs["limb_mask"]
        if update:
            self.obs_norm.update(proprio, mask)
        out = {"proprioceptive": torch.from_numpy(self.obs_norm.normalize(proprio, mask))}
        for key in STATIC_KEYS:
            out[key] = torch.from_numpy(np.ascontiguousarray(obs[key]))
        if "height_map" in obs:
            out["height_map"] = torch.from_numpy(np.ascontiguousarray(obs["height_map"]))
        return out

    def _reset_envs(self) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        seed = self.cfg.seed + 7919 * self.iteration if self.cfg.deterministic else None
        if seed is None and self.iteration == 0:
            seed = self.cfg.seed
        obs, info = self.envs.reset(seed=seed)
        self.reward_scaler.returns[:] = 0.0
        return self._torch_obs(obs, update=True), torch.as_tensor(info["robot_id"])

    # -- one iteration --------------------------------------------------------------------------
    def _collect(self, obs, robot_ids):
        cfg, ppo = self.cfg, self.cfg.ppo
        T, N = ppo.rollout_steps, ppo.num_envs
        buf_obs = {k: torch.zeros((T, *v.shape), dtype=v.dtype) for k, v in obs.items()}
        actions = torch.zeros((T, N, cfg.num_tokens, 2))
        log_probs, values = torch.zeros(T, N), torch.zeros(T, N)
        rewards = np.zeros((T, N), np.float32)
        term, trunc = np.zeros((T, N), bool), np.zeros((T, N), bool)
        final_values = np.zeros((T, N), np.float32)
        rids = torch.zeros((T, N), dtype=torch.long)
        seeds = torch.zeros((T, N), dtype=torch.long)
        t_sim = t_inf = 0.0
        # Act in the same mode as the update: with dropout, sample the rollout through it
        # (and, by default, replay each sample's mask in the update via its seed).
        dropout = cfg.policy.embed_dropout > 0
        self.policy.train(dropout)
        # Rollout batches are tiny: one inference thread is faster than several (thread
        # start-up dominates) and leaves the other cores to the env workers.
        update_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        for t in range(T):
            t0 = time.perf_counter()
            step_seeds = None
            if dropout and ppo.consistent_dropout:
                step_seeds = torch.randint(0, 2**31 - 1, (N,), generator=self.generator)
                seeds[t] = step_seeds
            with torch.inference_mode():
                action, log_prob, value = self.policy.act(obs, robot_ids, dropout_seeds=step_seeds)
            t1 = time.perf_counter()
            next_obs, reward, terminated, truncated, infos = self.envs.step(action.numpy())
            t2 = time.perf_counter()
            for key, value_t in obs.items():
                buf_obs[key][t] = value_t
            actions[t], log_probs[t], values[t], rids[t] = action, log_prob, value, robot_ids
            term[t], trunc[t] = terminated, truncated & ~terminated
            if trunc[t].any() and ppo.bootstrap_truncated:
                final_values[t] = self._final_values(infos, trunc[t])
            rewards[t] = self.reward_scaler(reward.astype(np.float64), terminated | truncated)
            self._record_episodes(infos)
            obs = self._torch_obs(next_obs, update=True)
            robot_ids = torch.as_tensor(infos["robot_id"])
            t_sim += t2 - t1
            t_inf += t1 - t0 + (time.perf_counter() - t2)
        self.policy.eval()  # bootstrap values without dropout noise
        with torch.inference_mode():
            last_values = self.policy.value(obs, robot_ids).numpy()
        torch.set_num_threads(update_threads)
        adv, ret = compute_gae(
            rewards, values.numpy(), term, trunc, final_values, last_values,
            ppo.gamma, ppo.gae_lambda, ppo.bootstrap_truncated,
        )  # fmt: skip
        adv = (adv - adv.mean()) / (adv.std() + 1e-5)  # buffer-wide, as the reference
        batch = {
            "obs": {k: v.reshape(T * N, *v.shape[2:]) for k, v in buf_obs.items()},
            "actions": actions.reshape(T * N, cfg.num_tokens, 2),
            "log_probs": log_probs.reshape(-1),
            "values": values.reshape(-1),
            "advantages": torch.from_numpy(adv.reshape(-1)),
            "returns": torch.from_numpy(ret.reshape(-1)),
            "robot_ids": rids.reshape(-1),
        }
        if dropout and ppo.consistent_dropout:
            batch["dropout_seeds"] = seeds.reshape(-1)
        return obs, robot_ids, batch, t_sim, t_inf

    def _final_values(self, infos: dict, rows: np.ndarray) -> np.ndarray:
        """V(true final observation) of the envs whose episode was truncated this step."""
        idx = np.flatnonzero(rows)
        final = {k: v[idx] for k, v in infos["final_obs"].items()}
        tobs = self._torch_obs(final, update=False)
        finished_robot = torch.as_tensor(infos["episode"]["robot_id"][idx])
        out = np.zeros(len(rows), np.float32)
        training = self.policy.training
        self.policy.eval()  # bootstrap values without dropout noise
        with torch.inference_mode():
            out[idx] = self.policy.value(tobs, finished_robot).numpy()
        self.policy.train(training)
        return out

    def _record_episodes(self, infos: dict) -> None:
        if "_episode" not in infos:
            return
        ep = infos["episode"]
        for i in np.flatnonzero(infos["_episode"]):
            r, length, rid = float(ep["r"][i]), int(ep["l"][i]), int(ep["robot_id"][i])
            self.episode_returns.append(r)
            self.episode_lengths.append(length)
            self._robot_iter.setdefault(rid, []).append((r, length))

    def _robot_summary(self) -> dict:
        """Per-robot mean return and length of this iteration's finished episodes."""
        names = self.suite.names
        out = {
            names[rid]: [float(np.mean([r for r, _ in eps])), float(np.mean([n for _, n in eps]))]
            for rid, eps in sorted(self._robot_iter.items())
        }
        self._robot_iter = {}
        return out

    # -- the run --------------------------------------------------------------------------------
    def train(self) -> TrainResult:
        cfg = self.cfg
        total = cfg.iterations
        interrupted = False
        bar = _progress(total, self.iteration, enabled=self.progress)
        curve: list[float] = []
        # The state after the last completed update; an interruption saves this, never a
        # half-collected or half-updated state.
        snapshot = copy.deepcopy(self.state_dict())
        obs = robot_ids = None
        try:
            with _Stop():
                while self.iteration < total:
                    boundary = cfg.deterministic and self.iteration % cfg.checkpoint_every == 0
                    if obs is None or boundary:
                        obs, robot_ids = self._reset_envs()
                    row = self._iteration(obs, robot_ids, total)
                    snapshot = copy.deepcopy(self.state_dict())
                    obs, robot_ids = row.pop("_obs"), row.pop("_robot_ids")
                    curve.append(row["mean_return"])
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(
                            steps_s=f"{row['steps_per_s']:.0f}", ret=f"{row['mean_return']:.1f}"
                        )
                    if self.iteration % cfg.checkpoint_every == 0 or self.iteration == total:
                        self.save()
        except KeyboardInterrupt:
            interrupted = True
            self.run.save_checkpoint(snapshot)
            self.iteration, self.env_steps = snapshot["iteration"], snapshot["env_steps"]
        finally:
            if bar is not None:
                bar.close()
            self.envs.close()
            self.run.logger.close()
        return TrainResult(self.iteration, self.env_steps, interrupted, curve)

    def _iteration(self, obs, robot_ids, total: int) -> dict:
        cfg = self.cfg
        lr = learning_rate(cfg.ppo, self.iteration, total)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        start = time.perf_counter()
        n_before = len(self.episode_returns)
        n_len_before = len(self.episode_lengths)
        obs, robot_ids, batch, t_sim, t_inf = self._collect(obs, robot_ids)
        t0 = time.perf_counter()
        stats = ppo_update(self.policy, self.optimizer, batch, cfg.ppo, self.generator, cfg.bf16)
        self.policy.clear_cache()
        t_upd = time.perf_counter() - t0
        self.envs.end_iteration()
        self.iteration += 1
        self.env_steps += cfg.ppo.batch_size
        elapsed = time.perf_counter() - start
        recent = self.episode_returns[n_before:]  # NaN below when no episode finished
        values, returns = batch["values"].numpy(), batch["returns"].numpy()
        var = float(np.var(returns))
        row = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "mean_return": float(np.mean(recent)) if recent else float("nan"),
            "mean_length": float(np.mean(self.episode_lengths[n_len_before:]))
            if len(self.episode_lengths) > n_len_before
            else float("nan"),
            "episodes": len(self.episode_returns) - n_before,
            "lr": lr,
            "explained_variance": float(1 - np.var(returns - values) / var) if var > 0 else 0.0,
            **stats.as_row(),
            "steps_per_s": cfg.ppo.batch_size / elapsed,
            "time_sim": t_sim,
            "time_inference": t_inf,
            "time_update": t_upd,
        }
        extras = {"ratio_hist": stats.ratio_hist, "robots": self._robot_summary(),
                  "sampler_p": self.envs.sampler.probabilities()}  # fmt: skip
        self.run.logger.log(row, extras)
        # Keep the episode history bounded (the checkpoint stores the last 1000 returns).
        del self.episode_returns[: max(0, len(self.episode_returns) - 1000)]
        del self.episode_lengths[: max(0, len(self.episode_lengths) - 1000)]
        row["_obs"], row["_robot_ids"] = obs, robot_ids
        return row


def _progress(total: int, done: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="it", desc="train", dynamic_ncols=True)


def train(
    cfg: TrainConfig, run: RunDir, suite: Suite, resume: bool = False, progress: bool = True
) -> TrainResult:
    """Train (or resume from ``run``'s checkpoint) one run; returns when done or interrupted
    (checkpoint saved). The checkpoint is read before any env worker starts."""
    state = None
    if resume:
        state = run.latest_checkpoint()
        if state is None:
            raise ModumorphError(f"{run.path}: no checkpoint to resume from")
    trainer = Trainer(cfg, suite, run, progress=progress)
    if state is not None:
        try:
            trainer.load_state_dict(state)
        except BaseException:
            trainer.envs.close()  # a checkpoint that does not fit must not leave workers behind
            raise
    return trainer.train()
