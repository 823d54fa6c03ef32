"""benchmarks/bench_learning.py --combine: several seeds' summaries in one table, with
Welch's t-test of each method against the first."""

from __future__ import annotations

import json

import pytest
from scipy import stats

from tests.conftest import benchmark_module


def _summary(folder, seed: int, random: float, finals: dict[str, float]):
    folder.mkdir(parents=True)
    runs = {name: {"final_return": f, "ratio_to_random": f / random} for name, f in finals.items()}
    summary = {"meta": {"seed": seed}, "random": {"mean": random}, "runs": runs}
    (folder / "summary.json").write_text(json.dumps(summary))
    return str(folder)


def test_combine_puts_seeds_side_by_side_with_welch(tmp_path, capsys):
    a = _summary(tmp_path / "a", 1409, 10.0, {"metamorph-star": 19.0, "modumorph": 28.0})
    b = _summary(tmp_path / "b", 1410, 12.0, {"metamorph-star": 22.0, "modumorph": 30.0})
    c = _summary(tmp_path / "c", 1411, 11.0, {"metamorph-star": 20.5, "modumorph": 27.0})
    with benchmark_module("bench_learning") as bench:
        # Folders out of seed order: every column and list still follows the seeds.
        assert bench.main(["--combine", c, a, b, "--out", str(tmp_path / "out")]) == 0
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
    assert "modumorph" in capsys.readouterr().out


def test_combine_refuses_a_seed_twice_and_a_folder_without_results(tmp_path):
    a = _summary(tmp_path / "a", 1409, 10.0, {"modumorph": 28.0})
    b = _summary(tmp_path / "b", 1409, 10.0, {"modumorph": 29.0})
    with benchmark_module("bench_learning") as bench:
        with pytest.raises(SystemExit, match="seed 1409 appears twice"):
            bench.main(["--combine", a, b, "--out", str(tmp_path / "out")])
        with pytest.raises(SystemExit, match="no summary.json"):
            bench.main(["--combine", str(tmp_path), "--out", str(tmp_path / "out")])
