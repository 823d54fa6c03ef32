"""``modumorph study`` as a user runs it, on a tiny plan: the smoke preset, two generated
suites of two robots, two cells (FT with ModuMorph, MetaMorph* and the widened MetaMorph*;
incline with ModuMorph) x 2 seeds of 256 steps, one evaluation episode per robot. The study
is trained once (module fixture); the other tests rerun the command against it."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from modumorph.commands import main
from modumorph.envs.vector import usable_cpus
from modumorph.robots.generate import generate_suite
from modumorph.robots.variations import PARAMETERS
from modumorph.study import plan as study_plan
from modumorph.study.driver import Slots

SEEDS = (1409, 1410)
STEPS = 256  # 2 iterations of the smoke preset's 2 envs x 64 steps
# in plan order: cell by cell, seed-major inside a cell
RUNS = (
    [f"ft/{a}-s{s}" for s in SEEDS for a in ("modumorph", "metamorph-star")]
    + [f"ft/metamorph-star-wide-s{s}" for s in SEEDS]
    + [f"incline/modumorph-s{s}" for s in SEEDS]
)


def study(*args) -> int:
    return main([str(a) for a in args])


def tiny_plan(suites: SimpleNamespace, steps: int = STEPS, seeds=SEEDS) -> study_plan.Plan:
    return study_plan.Plan(
        cells=(
            study_plan.Cell("ft", ("modumorph", "metamorph-star"), steps=steps, variants=True),
            study_plan.Cell("ft", ("metamorph-star-wide",), steps=steps, variants=True),
            study_plan.Cell("incline", ("modumorph",), steps=steps),
        ),
        seeds=tuple(seeds), robots=str(suites.train), test_robots=str(suites.test),
        episodes=1, preset="smoke", overrides=("ppo.epochs=1", "workers=0"),
        variants=study_plan.Variants(robots=2, seed=0, per_parameter=1, episodes=1,
                                     episode_steps=64),
    )  # fmt: skip


def plan_file(path: Path, plan: study_plan.Plan) -> Path:
    study_plan.write_plan(plan, path)
    return path


def ran_commands(output: str) -> list[str]:
    """The modumorph commands the driver ran (it prints each as ``+ python -m ...``)."""
    return [line for line in output.splitlines() if line.startswith("+ ")]


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> SimpleNamespace:
    root = tmp_path_factory.mktemp("study")
    s = SimpleNamespace(train=root / "train", test=root / "test", out=root / "out",
                        docs=root / "docs")  # fmt: skip
    generate_suite(s.train, count=2, seed=11)
    generate_suite(s.test, count=2, seed=12)
    s.plan = plan_file(root / "plan.json", tiny_plan(s))
    s.code = study("study", "run", "--out", s.out, "--docs", s.docs, "--plan", s.plan)
    return s


def test_run_trains_evaluates_and_records_every_run_of_the_plan(grid):
    assert grid.code == 0
    summary = json.loads((grid.docs / "summary.json").read_text())
    assert [r["run"] for r in summary] == RUNS
    for r in summary:
        assert r["env_steps"] == STEPS
        folder, name = r["run"].split("/")
        with open(grid.docs / folder / "runs" / name / "metrics.csv") as f:
            ended = sum(int(row["episodes"]) for row in csv.DictReader(f))
        # a training level, per robot, wherever an episode ended in the 256 steps
        assert math.isfinite(r["train_return_final"]) == (ended > 0), r["run"]
        assert (r["train_return_final_of"] == "robots") == (ended > 0), r["run"]
        assert math.isfinite(r["zero_shot_mean"]) and r["zero_shot_robots"] == 2
        assert r["episodes_per_robot"] == 1 and r["precision"] in ("bf16", "fp32")
        assert r["kl_early_stops"] >= 0 and r["iterations"] == 2
    params = {r["arm"]: r["parameters"] for r in summary if r["task"] == "ft"}
    assert params["metamorph-star-wide"] > params["metamorph-star"]  # widened
    for key in RUNS:
        rec = grid.docs / key.split("/")[0] / "runs" / key.split("/")[1]
        for f in ("config.yaml", "metrics.csv", "run_info.json",
                  "evaluation/study_test/returns.json"):  # fmt: skip
            assert (rec / f).is_file(), f"{key}: {f}"
        config = yaml.safe_load((rec / "config.yaml").read_text())
        assert config["ppo"]["epochs"] == 1 and config["task"] == key.split("/")[0]
        if "wide" in key:
            assert config["method"] == "metamorph-star"
            assert (config["policy"]["d_model"], config["policy"]["ff_dim"]) == (128, 336)
        info = json.loads((rec / "run_info.json").read_text())
        assert info["run"] == key and len(info["commits"]) == 1 and info["cpu_flags"] is not None
    assert not list(grid.docs.rglob("checkpoint.pt"))  # light records only
    assert not list(grid.docs.rglob("*.tmp"))
    table = (grid.docs / "table.md").read_text()
    assert "MetaMorph* wide" in table and "FA+HN" in table
    assert "| FT, paper | " in table and "1490 ± 59" in table
    incline = next(line for line in table.splitlines() if line.startswith("| Incline ("))
    # MetaMorph* and the wide control are planned nowhere on incline: "–", not a score
    assert incline.startswith("| Incline (256 steps of the paper's 100M): all ")
    assert incline.split("|")[2:4] == [" – ", " – "] and incline.split("|")[4].startswith(" **")
    # beside it, the distinct unseen robots of the same runs
    rows = table.splitlines()
    assert rows[rows.index(incline) + 1].startswith("| Incline: ")
    assert "distinct unseen test robots |" in rows[rows.index(incline) + 1]
    assert "Welch's t-test p =" in table
    assert "8 episodes" not in table and "1 episodes per robot (the paper: 64)" in table
    # one episode per robot has no spread to measure: no standard error claimed
    assert "standard error" not in table
    assert all(r["zero_shot_episode_se"] is None for r in summary)
    for folder in ("ft", "incline"):
        assert (grid.docs / folder / "curves.png").is_file()
        assert (grid.docs / folder / "table.md").is_file()
    status = (grid.docs / "status.md").read_text()
    assert all(f"- {key}: done" in status for key in RUNS)
    varied = [k for k in RUNS if k.startswith("ft/")]
    assert all(f"- {key}: done, variants done" in status for key in varied)


def test_the_ft_runs_are_evaluated_on_the_variants_and_tabled(grid):
    """The variants step after each FT run of a cell that asks for it; collect's
    per-parameter table (score and ratio) and figure, ModuMorph against MetaMorph*."""
    for key in RUNS:
        folder, name = key.split("/")
        path = grid.docs / folder / "runs" / name / "evaluation" / "study_variants"
        asked = folder == "ft"
        assert (path / "variants.json").is_file() == asked, key
        if asked:
            data = json.loads((path / "variants.json").read_text())
            assert data["complete"] and set(data["parameters"]) <= set(PARAMETERS)
    text = (grid.docs / "ft" / "variants.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    methods = [line.split(" | ")[0][2:] for line in rows[1:]]
    # ModuMorph and MetaMorph* first, the capacity control by its label, then the p-values of
    # ModuMorph against MetaMorph* (twice: scores, then ratios to the unvaried robots)
    assert methods[:4] == ["ModuMorph (FA+HN)", "MetaMorph*", "MetaMorph* wide",
                           "p (ModuMorph vs MetaMorph*)"]  # fmt: skip
    assert text.count("p (ModuMorph vs MetaMorph*)") == 2
    assert "1 variants per parameter of 2 training robots drawn with seed 0" in text
    assert "not the official variant files" in text
    assert (grid.docs / "ft" / "variants.png").is_file()
    assert "zero-shot on the variants" in (grid.docs / "table.md").read_text()
    assert not (grid.docs / "incline" / "variants.md").exists()
    saved = json.loads((grid.docs / "study.json").read_text())
    assert saved == json.loads((grid.out / "study.json").read_text())
    assert saved["format"] == study_plan.FORMAT


def test_a_second_run_trains_nothing_and_another_plan_is_refused(grid, capfd):
    stamps = {f: f.stat().st_mtime_ns for f in grid.out.rglob("metrics.csv")}
    assert len(stamps) == len(RUNS)
    capfd.readouterr()
    assert study("study", "run", "--out", grid.out, "--docs", grid.docs) == 0
    out = capfd.readouterr().out
    assert ran_commands(out) == []
    assert [line for line in out.splitlines() if line] == [f"{k}: done" for k in RUNS] + [
        f"{len(RUNS)} of {len(RUNS)} runs recorded; 0 env steps left to train"
    ]
    assert {f: f.stat().st_mtime_ns for f in grid.out.rglob("metrics.csv")} == stamps
    other = plan_file(grid.out.parent / "other.json", tiny_plan(grid, steps=128))
    saved = (grid.out / "study.json").read_text()
    for out in (grid.out, grid.out.with_name("other_out")):  # held by --out, then by --docs
        code = study("study", "run", "--out", out, "--docs", grid.docs, "--plan", other)
        captured = capfd.readouterr()
        err = captured.err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "study.json holds another plan" in err[0]
        assert ran_commands(captured.out) == []
    assert (grid.out / "study.json").read_text() == saved


def test_a_plan_that_only_reorders_the_cells_is_taken_and_trains_nothing(grid, capfd):
    plan = tiny_plan(grid)
    reordered = dataclasses.replace(plan, cells=plan.cells[::-1])
    path = plan_file(grid.out.parent / "reordered.json", reordered)
    capfd.readouterr()
    try:
        assert study("study", "run", "--out", grid.out, "--docs", grid.docs, "--plan", path) == 0
        out = capfd.readouterr().out
        assert ran_commands(out) == []
        assert [r.key for r in study_plan.read_plan(grid.out / "study.json").runs()] == [
            r.key for r in reordered.runs()]  # fmt: skip
        assert study_plan.read_plan(grid.docs / "study.json") == reordered
        # a changed seed is not a reordering
        other = dataclasses.replace(plan, seeds=(SEEDS[0] + 1,))
        code = study("study", "run", "--out", grid.out, "--docs", grid.docs,
                     "--plan", plan_file(grid.out.parent / "seeded.json", other))  # fmt: skip
        assert code == 2 and "holds another plan" in capfd.readouterr().err
    finally:  # the module's later tests read the plan in its first order
        for where in (grid.out, grid.docs):
            study_plan.write_plan(plan, where / "study.json")


def test_a_fresh_out_with_the_same_docs_skips_the_recorded_runs(grid, tmp_path, capfd):
    out = tmp_path / "elsewhere"  # another machine: only the committed docs folder
    capfd.readouterr()
    assert study("study", "run", "--out", out, "--docs", grid.docs) == 0
    assert ran_commands(capfd.readouterr().out) == []
    assert not (out / "ft").exists()


def test_status_and_collect(grid, tmp_path, capfd):
    capfd.readouterr()
    assert study("study", "status", "--out", grid.out, "--docs", tmp_path / "docs") == 0
    printed = capfd.readouterr()
    lines = printed.out.splitlines()
    assert lines[:-1] == [f"{k}: trained, not evaluated" for k in RUNS]  # nothing recorded there
    assert f"{tmp_path / 'docs'} holds no records of this study; pass --docs" in printed.err
    assert not (tmp_path / "docs").exists()  # a status writes nothing
    assert lines[-1] == f"0 of {len(RUNS)} runs recorded; 0 env steps left to train"
    out = tmp_path / "out"  # a run under way: how far its metrics go
    run = out / "ft" / "runs" / "modumorph-s1409"
    run.mkdir(parents=True)
    (out / "study.json").write_text((grid.out / "study.json").read_text())
    (run / "checkpoint.pt").write_bytes(b"")
    (run / "config.yaml").write_text((grid.out / "ft/runs/modumorph-s1409/config.yaml").read_text())
    (run / "metrics.csv").write_text("iteration,env_steps,mean_return\n1,128,0.5\n")
    assert study("study", "status", "--out", out, "--docs", tmp_path / "docs2") == 0
    assert capfd.readouterr().out.splitlines()[:2] == [
        "ft/modumorph-s1409: in progress: 128 of 256 env steps logged (resumes from its "
        "checkpoint)",
        "ft/metamorph-star-s1409: to do",
    ]
    # one record gone and no run of it here: its steps are left, at the recorded runs' pace
    docs3 = tmp_path / "docs3"
    shutil.copytree(grid.docs, docs3)
    shutil.rmtree(docs3 / RUNS[0].replace("/", "/runs/", 1))  # its record
    assert study("study", "status", "--out", tmp_path / "out3", "--docs", docs3) == 0
    paces = [float(np.median([float(row["steps_per_s"]) for row in
                              csv.DictReader(open(docs3 / k.replace("/", "/runs/", 1) /
                                                  "metrics.csv"))]))
             for k in RUNS[1:]]  # fmt: skip
    last = capfd.readouterr().out.splitlines()[-1]
    assert last.startswith(f"{len(RUNS) - 1} of {len(RUNS)} runs recorded; 256 env steps left")
    assert f"median pace of {np.median(paces):,.0f} env steps/s" in last
    (grid.docs / "table.md").unlink()
    assert study("study", "collect", "--out", grid.out, "--docs", grid.docs) == 0
    assert "MetaMorph* wide" in (grid.docs / "table.md").read_text()
    assert study("study", "status", "--out", tmp_path / "none") == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no study.json" in err[0]


ZERO_STEPS = '{"cells": [{"task": "ft", "arms": ["hn"]}], "variants": {"episode_steps": 0}}'


def test_bad_plans_and_options_are_one_line_errors(tmp_path, capfd):
    cases = {
        "[1, 2]": "not a study plan",
        '{"cells": []}': "no cells",
        '{"cells": [{"task": "ft", "arms": ["nope"]}]}': "unknown policy method 'nope'",
        '{"cells": [{"task": "moon", "arms": ["hn"]}]}': "moon",
        '{"cells": [{"task": "ft", "arms": ["hn", "hn"]}]}': "runs listed twice",
        "{": "cannot read the study plan",
        ZERO_STEPS: "variants.episode_steps: expected an integer >= 1, got 0",
    }
    for text, expected in cases.items():
        path = tmp_path / "plan.json"
        path.write_text(text)
        capfd.readouterr()
        assert study("study", "run", "--out", tmp_path / "o", "--plan", path) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0], (text, err)
        assert not (tmp_path / "o").exists()
    assert study("study", "run", "--out", tmp_path / "o", "--parallel", "0") == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and ">= 1, got 0" in err[0]
    assert not (tmp_path / "o").exists()


def test_the_default_plan_puts_the_capacity_control_and_the_ft_row_first():
    plan = study_plan.default_plan()
    keys = [r.key for r in plan.runs()]
    assert keys[:6] == [f"ft/{m}-s{s}" for s in plan.seeds for m in ("modumorph", "metamorph-star")]
    assert keys[6:9] == [f"ft/metamorph-star-wide-s{s}" for s in plan.seeds]
    assert {k.split("/")[1].rsplit("-s", 1)[0] for k in keys[9:18]} == {"metamorph", "fa", "hn"}
    tasks = [k.split("/")[0] for k in keys[18:]]
    assert tasks[:6] == ["vt"] * 6 and tasks[6:12] == ["incline"] * 6
    # the reruns (the variants of the first result) come after two more environments, before
    # obstacles, exploration, and FA and HN off FT
    assert tasks[12:18] == ["ft-rerun"] * 6
    assert tasks[18:24] == ["obstacles"] * 6 and tasks[24:30] == ["exploration"] * 6
    assert {k.split("/")[1].rsplit("-s", 1)[0] for k in keys[48:]} == {"fa", "hn"}
    assert all(r.cell.variants for r in plan.runs() if r.cell.task == "ft")
    assert study_plan.from_json(study_plan.to_json(plan), "x") == plan


def test_the_table_ranks_only_cells_of_two_seeds_or_more():
    """A single seed shows its score without a spread, counted as 1 of 3 seeds, and is
    neither best nor tied even when it scores highest."""
    from modumorph.study.results import paper_table

    plan = study_plan.Plan(cells=(study_plan.Cell("ft", ("modumorph", "metamorph-star", "fa")),))
    scores = {"modumorph": [300.0, 320.0, 340.0], "metamorph-star": [100.0, 110.0, 120.0],
              "fa": [900.0]}  # fmt: skip
    summary = [{"task": "ft", "group": "ft", "arm": arm, "score": v, "parameters": 1}
               for arm, values in scores.items() for v in values]  # fmt: skip
    row = next(line for line in paper_table(plan, summary, ("score",)).splitlines()
               if line.startswith("| FT ("))  # fmt: skip
    cells = [c.strip() for c in row.split("|")[2:-1]]
    assert cells == ["110 ± 8", "900 (1 of 3 seeds)", "**320 ± 16**"]


def test_the_table_gives_parameter_counts_per_environment_where_they_differ():
    """The height map of vt changes the counts: vt gets its own row; incline, of the same
    counts as FT, shares FT's; an environment without runs has none."""
    from modumorph.study.results import paper_table

    cells = tuple(study_plan.Cell(t, ("modumorph", "metamorph-star"))
                  for t in ("ft", "incline", "vt", "obstacles"))  # fmt: skip
    counts = {"ft": (622, 141), "incline": (622, 141), "vt": (1884, 346)}
    summary = [{"task": t, "group": t, "arm": arm, "score": 1.0, "parameters": n}
               for t, (mm, ms) in counts.items()
               for arm, n in (("modumorph", mm), ("metamorph-star", ms))]  # fmt: skip
    rows = [line for line in paper_table(study_plan.Plan(cells=cells), summary, ("score",))
            .splitlines() if line.startswith("| parameters")]  # fmt: skip
    assert rows == ["| parameters (FT, Incline) | 141 | 622 |", "| parameters (VT) | 346 | 1,884 |"]


