"""Atomic file writes and output folders, shared by every package that writes files users keep.

A file is written to a temporary sibling, flushed and fsynced, made world-readable (mkstemp
creates owner-only files; suites and results are meant to be shared) and renamed over the
target, so a crash or kill leaves the old file or the new one, never a torn one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from modumorph.errors import ModumorphError


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:  # name the file the user asked for, not the temporary one
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename in (None, tmp):
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise


def os_error_text(exc: OSError) -> str:
    """``strerror`` of an OSError (e.g. 'No space left on device'), else its text."""
    return exc.strerror or str(exc) or type(exc).__name__


def make_folder(path: str | Path, label: str, what: str) -> Path:
    """Create the folder ``path`` (with its parents) or raise a one-line error that starts
    with ``label`` and calls the folder ``what`` (e.g. "the run directory")."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ModumorphError(f"{label}: exists and is not a folder ({what} is a folder)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ModumorphError(f"{label}: cannot create {what} ({os_error_text(exc)})") from None
    return path
