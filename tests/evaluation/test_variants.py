"""Variants: one score per parameter, the ratio to the unvaried robots, folder errors."""

from __future__ import annotations

import csv
import json

import pytest

from modumorph.commands import main
from modumorph.errors import ModumorphError
from modumorph.evaluation.stats import variant_scores
from modumorph.evaluation.variants import VARIANTS_CSV, VARIANTS_JSON, open_variants
from modumorph.robots.generate import generate_suite
from modumorph.robots.variant_suites import vary_suite
from modumorph.robots.variations import PARAMETERS
from tests.evaluation import fake_run


def test_variant_scores_are_means_per_parameter_and_ratios_of_means():
    info = {"a_gear_0": ("a", "gear"), "a_gear_1": ("a", "gear"), "b_gear_0": ("b", "gear"),
            "a_density_0": ("a", "density")}  # fmt: skip
    means = {"a_gear_0": 10.0, "a_gear_1": 20.0, "b_gear_0": 30.0, "a_density_0": 5.0}
    scores = variant_scores(means, info, {"a": 40.0, "b": 20.0, "c": 1000.0}, PARAMETERS)
    assert list(scores) == ["density", "gear"]  # the order of PARAMETERS, only those present
    gear = scores["gear"]
    assert gear.score == 20.0 and gear.robots == 3 and gear.originals == 2
    assert gear.original_score == 30.0 and gear.ratio == 20.0 / 30.0
    assert scores["density"].original_score == 40.0 and scores["density"].ratio == 5.0 / 40.0
    with pytest.raises(ValueError, match="no unvaried result for robot b"):
        variant_scores(means, info, {"a": 1.0})


def test_variant_names_without_metadata_are_parsed(tmp_path):
    for group, name in (("kinematics", "floor-1_limb_params_0"),
                        ("kinematics", "floor-1_joint_angle_3"),
                        ("dynamics", "floor-1_perturb_density_1"),
                        ("dynamics", "floor-2_gear_0")):  # fmt: skip
        (tmp_path / group / "xml").mkdir(parents=True, exist_ok=True)
        (tmp_path / group / "xml" / f"{name}.xml").write_text("<mujoco/>")
    variants = open_variants(tmp_path)
    assert variants.info == {
        "floor-1_limb_params_0": ("floor-1", "limb_params"),
        "floor-1_joint_angle_3": ("floor-1", "joint_angle"),
        "floor-1_perturb_density_1": ("floor-1", "density"),
        "floor-2_gear_0": ("floor-2", "gear"),
    }
    assert variants.originals == ["floor-1", "floor-2"]


def test_a_variants_dir_needs_both_subfolders(tmp_path):
    (tmp_path / "kinematics" / "xml").mkdir(parents=True)
    with pytest.raises(ModumorphError, match=r"no dynamics/xml folder") as err:
        open_variants(tmp_path)
    assert "\n" not in str(err.value)
    with pytest.raises(ModumorphError, match="does not exist"):
        open_variants(tmp_path / "missing")