def test_a_rerun_is_shown_beside_its_first_runs_with_welchs_test():
    from modumorph.study.reruns import rerun_table

    def row(group, arm, seed, score):
        return {
            "group": group,
            "task": "ft",
            "arm": arm,
            "seed": seed,
            "zero_shot_mean": score,
            "zero_shot_distinct_unseen": score - 10,
            "train_return_final": float("nan"),
        }

    first = {"modumorph": [300.0, 320.0, 340.0], "metamorph-star": [100.0, 110.0, 120.0]}
    again = {"modumorph": [310.0, 330.0, 350.0], "metamorph-star": [900.0, 910.0, 920.0]}
    summary = [row(g, arm, 1409 + i, v) for g, scores in (("ft", first), ("ft-rerun", again))
               for arm, values in scores.items() for i, v in enumerate(values)]  # fmt: skip
    table = rerun_table(summary, {"modumorph": "ModuMorph", "metamorph-star": "MM*"}.get)
    lines = table.splitlines()
    mm = next(x for x in lines if x.startswith("| ModuMorph | zero-shot, all test files"))
    assert "| 300, 320, 340 (320 ± 16) | 310, 330, 350 (330 ± 16) | 0.57 |" in mm
    star = next(x for x in lines if x.startswith("| MM* | zero-shot, all test files"))
    assert star.endswith("| 6.5e-08 |")  # a rerun far from its first runs shows as different
    train = next(x for x in lines if x.startswith("| ModuMorph | training return"))
    assert train.endswith("| – | – | – |")  # no finite values: no cell, no test
    alone = next(x for x in lines if x.startswith("- ft-rerun, ModuMorph vs MM*"))
    assert "zero-shot, all test files p = 2.9e-05" in alone
    assert rerun_table([r for r in summary if r["group"] == "ft"]) == ""


