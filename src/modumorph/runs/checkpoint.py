"""Atomic checkpoints that are loaded as data, never as code.

A checkpoint is written to a temporary file in the same directory, flushed and fsynced, then
moved over the old one with ``os.replace``: a crash or a kill at any moment leaves either the
previous or the new checkpoint, never a torn file. Loading uses ``torch.load(weights_only=True)``
so an untrusted file cannot run code; everything stored is tensors and plain containers
(numpy arrays are converted to tensors on the way in and back on the way out).
"""

from __future__ import annotations

import copy
import io
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modumorph.errors import ModumorphError
from modumorph.fileio import os_error_text

FORMAT_VERSION = 1


class CheckpointWriteError(ModumorphError):
    """A checkpoint could not be written (full disk, read-only folder); the file on disk,
    if any, is the previous checkpoint, untouched."""

    def __init__(self, path: Path, reason: str):
        self.path, self.reason = path, reason
        kept = "the previous checkpoint is kept" if path.is_file() else "no checkpoint was written"
        super().__init__(f"{path}: cannot write the checkpoint ({reason}); {kept}")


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
    """Write ``state`` atomically to ``path``.

    The checkpoint is serialised in memory first, so a failing write is a plain OSError
    (a full disk, a read-only folder) and not an error from inside the serialiser; the
    temporary file is removed whatever fails, so a full disk does not stay full, and the
    previous checkpoint is untouched. Failures are one-line errors naming the file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    payload = {"format_version": FORMAT_VERSION, **_to_storable(state)}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as fh:
            fh.write(buffer.getbuffer())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if not isinstance(exc, OSError):
            raise
        raise CheckpointWriteError(path, os_error_text(exc)) from None


def _load_problem(path: Path, exc: Exception) -> str:
    """One line saying why ``torch.load`` refused ``path``, with what the user needs: the
    blocked global of a file that would run code, or what the file is instead."""
    text = " ".join(str(exc).split())
    blocked = re.search(r"GLOBAL ([\w.]+)", text)
    if blocked:
        return (
            f"refusing to load: it asks for the Python object {blocked.group(1)}, and loading "
            "that could run arbitrary code (a checkpoint holds only tensors and plain data); "
            "load only checkpoints from a source you trust"
        )
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as err:
        return f"cannot read it ({err.strerror or err})"
    if not head.startswith((b"PK\x03\x04", b"\x80")):  # a zip (torch.save) or a pickle
        shown = head.decode("utf-8", "replace")
        return f"not a PyTorch checkpoint file (it starts with {shown!r})"
    return f"corrupt or truncated checkpoint ({text or type(exc).__name__})"


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint as data; a one-line error for a missing, corrupt or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise ModumorphError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise ModumorphError(f"{path}: {_load_problem(path, exc)}") from None
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise ModumorphError(f"{path}: not a modumorph checkpoint (format version mismatch)")
    return _from_storable(payload)


def weights_problem(expected: dict, weights) -> str | None:
    """Why ``weights`` (a state dict) does not fit a model whose state dict is ``expected``:
    the first missing, unexpected or mis-shaped key, by name; None when it fits."""
    if not isinstance(weights, dict):
        return "the 'model' entry is not a state dict"
    missing = [k for k in expected if k not in weights]
    unexpected = [k for k in weights if k not in expected]
    if missing:
        return f"parameter {missing[0]} is missing ({len(missing)} missing in all)"
    if unexpected:
        return f"unexpected parameter {unexpected[0]} ({len(unexpected)} in all)"
    for key, tensor in expected.items():
        got = weights[key]
        if not isinstance(got, torch.Tensor) or got.shape != tensor.shape:
            got_shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            return f"{key} has shape {got_shape}, the model has {tuple(tensor.shape)}"
    return None


def first_non_finite(tensors: dict) -> str | None:
    """The name of the first floating tensor (or array) in ``tensors`` (nested dicts allowed)
    holding a NaN or an infinity, as ``a.b``; None when every value is finite."""
    for key, value in tensors.items():
        if isinstance(value, dict):
            inner = first_non_finite(value)
            if inner is not None:
                return f"{key}.{inner}"
        elif isinstance(value, torch.Tensor) and value.is_floating_point():
            if not bool(torch.isfinite(value).all()):
                return str(key)
        elif isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.floating):
            if not np.isfinite(value).all():
                return str(key)
    return None
