"""How much memory a training run will hold, estimated before anything is written.

Why: a size typo (``ppo.num_envs=200000``, ``ppo.rollout_steps=10000000``) otherwise costs a
run directory and minutes of swapping before the kernel's OOM killer or a bare allocator
error ends the run. :func:`check_memory` turns such a configuration into one line naming the
setting, what it sizes and how much memory it needs against what the machine has, and warns
when a run will take more than half of it. docs/resources.md lists what is counted.

The parts, per training process (a distributed run has one per local rank):

* the rollout: ``ppo.rollout_steps x ppo.num_envs`` samples of observations, actions and the
  per-step scalars, plus the advantage estimate's float64 temporaries;
* the env workers' shared step buffers, one ``(num_envs, ...)`` array per observation part;
* the env objects: each worker keeps one compiled env per env slot and per robot it has run
  (:class:`~modumorph.envs.vector_worker._EnvPool`), at a per-task size measured on the
  unimal-100 robots plus what the allocator keeps of each compile, and each worker
  process's own interpreter and libraries;
* the learner: its interpreter and libraries, the parameters, gradients and Adam moments;
* the update's activations at ``ppo.minibatch_size``: the tensors one forward of the real
  policy saves for backward, measured on two small synthetic batches and scaled linearly,
  times the backward's transient buffers (:data:`ACTIVATION_PEAK`), plus the minibatch copy.

The zero-shot evaluation that follows training runs its own envs in the same process; its
estimate is the learner's part plus its workers and envs, and the run's peak is the larger of
the two phases. The estimate is of the host's memory; a CUDA learner's tensors are on the GPU.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from modumorph.envs.tasks import make_task, observation_space
from modumorph.errors import ConfigError
from modumorph.runs.train_config import TrainConfig

# Resident memory of one UnimalEnv object of its own (compiled model, data, the touched part
# of its arena; the height field of vt and obstacles), built, reset and stepped: the mean over
# the 100 unimal-100 training robots, with glibc's mmap threshold fixed so that freed memory
# goes back. With the default, adaptive threshold glibc's heap also keeps part of each
# compile's temporaries: between 1.2 and 3.0 MB more per env built, counted as ENV_HEAP_SLACK.
ENV_OWN_BYTES = {"ft": 0.8e6, "incline": 0.8e6, "exploration": 0.8e6, "vt": 5.9e6,
                 "obstacles": 5.6e6}  # fmt: skip
ENV_HEAP_SLACK = 3.0e6
ENV_BYTES = {task: own + ENV_HEAP_SLACK for task, own in ENV_OWN_BYTES.items()}
WORKER_BYTES = 60e6  # an env worker process before its envs (interpreter, numpy, MuJoCo)
# The training process before its run-sized tensors: the interpreter, torch, MuJoCo and the
# metrics writers loaded, the thread pools and the kernels of the first update (smoke preset).
LEARNER_BYTES = 450e6
ACTIVATION_PEAK = 1.15  # peak of one PPO minibatch step / the tensors saved for backward
EVAL_BLOCK = 32  # envs run together per robot in the evaluation (EvalProtocol.envs_per_robot)
WARN_FRACTION = 0.5  # warn above this share of the available memory


@dataclass(frozen=True)
class Part:
    """One thing a run holds: the setting that sizes it, what it is, its bytes."""

    field: str
    what: str
    nbytes: float


@dataclass(frozen=True)
class MemoryEstimate:
    """The parts held while training and while evaluating after it (bytes, this machine)."""

    train: tuple[Part, ...]
    evaluation: tuple[Part, ...]

    @property
    def peak_phase(self) -> tuple[Part, ...]:
        return max(self.train, self.evaluation, key=lambda parts: sum(p.nbytes for p in parts))

    @property
    def peak(self) -> float:
        return sum(p.nbytes for p in self.peak_phase)

    @property
    def largest(self) -> Part:
        return max(self.peak_phase, key=lambda p: p.nbytes)

    def part(self, what_prefix: str) -> Part:
        """The training part whose description starts with ``what_prefix``."""
        return next(p for p in self.train if p.what.startswith(what_prefix))


def gb(nbytes: float) -> str:
    """Bytes as decimal gigabytes, with a sensible number of digits."""
    value = nbytes / 1e9
    return f"{value:.0f} GB" if value >= 100 else f"{value:.1f} GB" if value >= 1 else (
        f"{value:.2f} GB")  # fmt: skip


def observation_bytes(num_tokens: int, task: str) -> int:
    """Bytes of one env's observation (every part the policy takes, as the env gives it)."""
    space = observation_space(num_tokens, make_task(task).uses_height_map)
    return sum(int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize for s in space.spaces.values())


