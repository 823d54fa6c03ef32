"""The A/B runner of benchmarks/bench_commits.py: ratios of this checkout to a baseline commit,
rounds alternating, each side importing its own checkout."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.conftest import benchmark_module

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    with benchmark_module("bench_commits") as module:
        yield module


def test_summary_pairs_lines_by_position_and_takes_median_ratios(bench):
    base = [[{"config": "cpu", "v": 10.0}], [{"config": "cpu", "v": 20.0}],
            [{"config": "cpu", "v": 10.0}]]  # fmt: skip
    new = [[{"config": "cpu", "v": 20.0}], [{"config": "cpu", "v": 20.0}],
           [{"config": "cpu", "v": 30.0}]]  # fmt: skip
    (s,) = bench.summarise(base, new, ["v"], [])
    assert s["line"] == "cpu" and s["key"] == "v" and s["rounds"] == 3
    assert s["base_median"] == 10.0 and s["new_median"] == 20.0
    assert s["ratio_median"] == pytest.approx(2.0)
    assert (s["ratio_min"], s["ratio_max"]) == (pytest.approx(1.0), pytest.approx(3.0))


def test_dotted_keys_read_nested_fields(bench):
    base = [[{"part": "policy", "ms": {"new": 4.0}}]]
    new = [[{"part": "policy", "ms": {"new": 2.0}}]]
    (s,) = bench.summarise(base, new, ["ms.new", "ms.old"], [])  # a missing key is left out
    assert s["line"] == "policy" and s["key"] == "ms.new" and s["ratio_median"] == 0.5


def test_the_command_is_required(bench):
    with pytest.raises(SystemExit, match="after '--'"):
        bench.parse(["--key", "v"])


@pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout"
)
def test_each_side_imports_its_own_checkout(bench, tmp_path, capsys):
    # The command prints where modumorph was imported from: the baseline side must see the
    # worktree's copy, the new side this checkout's.
    code = ("import json, modumorph, pathlib; p = pathlib.Path(modumorph.__file__).resolve(); "
            f"print(json.dumps({{'here': float(p.is_relative_to({str(ROOT)!r})) }}))")  # fmt: skip
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True).stdout.strip()  # fmt: skip
    base_dir = tmp_path / "base"
    try:
        assert bench.main(["--base", head, "--rounds", "2", "--key", "here", "--json",
                           "--base-dir", str(base_dir), "--", "-c", code]) == 0  # fmt: skip
        first = capsys.readouterr().out
        with pytest.raises(SystemExit, match="holds"):  # a kept tree at another commit
            bench.main(["--base", f"{head}~1", "--key", "here", "--base-dir", str(base_dir),
                        "--", "-c", code])  # fmt: skip
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base_dir)],
                       capture_output=True)  # fmt: skip
    out = json.loads(first.strip().splitlines()[-1])
    assert out["base"] == head
    (s,) = out["results"]
    assert s["new_median"] == 1.0 and s["base_median"] == 0.0  # the base side ran its own copy
