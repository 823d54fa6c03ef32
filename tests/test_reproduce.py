"""benchmarks/reproduce.py as a user runs it, on a tiny grid: the smoke preset, two generated
suites of two robots, 2 methods x 2 seeds of 256 steps, one evaluation episode per robot.
The study is trained once (module fixture); the other tests rerun the driver against it."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from modumorph.envs.vector import usable_cpus
from modumorph.robots.generate import generate_suite
from tests.conftest import REPO, benchmark_module

METHODS = ("modumorph", "metamorph-star")
SEEDS = (1409, 1410)
STEPS = 256  # 2 iterations of the smoke preset's 2 envs x 64 steps
RUNS = [f"{m}-s{s}" for s in SEEDS for m in METHODS]


def reproduce(*args: str) -> int:
    """The driver's main, with its exit status whether it returns or raises SystemExit."""
    with benchmark_module("reproduce") as bench:
        try:
            return bench.main([str(a) for a in args])
        except SystemExit as stop:
            return stop.code


def grid(suites: SimpleNamespace, steps: int = STEPS) -> list[str]:
    """The study's options; its train overrides stand after list options, as users write."""
    return ["--preset", "smoke", "--robots", str(suites.train), "--test-robots",
            str(suites.test), "--steps", str(steps), "--episodes", "1",
            "--methods", *METHODS, "ppo.epochs=1", "--seeds", *map(str, SEEDS),
            "workers=0"]  # fmt: skip


def ran_commands(output: str) -> list[str]:
    """The modumorph commands the driver ran (it prints each as ``+ python -m ...``)."""
    return [line for line in output.splitlines() if line.startswith("+ ")]


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> SimpleNamespace:
    root = tmp_path_factory.mktemp("study")
    s = SimpleNamespace(train=root / "train", test=root / "test", out=root / "out",
                        docs=root / "docs")  # fmt: skip
    generate_suite(s.train, count=2, seed=11)
    generate_suite(s.test, count=2, seed=12)
    s.code = reproduce("run", "--out", s.out, "--docs", s.docs, *grid(s))
    return s


def test_run_trains_evaluates_and_records_every_run(study):
    assert study.code == 0
    summary = json.loads((study.docs / "summary.json").read_text())
    assert sorted(r["run"] for r in summary) == sorted(RUNS)
    assert {(r["method"], r["seed"]) for r in summary} == {(m, s) for m in METHODS for s in SEEDS}
    for r in summary:
        assert r["env_steps"] == STEPS
        assert math.isfinite(r["train_return_final"])
        assert r["train_return_final_of"] == "robots"  # per-robot columns of metrics.csv
        assert math.isfinite(r["zero_shot_mean"]) and r["zero_shot_robots"] == 2
        assert r["episodes_per_robot"] == 1
    table = (study.docs / "table.md").read_text()
    assert "FA+HN" in table and "MetaMorph*" in table  # modumorph, metamorph-star
    assert any("Welch's t-test p =" in line for line in table.splitlines())
    assert (study.docs / "table.tex").is_file()
    assert (study.docs / "curves.png").is_file()
    status = (study.docs / "status.md").read_text()
    for name in RUNS:
        assert f"- {name}: done" in status
    assert "to do" not in status
    saved = json.loads((study.docs / "study.json").read_text())
    assert saved == json.loads((study.out / "study.json").read_text())
    assert saved["steps"] == STEPS and saved["overrides"] == ["ppo.epochs=1", "workers=0"]
    assert saved["methods"] == list(METHODS) and saved["seeds"] == list(SEEDS)
    assert sorted(p.name for p in (study.docs / "runs").iterdir()) == sorted(RUNS)  # no .tmp
    for name in RUNS:
        rec = study.docs / "runs" / name
        for f in ("config.yaml", "metrics.csv", "evaluation/study_test/returns.json"):
            assert (rec / f).is_file(), f"{name}: {f}"
        assert json.loads((rec / "evaluation/study_test/returns.json").read_text())["complete"]
        config = yaml.safe_load((rec / "config.yaml").read_text())
        assert f"{config['method']}-s{config['seed']}" == name and config["ppo"]["epochs"] == 1
        assert (study.out / "runs" / name / "checkpoint.pt").is_file()
    assert not list(study.docs.rglob("checkpoint.pt"))  # light records only