def test_evaluate_variants_end_to_end(tmp_path, capsys):
    suite = tmp_path / "suite"
    generate_suite(suite, count=1, seed=2)
    vary_suite(suite, tmp_path / "var", seed=0, variants=1)
    run = fake_run(tmp_path / "run", suite)
    args = ["evaluate", str(run), "--variants", str(tmp_path / "var"), "--episodes", "1",
            "--workers", "0", "--episode-steps", "20", "--no-progress"]  # fmt: skip
    # the fake run's training suite is `suite`, so the originals are found without --robots
    assert main(args) == 0
    out = capsys.readouterr().out
    folder = run / "evaluation" / "var_paper_e1_t20"
    report = json.loads((folder / VARIANTS_JSON).read_text())
    assert report["complete"] and list(report["parameters"]) == list(PARAMETERS)
    assert report["skipped_variants"] == []  # from robots vary's vary.json
    originals = json.loads((folder / "originals" / "returns.json").read_text())
    assert list(originals["robots"]) == ["gen-2-0"]
    for parameter, entry in report["parameters"].items():
        group = "kinematics" if parameter in ("limb_params", "joint_angle") else "dynamics"
        data = json.loads((folder / group / "returns.json").read_text())
        name = f"gen-2-0_{parameter}_0"
        assert data["robots"][name]["parameter"] == parameter
        assert entry["score"] == data["robots"][name]["mean"] and entry["robots"] == 1
        assert entry["original_score"] == originals["suite_mean"]
        assert entry["ratio"] == pytest.approx(entry["score"] / entry["original_score"])
    rows = list(csv.DictReader((folder / VARIANTS_CSV).open()))
    assert [r["parameter"] for r in rows] == list(PARAMETERS)
    header = next(line for line in out.splitlines() if "armature" in line)
    assert header.split() == list(PARAMETERS)
    assert "ratio" in out
    # --robots pointing at a suite without the originals: one-line error
    other = tmp_path / "other"
    generate_suite(other, count=1, seed=9)
    assert main([*args, "--robots", str(other)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has no robot gen-2-0" in err


# -- the per-parameter table over runs ---------------------------------------------------------
# gear: modumorph best, fa tied (p > 0.05), metamorph-star far; damping: metamorph-star best.
GEAR = {"modumorph": [300.0, 320.0, 340.0], "metamorph-star": [100.0, 110.0, 120.0],
        "fa": [290.0, 330.0, 270.0]}  # fmt: skip
DAMPING = {"modumorph": [50.0, 60.0, 70.0], "metamorph-star": [200.0, 210.0, 190.0],
           "fa": [10.0, 20.0, 30.0]}  # fmt: skip


def _variant_run(root, method, i, seed, name="study_variants", complete=True):
    folder = root / f"{method}-{seed}" / "evaluation" / name
    folder.mkdir(parents=True)
    params = {p: {"score": table[method][i], "ratio": table[method][i] / 1000.0}
              for p, table in (("damping", DAMPING), ("gear", GEAR))}  # fmt: skip
    data = {"format": "modumorph-variants/1", "complete": complete, "parameters": params}
    (folder / VARIANTS_JSON).write_text(json.dumps(data))
    return root / f"{method}-{seed}"


def test_variant_table_marks_and_compares_over_seeds(tmp_path):
    import numpy as np
    from scipy import stats as sps

    from modumorph.evaluation.variants import (
        VariantRun,
        plot_variant_table,
        table_latex,
        table_markdown,
        variant_table,
    )

    runs = [(m, seed, _variant_run(tmp_path, m, i, seed))
            for m in ("fa", "metamorph-star", "modumorph")
            for i, seed in enumerate((1409, 1410, 1411))]  # fmt: skip
    table = variant_table(runs)
    assert table.methods == ["modumorph", "metamorph-star", "fa"]  # the paper's pair first
    assert table.parameters == ["damping", "gear"]  # PARAMETERS order, only those present
    gear = {m: table.cells[(m, "gear")] for m in table.methods}
    assert gear["modumorph"].best and gear["fa"].not_different
    assert not gear["metamorph-star"].not_different
    assert (gear["fa"].mean, gear["fa"].std) == pytest.approx(
        (np.mean(GEAR["fa"]), np.std(GEAR["fa"])), rel=1e-6
    )
    assert gear["fa"].seeds == [1409, 1410, 1411] and gear["fa"].values == GEAR["fa"]
    assert gear["fa"].p_vs_best == pytest.approx(
        sps.ttest_ind(GEAR["fa"], GEAR["modumorph"], equal_var=False).pvalue, rel=1e-9
    )
    assert table.cells[("metamorph-star", "damping")].best
    for p, data in (("gear", GEAR), ("damping", DAMPING)):
        expect = sps.ttest_ind(data["modumorph"], data["metamorph-star"], equal_var=False)
        assert table.modumorph_vs_star[p].p == pytest.approx(expect.pvalue, rel=1e-12)
    md = table_markdown(table).splitlines()
    assert md[0] == "| Method | damping | gear |"
    assert md[2] == "| ModuMorph (FA+HN) | 60.0 ± 8.2 | **320.0 ± 16.3** |"
    assert md[4] == "| FA | 20.0 ± 8.2 | <u>296.7 ± 24.9</u> |"
    assert md[5].startswith("| p (ModuMorph vs MetaMorph*) | ")
    tex = table_latex(table)
    assert r"$\bf{320.0\pm16.3}$" in tex and r"$\underline{296.7\pm24.9}$" in tex
    ratio = variant_table([VariantRun(*r) for r in runs], value="ratio")
    assert ratio.cells[("fa", "gear")].values == [v / 1000.0 for v in GEAR["fa"]]
    paths = plot_variant_table(table, tmp_path / "fig" / "variants")
    assert paths.png.stat().st_size > 0 and paths.pdf.is_file() and paths.panels == 2


def test_a_method_of_one_seed_is_not_ranked_beside_methods_of_three(tmp_path):
    """A single seed's mean has no spread to test: highest or not, it is neither best nor a
    tie while other methods have seeds; alone among single seeds it may be best."""
    from modumorph.evaluation.variants import table_markdown, variant_table

    runs = [(m, seed, _variant_run(tmp_path, m, i, seed))
            for m in ("metamorph-star", "modumorph")
            for i, seed in enumerate((1409, 1410, 1411))]  # fmt: skip
    folder = tmp_path / "hn-1409" / "evaluation" / "study_variants"
    folder.mkdir(parents=True)
    params = {p: {"score": 1000.0, "ratio": 1.0} for p in ("damping", "gear")}  # above all
    (folder / VARIANTS_JSON).write_text(json.dumps(
        {"format": "modumorph-variants/1", "complete": True, "parameters": params}))  # fmt: skip
    table = variant_table([*runs, ("hn", 1409, tmp_path / "hn-1409")])
    gear = {m: table.cells[(m, "gear")] for m in table.methods}
    assert gear["modumorph"].best and not gear["hn"].best and not gear["hn"].not_different
    assert table.cells[("metamorph-star", "damping")].best
    assert "best per parameter among methods with 2 or more seeds" in table_markdown(table)
    alone = variant_table([("hn", 1409, tmp_path / "hn-1409"), runs[0]])
    assert alone.cells[("hn", "gear")].best
    assert "among methods" not in table_markdown(alone)


def test_a_planned_method_without_runs_shows_as_not_run(tmp_path):
    from modumorph.evaluation.variants import table_latex, table_markdown, variant_table

    runs = [("fa", seed, _variant_run(tmp_path, "fa", i, seed))
            for i, seed in enumerate((1409, 1410, 1411))]  # fmt: skip
    table = variant_table(runs, expected=["modumorph", "metamorph-star", "fa"])
    assert table.methods == ["modumorph", "metamorph-star", "fa"]
    assert table.cells[("fa", "gear")].best and not table.modumorph_vs_star
    md = table_markdown(table).splitlines()
    assert md[2] == "| ModuMorph (FA+HN) | not run | not run |"
    assert md[3] == "| MetaMorph* | not run | not run |"
    assert md[4] == "| FA | **20.0 ± 8.2** | **296.7 ± 24.9** |"
    assert "over 3 training seeds" in md[-1] and "once both have runs" in md[-1]
    assert r"ModuMorph (FA+HN) & not run & not run \\" in table_latex(table)


def test_variant_table_refuses_what_it_cannot_compare(tmp_path):
    from modumorph.evaluation.variants import variant_table

    run = _variant_run(tmp_path, "fa", 0, 1409)
    with pytest.raises(ModumorphError, match="both fa with seed 1409"):
        variant_table([("fa", 1409, run), ("fa", 1409, run)])
    with pytest.raises(ModumorphError, match="0 variants evaluations"):
        variant_table([("fa", 1410, tmp_path / "nothing")])
    _variant_run(tmp_path / "more", "fa", 0, 1409)
    _variant_run(tmp_path / "more", "fa", 0, 1409, name="other")
    with pytest.raises(ModumorphError, match=r"2 variants evaluations \(other, study_variants\)"):
        variant_table([("fa", 1409, tmp_path / "more" / "fa-1409")])
    assert variant_table([("fa", 1409, tmp_path / "more" / "fa-1409", "other")]).methods == ["fa"]
    late = _variant_run(tmp_path / "late", "fa", 0, 1409, complete=False)
    with pytest.raises(ModumorphError, match="incomplete variants evaluation"):
        variant_table([("fa", 1409, late)])
