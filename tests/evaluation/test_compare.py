"""compare: Welch's-test marks against scipy, the three output formats, run selection."""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy import stats as sps

from modumorph.commands import main
from modumorph.errors import ModumorphError
from modumorph.evaluation.compare import RunScore, build_table
from modumorph.evaluation.compare_formats import to_csv, to_latex, to_markdown
from modumorph.evaluation.evaluate import Evaluation, write_files
from modumorph.evaluation.stats import fmt_number, mark_best, mean_std, suite_mean, welch
from modumorph.evaluation.zero_shot import RobotResult, make_protocol
from tests.evaluation import fake_run

# FT: modumorph best; fa close (p > 0.05); metamorph-star far (p < 0.05).
FT = {"modumorph": [1490.0, 1430.0, 1550.0], "fa": [1439.0, 1410.0, 1468.0],
      "metamorph-star": [1266.0, 1250.0, 1282.0]}  # fmt: skip
VT = {"modumorph": [900.0, 910.0, 920.0], "fa": [700.0, 710.0, 720.0],
      "metamorph-star": [960.0, 1000.0, 1040.0]}  # fmt: skip


# FT over the distinct unseen robots: another best (fa), so each split is marked on its own.
FT_UNSEEN = {"modumorph": [700.0, 650.0, 750.0], "fa": [800.0, 790.0, 810.0],
             "metamorph-star": [600.0, 610.0, 620.0]}  # fmt: skip


def _score(task: str, method: str, seed: int, value: float, unseen: float | None) -> RunScore:
    return RunScore(Path(f"/runs/{task}/{method}/{seed}"), method, task, seed, "test_paper",
                    value, "same", unseen, 102, None if unseen is None else 86)  # fmt: skip


def _scores(table: dict[str, dict[str, list[float]]],
            unseen: dict[str, dict[str, list[float]]] | None = None) -> list[RunScore]:  # fmt: skip
    unseen = unseen or {}
    return [
        _score(task, m, seed, v, unseen[task][m][i] if task in unseen else None)
        for task, cells in table.items()
        for m, values in cells.items()
        for i, (seed, v) in enumerate(zip((1409, 1410, 1411), values, strict=False))
    ]


def test_numbers_in_tables_have_no_minus_sign_on_a_rounded_zero():
    assert fmt_number(-0.4) == "0" and fmt_number(-0.04, 1) == "0.0"
    assert fmt_number(-0.6) == "-1" and fmt_number(-1234.5) == "-1,234"
    assert fmt_number(2014.0) == "2,014" and fmt_number(0.0) == "0"
    assert (
        fmt_number(-0.04, 1, grouping=False) == "0.0" and fmt_number(-1234.5, 1, False) == "-1234.5"
    )


def test_welch_matches_scipy_and_decides_the_degenerate_cases():
    far, close = welch(FT["metamorph-star"], FT["modumorph"]), welch(FT["fa"], FT["modumorph"])
    assert far.p == sps.ttest_ind(FT["metamorph-star"], FT["modumorph"], equal_var=False).pvalue
    assert close.p == sps.ttest_ind(FT["fa"], FT["modumorph"], equal_var=False).pvalue
    assert far.p < 0.05 < close.p
    assert not welch([1.0], [1.0, 2.0]).testable
    assert welch([2.0, 2.0], [2.0, 2.0]).p == 1.0 and welch([1.0, 1.0], [2.0, 2.0]).p == 0.0
    marks = mark_best(FT)
    assert marks.best == "modumorph"
    assert marks.not_different("fa") and not marks.not_different("metamorph-star")
    assert suite_mean({"a": [1.0, 3.0], "b": [10.0]}) == 6.0  # robots weigh the same
    assert mean_std([1.0, 3.0]) == (2.0, 1.0) and mean_std([1.0, 3.0], ddof=1)[1] == np.sqrt(2)


