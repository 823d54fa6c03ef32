"""Which device this process trains on, read from the launcher's environment, and what its
CPU is.

Below the training code because the saved config resolves ``precision=auto`` with it (bf16
only where the learner's device runs it natively) without starting any distributed machinery.
The CPU facts live here once, for that choice and for every record that says where a number
came from (the study's run records, the benchmarks).
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

from modumorph.errors import ConfigError


def pick_device(
    requested: str, local_rank: int, world_size: int = 1, local_world_size: int | None = 1
) -> torch.device:
    """``auto``: this rank's GPU (``cuda:LOCAL_RANK``) when CUDA is present, else the CPU.

    Several ranks must not share a GPU (NCCL refuses it), so with several ranks the GPU is
    always the local rank's, and a node with more ranks than GPUs is an error (when the
    ranks per node are known: ``local_world_size`` None skips the check and leaves it to
    NCCL). One visible GPU per process (SLURM's per-task binding) is the exception: every
    rank takes cuda:0.
    """
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested == "cpu":
        return torch.device("cpu")
    if not requested.startswith("cuda"):
        raise ConfigError(f"device: expected auto, cpu, cuda or cuda:N, got {requested!r}")
    if not torch.cuda.is_available():
        raise ConfigError(f"device: '{requested}' requested but CUDA is not available")
    count = torch.cuda.device_count()
    if requested != "cuda":
        try:
            index = torch.device(requested).index
        except RuntimeError:
            raise ConfigError(f"device: expected cuda or cuda:N, got {requested!r}") from None
        if world_size > 1:
            raise ConfigError(
                f"device: {requested} would put every rank on one GPU; in a distributed run "
                "use device=cuda (or auto), each rank takes cuda:LOCAL_RANK"
            )
        if index is None or not 0 <= index < count:
            raise ConfigError(f"device: {requested} requested but there are {count} GPUs")
        return torch.device("cuda", index)
    if count > 1 and local_world_size is not None and local_world_size > count:
        raise ConfigError(
            f"device: {local_world_size} ranks on this node but {count} GPUs; start at most "
            f"one rank per GPU (--nproc-per-node {count}) or train on CPUs with device=cpu"
        )
    return torch.device("cuda", local_rank % count)


def env_int(name: str, default: int) -> int:
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        return int(raw)
    except ValueError:
        raise ConfigError(
            f"environment variable {name}: expected an integer, got {raw!r}"
        ) from None


def local_rank_from_env() -> int:
    """This process's rank on its node: torchrun's ``LOCAL_RANK``, else SLURM's
    ``SLURM_LOCALID``, else 0."""
    return env_int("LOCAL_RANK", env_int("SLURM_LOCALID", 0))


# The instruction sets that decide a CPU learner's speed: bfloat16 is native only with
# AVX512-BF16 or AMX, and the cpu preset turns bf16 on only there.
SIMD_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile")


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux; what ``platform`` says elsewhere)."""
    for line in _cpuinfo().splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name":
            return value.strip()
    return platform.processor() or platform.machine() or "unknown"


def cpu_flag_set() -> frozenset[str]:
    """Every flag ``/proc/cpuinfo`` lists (empty where there is none)."""
    flags: set[str] = set()
    for line in _cpuinfo().splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            flags.update(value.split())
    return frozenset(flags)


def cpu_simd_flags() -> list[str]:
    """Which of :data:`SIMD_FLAGS` this CPU has, in that order."""
    flags = cpu_flag_set()
    return [f for f in SIMD_FLAGS if f in flags]