def shared_buffer_bytes(num_envs: int, num_tokens: int, task: str) -> int:
    """The vector env's shared step buffer: observations, actions, rewards and end flags of
    every env, each array 64-byte aligned (:class:`~modumorph.envs.vector_shared._Layout`)."""
    space = observation_space(num_tokens, make_task(task).uses_height_map)
    sizes = [int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize for s in space.spaces.values()]
    sizes += [num_tokens * 2 * 4, 4, 1, 1]  # action (float32), reward, terminated, truncated
    return sum(-(-num_envs * size // 64) * 64 for size in sizes)


def rollout_bytes(steps: int, num_envs: int, cfg: TrainConfig) -> float:
    """The rollout storage of ``steps x num_envs`` samples with its returns: observations,
    actions (float32), log-probs, values, robot ids (int64), dropout seeds (int64, with
    consistent dropout), rewards, end flags, truncation values, advantages and returns, the
    normalised advantages, and the advantage estimate's float64 temporaries."""
    per_sample = observation_bytes(cfg.num_tokens, cfg.task) + cfg.num_tokens * 2 * 4
    per_sample += 4 + 4 + 8  # log_probs, values, robot_ids
    if cfg.policy.embed_dropout > 0 and cfg.ppo.consistent_dropout:
        per_sample += 8
    per_sample += 4 + 1 + 1 + 4  # rewards, terminated, truncated, final_values
    per_sample += 4 + 4 + 4  # advantages, returns, normalised advantages
    per_sample += 8 + 8 + 4 + 4  # compute_gae: float64 advantages and returns, values copy
    return float(steps) * num_envs * per_sample


def _saved_bytes(policy, robots, batch: int, height_map: bool, bf16: bool) -> int:
    """Bytes of the tensors one forward of ``policy``'s loss terms saves for backward (the
    parameters excluded), on ``batch`` synthetic samples spread over the robots."""
    gen = torch.Generator().manual_seed(0)
    ids = torch.arange(batch) % robots.num_robots
    obs = robots.observe(ids, gen, height_map=height_map)
    actions = torch.rand(batch, robots.limb_mask.shape[1], 2, generator=gen) * 2 - 1
    params = {p.untyped_storage().data_ptr() for p in policy.parameters()}
    saved: dict[int, int] = {}

    def pack(tensor):
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in params:
            saved[storage.data_ptr()] = storage.nbytes()
        return tensor

    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), autocast:
        policy.evaluate_actions(obs, actions, ids)
    return sum(saved.values())


def learner_bytes(cfg: TrainConfig, num_robots: int, minibatch: int) -> tuple[float, float]:
    """(the policy's parameters, gradients and Adam moments; the update's activations at
    ``minibatch`` samples), in bytes. Builds the real policy on the CPU and measures."""
    from modumorph.policies.actor_critic import ActorCritic
    from modumorph.policies.synthetic import random_robots

    with torch.random.fork_rng(devices=[]):
        policy = ActorCritic(cfg.policy)
        policy.train(cfg.policy.embed_dropout > 0)
        params = sum(p.numel() * p.element_size() for p in policy.parameters())
        robots = random_robots(
            max(1, num_robots), cfg.num_tokens, max_limbs=min(11, cfg.num_tokens),
            generator=torch.Generator().manual_seed(0),
        )  # fmt: skip
        height_map = cfg.policy.height_map is not None
        # Two batches that both hold every robot (node-wise work grows with the robots of a
        # minibatch, everything else with its samples); the minibatch itself when small.
        small = min(minibatch, max(32, min(num_robots, 128)))
        if minibatch <= 2 * small:
            saved = float(_saved_bytes(policy, robots, minibatch, height_map, cfg.bf16))
        else:
            a = _saved_bytes(policy, robots, small, height_map, cfg.bf16)
            b = _saved_bytes(policy, robots, 2 * small, height_map, cfg.bf16)
            saved = a + (b - a) / small * (minibatch - small)
    return 4.0 * params, ACTIVATION_PEAK * saved


def estimate_memory(
    cfg: TrainConfig,
    num_robots: int,
    world_size: int = 1,
    local_ranks: int = 1,
    measure: bool = True,
) -> MemoryEstimate:
    """What a run of ``cfg`` on ``num_robots`` robots holds on this machine, where
    ``local_ranks`` of its ``world_size`` training processes run. ``measure=False`` leaves
    out the policy's parameters and activations (nothing is built): a lower bound."""
    if cfg.task not in ENV_BYTES:
        raise ConfigError(f"unknown task {cfg.task!r}")
    ppo, ranks = cfg.ppo, max(1, local_ranks)
    split = world_size if cfg.global_batch and world_size > 1 else 1
    n, minibatch = max(1, ppo.num_envs // split), max(1, ppo.minibatch_size // split)
    workers = 0 if cfg.deterministic else min(cfg.workers, n)
    slots = -(-n // max(1, workers))
    # Per worker: an env per slot, and per robot it has run one kept for the next episode.
    envs = max(1, workers) * min(slots * num_robots, slots + num_robots)
    env_bytes = ENV_BYTES[cfg.task]
    params, activations = learner_bytes(cfg, num_robots, minibatch) if measure else (0, 0)
    per_sample = rollout_bytes(1, 1, cfg)
    each = "" if ranks == 1 else f" ({ranks} ranks on this machine)"
    learner = Part("policy_size", f"the learner process{each}",
                   ranks * (LEARNER_BYTES + params))  # fmt: skip
    train = (
        learner,
        Part(f"ppo.num_envs={ppo.num_envs} x ppo.rollout_steps={ppo.rollout_steps}",
             f"the rollout{each}", ranks * rollout_bytes(ppo.rollout_steps, n, cfg)),
        Part(f"ppo.minibatch_size={ppo.minibatch_size}", f"the update at this minibatch size{each}",
             ranks * (activations + minibatch * per_sample)),
        Part(f"ppo.num_envs={ppo.num_envs}", f"the shared step buffer{each}",
             ranks * shared_buffer_bytes(n, cfg.num_tokens, cfg.task)),
        Part(f"ppo.num_envs={ppo.num_envs}", f"the env pool ({ranks * envs} envs)", ranks * envs * env_bytes),
        Part(f"workers={cfg.workers}", f"the env workers ({ranks * workers} processes)",
             ranks * workers * WORKER_BYTES),
    )  # fmt: skip
    # The evaluation (rank 0 only): envs of one robot at a time, at most two per slot kept.
    eval_workers = 0 if cfg.deterministic else cfg.workers
    block = min(EVAL_BLOCK, cfg.eval_episodes)
    eval_slots = -(-block // max(1, eval_workers))
    eval_envs = max(1, min(eval_workers, block)) * min(2 * eval_slots, eval_slots + num_robots)
    evaluation = train[:3] + (
        Part(f"eval_episodes={cfg.eval_episodes}", f"the evaluation's env pool ({eval_envs} envs)",
             eval_envs * env_bytes),
        Part(f"workers={cfg.workers}", f"the evaluation's env workers ({eval_workers} processes)",
             min(eval_workers, block) * WORKER_BYTES),
    )  # fmt: skip
    if not cfg.eval_robots:
        evaluation = ()
    return MemoryEstimate(train, evaluation)


def available_memory() -> int | None:
    """Bytes this process may still use: the kernel's ``MemAvailable``, or less where a
    cgroup limit leaves less; None where neither can be read."""
    found = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text())
            found.append(max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return min(found) if found else None


def check_memory(
    cfg: TrainConfig, num_robots: int, available: int | None = None
) -> MemoryEstimate | None:
    """Refuse a run that cannot fit in the memory available (:class:`ConfigError` naming the
    setting that sizes its largest part); warn on stderr (rank 0) above half of it. The
    world is read from torchrun's ``WORLD_SIZE``/``LOCAL_WORLD_SIZE``."""
    available = available_memory() if available is None else available
    if available is None:
        return None
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    local = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)) or world)
    # A part that alone cannot fit is refused before the policy is built and measured.
    est = estimate_memory(cfg, num_robots, world, local, measure=False)
    if est.largest.nbytes <= available:
        est = estimate_memory(cfg, num_robots, world, local)
    big = est.largest
    if big.nbytes > available:
        raise ConfigError(f"{big.field}: {big.what} needs about {gb(big.nbytes)}, this machine "
                          f"has {gb(available)} available")  # fmt: skip
    if est.peak > available:
        raise ConfigError(f"{big.field}: {big.what} needs about {gb(big.nbytes)} and the run "
                          f"about {gb(est.peak)}, this machine has {gb(available)} available")  # fmt: skip
    if est.peak > WARN_FRACTION * available and int(os.environ.get("RANK", "0") or 0) == 0:
        print(f"modumorph: warning: the run needs about {gb(est.peak)} of memory, more than "
              f"half of the {gb(available)} available (largest: {big.what}, {gb(big.nbytes)}, "
              f"sized by {big.field})", file=sys.stderr)  # fmt: skip
    return est
