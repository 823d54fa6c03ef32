"""A run directory: its config, checkpoint and logs, and the rules that protect it.

Layout: ``config.yaml`` (the resolved config), ``checkpoint.pt`` (latest, written atomically),
``metrics.csv`` / ``metrics.jsonl`` (one row per iteration), ``tb/`` (TensorBoard events).
A directory that already holds a run is never overwritten unless ``force=True``; resuming
requires the directory's own config.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from modumorph.config import load_yaml, save_yaml
from modumorph.errors import ModumorphError
from modumorph.training.checkpoint import load_checkpoint, save_checkpoint
from modumorph.training.config import TrainConfig, config_from_saved
from modumorph.training.logger import MetricsLogger

CONFIG = "config.yaml"
CHECKPOINT = "checkpoint.pt"
RUN_FILES = (CONFIG, CHECKPOINT, "metrics.csv", "metrics.jsonl", "tb", "evaluation")


class RunDir:
    def __init__(self, path: Path, logger: MetricsLogger | None):
        self.path = path
        self.logger = logger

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

    # -- opening --------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, cfg: TrainConfig, force: bool = False) -> RunDir:
        """A new run in ``path``; refuses a directory holding another run unless ``force``."""
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise ModumorphError(f"{path}: exists and is not a directory")
        existing = [name for name in RUN_FILES if (path / name).exists()]
        if existing and not force:
            raise ModumorphError(
                f"{path}: already holds a run ({', '.join(existing)}); "
                "use --resume to continue it or --force to overwrite it"
            )
        for name in existing:
            target = path / name
            shutil.rmtree(target) if target.is_dir() else target.unlink()
        path.mkdir(parents=True, exist_ok=True)
        save_yaml(cfg, path / CONFIG)
        return cls(path, MetricsLogger(path, resume=False))

    @classmethod
    def open(cls, path: str | Path, with_logger: bool = True) -> tuple[RunDir, TrainConfig]:
        """An existing run (for ``--resume``, evaluation and reports)."""
        path = Path(path)
        if not (path / CONFIG).is_file():
            raise ModumorphError(f"{path}: not a run directory (no {CONFIG})")
        data = load_yaml(path / CONFIG)
        try:
            cfg = config_from_saved(data)
        except ModumorphError as exc:
            raise ModumorphError(f"{path / CONFIG}: {exc}") from None
        logger = MetricsLogger(path, resume=True) if with_logger else None
        return cls(path, logger), cfg
