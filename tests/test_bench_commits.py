"""The A/B runner benchmarks/bench_commits.py, run as a script: ratios of this checkout to a
baseline commit, rounds alternating, each side importing its own checkout."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from tests.conftest import REPO

SCRIPT = REPO / "benchmarks" / "bench_commits.py"
needs_git = pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(),
                               reason="needs a git checkout")  # fmt: skip


def _run(tmp_path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"),
           "MODUMORPH_RESULTS": str(tmp_path / "results")}  # fmt: skip
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=300, cwd=REPO)  # fmt: skip


def _head() -> str:
    return subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()  # fmt: skip


@pytest.fixture(scope="module")
def base_tree(tmp_path_factory):
    """One kept baseline worktree (at HEAD) for the module's runs, removed at the end."""
    path = tmp_path_factory.mktemp("base") / "tree"
    yield path
    subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(path)],
                   capture_output=True)  # fmt: skip


# The benchmark command: each side tells by where it imported modumorph from whether it is
# this checkout ("new") or the baseline's tree; the new side's values grow by round (a count
# in a file), so the per-round ratios are 2, 2 and 3.
CODE = """
import json, modumorph, pathlib, sys
here = pathlib.Path(modumorph.__file__).resolve().is_relative_to(pathlib.Path({root!r}))
count = pathlib.Path({count!r})
n = int(count.read_text()) if count.exists() else 0
if here:
    count.write_text(str(n + 1))
v = [20.0, 20.0, 30.0][n] if here else 10.0
print(json.dumps({{"config": "cpu", "v": v, "ms": {{"new": 2.0 if here else 4.0}}}}))
"""


@needs_git
def test_median_ratios_per_key_each_side_its_own_checkout_and_the_record(tmp_path, base_tree):
    code = CODE.format(root=str(REPO), count=str(tmp_path / "count"))
    proc = _run(tmp_path, "--base", "HEAD", "--rounds", "3", "--key", "v", "--key", "ms.new",
                "--key", "ms.old", "--json", "--record", "--base-dir", str(base_tree),
                "--", "-c", code)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["base"] == _head()
    v, ms = out["results"]  # a key no line has (ms.old) is left out
    assert (v["line"], v["key"], v["rounds"]) == ("cpu", "v", 3)
    assert v["base_median"] == 10.0 and v["new_median"] == 20.0
    assert v["ratio_median"] == pytest.approx(2.0)
    assert (v["ratio_min"], v["ratio_max"]) == (pytest.approx(2.0), pytest.approx(3.0))
    assert ms["key"] == "ms.new" and ms["ratio_median"] == pytest.approx(0.5)
    (line,) = (tmp_path / "results" / "command_vs_base_commit.jsonl").read_text().splitlines()
    rec = json.loads(line)
    assert rec["ratio"] == pytest.approx(2.0) and rec["numbers"]["base"] == out["base"]
    assert out["base"][:10] in rec["baseline"]


@needs_git
def test_a_kept_tree_at_another_commit_is_refused(tmp_path, base_tree):
    if not base_tree.exists():
        _run(tmp_path, "--base", "HEAD", "--rounds", "1", "--key", "v", "--base-dir",
             str(base_tree), "--", "-c", "print('{\"v\": 1}')")  # fmt: skip
    proc = _run(tmp_path, "--base", "HEAD~1", "--key", "v", "--base-dir", str(base_tree),
                "--", "-c", "print(1)")  # fmt: skip
    assert proc.returncode != 0 and "holds" in proc.stderr


def test_the_command_is_required(tmp_path):
    proc = _run(tmp_path, "--key", "v")
    assert proc.returncode != 0 and "after '--'" in proc.stderr