def test_a_test_split_that_overlaps_training_is_named_under_the_table():
    from modumorph.study.results import overlap_note, score_words

    runs = [{"zero_shot_files_in_training": 5, "zero_shot_robots": 102,
             "zero_shot_num_distinct": 90, "zero_shot_num_distinct_unseen": 86}] * 2  # fmt: skip
    note = overlap_note(runs)
    assert note.startswith("Warning: the test split overlaps training: 5 of the 102 evaluation "
                           "files are training robots and 12 repeat another file's robot")  # fmt: skip
    assert "\n" not in note
    assert score_words("zero_shot_mean", runs) == "all 102 test files"
    assert score_words("zero_shot_distinct_unseen", runs) == "86 distinct unseen test robots"
    clean = [{**runs[0], "zero_shot_files_in_training": 0}]
    assert overlap_note(clean) == "" and overlap_note([]) == ""


def test_the_episode_noise_of_a_score_is_its_standard_error_over_episodes():
    from modumorph.study.results import episode_se, noise_note

    # robot a: variance 2 over 2 episodes (1.0); robot b: no spread; sqrt(1.0) / 2 robots
    ev = {"robots": {"a": {"returns": [1.0, 3.0]}, "b": {"returns": [5.0, 5.0, 5.0, 5.0]}}}
    assert episode_se(ev) == pytest.approx(0.5, rel=1e-9)
    assert episode_se({"robots": {"a": {"returns": [1.0]}}}) is None  # one episode: no spread
    runs = [{"zero_shot_episode_se": 3.14}, {"zero_shot_episode_se": 7.7}, {}]
    assert "a standard error of 3.1-7.7 on a run's score" in noise_note(runs)
    assert noise_note([{}]) == ""


