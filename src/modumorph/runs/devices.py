"""Which device this process trains on, read from the launcher's environment.

Below the training code because the saved config resolves ``precision=auto`` with it (bf16
only where the learner's device runs it natively) without starting any distributed machinery.
"""

from __future__ import annotations

import os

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