def test_a_second_run_trains_nothing(study, capfd):
    def stamps() -> dict[Path, int]:
        files = [*study.out.glob("runs/*/metrics.csv"), *study.docs.glob("runs/*/metrics.csv"),
                 *study.out.glob("runs/*/evaluation/study_test/returns.json")]  # fmt: skip
        assert len(files) == 3 * len(RUNS)
        return {f: f.stat().st_mtime_ns for f in files}

    before = stamps()
    capfd.readouterr()
    assert reproduce("run", "--out", study.out, "--docs", study.docs, *grid(study)) == 0
    out = capfd.readouterr().out
    assert ran_commands(out) == []
    for name in RUNS:
        assert f"{name}: done (recorded in {study.docs})" in out
    assert stamps() == before
    assert len(json.loads((study.docs / "summary.json").read_text())) == len(RUNS)


def test_another_grid_is_refused(study, capfd):
    saved = (study.out / "study.json").read_text()
    capfd.readouterr()
    for out in (study.out, study.out.with_name("other_out")):  # held by --out, then by --docs
        code = reproduce("run", "--out", out, "--docs", study.docs, *grid(study, steps=128))
        assert code == 2
        captured = capfd.readouterr()
        err = captured.err.strip().splitlines()
        assert len(err) == 1 and "study.json" in err[0] and "another grid" in err[0]
        assert ran_commands(captured.out) == []
    assert not study.out.with_name("other_out").exists()
    assert (study.out / "study.json").read_text() == saved
    assert (study.docs / "study.json").read_text() == saved


def test_a_fresh_out_with_the_same_docs_skips_the_recorded_runs(study, tmp_path, capfd):
    out = tmp_path / "elsewhere"  # another machine: only the committed docs folder
    capfd.readouterr()
    assert reproduce("run", "--out", out, "--docs", study.docs, *grid(study)) == 0
    printed = capfd.readouterr().out
    assert ran_commands(printed) == []
    for name in RUNS:
        assert f"{name}: done (recorded in {study.docs})" in printed
    assert not (out / "runs").exists()
    assert json.loads((out / "study.json").read_text())["steps"] == STEPS


def test_status(study, tmp_path, capfd):
    capfd.readouterr()
    assert reproduce("status", "--out", study.out, "--docs", study.docs) == 0
    captured = capfd.readouterr()
    assert ran_commands(captured.out) == []
    assert captured.out.splitlines() == [f"{name}: done" for name in RUNS]
    # a run trained but not recorded in docs; a folder without a study
    other_docs = tmp_path / "docs"
    assert reproduce("status", "--out", study.out, "--docs", other_docs) == 0
    assert capfd.readouterr().out.splitlines() == [
        f"{name}: trained, not evaluated" for name in RUNS
    ]
    # a run under way elsewhere: how far its metrics go
    out = tmp_path / "out"
    (out / "runs" / RUNS[0]).mkdir(parents=True)
    (out / "study.json").write_text((study.out / "study.json").read_text())
    (out / "runs" / RUNS[0] / "checkpoint.pt").write_bytes(b"")
    config = (study.out / "runs" / RUNS[0] / "config.yaml").read_text()
    (out / "runs" / RUNS[0] / "config.yaml").write_text(config)
    (out / "runs" / RUNS[0] / "metrics.csv").write_text(
        "iteration,env_steps,mean_return\n1,128,0.5\n"
    )
    assert reproduce("status", "--out", out, "--docs", other_docs) == 0
    assert capfd.readouterr().out.splitlines()[:2] == [
        f"{RUNS[0]}: in progress: 128 of 256 env steps logged (resumes from its checkpoint)",
        f"{RUNS[1]}: to do",
    ]
    assert reproduce("status", "--out", tmp_path / "none", "--docs", tmp_path / "none") == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no study.json" in err[0]


