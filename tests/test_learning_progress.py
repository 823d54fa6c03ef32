"""benchmarks/learning_progress.py on a committed light record: the single-robot anchor of
docs/learning/sr_anchor, whose README states when it first passed a return of 500."""

from __future__ import annotations

from pathlib import Path

from tests.conftest import benchmark_module

ANCHOR = Path(__file__).resolve().parents[1] / "docs" / "learning" / "sr_anchor"


def test_the_anchor_passes_500_where_its_readme_says(tmp_path, capsys):
    with benchmark_module("learning_progress") as bench:
        assert bench.main([f"{ANCHOR}=mlp", "--out", str(tmp_path / "p")]) == 0
    row = next(x for x in (tmp_path / "p.md").read_text().splitlines() if x.startswith("| mlp"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[-1] == "0.31M"  # 311,296 steps (iteration 76 of 4096)
    assert cells[3] == "episodes"  # a record of an older version: per-episode means only
    assert float(cells[4]) > 500 and cells[1] == "0.91M" and cells[4] == cells[7]
    assert (tmp_path / "p.png").is_file() and "wrote" in capsys.readouterr().out


def test_a_folder_that_is_not_a_run_is_one_line(tmp_path, capsys):
    with benchmark_module("learning_progress") as bench:
        assert bench.main([str(tmp_path), "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "not a run directory" in err
