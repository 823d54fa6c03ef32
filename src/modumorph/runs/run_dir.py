"""A run directory: its config, checkpoint and logs, and the rules that protect it.

Layout: ``config.yaml`` (the resolved config), ``checkpoint.pt`` (latest, written atomically),
``metrics.csv`` / ``metrics.jsonl`` (one row per iteration), ``tb/`` (TensorBoard events),
``run.json`` (how the run was started, e.g. ``--no-eval``) and ``run.lock``.
A directory that already holds a run is never overwritten unless ``force=True``; resuming
requires the directory's own config.

One writer at a time: a process that creates or resumes a run holds an exclusive OS lock
(``flock``) on ``run.lock`` until it closes the run or ends. The kernel drops the lock when the
process dies, however it dies (``kill -9`` included), so a crashed run never stays locked, and a
second ``train --resume`` of a run that is still training is refused at once, naming the pid,
instead of interleaving its rows and checkpoints with the first one's. Readers (evaluation,
reports) do not take the lock.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import weakref
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.fileio import make_folder, os_error_text, write_text_atomic
from modumorph.runs.checkpoint import load_checkpoint, save_checkpoint
from modumorph.runs.logger import MetricsLogger
from modumorph.runs.train_config import TrainConfig, config_from_saved
from modumorph.typed_config import load_yaml, save_yaml

CONFIG = "config.yaml"
CHECKPOINT = "checkpoint.pt"
OPTIONS = "run.json"
LOCK = "run.lock"
STUDY_COMMITS = "study_commits.txt"  # the commit of each start or resume by the study driver
RUN_FILES = (CONFIG, CHECKPOINT, "metrics.csv", "metrics.jsonl", "tb", "evaluation", OPTIONS)

# Locks this process holds: {lock file: [fd, users]}. flock conflicts between two open files of
# one process too, so a second RunDir of the same run in this process shares the first one's
# lock instead of refusing itself (a test, or a command that reopens its own run).
_HELD: dict[str, list[int]] = {}


def _acquire(path: Path) -> str:
    """Lock ``path/run.lock`` for this process (or join this process's lock); returns its key."""
    lock = path / LOCK
    key = os.path.realpath(lock)
    if key in _HELD:
        _HELD[key][1] += 1
        return key
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise ModumorphError(f"{lock}: cannot create the run lock ({os_error_text(exc)})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = _read_pid(fd)
        os.close(fd)
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise ModumorphError(f"{lock}: cannot lock the run ({os_error_text(exc)})") from None
        who = f"process {holder}" if holder else "another process"
        raise ModumorphError(
            f"{path}: the run is in use by {who}; wait for it to finish or stop it first "
            "(one process writes a run at a time)"
        ) from None
    try:  # the pid, for the refusal message of the next process
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError:
        pass  # a full disk: the lock itself still holds
    _HELD[key] = [fd, 1]
    return key


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _release(key: str | None) -> None:
    held = _HELD.get(key) if key is not None else None
    if held is None:
        return
    held[1] -= 1
    if held[1] <= 0:
        del _HELD[key]
        os.close(held[0])  # closing the file drops the flock


class RunDir:
    def __init__(self, path: Path, logger: MetricsLogger | None, lock: str | None = None):
        self.path = path
        self.logger = logger
        self._lock = lock
        # A RunDir dropped without close() still gives its share of the lock back.
        self._finalizer = weakref.finalize(self, _release, lock) if lock else None

    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT

    def save_checkpoint(self, state: dict) -> Path:
        save_checkpoint(state, self.checkpoint_path)
        return self.checkpoint_path

    def latest_checkpoint(self) -> dict | None:
        if not self.checkpoint_path.is_file():
            return None
        return load_checkpoint(self.checkpoint_path)

    @property
    def options(self) -> dict:
        """How the run was started (``run.json``): e.g. ``{"no_eval": true}``; {} if absent."""
        file = self.path / OPTIONS
        try:
            data = json.loads(file.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise ModumorphError(f"{file}: unreadable run options ({exc})") from None
        if not isinstance(data, dict):
            raise ModumorphError(f"{file}: run options must be a JSON object")
        return data

    def hold(self) -> RunDir:
        """A second handle on this run's lock (no logger), for a caller that must keep the
        run locked after the trainer has closed it (the command, through the evaluation)."""
        return RunDir(self.path, None, _acquire(self.path) if self._lock else None)

    def close(self) -> None:
        """Close the logs and give this handle's share of the lock back (idempotent)."""
        if self.logger is not None:
            self.logger.close()
        if self._finalizer is not None:
            self._finalizer()

    # -- opening --------------------------------------------------------------------------------
    @classmethod
    def create(
        cls, path: str | Path, cfg: TrainConfig, force: bool = False, options: dict | None = None
    ) -> RunDir:
        """A new run in ``path``; refuses a directory holding another run unless ``force``,
        and a run another process is writing even with ``force``."""
        path = make_folder(path, str(path), "the run directory")
        lock = _acquire(path)
        try:
            existing = [name for name in RUN_FILES if (path / name).exists()]
            if existing and not force:
                raise ModumorphError(
                    f"{path}: already holds a run ({', '.join(existing)}); "
                    "use --resume to continue it or --force to overwrite it"
                )
            try:
                for name in existing:
                    target = path / name
                    shutil.rmtree(target) if target.is_dir() else target.unlink()
                save_yaml(cfg, path / CONFIG)
                if options:
                    write_text_atomic(path / OPTIONS, json.dumps(options, sort_keys=True) + "\n")
            except OSError as exc:
                where = exc.filename or path
                raise ModumorphError(
                    f"{where}: cannot write the run ({os_error_text(exc)})"
                ) from None
            return cls(path, MetricsLogger(path, resume=False), lock)
        except BaseException:
            _release(lock)
            raise

    @classmethod
    def open(cls, path: str | Path, with_logger: bool = True) -> tuple[RunDir, TrainConfig]:
        """An existing run: with the logger (``--resume``) this process becomes its one writer
        (see the module docstring); without it (evaluation, reports) it only reads."""
        path = Path(path)
        if not (path / CONFIG).is_file():
            raise ModumorphError(f"{path}: not a run directory (no {CONFIG})")
        data = load_yaml(path / CONFIG)
        try:
            cfg = config_from_saved(data)
        except ModumorphError as exc:
            raise ModumorphError(f"{path / CONFIG}: {exc}") from None
        if not with_logger:
            return cls(path, None), cfg
        lock = _acquire(path)
        try:
            return cls(path, MetricsLogger(path, resume=True), lock), cfg
        except BaseException:
            _release(lock)
            raise