def test_table_marks_and_the_three_formats():
    table = build_table(_scores({"ft": FT, "vt": VT}, {"ft": FT_UNSEEN}))
    assert table.groups == ["metamorph-star", "fa", "modumorph"]  # the paper's order
    assert table.tasks == ["ft", "vt"]
    ft = {g: table.cells[(g, "ft")] for g in table.groups}
    assert ft["modumorph"].best and ft["fa"].not_different
    assert not ft["metamorph-star"].best and not ft["metamorph-star"].not_different
    assert ft["fa"].p_value == sps.ttest_ind(FT["fa"], FT["modumorph"], equal_var=False).pvalue
    assert table.cells[("metamorph-star", "vt")].best
    mean, std = ft["modumorph"].mean, ft["modumorph"].std
    assert (mean, std) == (1490.0, float(np.std(FT["modumorph"])))

    unseen = {g: table.unseen[(g, "ft")] for g in table.groups}
    assert unseen["fa"].best and unseen["modumorph"].not_different  # marked on its own
    assert unseen["fa"].values == FT_UNSEEN["fa"] and ("fa", "vt") not in table.unseen
    assert (
        unseen["modumorph"].p_value
        == sps.ttest_ind(FT_UNSEEN["modumorph"], FT_UNSEEN["fa"], equal_var=False).pvalue
    )

    md = to_markdown(table)
    lines = md.splitlines()
    assert lines[0] == ("| Method | FT (all 102) | FT (distinct unseen 86) | VT (all 102) | "
                        "VT (distinct unseen) |")  # fmt: skip
    assert lines[2] == "| MetaMorph* | 1266 ± 13 | 610 ± 8 | **1000 ± 33** | n/a |"
    assert "| FA | 1439 ± 24 † | **800 ± 8** |" in lines[3]
    assert lines[4].startswith("| FA+HN | **1490 ± 49** | 700 ± 41 † |")
    assert "Welch's t-test" in md and "3 training seed(s)" in md
    assert "distinct unseen: each robot once" in md

    tex = to_latex(table, transpose=True)  # the paper's orientation
    assert r"Environment & MetaMorph* & FA & FA+HN \\" in tex
    assert r"FT (all 102) & $1266\pm13$ & $\underline{1439\pm24}$ & $\bf{1490\pm49}$ \\" in tex
    assert (r"FT (distinct unseen 86) & $610\pm8$ & $\bf{800\pm8}$ & $\underline{700\pm41}$ \\"
            in tex)  # fmt: skip
    assert r"\toprule" in tex and r"\bottomrule" in tex

    rows = list(csv.DictReader(io.StringIO(to_csv(table))))
    by = {(r["method"], r["task"]): r for r in rows}
    assert by[("modumorph", "ft")]["best"] == "true"
    assert by[("fa", "ft")]["not_significantly_different"] == "true"
    assert by[("metamorph-star", "ft")]["not_significantly_different"] == "false"
    assert float(by[("fa", "ft")]["p_value_vs_best"]) == ft["fa"].p_value
    assert by[("fa", "ft")]["seeds"] == "1409;1410;1411"
    assert by[("fa", "ft")]["unseen_best"] == "true" and by[("fa", "ft")]["n_robots"] == "102"
    assert float(by[("fa", "ft")]["unseen_mean"]) == 800.0
    assert by[("fa", "ft")]["n_distinct_unseen"] == "86" and by[("fa", "vt")]["unseen_mean"] == ""


def test_single_seed_has_no_test_and_says_so():
    table = build_table(_scores({"ft": {"fa": [10.0], "modumorph": [12.0]}}))
    assert table.cells[("modumorph", "ft")].best
    assert not table.cells[("fa", "ft")].not_different
    md = to_markdown(table)
    assert "†" not in md.split("\n\n")[0] and "Single seed per cell" in md
    assert "Single seed per cell" in to_latex(table)
    row = next(r for r in csv.DictReader(io.StringIO(to_csv(table))) if r["method"] == "fa")
    assert row["p_value_vs_best"] == "" and row["test"] == "fewer than 2 seeds"
    mixed = build_table(_scores({"ft": {"fa": [10.0], "modumorph": [12.0, 13.0]}}))
    assert "No significance test (fewer than 2 seeds) for: FA on FT" in to_markdown(mixed)
    # a single seed above entries of several is not ranked: neither best nor tied
    high = build_table(_scores({"ft": {"fa": [20.0], "modumorph": [12.0, 13.0]}}))
    assert high.cells[("modumorph", "ft")].best and not high.cells[("fa", "ft")].best
    assert not high.cells[("fa", "ft")].not_different
    assert "No significance test (fewer than 2 seeds) for: FA on FT" in to_markdown(high)


def test_duplicates_and_mixed_protocols_are_refused():
    scores = _scores({"ft": FT})
    with pytest.raises(ModumorphError, match="both method fa on ft with seed 1409"):
        build_table([*scores, scores[3]])
    odd = RunScore(Path("/x"), "hn", "ft", 1409, "other", 1.0, "different")
    with pytest.raises(ModumorphError, match="evaluated differently"):
        build_table([*scores, odd])


