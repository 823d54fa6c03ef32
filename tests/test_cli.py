"""The ``modumorph`` command as a user runs it: help everywhere, one-line errors, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from modumorph.cli import main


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
        (["robots", "vary", "/nonexistent", "--out", "/tmp/x"], "not a robot suite"),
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
