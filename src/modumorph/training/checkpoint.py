"""Atomic checkpoints that are loaded as data, never as code.

A checkpoint is written to a temporary file in the same directory, flushed and fsynced, then
moved over the old one with ``os.replace``: a crash or a kill at any moment leaves either the
previous or the new checkpoint, never a torn file. Loading uses ``torch.load(weights_only=True)``
so an untrusted file cannot run code; everything stored is tensors and plain containers
(numpy arrays are converted to tensors on the way in and back on the way out).
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modumorph.errors import ModumorphError

FORMAT_VERSION = 1


def host_copy(obj: Any) -> Any:
    """A deep copy with every tensor copied to the CPU (``copy.deepcopy`` would keep a GPU
    tensor on its GPU)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().to("cpu", copy=True)
    if isinstance(obj, np.ndarray):
        return obj.copy()
    if isinstance(obj, dict):
        return {k: host_copy(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(host_copy(v) for v in obj)
    return copy.deepcopy(obj)


def _to_storable(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()  # a checkpoint loads anywhere, with or without a GPU
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": torch.from_numpy(np.ascontiguousarray(obj))}
    if isinstance(obj, dict):
        return {k: _to_storable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_to_storable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _from_storable(obj: Any) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__ndarray__"}:
            return obj["__ndarray__"].numpy()
        return {k: _from_storable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_storable(v) for v in obj]
    return obj


def save_checkpoint(state: dict, path: str | Path) -> None:
    """Write ``state`` atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    payload = {"format_version": FORMAT_VERSION, **_to_storable(state)}
    with open(tmp, "wb") as fh:
        torch.save(payload, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint as data; a one-line error for a missing or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise ModumorphError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise ModumorphError(f"{path}: corrupt or unreadable checkpoint ({first})") from None
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise ModumorphError(f"{path}: not a modumorph checkpoint (format version mismatch)")
    return _from_storable(payload)