def _evaluation(run: Path, name: str, means: list[float], episodes: int = 2) -> None:
    protocol = make_protocol("paper", episodes=episodes)
    names = tuple(f"robot{i}" for i in range(len(means)))
    header = {"name": name, "method": "x", "task": "ft", "checkpoint": {}, "suite": "/s",
              "suite_name": "test", "protocol": protocol.to_dict()}  # fmt: skip
    results = {n: RobotResult(n, [m] * episodes, [1000] * episodes) for n, m in zip(names, means, strict=True)}  # fmt: skip
    (run / "evaluation" / name).mkdir(parents=True)
    write_files(Evaluation(run / "evaluation" / name, header, names, results, {}))


def test_compare_command_on_run_directories(tmp_path, capsys):
    runs = []
    for method, values in FT.items():
        for seed, value in zip((1409, 1410, 1411), values, strict=True):
            run = fake_run(tmp_path / f"{method}-{seed}", checkpoint=False, method=method,
                           seed=seed)  # fmt: skip
            _evaluation(run, "test_paper", [value - 1.0, value + 1.0])
            runs.append(str(run))
    out = tmp_path / "table.csv"
    assert main(["compare", *runs, "--format", "csv", "--out", str(out)]) == 0
    rows = {r["method"]: r for r in csv.DictReader(out.open())}
    assert float(rows["modumorph"]["mean"]) == 1490.0 and rows["modumorph"]["best"] == "true"
    assert rows["fa"]["not_significantly_different"] == "true"
    assert main(["compare", *runs]) == 0
    out = capsys.readouterr().out
    assert "**1490 ± 49**" in out
    assert "- FT: evaluation test_paper, paper" in out  # which evaluation the column used
    # a second evaluation, even a newer one, is never picked silently: --eval chooses
    newest = Path(runs[0])
    _evaluation(newest, "later", [0.0, 0.0], episodes=3)
    os.utime(newest / "evaluation" / "later" / "returns.json", (2e9, 2e9))
    assert main(["compare", *runs]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "2 complete evaluations on it (later, test_paper); choose one with --eval" in err
    assert main(["compare", *runs, "--eval", "test_paper"]) == 0
    capsys.readouterr()
    # a run without any evaluation: one line naming it
    bare = fake_run(tmp_path / "bare", checkpoint=False)
    assert main(["compare", *runs[1:], str(bare)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bare: no evaluation" in err
    assert main(["compare", runs[0], "--eval", "nope"]) == 2
    assert "no evaluation named 'nope'" in capsys.readouterr().err


def test_the_same_protocol_in_other_words_compares_and_another_protocol_does_not(tmp_path):
    """Runs are compared by their protocol's fields: a file whose description was written in
    other words (an earlier wording of the same protocol) is not "evaluated differently"."""
    from modumorph.evaluation.compare import compare_runs

    runs = []
    for seed, value in zip((1409, 1410), (10.0, 12.0), strict=True):
        for method in ("modumorph", "metamorph-star"):
            run = fake_run(tmp_path / f"{method}-{seed}", checkpoint=False, method=method,
                           seed=seed)  # fmt: skip
            _evaluation(run, "test_paper", [value, value + 2.0])
            runs.append(run)
    returns = runs[0] / "evaluation" / "test_paper" / "returns.json"
    data = json.loads(returns.read_text())
    data["protocol"]["description"] = "paper: 2 episodes per robot, in older words"
    returns.write_text(json.dumps(data))
    table = compare_runs([str(r) for r in runs], "method", "test_paper", 0.05, 0)
    assert "in older words" not in table.signatures["ft"]
    assert "(the paper's is 64)" in table.signatures["ft"]
    data["protocol"]["episodes"] = 3  # another protocol: refused
    returns.write_text(json.dumps(data))
    with pytest.raises(ModumorphError, match="evaluated differently"):
        compare_runs([str(r) for r in runs], "method", "test_paper", 0.05, 0)


def test_the_default_is_the_evaluation_on_the_runs_own_test_split(tmp_path, capsys):
    """Without --eval, a run with a test split scores on it, whatever else it was evaluated
    on and however recently; an incomplete evaluation there is never used."""
    from modumorph.evaluation.compare import run_score

    suite = tmp_path / "robots"
    run = fake_run(tmp_path / "run", checkpoint=False, eval_robots=str(suite))
    (suite / "xml").mkdir(parents=True)
    (suite / "xml" / "r.xml").write_text("<mujoco/>")
    _evaluation(run, "own", [10.0, 20.0])
    _evaluation(run, "elsewhere", [1.0, 1.0])
    for name, path in (("own", suite), ("elsewhere", tmp_path / "other")):
        data = json.loads((run / "evaluation" / name / "returns.json").read_text())
        data["suite"] = str(path.resolve())
        (run / "evaluation" / name / "returns.json").write_text(json.dumps(data))
    os.utime(run / "evaluation" / "elsewhere" / "returns.json", (2e9, 2e9))  # newer
    score = run_score(run)
    assert score.evaluation == "own" and score.score == 15.0
    data["suite"] = str(suite.resolve())  # now both are on the test split: ambiguous
    (run / "evaluation" / "elsewhere" / "returns.json").write_text(json.dumps(data))
    with pytest.raises(ModumorphError, match=r"2 complete evaluations on its test split"):
        run_score(run)
    data.update(complete=False)  # an incomplete one is not a candidate
    (run / "evaluation" / "elsewhere" / "returns.json").write_text(json.dumps(data))
    assert run_score(run).evaluation == "own"


def test_the_parts_of_a_variants_evaluation_are_not_a_zero_shot_score(tmp_path):
    """A run without a test split, evaluated on other robots and on variants, scores on the
    other robots: the variants' kinematics/, dynamics/ and originals/ are not candidates."""
    from modumorph.evaluation.compare import run_score

    run = fake_run(tmp_path / "run", checkpoint=False)
    _evaluation(run, "my_test_paper", [10.0, 20.0])
    for group in ("kinematics", "dynamics", "originals"):
        _evaluation(run, f"variants/{group}", [1.0, 1.0])
    (run / "evaluation" / "variants" / "variants.json").write_text("{}")
    score = run_score(run)
    assert score.evaluation == "my_test_paper" and score.score == 15.0
    assert run_score(run, "variants/originals").score == 1.0  # still there when named


def test_the_training_commands_zero_shot_json_is_read(tmp_path):
    import json

    from modumorph.evaluation.compare import run_score

    run = fake_run(tmp_path / "run", checkpoint=False)
    (run / "evaluation").mkdir()
    data = {"protocol": "4 episodes per robot", "suite": "/x/test", "mean": 7.5,
            "returns": {"a": [5.0, 5.0], "b": [10.0, 10.0]}}  # fmt: skip
    (run / "evaluation" / "zero_shot.json").write_text(json.dumps(data))
    score = run_score(run)
    assert score.evaluation == "zero_shot" and score.score == 7.5 and score.group == "modumorph"


def test_compare_scores_the_distinct_unseen_robots_beside_all(tmp_path, capsys):
    """Evaluations written without identities are compared by content with the run's training
    suite: the training robot in the test folder is left out of the distinct-unseen column."""
    from modumorph.robots.generate import generate_suite

    train, test = tmp_path / "train", tmp_path / "test"
    generate_suite(train, count=1, seed=2)
    generate_suite(test, count=2, seed=3)  # gen-3-0 and gen-3-1; gen-3-1 becomes gen-2-0
    for sub, ext in (("xml", ".xml"), ("metadata", ".json")):
        (test / sub / f"gen-3-1{ext}").write_text((train / sub / f"gen-2-0{ext}").read_text())
    runs = []
    for method, values in (("modumorph", [10.0, 12.0]), ("fa", [20.0, 22.0])):
        for seed, value in zip((1409, 1410), values, strict=True):
            run = fake_run(tmp_path / f"{method}-{seed}", train, checkpoint=False,
                           method=method, seed=seed)  # fmt: skip
            _evaluation(run, "test_paper", [value, 100.0 * value])
            data = json.loads((run / "evaluation" / "test_paper" / "returns.json").read_text())
            data["robots"] = {f"gen-3-{i}": r for i, r in enumerate(data["robots"].values())}
            data["suite"] = str(test)
            (run / "evaluation" / "test_paper" / "returns.json").write_text(json.dumps(data))
            runs.append(str(run))
    assert main(["compare", *runs, "--decimals", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| Method | FT (all 2) | FT (distinct unseen 1) |"
    assert lines[2] == "| FA | **1060.5 ± 50.5** | **21.0 ± 1.0** |"  # gen-3-0 only
    assert lines[3] == "| FA+HN | 555.5 ± 50.5 | 11.0 ± 1.0 |"
    assert ("- Warning (FT): 1 of the 2 evaluation files are training robots; the all column "
            "is not a zero-shot score there, the distinct unseen column leaves them out.") \
        in lines  # fmt: skip


def test_every_overlap_warning_says_it_in_one_wording():
    from modumorph.evaluation.unseen import overlap_phrase

    assert overlap_phrase(5, 102, 90, "unimal-100/train") == (
        "5 of the 102 evaluation files are training robots (of unimal-100/train) and 12 "
        "repeat another file's robot"
    )
    assert overlap_phrase(1, 2, 2) == "1 of the 2 evaluation files are training robots"
    assert overlap_phrase(3, None, None) == "3 of the evaluation files are training robots"
