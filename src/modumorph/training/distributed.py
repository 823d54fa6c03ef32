"""Data-parallel PPO across processes and machines with ``torch.distributed``.

The scheme is the field's usual one (rsl_rl, IsaacLab, mjlab): every rank runs its own vector
env over its own shard of the robots and its own copy of the policy; after each backward pass
the gradients are averaged with one ``all_reduce`` over a flat buffer, so all ranks take the
same optimiser step and their parameters stay identical. Everything else that must agree is
merged explicitly (see :mod:`modumorph.training.trainer`): the KL early-stopping decision, the
advantage statistics, the observation and return statistics, the robot sampler's episode
statistics and the logged episode returns.

The process group comes from the environment that ``torchrun`` (or SLURM with ``srun``
setting the same variables) provides: ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR``, ``MASTER_PORT``. The backend is NCCL when the learner is on a GPU and gloo
on CPUs. Every collective has a timeout, and a failing collective (a rank that died, a
network that broke) is turned into :class:`RankLostError`, a one-line error, instead of a
hang or a traceback from inside the backend.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from modumorph.errors import ConfigError, ModumorphError

__all__ = ["DistContext", "RankLostError", "init_distributed", "rank_seed"]


class RankLostError(ModumorphError):
    """A collective failed or timed out: another rank died or cannot be reached."""


def rank_seed(seed: int, rank: int, iteration: int = 0) -> int:
    """An independent 31-bit seed for ``rank`` (and, after a resume, for the iteration)."""
    state = np.random.SeedSequence([int(seed), int(rank), int(iteration)]).generate_state(1)
    return int(state[0] & 0x7FFFFFFF)


@dataclass
class DistContext:
    """Where this process stands in the group, and the collectives the trainer uses.

    A single-process run has ``world_size == 1`` and every method is the identity, so the
    trainer has one code path.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    # -- collectives ----------------------------------------------------------------------------
    def _run(self, what: str, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except RuntimeError as exc:
            if not _is_comm_failure(exc):
                raise  # a real bug or an out-of-memory error, not a lost rank
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
            raise RankLostError(
                f"distributed: rank {self.rank} of {self.world_size} lost the group during "
                f"{what} (another rank died or cannot be reached: {first})"
            ) from None

    def mean(self, tensor: torch.Tensor, what: str = "all_reduce") -> torch.Tensor:
        """The mean of ``tensor`` over ranks (a new tensor on the tensor's device)."""
        if not self.enabled:
            return tensor
        out = tensor.detach().to(self.device, torch.float32, copy=True)
        self._run(what, dist.all_reduce, out, op=dist.ReduceOp.SUM)
        return (out / self.world_size).to(tensor.device)

    def sum_array(self, values: np.ndarray, what: str) -> np.ndarray:
        """Elementwise float64 sum of a numpy array over ranks."""
        if not self.enabled:
            return np.asarray(values, dtype=np.float64)
        t = torch.as_tensor(np.asarray(values, dtype=np.float64), device=self.device)
        self._run(what, dist.all_reduce, t, op=dist.ReduceOp.SUM)
        return t.cpu().numpy()

    def average_gradients(self, params: list[torch.nn.Parameter]) -> None:
        """Average ``.grad`` over ranks with one all-reduce of a flat buffer.

        A parameter without a gradient on this rank contributes zeros (and gets the others'
        average), so every rank calls the collective with the same buffer size.
        """
        if not self.enabled:
            return
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        self._run("the gradient all-reduce", dist.all_reduce, flat, op=dist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for p in params:
            n = p.numel()
            p.grad = flat[offset : offset + n].view_as(p).clone()
            offset += n

    def gather(self, obj: Any, what: str) -> list[Any]:
        """Every rank's ``obj`` (small picklable data), in rank order, on every rank."""
        if not self.enabled:
            return [obj]
        out: list[Any] = [None] * self.world_size
        self._run(what, dist.all_gather_object, out, obj)
        return out

    def broadcast(self, obj: Any, what: str) -> Any:
        """Rank 0's ``obj`` on every rank."""
        if not self.enabled:
            return obj
        box = [obj if self.is_main else None]
        self._run(what, dist.broadcast_object_list, box, src=0)
        return box[0]

    def broadcast_module(self, module: torch.nn.Module) -> None:
        """Make every rank's parameters and buffers rank 0's (start of a run, after resume)."""
        if not self.enabled:
            return
        with torch.no_grad():
            for t in list(module.parameters()) + list(module.buffers()):
                self._run("the parameter broadcast", dist.broadcast, t.data, src=0)

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            try:
                dist.destroy_process_group()
            except (RuntimeError, dist.DistError):
                pass  # the group is already broken; the process exits anyway


_COMM_WORDS = ("gloo", "nccl", "connection", "timed out", "timeout", "socket", "peer", "closed")


def _is_comm_failure(exc: RuntimeError) -> bool:
    """A failing collective: the backend's own error types, or gloo's plain RuntimeErrors
    about connections and timeouts."""
    if isinstance(exc, dist.DistError):
        return True
    text = str(exc).lower()
    return any(word in text for word in _COMM_WORDS)


def pick_device(requested: str, local_rank: int) -> torch.device:
    """``auto``: this rank's GPU when CUDA is present, else the CPU."""
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested == "cpu":
        return torch.device("cpu")
    if requested.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"device: '{requested}' requested but CUDA is not available")
        index = local_rank if requested == "cuda" else torch.device(requested).index
        return torch.device("cuda", index % torch.cuda.device_count())
    raise ConfigError(f"device: expected auto, cpu, cuda or cuda:N, got {requested!r}")


def _env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(
            f"environment variable {name}: expected an integer, got {raw!r}"
        ) from None


def init_distributed(device: str = "auto", timeout_s: float = 1800.0) -> DistContext:
    """Join the process group described by the environment (or run alone without one).

    ``timeout_s`` bounds every collective, including the rendezvous: a rank that never
    arrives or dies makes the others fail with :class:`RankLostError` after at most this
    long (sooner when the backend sees the connection drop).
    """
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    local_world = _env_int("LOCAL_WORLD_SIZE", _env_int("SLURM_NTASKS_PER_NODE", world))
    dev = pick_device(device, local_rank)
    if world <= 1:
        return DistContext(device=dev)
    if not 0 <= rank < world:
        raise ConfigError(f"environment variable RANK={rank}: expected 0 <= RANK < {world}")
    if "MASTER_ADDR" not in os.environ or "MASTER_PORT" not in os.environ:
        raise ConfigError(
            "distributed: WORLD_SIZE > 1 but MASTER_ADDR/MASTER_PORT are not set "
            "(launch with torchrun, or set them as SLURM scripts do)"
        )
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
        # Collectives block until done or timed out and then raise here, inside
        # ``_run``, instead of failing later at some unrelated synchronisation point.
        os.environ.setdefault("TORCH_NCCL_BLOCKING_WAIT", "1")
    ctx = DistContext(rank, world, local_rank, local_world, dev, backend)
    ctx._run(
        "the rendezvous",
        dist.init_process_group,
        backend=backend,
        rank=rank,
        world_size=world,
        timeout=datetime.timedelta(seconds=timeout_s),
    )
    return ctx
