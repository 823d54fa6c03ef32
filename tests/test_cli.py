"""The ``modumorph`` command as a user runs it: help everywhere, one-line errors, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from modumorph.commands import main


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "modumorph", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    "args",
    [
        [],
        ["robots"],
        ["robots", "generate"],
        ["robots", "vary"],
        ["robots", "inspect"],
        ["robots", "download"],
        ["rollout"],
        ["bench"],
    ],
)
def test_help_on_every_level(args, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*args, "--help"])
    assert exc.value.code == 0
    assert "usage: modumorph" in capsys.readouterr().out


def test_generate_inspect_vary_round_trip(tmp_path, capsys):
    out = tmp_path / "suite"
    assert main(["robots", "generate", "--count", "2", "--seed", "3", "--out", str(out)]) == 0
    assert sorted(p.name for p in (out / "xml").iterdir()) == ["gen-3-0.xml", "gen-3-1.xml"]
    capsys.readouterr()
    assert main(["robots", "inspect", str(out), "--json"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["name"] for r in records] == ["gen-3-0", "gen-3-1"]
    for rec in records:
        assert rec["outside_design_space"] == [] and rec["tokens"] == rec["num_limbs"] + 1
    var = tmp_path / "var"
    assert main(["robots", "vary", str(out), "--out", str(var)]) == 0
    assert len(list((var / "kinematics" / "xml").glob("*.xml"))) == 2 * 2 * 4
    assert len(list((var / "dynamics" / "xml").glob("*.xml"))) == 2 * 4 * 4
    assert (var / "dynamics" / "xml" / "gen-3-0_gear_3.xml").is_file()


@pytest.mark.parametrize(
    "args, expected",
    [
        (["robots", "inspect", "/nonexistent/robot.xml"], "no such robot file"),
        (["robots", "vary", "/nonexistent", "--out", "/tmp/x"], "robot directory does not exist"),
        (["rollout", "--task", "fx", "--robots", "/nonexistent"], "unknown task 'fx'"),
        (["rollout", "--robots", "/nonexistent"], "robot directory does not exist"),
    ],
)
def test_bad_input_is_one_line_without_traceback(args, expected):
    proc = run(*args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], proc.stderr


def test_malformed_robot_file(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody>")
    proc = run("robots", "inspect", str(bad))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"{bad}: malformed MJCF" in proc.stderr


def test_rollout_runs_random_episodes(tmp_path, capsys):
    suite = tmp_path / "suite"
    assert main(["robots", "generate", "--count", "2", "--seed", "5", "--out", str(suite)]) == 0
    capsys.readouterr()
    args = ["rollout", "--robots", str(suite), "--num-envs", "2", "--workers", "0",
            "--steps", "300", "--task", "exploration"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "600 env steps" in out and "2 robots" in out


def test_inspect_reports_every_robot_and_then_each_bad_one(tmp_path):
    suite = tmp_path / "suite"
    assert main(["robots", "generate", "--count", "2", "--seed", "3", "--out", str(suite)]) == 0
    (suite / "xml" / "a-broken.xml").write_text("<mujoco><worldbody>")
    (suite / "metadata" / "a-broken.json").write_text("{}")
    (suite / "xml" / "z-lost.xml").write_bytes((suite / "xml" / "gen-3-0.xml").read_bytes())
    proc = run("robots", "inspect", str(suite))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    table, identity = proc.stdout.strip().split("\n\n")
    rows = table.splitlines()
    assert [r.split()[0] for r in rows[1:]] == ["gen-3-0", "gen-3-1"]  # the good ones, all
    assert identity.startswith("2 files, 2 distinct robots")
    errors = proc.stderr.strip().splitlines()
    assert len(errors) == 2
    assert "a-broken.xml: malformed MJCF" in errors[0]
    assert "z-lost.json: missing metadata file" in errors[1]


def _no_download_cache(tmp_path) -> dict:
    import os

    return {**os.environ, "MODUMORPH_CACHE": str(tmp_path / "empty-cache")}


@pytest.mark.parametrize(
    "args",
    [
        ["robots", "inspect", "unimal-100/train"],
        ["rollout", "--robots", "unimal-100/test", "--steps", "1"],
        ["train", "--robots", "unimal-100/train", "--preset", "smoke", "--out", "run"],
    ],
)
def test_a_named_suite_not_downloaded_is_one_line_naming_the_command(args, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "modumorph", *args], capture_output=True,
                          text=True, timeout=300, env=_no_download_cache(tmp_path),
                          cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "modumorph robots download unimal-100" in lines[0], proc.stderr


def test_download_from_a_path_then_use_the_named_suites(tmp_path, monkeypatch, capsys):
    from tests.robots.test_download import make_archive

    monkeypatch.setenv("MODUMORPH_CACHE", str(tmp_path / "cache"))
    archive = make_archive(tmp_path / "unimals_100.zip", limit=2, variants=False)
    assert main(["robots", "download", "unimal-100", "--from", str(archive)]) == 0
    out = capsys.readouterr().out
    assert "installed unimal-100" in out and "train 2, test 2 robots" in out
    assert "note: the archive has no kinematics or dynamics robots" in out
    assert main(["robots", "inspect", "unimal-100/test", "--json"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(records) == 2 and all(r["outside_design_space"] == [] for r in records)
    assert main(["robots", "download", "unimal-100", "--from", str(archive)]) == 0
    assert "already installed" in capsys.readouterr().out

    import gymnasium as gym

    import modumorph

    env = gym.make(modumorph.ENV_ID, robot=f"unimal-100/test/{records[0]['name']}")
    assert env.unwrapped.morphology.name == records[0]["name"]
    env.close()


def test_download_bad_source_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "modumorph", "robots", "download", "unimal-100", "--from",
         str(tmp_path / "nothing.zip")],
        capture_output=True, text=True, timeout=300, env=_no_download_cache(tmp_path),
    )  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nothing.zip: --from: no such archive file" in lines[0]


def test_the_entry_point_is_the_commands_main_and_package_data_exists():
    """pyproject's ``modumorph`` script is :func:`modumorph.commands.main`, and every file
    pattern it ships matches a file (it once declared assets/*.xml, which never existed)."""
    import importlib
    import tomllib

    root = Path(__file__).resolve().parents[1]
    project = tomllib.loads((root / "pyproject.toml").read_text())
    target = project["project"]["scripts"]["modumorph"]
    module, _, name = target.partition(":")
    assert target == "modumorph.commands:main"
    assert getattr(importlib.import_module(module), name) is main
    for pattern in project["tool"]["setuptools"]["package-data"]["modumorph"]:
        assert list((root / "src" / "modumorph").glob(pattern)), pattern


def test_evaluate_uses_no_more_workers_than_the_cpus_it_may_run_on(monkeypatch):
    """Under an affinity mask (taskset, a cluster's cgroup) the config's workers are capped at
    the CPUs this process may use, not at all the machine's; an explicit --workers is kept."""
    from types import SimpleNamespace

    import modumorph.envs.vector as vector
    from modumorph.commands.evaluate import _workers

    monkeypatch.setattr(vector, "usable_cpus", lambda: 1)
    cfg = SimpleNamespace(workers=2)
    assert _workers(SimpleNamespace(workers=None), cfg) == 1
    assert _workers(SimpleNamespace(workers=3), cfg) == 3
    monkeypatch.setattr(vector, "usable_cpus", lambda: 4)
    assert _workers(SimpleNamespace(workers=None), cfg) == 2


def test_train_ends_with_the_per_robot_curve_and_the_command_that_renders_it(tmp_path, capsys):
    """The closing lines of ``modumorph train``: the per-robot training return (the paper's
    curve, read back from the run's metrics), where the curve is, the zero-shot score, and a
    render command that works as printed."""
    import csv
    import shlex

    import numpy as np

    from modumorph.robots.generate import generate_suite

    generate_suite(tmp_path / "s" / "train", count=2, seed=3)
    generate_suite(tmp_path / "s" / "test", count=1, seed=4)
    run_dir = tmp_path / "run"
    assert main(["train", "--preset", "smoke", "--robots", str(tmp_path / "s" / "train"),
                 "--out", str(run_dir), "--no-progress", "--steps", "512"]) == 0  # fmt: skip
    lines = capsys.readouterr().out.strip().splitlines()
    curve, where, zero_shot, unseen, watch = lines[-5:]
    with open(run_dir / "metrics.csv", newline="") as f:
        ret = np.array([float(r["robot_return"]) for r in csv.DictReader(f)])
    ret = ret[np.isfinite(ret)]
    k = max(1, len(ret) // 5)
    assert curve.startswith("training return per robot")
    assert f"{np.mean(ret[:k]):.1f} in the first fifth" in curve
    assert f"{np.mean(ret[-k:]):.1f} in the last" in curve and "ending in a fall" in curve
    assert where.startswith(f"curve: {run_dir / 'metrics.csv'}")
    assert zero_shot.startswith("zero-shot on 1 held-out file (")
    assert unseen.startswith("distinct unseen robots: ") and "0 files of training robots" in unseen
    assert watch.startswith("watch it: modumorph render ")
    argv = shlex.split(watch.removeprefix("watch it: modumorph "))
    assert main([*argv, "--steps", "4", "--width", "64", "--height", "48"]) == 0
    assert (run_dir / "walk.gif").is_file() and (run_dir / "walk.png").is_file()
