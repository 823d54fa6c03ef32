"""The run directory's protections, unit by unit: the writer lock, torn metrics lines, the
checkpoint write that fails, the statistics that forget an unstable episode."""

from __future__ import annotations

import errno
import fcntl
import json
import os

import numpy as np
import pytest
import torch

from modumorph.errors import ModumorphError
from modumorph.policies.normalize import ObsNormalizer
from modumorph.runs import checkpoint as checkpoint_mod
from modumorph.runs.checkpoint import load_checkpoint, save_checkpoint
from modumorph.runs.logger import MetricsLogger
from modumorph.runs.run_dir import LOCK, RunDir
from modumorph.runs.train_config import resolve_train_config


def test_a_run_another_process_locks_is_refused_naming_its_pid(tmp_path):
    cfg = resolve_train_config("smoke", {"eval_robots": None})
    run = RunDir.create(tmp_path / "run", cfg)
    assert (tmp_path / "run" / LOCK).read_text().strip() == str(os.getpid())
    # this process shares its own lock (a command reopening its run)...
    again, _ = RunDir.open(tmp_path / "run")
    again.close()
    run.close()
    # ...while a lock held through another open file is another writer's
    other = os.open(tmp_path / "run" / LOCK, os.O_RDWR)
    fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.pwrite(other, b"4242\n", 0)
    try:
        for attempt in (lambda: RunDir.open(tmp_path / "run"),
                        lambda: RunDir.create(tmp_path / "run", cfg, force=True)):  # fmt: skip
            with pytest.raises(ModumorphError, match="in use by process 4242"):
                attempt()
        RunDir.open(tmp_path / "run", with_logger=False)  # readers take no lock
    finally:
        os.close(other)  # as the other process's death would
    run, _ = RunDir.open(tmp_path / "run")
    run.close()


def test_torn_and_later_metrics_lines_are_dropped_before_either_file_is_rewritten(tmp_path):
    (tmp_path / "metrics.csv").write_text("iteration,x\n1,0.5\n2,0.6\n3,0.7\n4,0.")
    lines = [json.dumps({"iteration": i}) + "\n" for i in (1, 2, 3)]
    (tmp_path / "metrics.jsonl").write_text("".join(lines) + '{"iteration": 4, "x"')
    logger = MetricsLogger(tmp_path, resume=True)
    notes = logger.truncate_after(2, env_steps=256)
    assert (tmp_path / "metrics.csv").read_text() == "iteration,x\n1,0.5\n2,0.6\n"
    assert (tmp_path / "metrics.jsonl").read_text() == "".join(lines[:2])
    assert len(notes) == 2 and all("dropped 1 unreadable line(s)" in n for n in notes)
    logger.log({"iteration": 3, "x": 0.8})
    assert (tmp_path / "metrics.csv").read_text().endswith("2,0.6\n3,0.8\n")
    logger.close()
    # only a torn header: the file starts afresh
    (tmp_path / "metrics.csv").write_text("iterat")
    logger = MetricsLogger(tmp_path, resume=True)
    logger.truncate_after(0)
    logger.log({"iteration": 1, "x": 1.0})
    assert (tmp_path / "metrics.csv").read_text() == "iteration,x\n1,1.0\n"
    logger.close()


def test_a_resumed_run_that_logs_new_columns_keeps_them_in_its_csv(tmp_path):
    """A run of an older version resumed by this one: the CSV gains the new columns (empty
    in the older rows), and no temporary file is left."""
    (tmp_path / "metrics.csv").write_text("iteration,x\n1,0.5\n2,0.6\n")
    logger = MetricsLogger(tmp_path, resume=True)
    logger.truncate_after(2)
    logger.log({"iteration": 3, "x": 0.7, "robot_return": 9.5})
    logger.log({"iteration": 4, "x": 0.8, "robot_return": 9.75})
    logger.close()
    assert (tmp_path / "metrics.csv").read_text() == (
        "iteration,x,robot_return\n1,0.5,\n2,0.6,\n3,0.7,9.5\n4,0.8,9.75\n"
    )
    assert not list(tmp_path.glob("*.tmp"))


def test_a_failed_checkpoint_write_keeps_the_old_one_and_leaves_no_temp_file(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.pt"
    save_checkpoint({"iteration": 1, "w": torch.ones(3)}, path)

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(checkpoint_mod.os, "fsync", full)
    with pytest.raises(ModumorphError) as excinfo:
        save_checkpoint({"iteration": 2, "w": torch.zeros(3)}, path)
    message = str(excinfo.value)
    assert "\n" not in message
    assert "cannot write the checkpoint (No space left on device)" in message
    assert "the previous checkpoint is kept" in message
    assert os.listdir(tmp_path) == ["checkpoint.pt"]
    assert load_checkpoint(path)["iteration"] == 1


def test_forgetting_rows_gives_exactly_the_statistics_without_them():
    """An unstable episode's rows taken back out equal never having seen them (the replay
    runs the same arithmetic); updates without a forget are untouched."""
    rng = np.random.default_rng(0)
    steps = [rng.normal(0, 1, (4, 3, 5)) for _ in range(6)]
    masks = [np.ones((4, 3), np.int8) for _ in range(6)]
    steps[4][2] = 1e9  # env 2 blows up over its last two steps
    steps[5][2] = 1e9
    norm = ObsNormalizer(3, 5, lookback=8)
    plain = ObsNormalizer(3, 5)
    clean = ObsNormalizer(3, 5)
    for t, (x, m) in enumerate(zip(steps, masks, strict=True)):
        norm.update(x, m)
        plain.update(x, m)
        keep = np.arange(4) != 2 if t >= 4 else np.ones(4, bool)
        clean.update(x[keep], m[keep])
    assert norm.forget(np.array([0, 0, 2, 0])) == 2
    for key in ("mean", "var", "count"):
        np.testing.assert_array_equal(getattr(norm.rms, key), getattr(clean.rms, key))
    assert np.abs(norm.rms.mean).max() < 10 < np.abs(plain.rms.mean).max()
    # beyond the lookback nothing is replayed; after commit nothing is remembered
    norm.commit()
    before = norm.rms.state_dict()
    assert norm.forget(np.array([5, 5, 5, 5])) == 0
    np.testing.assert_array_equal(norm.rms.mean, before["mean"])
