"""Per-iteration metrics: ``metrics.csv`` and ``metrics.jsonl`` always, TensorBoard when present.

The CSV has one row per iteration with a fixed column order (the first row's keys); the JSONL
file carries the same rows plus arrays (ratio histograms, per-robot returns). Both are
appended and flushed per row, so a killed run keeps every completed iteration.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from modumorph.fileio import write_text_atomic


def _iteration_of_csv(line: str) -> int:
    """The first column (``iteration``) of a metrics.csv row; unreadable rows count as 0."""
    first = line.split(",", 1)[0].strip()
    return int(first) if first.isdigit() else 0


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


class MetricsLogger:
    def __init__(self, run_dir: Path, resume: bool):
        self.run_dir = run_dir
        self.csv_path = run_dir / "metrics.csv"
        self.jsonl_path = run_dir / "metrics.jsonl"
        self._columns: list[str] | None = None
        if resume and self.csv_path.is_file():
            with open(self.csv_path, newline="") as fh:
                header = next(csv.reader(fh), None)
            self._columns = header
        elif not resume:
            for path in (self.csv_path, self.jsonl_path):
                path.unlink(missing_ok=True)
        self._tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(log_dir=str(run_dir / "tb"))
        except ImportError:  # tensorboard is optional
            self._tb = None

    def truncate_after(self, iteration: int) -> int:
        """Drop the rows of iterations after ``iteration`` (logged after the checkpoint a run
        resumes from, then lost with the process): a resumed run logs them again, once.
        Returns how many rows were dropped. TensorBoard events are append-only and stay."""
        dropped = 0
        if self.csv_path.is_file():
            lines = self.csv_path.read_text().splitlines(keepends=True)
            header, rows = lines[:1], lines[1:]
            keep = [r for r in rows if _iteration_of_csv(r) <= iteration]
            dropped = len(rows) - len(keep)
            if dropped:
                write_text_atomic(self.csv_path, "".join(header + keep))
        if self.jsonl_path.is_file():
            lines = self.jsonl_path.read_text().splitlines(keepends=True)
            keep = [r for r in lines if json.loads(r).get("iteration", 0) <= iteration]
            if len(keep) != len(lines):
                write_text_atomic(self.jsonl_path, "".join(keep))
        return dropped

    def log(self, row: dict, extras: dict | None = None) -> None:
        scalars = {k: v for k, v in row.items() if isinstance(v, int | float | str)}
        if self._columns is None:
            self._columns = list(scalars)
            with open(self.csv_path, "w", newline="") as fh:
                csv.writer(fh).writerow(self._columns)
        with open(self.csv_path, "a", newline="") as fh:
            csv.writer(fh).writerow([scalars.get(c, "") for c in self._columns])
        record = dict(scalars)
        for key, value in (extras or {}).items():
            record[key] = _plain(value)
        with open(self.jsonl_path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
        if self._tb is not None:
            step = int(row.get("env_steps", row.get("iteration", 0)))
            for key, value in scalars.items():
                if isinstance(value, int | float) and not isinstance(value, bool):
                    self._tb.add_scalar(key, value, step)
            for epoch, hist in enumerate((extras or {}).get("ratio_hist", [])):
                self._add_ratio_hist(np.asarray(hist), step, epoch)
            self._tb.flush()

    def _add_ratio_hist(self, counts: np.ndarray, step: int, epoch: int) -> None:
        from modumorph.training.ppo import RATIO_BINS

        if counts.sum() == 0:
            return
        centres = 0.5 * (RATIO_BINS[1:] + RATIO_BINS[:-1])
        values = np.repeat(centres, counts.astype(np.int64))
        self._tb.add_histogram(f"ratio/epoch_{epoch}", values, step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
