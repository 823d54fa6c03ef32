"""benchmarks/learning_progress.py, run as a script on a committed light record: the
single-robot anchor of docs/learning/sr_anchor, whose README states when it first passed a
return of 500."""

from __future__ import annotations

import os
import subprocess
import sys

from tests.conftest import REPO

ANCHOR = REPO / "docs" / "learning" / "sr_anchor"
SCRIPT = REPO / "benchmarks" / "learning_progress.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip


def test_the_anchor_passes_500_where_its_readme_says(tmp_path):
    proc = _run(f"{ANCHOR}=mlp", "--out", str(tmp_path / "p"))
    assert proc.returncode == 0, proc.stderr
    row = next(x for x in (tmp_path / "p.md").read_text().splitlines() if x.startswith("| mlp"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[-1] == "0.31M"  # 311,296 steps (iteration 76 of 4096)
    assert cells[3] == "episodes"  # a record of an older version: per-episode means only
    assert float(cells[4]) > 500 and cells[1] == "0.91M" and cells[4] == cells[7]
    assert (tmp_path / "p.png").is_file() and "wrote" in proc.stdout


def test_a_folder_that_is_not_a_run_is_one_line(tmp_path):
    proc = _run(str(tmp_path), "--out", str(tmp_path / "p"))
    assert proc.returncode == 2
    err = proc.stderr.strip()
    assert err.count("\n") == 0 and "not a run directory" in err