def test_the_wide_control_is_within_10_percent_of_modumorph():
    from modumorph.policies.presets import make_policy

    def count(method, **extra):
        sizes = {"num_layers": 2, "ff_dim": 128, **extra}  # the cpu preset's, then the arm's
        policy = make_policy(method, "ft", size="small", **sizes)
        return sum(p.numel() for p in policy.parameters())

    wide = dict(o.split("=") for o in study_plan.WIDE_OVERRIDES)
    wide = {k.removeprefix("policy."): int(v) for k, v in wide.items()}
    ratio = count("metamorph-star", **wide) / count("modumorph")
    assert 0.9 <= ratio <= 1.1
    assert count("metamorph-star") / count("modumorph") < 0.3  # the gap the control closes


def test_the_share_of_a_parallel_run():
    plain = study_plan.Plan(cells=(), overrides=("ppo.epochs=1",))
    assert Slots(1, 2).train_overrides(plain) == () and Slots(1, 2).eval_options(plain) == ()
    assert Slots(2, 1).train_overrides(plain) == ("workers=1", "torch_threads=1")
    assert Slots(2, 1).eval_options(plain) == ("--workers", "1")
    pinned = study_plan.Plan(cells=(), overrides=("workers=0", "torch_threads=2"))
    assert Slots(2, 1).train_overrides(pinned) == () and Slots(2, 1).eval_options(pinned) == ()
    assert usable_cpus() >= 1


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmdline:
            found.append(int(pid))
    return found


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs Linux /proc")
def test_a_stopped_driver_lets_its_training_save_and_exits_with_one_line(grid, tmp_path):
    """SIGTERM to the driver reaches the training, which saves; the driver then exits with
    one line and leaves nothing running."""
    out, docs = tmp_path / "out", tmp_path / "docs"
    plan = plan_file(tmp_path / "plan.json", study_plan.Plan(
        cells=(study_plan.Cell("ft", ("modumorph",), steps=1_000_000),), seeds=(1409,),
        robots=str(grid.train), test_robots=str(grid.test), episodes=1, preset="smoke",
        overrides=("workers=0", "checkpoint_every=1000"),
    ))  # fmt: skip
    run = out / "ft" / "runs" / "modumorph-s1409"
    cmd = [sys.executable, "-m", "modumorph", "study", "run", "--out", str(out), "--docs",
           str(docs), "--plan", str(plan)]  # fmt: skip
    with open(tmp_path / "stdout", "w") as so, open(tmp_path / "stderr", "w") as se:
        driver = subprocess.Popen(cmd, stdout=so, stderr=se, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        metrics = run / "metrics.csv"
        while not metrics.is_file() or metrics.read_text().count("\n") < 3:
            assert driver.poll() is None, (tmp_path / "stderr").read_text()
            assert time.monotonic() < deadline, "the training did not start"
            time.sleep(0.2)
        assert not (run / "checkpoint.pt").exists()  # the next periodic save is far away
        driver.send_signal(signal.SIGTERM)
        driver.wait(timeout=120)
        time.sleep(0.5)
        left = _processes_mentioning(str(run))
    finally:
        try:
            os.killpg(driver.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        driver.wait()
    stdout, stderr = (tmp_path / "stdout").read_text(), (tmp_path / "stderr").read_text()
    assert driver.returncode == 2
    err = stderr.strip().splitlines()
    assert err[-1].startswith("modumorph: error: training ft/modumorph-s1409 stopped")
    assert "Traceback" not in stderr and "interrupted at iteration" in stdout + stderr
    assert (run / "checkpoint.pt").is_file() and not (run / "study_trained").exists()
    assert left == []


def test_status_names_the_rerun_that_gives_a_run_its_variants(tmp_path):
    """A recorded FT run without variants points at the later run of its arm and seed that
    trains it again for them; a run with them, or on a task without variants, says done."""
    from modumorph.study.driver import Places
    from modumorph.study.plan import default_plan
    from modumorph.study.results import _run_state

    plan = default_plan()
    places = Places(tmp_path / "out", tmp_path / "docs")
    runs = {r.key: r for r in plan.runs()}
    for key in ("ft/modumorph-s1409", "ft/hn-s1409", "vt/modumorph-s1409"):
        ev = places.record(runs[key]) / "evaluation"
        (ev / "study_test").mkdir(parents=True)
        (ev / "study_test" / "returns.json").write_text('{"complete": true}')
    varied = places.record(runs["ft/hn-s1409"]) / "evaluation" / "study_variants"
    varied.mkdir()
    (varied / "variants.json").write_text("{}")
    state = {k: _run_state(plan, places, runs[k]) for k in runs}
    assert state["ft/modumorph-s1409"] == (
        "done, variants not done (ft-rerun/modumorph-s1409 trains it again for them)"
    )
    assert state["ft/hn-s1409"] == "done, variants done"
    assert state["vt/modumorph-s1409"] == "done"
    assert state["ft-rerun/modumorph-s1409"] == state["ft/fa-s1409"] == "to do"
    from modumorph.commands.study import state as cli_state

    assert cli_state(plan, places, runs["ft/modumorph-s1409"]) == (
        "done (variants need the checkpoint, which is not on this machine; "
        "ft-rerun/modumorph-s1409 trains it again for them)"
    )