def test_parallel_runs_train_side_by_side_with_a_share_of_the_cpus(study, tmp_path, capfd):
    out, docs = tmp_path / "out", tmp_path / "docs"
    options = ["--preset", "smoke", "--robots", str(study.train), "--test-robots",
               str(study.test), "--steps", str(STEPS), "--episodes", "1",
               "--methods", *METHODS, "--seeds", "1409", "ppo.epochs=1", "workers=0"]  # fmt: skip
    capfd.readouterr()
    assert reproduce("run", "--out", out, "--docs", docs, "--parallel", "2", *options) == 0
    printed = capfd.readouterr().out
    share = max(1, usable_cpus() // 2)
    trains = [c for c in ran_commands(printed) if " train " in c]
    evals = [c for c in ran_commands(printed) if " evaluate " in c]
    assert len(trains) == 2 and len(evals) == 2
    # the grid sets workers=0, so only the torch threads are shared out
    assert all(c.endswith(f"workers=0 torch_threads={share}") for c in trains)
    assert not any("--workers" in c for c in evals)
    summary = json.loads((docs / "summary.json").read_text())
    assert sorted(r["run"] for r in summary) == sorted(f"{m}-s1409" for m in METHODS)
    for m in METHODS:
        config = yaml.safe_load((docs / "runs" / f"{m}-s1409" / "config.yaml").read_text())
        assert config["torch_threads"] == share and config["workers"] == 0
        log = (out / "logs" / f"{m}-s1409.log").read_text()  # the run's own output
        assert f"run {out / 'runs' / f'{m}-s1409'}" in log and "suite mean" in log.lower()
    assert json.loads((docs / "study.json").read_text())["overrides"] == [
        "ppo.epochs=1",
        "workers=0",
    ]


def test_the_share_of_a_parallel_run(tmp_path, capfd):
    with benchmark_module("reproduce") as bench:
        plain = bench.Study(overrides=("ppo.epochs=1",))
        assert bench.Slots(1, 2).train_overrides(plain) == ()
        assert bench.Slots(1, 2).eval_options(plain) == ()
        assert bench.Slots(2, 1).train_overrides(plain) == ("workers=1", "torch_threads=1")
        assert bench.Slots(2, 1).eval_options(plain) == ("--workers", "1")
        assert bench.Slots(3, 4).train_overrides(plain) == ("workers=4", "torch_threads=4")
        pinned = bench.Study(overrides=("workers=0", "torch_threads=2"))
        assert bench.Slots(2, 1).train_overrides(pinned) == ()
        assert bench.Slots(2, 1).eval_options(pinned) == ()
    capfd.readouterr()
    assert reproduce("run", "--out", tmp_path, "--docs", tmp_path, "--parallel", "0") == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--parallel" in err[0] and ">= 1, got 0" in err[0]
    assert not list(tmp_path.iterdir())  # refused before anything is written


def _processes_mentioning(text: str) -> list[int]:
    """Live processes whose command line holds ``text`` (Linux /proc)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmdline:
            found.append(int(pid))
    return found


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs Linux /proc")
@pytest.mark.parametrize("how", ["sigterm-to-driver", "ctrl-c"])
def test_a_stopped_driver_lets_its_training_save_and_exits_with_one_line(study, tmp_path, how):
    """The driver never kills a training: SIGTERM is passed on to it, and on Ctrl-C (SIGINT
    to the whole process group) the driver waits while the training saves its checkpoint."""
    out, docs = tmp_path / "out", tmp_path / "docs"
    run = out / "runs" / "modumorph-s1409"
    cmd = [sys.executable, str(REPO / "benchmarks" / "reproduce.py"), "run", "--out", str(out),
           "--docs", str(docs), "--preset", "smoke", "--robots", str(study.train),
           "--test-robots", str(study.test), "--steps", "1000000", "--episodes", "1",
           "--methods", "modumorph", "--seeds", "1409", "workers=0", "checkpoint_every=1000"]  # fmt: skip
    # a child of a shell that ignores SIGINT (a background job) would inherit that; files,
    # not pipes, so that a training left running could not hold the test up
    with open(tmp_path / "stdout", "w") as so, open(tmp_path / "stderr", "w") as se:
        driver = subprocess.Popen(
            cmd, stdout=so, stderr=se, start_new_session=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        metrics = run / "metrics.csv"
        while not metrics.is_file() or metrics.read_text().count("\n") < 3:
            assert driver.poll() is None, (tmp_path / "stderr").read_text()
            assert time.monotonic() < deadline, "the training did not start"
            time.sleep(0.2)
        assert not (run / "checkpoint.pt").exists()  # the next periodic save is far away
        if how == "ctrl-c":
            os.killpg(driver.pid, signal.SIGINT)
        else:
            driver.send_signal(signal.SIGTERM)
        driver.wait(timeout=120)
        time.sleep(0.5)
        left = _processes_mentioning(str(run))
    finally:
        try:  # whatever is left of the driver's session (the training on a failure)
            os.killpg(driver.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        driver.wait()
    stdout, stderr = (tmp_path / "stdout").read_text(), (tmp_path / "stderr").read_text()
    assert driver.returncode == 2
    err = stderr.strip().splitlines()
    assert err[-1].startswith("reproduce: error: training modumorph-s1409 stopped")
    assert "rerun the same command" in err[-1] and "Traceback" not in stderr
    assert "interrupted at iteration" in stdout + stderr  # the trainer's own clean stop
    assert (run / "checkpoint.pt").is_file()  # saved on the stop, not periodically
    assert not (run / "study_trained").exists()
    assert left == []  # nothing left running
