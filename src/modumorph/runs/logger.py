"""Per-iteration metrics: ``metrics.csv`` and ``metrics.jsonl`` always, TensorBoard beside them.

The CSV has one row per iteration with a fixed column order (the first row's keys); the JSONL
file carries the same rows plus arrays (ratio histograms, per-robot returns). Both are
appended and flushed per row, so a killed run keeps every completed iteration.

A crash (a kill, a full disk) can leave the last line of either file cut short. That is
normal, not corruption: a resumed run drops such a line (and says so) together with the rows
logged after the checkpoint it resumes from, and logs those iterations again. TensorBoard's
event files are append-only; a resumed run opens them with a purge step, so TensorBoard
hides the events of the iterations that are logged again instead of showing them twice.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import numpy as np

from modumorph.errors import ModumorphError
from modumorph.fileio import os_error_text, write_text_atomic

# Histogram bins of PPO's probability ratio per epoch (the update counts, the logger plots).
RATIO_BINS = np.linspace(0.0, 2.0, 41)


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _os_error(path: Path, what: str, exc: OSError) -> ModumorphError:
    return ModumorphError(f"{path}: cannot {what} ({os_error_text(exc)})")


class MetricsLogger:
    def __init__(self, run_dir: Path, resume: bool):
        self.run_dir = run_dir
        self.csv_path = run_dir / "metrics.csv"
        self.jsonl_path = run_dir / "metrics.jsonl"
        self._columns: list[str] | None = None
        if resume and self.csv_path.is_file():
            try:
                with open(self.csv_path, newline="") as fh:
                    header = fh.readline()
            except OSError as exc:
                raise _os_error(self.csv_path, "read the metrics", exc) from None
            if header.endswith("\n"):  # a header cut short is rewritten by the next row
                self._columns = next(csv.reader([header]))
        elif not resume:
            for path in (self.csv_path, self.jsonl_path):
                path.unlink(missing_ok=True)
        # TensorBoard's writer is opened at the first row, so that a resumed run can give it
        # the purge step of the checkpoint it resumes from (see truncate_after).
        self._tb = None
        self._tb_ok = True
        self._tb_purge_step: int | None = None

    def truncate_after(self, iteration: int, env_steps: int | None = None) -> list[str]:
        """Drop the rows of iterations after ``iteration`` (logged after the checkpoint a run
        resumes from, then lost with the process) and any line a crash cut short: a resumed
        run logs those iterations again, once. ``env_steps`` (the checkpoint's) makes
        TensorBoard hide its later events. Returns a note per file that had unreadable lines.

        Both files are read and checked before either is rewritten."""
        if env_steps is not None:
            self._tb_purge_step = int(env_steps) + 1
        plans = []
        for path, parse in ((self.csv_path, _csv_iteration), (self.jsonl_path, _json_iteration)):
            if not path.is_file():
                continue
            try:
                text = path.read_text(encoding="utf-8", errors="replace")
            except OSError as exc:
                raise _os_error(path, "read the metrics", exc) from None
            lines = text.splitlines(keepends=True)
            header = lines[:1] if path == self.csv_path else []
            if header and not header[0].endswith("\n"):  # only a torn header: start afresh
                plans.append((path, "", 0, [1]))
                continue
            keep, later, torn = [], 0, []
            for number, line in enumerate(lines[len(header) :], start=len(header) + 1):
                it = parse(line) if line.endswith("\n") else None
                if it is None:
                    torn.append(number)
                elif it <= iteration:
                    keep.append(line)
                else:
                    later += 1
            if later or torn:
                plans.append((path, "".join(header + keep), later, torn))
        notes = []
        for path, content, later, torn in plans:
            try:
                write_text_atomic(path, content)
            except OSError as exc:
                raise _os_error(path, "rewrite the metrics", exc) from None
            parts = []
            if torn:
                where = ", ".join(map(str, torn))
                parts.append(
                    f"dropped {len(torn)} unreadable line(s) (line {where}; a crash leaves "
                    "the last one cut short)"
                )
            if later:
                parts.append(f"dropped {later} row(s) logged after iteration {iteration}")
            if torn:  # rows after the checkpoint are dropped on every resume: no note
                notes.append(f"{path}: {'; '.join(parts)}")
            if path == self.csv_path:
                self._columns = None
                if content:
                    self._columns = next(csv.reader(io.StringIO(content)))
        return notes

    def log(self, row: dict, extras: dict | None = None) -> None:
        """Append one row to both files; a failed write (a full disk) is a one-line error."""
        scalars = {k: v for k, v in row.items() if isinstance(v, int | float | str)}
        try:
            if self._columns is None:
                self._columns = list(scalars)
                with open(self.csv_path, "w", newline="") as fh:
                    csv.writer(fh).writerow(self._columns)
            elif any(k not in self._columns for k in scalars):
                self._widen([k for k in scalars if k not in self._columns])
            with open(self.csv_path, "a", newline="") as fh:
                csv.writer(fh).writerow([scalars.get(c, "") for c in self._columns])
        except OSError as exc:
            raise _os_error(self.csv_path, "write the metrics", exc) from None
        record = dict(scalars)
        for key, value in (extras or {}).items():
            record[key] = _plain(value)
        try:
            with open(self.jsonl_path, "a") as fh:
                fh.write(json.dumps(record) + "\n")
        except OSError as exc:
            raise _os_error(self.jsonl_path, "write the metrics", exc) from None
        self._log_tensorboard(row, scalars, extras or {})

    def _widen(self, added: list[str]) -> None:
        """A run resumed by a newer version logs columns its CSV lacks: rewrite the file
        once with them appended to the header (empty in the older rows), so that the CSV
        keeps every column; atomically, so a kill leaves one of the two whole files."""
        with open(self.csv_path, newline="") as fh:
            rows = list(csv.reader(fh))
        columns = self._columns + added
        text = io.StringIO()
        writer = csv.writer(text)
        writer.writerow(columns)
        writer.writerows(r + [""] * len(added) for r in rows[1:])
        write_text_atomic(self.csv_path, text.getvalue())
        self._columns = columns

    def _log_tensorboard(self, row: dict, scalars: dict, extras: dict) -> None:
        """TensorBoard is a convenience next to the metrics files: if it cannot write, it is
        turned off for the rest of the run with one warning, and training goes on."""
        if not self._tb_ok:
            return
        try:
            if self._tb is None:
                # a dependency of the package; an install without it warns below
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(
                    log_dir=str(self.run_dir / "tb"), purge_step=self._tb_purge_step
                )
            step = int(row.get("env_steps", row.get("iteration", 0)))
            for key, value in scalars.items():
                if isinstance(value, int | float) and not isinstance(value, bool):
                    self._tb.add_scalar(key, value, step)
            for epoch, hist in enumerate(extras.get("ratio_hist", [])):
                self._add_ratio_hist(np.asarray(hist), step, epoch)
            self._tb.flush()
        except Exception as exc:  # noqa: BLE001 - any failure of the optional writer
            self._tb_ok = False
            print(
                f"modumorph: warning: TensorBoard logging stopped ({exc}); "
                f"{self.csv_path.name} and {self.jsonl_path.name} go on",
                file=sys.stderr,
            )

    def _add_ratio_hist(self, counts: np.ndarray, step: int, epoch: int) -> None:
        if counts.sum() == 0:
            return
        centres = 0.5 * (RATIO_BINS[1:] + RATIO_BINS[:-1])
        values = np.repeat(centres, counts.astype(np.int64))
        self._tb.add_histogram(f"ratio/epoch_{epoch}", values, step)

    def close(self) -> None:
        """Close TensorBoard's writer; best effort (after a full disk it may fail to flush,
        and a close must not hide the error that ended the run)."""
        tb, self._tb = self._tb, None
        if tb is not None:
            try:
                tb.close()
            except Exception:  # noqa: BLE001, S110
                pass


def _csv_iteration(line: str) -> int | None:
    """The ``iteration`` (first column) of a complete metrics.csv row, None if unreadable."""
    first = line.split(",", 1)[0].strip()
    return int(first) if first.isdigit() else None


def _json_iteration(line: str) -> int | None:
    """The ``iteration`` of a complete metrics.jsonl line, None if it is not a JSON row."""
    try:
        record = json.loads(line)
    except ValueError:
        return None
    if not isinstance(record, dict):
        return None
    it = record.get("iteration", 0)
    return it if isinstance(it, int) else None
