"""benchmarks/bench_learning.py --combine, run as a script: several seeds' summaries in one
table, with Welch's t-test of each method against the first, and its record."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from scipy import stats

from tests.conftest import REPO

SCRIPT = REPO / "benchmarks" / "bench_learning.py"


def _summary(folder, seed: int, random: float, finals: dict[str, float]):
    folder.mkdir(parents=True)
    runs = {name: {"final_return": f, "ratio_to_random": f / random} for name, f in finals.items()}
    summary = {"meta": {"seed": seed}, "random": {"mean": random}, "runs": runs}
    (folder / "summary.json").write_text(json.dumps(summary))
    return str(folder)


def _run(tmp_path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"),
           "MODUMORPH_RESULTS": str(tmp_path / "results")}  # fmt: skip
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip


def test_combine_puts_seeds_side_by_side_with_welch(tmp_path):
    a = _summary(tmp_path / "a", 1409, 10.0, {"metamorph-star": 19.0, "modumorph": 28.0})
    b = _summary(tmp_path / "b", 1410, 12.0, {"metamorph-star": 22.0, "modumorph": 30.0})
    c = _summary(tmp_path / "c", 1411, 11.0, {"metamorph-star": 20.5, "modumorph": 27.0})
    # Folders out of seed order: every column and list still follows the seeds.
    proc = _run(tmp_path, "--combine", c, a, b, "--out", str(tmp_path / "out"))
    assert proc.returncode == 0, proc.stderr
    table = json.loads((tmp_path / "out" / "seeds.json").read_text())
    assert table["seeds"] == [1409, 1410, 1411]
    assert table["random"]["per_seed"] == [10.0, 12.0, 11.0]
    assert table["runs"]["modumorph"]["x_random_per_seed"] == pytest.approx([2.8, 2.5, 27 / 11])
    mm = table["runs"]["modumorph"]
    assert mm["final_per_seed"] == {"1409": 28.0, "1410": 30.0, "1411": 27.0}
    assert mm["mean"] == pytest.approx(85.0 / 3)
    assert mm["std"] == pytest.approx(stats.tstd([28.0, 30.0, 27.0]))
    ref = stats.ttest_ind([28.0, 30.0, 27.0], [19.0, 22.0, 20.5], equal_var=False)
    assert mm["welch_vs_metamorph-star"]["p"] == pytest.approx(ref.pvalue)
    assert "welch_vs_metamorph-star" not in table["runs"]["metamorph-star"]
    assert table["random"]["mean"] == pytest.approx(11.0)
    assert "modumorph" in proc.stdout
    assert not (tmp_path / "results").exists()  # a record only when asked for


def test_combine_records_the_ratio_with_the_machine(tmp_path):
    a = _summary(tmp_path / "a", 1409, 10.0, {"metamorph-star": 20.0, "modumorph": 30.0})
    b = _summary(tmp_path / "b", 1410, 10.0, {"metamorph-star": 20.0, "modumorph": 26.0})
    for _ in range(2):  # a new measurement appends a line
        proc = _run(tmp_path, "--combine", a, b, "--out", str(tmp_path / "out"), "--record")
        assert proc.returncode == 0, proc.stderr
    lines = (tmp_path / "results" / "learning_over_seeds.jsonl").read_text().splitlines()
    assert len(lines) == 2
    rec = json.loads(lines[-1])
    fields = ("what", "command", "commit", "cpu_model", "cpu_flags", "precision", "torch",
              "mujoco", "date", "numbers", "baseline", "ratio")  # fmt: skip
    assert set(fields) <= set(rec)
    assert rec["what"] == "learning_over_seeds" and rec["ratio"] == pytest.approx(28 / 20)
    assert "metamorph-star" in rec["baseline"] and rec["command"].startswith("python benchmarks/")
    assert set(rec["cpu_flags"]) <= {"avx2", "avx512f", "avx512_bf16", "amx_tile"}
    assert rec["torch"] and rec["numbers"]["runs"]["modumorph"]["mean"] == pytest.approx(28.0)
    assert "ratio 1.400" in proc.stderr


def test_combine_refuses_a_seed_twice_and_a_folder_without_results(tmp_path):
    a = _summary(tmp_path / "a", 1409, 10.0, {"modumorph": 28.0})
    b = _summary(tmp_path / "b", 1409, 10.0, {"modumorph": 29.0})
    proc = _run(tmp_path, "--combine", a, b, "--out", str(tmp_path / "out"))
    assert proc.returncode != 0 and "seed 1409 appears twice" in proc.stderr
    proc = _run(tmp_path, "--combine", str(tmp_path), "--out", str(tmp_path / "out"))
    assert proc.returncode != 0 and "no summary.json" in proc.stderr
