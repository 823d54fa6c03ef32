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

Collectives are started asynchronously and waited for from Python, not inside the backend,
for three reasons: the deadline (``dist_timeout_s``) is the same on gloo and NCCL; a signal
(torchrun's SIGTERM when another rank died, SLURM's pre-emption) is handled while waiting,
so a rank stuck on a dead peer saves its state within ``signal_grace_s`` instead of being
killed with it; and a stuck NCCL kernel never blocks the Python thread, so the host-side
snapshot can still be written.
"""

from __future__ import annotations

import datetime
import os
import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from modumorph.errors import ConfigError, ModumorphError
from modumorph.runs.devices import env_int, local_rank_from_env, pick_device

# The process group's own timeout is a backstop behind ours: NCCL's watchdog tears the
# process down when it fires, so it must come after our deadline and the snapshot save.
_BACKSTOP_S = 300.0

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
    trainer has one code path. ``interrupted`` (set by the trainer) says whether a stop
    signal has arrived; a collective still waiting ``signal_grace_s`` after that gives up.
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")
    backend: str | None = None
    timeout_s: float = 1800.0
    signal_grace_s: float = 10.0
    interrupted: Callable[[], bool] | None = field(default=None, repr=False)
    broken: bool = False  # a collective failed: the group cannot be torn down politely
    ready: bool = False  # a collective has completed (NCCL's communicators exist)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    # -- running and waiting ----------------------------------------------------------------
    def run_collective(self, what: str, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except RuntimeError as exc:
            if not _is_comm_failure(exc):
                raise  # a real bug or an out-of-memory error, not a lost rank
            detail = _error_detail(exc)
            self.broken = True
            if not self.ready and _is_setup_error(detail):  # later: a GPU fault, a lost peer
                raise ModumorphError(
                    f"distributed: the {self.backend} backend refused {what} on rank "
                    f"{self.rank} ({detail}); one GPU per rank is needed"
                ) from None
            raise self._lost(what, detail) from None

    def _lost(self, what: str, reason: str) -> RankLostError:
        return RankLostError(
            f"distributed: rank {self.rank} of {self.world_size} lost the group during "
            f"{what} (another rank died or cannot be reached: {reason})"
        )

    def _collective(self, what: str, fn, *args, **kwargs) -> None:
        """Start ``fn`` asynchronously and wait for it (see the module docstring)."""
        self.wait_for(what, self.run_collective(what, fn, *args, async_op=True, **kwargs))

    def wait_for(self, what: str, work) -> None:
        start = time.monotonic()
        noticed: float | None = None  # when a stop signal was first seen in this wait
        pause = 0.0
        try:
            while not self.run_collective(what, work.is_completed):
                now = time.monotonic()
                if now - start > self.timeout_s:
                    raise self._lost(what, f"no answer within dist_timeout_s={self.timeout_s:g} s")
                if self.interrupted is not None and self.interrupted():
                    noticed = now if noticed is None else noticed
                    if now - noticed > self.signal_grace_s:
                        raise self._lost(
                            what,
                            f"asked to stop and still waiting after {self.signal_grace_s:g} s",
                        )
                time.sleep(pause)
                pause = min(2 * pause + 2e-5, 1e-3)
        except BaseException:
            # Whatever left the wait (a second Ctrl-C included), the work is still pending
            # in the backend: the group cannot be torn down without it.
            self.broken = True
            raise
        self.run_collective(what, work.wait)
        self.ready = True

    # -- collectives ----------------------------------------------------------------------------
    def mean(self, tensor: torch.Tensor, what: str = "all_reduce") -> torch.Tensor:
        """The mean of ``tensor`` over ranks (a new tensor on the tensor's device)."""
        if not self.enabled:
            return tensor
        out = tensor.detach().to(self.device, torch.float32, copy=True)
        self._collective(what, dist.all_reduce, out, op=dist.ReduceOp.SUM)
        return (out / self.world_size).to(tensor.device)

    def sum_array(self, values: np.ndarray, what: str) -> np.ndarray:
        """Elementwise float64 sum of a numpy array over ranks."""
        if not self.enabled:
            return np.asarray(values, dtype=np.float64)
        t = torch.as_tensor(np.asarray(values, dtype=np.float64), device=self.device)
        self._collective(what, dist.all_reduce, t, op=dist.ReduceOp.SUM)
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
        self._collective("the gradient all-reduce", dist.all_reduce, flat, op=dist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for p in params:
            n = p.numel()
            p.grad = flat[offset : offset + n].view_as(p).clone()
            offset += n

    def gather(self, obj: Any, what: str) -> list[Any]:
        """Every rank's ``obj`` (small picklable data from our own ranks), in rank order."""
        if not self.enabled:
            return [obj]
        data = self._bytes(pickle.dumps(obj))
        size = torch.tensor([data.numel()], dtype=torch.int64, device=self.device)
        sizes = [torch.zeros_like(size) for _ in range(self.world_size)]
        self._collective(what, dist.all_gather, sizes, size)
        lengths = [int(n) for n in torch.cat(sizes).cpu()]
        padded = torch.zeros(max(lengths), dtype=torch.uint8, device=self.device)
        padded[: data.numel()] = data
        parts = [torch.empty_like(padded) for _ in range(self.world_size)]
        self._collective(what, dist.all_gather, parts, padded)
        return [_unpickle(part[:n]) for part, n in zip(parts, lengths, strict=True)]

    def broadcast(self, obj: Any, what: str) -> Any:
        """Rank 0's ``obj`` on every rank."""
        if not self.enabled:
            return obj
        payload = pickle.dumps(obj) if self.is_main else b""
        size = torch.tensor([len(payload)], dtype=torch.int64, device=self.device)
        self._collective(what, dist.broadcast, size, src=0)
        if self.is_main:
            data = self._bytes(payload)
        else:
            data = torch.empty(int(size.cpu()), dtype=torch.uint8, device=self.device)
        self._collective(what, dist.broadcast, data, src=0)
        return obj if self.is_main else _unpickle(data)

    def broadcast_module(self, module: torch.nn.Module) -> None:
        """Make every rank's parameters and buffers rank 0's (start of a run, after resume)."""
        if not self.enabled:
            return
        what = "the parameter broadcast"
        with torch.no_grad():
            tensors = list(module.parameters()) + list(module.buffers())
            works = [self.run_collective(what, dist.broadcast, t.data, src=0, async_op=True)
                     for t in tensors]  # fmt: skip
            for work in works:
                self.wait_for(what, work)

    def _bytes(self, payload: bytes) -> torch.Tensor:
        """A pickle (never empty) as a uint8 tensor on the collectives' device."""
        return torch.frombuffer(bytearray(payload), dtype=torch.uint8).to(self.device)

    def close(self) -> None:
        """Leave the group. After a failed collective the backend may still be waiting on
        the lost peer in its own threads; nothing can release those, so the process must
        end with ``os._exit`` (``modumorph train`` does, after saving and reporting)."""
        if not (self.enabled and dist.is_initialized()) or self.broken:
            return
        try:
            dist.destroy_process_group()
        except (RuntimeError, dist.DistError):
            pass  # the group is already broken; the process exits anyway


def _unpickle(data: torch.Tensor) -> Any:
    return pickle.loads(data.cpu().numpy().tobytes())


def _error_detail(exc: BaseException) -> str:
    """The backend's first line and, for NCCL, its "Last error" line (where the cause is)."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    detail = lines[0][:200]
    for k, line in enumerate(lines[1:], start=1):
        if line.lower().startswith("last error"):
            cause = line.split(":", 1)[1].strip() if ":" in line else ""
            if not cause and k + 1 < len(lines):  # "Last error:" then the cause on its line
                cause = lines[k + 1]
            detail += f" / Last error: {cause[:200]}"
            break
    return detail


_SETUP_WORDS = ("invalid usage", "duplicate gpu", "invalid argument", "unhandled cuda error")


def _is_setup_error(detail: str) -> bool:
    """NCCL's words for a layout it refuses (two ranks on one GPU, ...), not a lost peer."""
    text = detail.lower()
    return any(word in text for word in _SETUP_WORDS)


_COMM_WORDS = ("gloo", "nccl", "connection", "timed out", "timeout", "socket", "peer", "closed")


def _is_comm_failure(exc: RuntimeError) -> bool:
    """A failing collective: the backend's own error types, or gloo's plain RuntimeErrors
    about connections and timeouts."""
    if isinstance(exc, dist.DistError):
        return True
    text = str(exc).lower()
    return any(word in text for word in _COMM_WORDS)


def init_distributed(device: str = "auto", timeout_s: float = 1800.0) -> DistContext:
    """Join the process group described by the environment (or run alone without one).

    ``timeout_s`` bounds every collective: a rank that dies makes the others fail with
    :class:`RankLostError` after at most this long (sooner when the backend sees the
    connection drop). The rendezvous and the backend's own timeout are ``timeout_s`` plus a
    backstop of 300 s (see ``_BACKSTOP_S``).
    """
    world = env_int("WORLD_SIZE", 1)
    rank = env_int("RANK", 0)
    local_rank = local_rank_from_env()
    known = next(
        (n for n in ("LOCAL_WORLD_SIZE", "SLURM_NTASKS_PER_NODE") if n in os.environ), None
    )
    local_world = env_int(known, world) if known else world  # for the threads per rank
    dev = pick_device(device, local_rank, world, local_world if known else None)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)  # pinned memory and NCCL use the current device
    if world <= 1:
        return DistContext(device=dev, timeout_s=timeout_s)
    if not 0 <= rank < world:
        raise ConfigError(f"environment variable RANK={rank}: expected 0 <= RANK < {world}")
    if "MASTER_ADDR" not in os.environ or "MASTER_PORT" not in os.environ:
        raise ConfigError(
            "distributed: WORLD_SIZE > 1 but MASTER_ADDR/MASTER_PORT are not set "
            "(launch with torchrun, or set them as SLURM scripts do)"
        )
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if backend == "nccl":
        # Errors are handled in Python (``wait_for``): NCCL's watchdog should abort the
        # communicator (so the pending work fails and ``wait_for`` raises), not end the process
        # before the state is saved (its default, 3).
        os.environ.setdefault("TORCH_NCCL_ASYNC_ERROR_HANDLING", "2")
    ctx = DistContext(rank, world, local_rank, local_world, dev, backend, timeout_s)
    ctx.run_collective(
        "the rendezvous",
        dist.init_process_group,
        backend=backend,
        rank=rank,
        world_size=world,
        timeout=datetime.timedelta(seconds=timeout_s + _BACKSTOP_S),
    )
    return ctx
