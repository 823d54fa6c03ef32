"""Variant suites: written whole or not at all, robots without a valid variant skipped and
recorded, seeded subsets, and the official files copied instead of generated."""

from __future__ import annotations

import json

import pytest

from modumorph.commands import main
from modumorph.errors import ConfigError, ModumorphError
from modumorph.robots import variant_suites as VS
from modumorph.robots import variations as V
from modumorph.robots.generate import generate_suite
from modumorph.robots.morphology import load_morphology
from tests.conftest import F1
from tests.robots.test_variations import TINY_XML, TRICKY, _suite, _suite_add, shared_robot


def _tree(root):
    """{relative path: bytes} of every file under root."""
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_layout_manifest_and_loading(tmp_path):
    suite = _suite(tmp_path / "in", {"tiny_b": TINY_XML, "tiny_a": TINY_XML})
    out = tmp_path / "out"
    done = VS.vary_suite(suite, out, seed=1, variants=2)
    expect = {
        group: [
            out / group / "xml" / f"{robot}_{p}_{k}.xml"
            for robot in ("tiny_a", "tiny_b")
            for p in V.PARAMETERS
            if p in params
            for k in range(2)
        ]
        for group, params in (("kinematics", V.KINEMATICS), ("dynamics", V.DYNAMICS))
    }
    assert done.written == expect and done.skipped == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out"]  # no temp folder left
    assert sorted(p.name for p in out.iterdir()) == ["dynamics", "kinematics", VS.MANIFEST]
    assert out.stat().st_mode & 0o777 == 0o755
    manifest = json.loads((out / VS.MANIFEST).read_text())
    assert manifest == done.manifest
    assert manifest["robots"] == ["tiny_a", "tiny_b"] and manifest["skipped"] == []
    assert manifest["counts"] == {"kinematics": 8, "dynamics": 16}
    assert (manifest["seed"], manifest["variants"], manifest["robots_count"]) == (1, 2, None)
    for group, paths in done.written.items():
        assert sorted((out / group / "xml").iterdir()) == sorted(paths)
        metas = sorted(p.name for p in (out / group / "metadata").iterdir())
        assert metas == sorted(p.stem + ".json" for p in paths)
        for path in paths:
            morph = load_morphology(path)  # suite layout: metadata required and checked
            assert path.stat().st_mode & 0o777 == 0o644
            assert (morph.dof, morph.num_limbs) == (7, 6)
            assert path.stem.startswith(morph.metadata["variant_of"] + "_")
    # The files are the variants of variations.make_variants, byte for byte.
    made = V.make_variants(suite / "xml" / "tiny_a.xml", "gear", 2, seed=1)
    assert [v.xml.encode() for v in made] == [
        p.read_bytes() for p in done.written["dynamics"] if "tiny_a_gear_" in p.name
    ]
    again = VS.vary_suite(suite, tmp_path / "again", seed=1, variants=2, parameters=["gear"])
    assert set(again.written) == {"dynamics"} and not (tmp_path / "again" / "kinematics").exists()


def test_real_robots_vary_into_loadable_suites(tmp_path):
    suite = tmp_path / "in"
    for name in (F1, TRICKY):
        src = shared_robot(name)
        meta = json.loads((src.parents[1] / "metadata" / f"{name}.json").read_text())
        _suite_add(suite, name, src.read_text(), meta)
    done = VS.vary_suite(suite, tmp_path / "out", seed=0, variants=1)
    assert sum(map(len, done.written.values())) == 2 * len(V.PARAMETERS)
    for path in done.written["kinematics"] + done.written["dynamics"]:
        morph = load_morphology(path)
        original = json.loads(
            (suite / "metadata" / f"{morph.metadata['variant_of']}.json").read_text()
        )
        for key in ("dof", "num_limbs", "symmetric_limbs"):
            assert morph.metadata[key] == original[key]


def test_a_robot_without_a_valid_variant_is_skipped_and_recorded(tmp_path, capsys):
    """gen-0-8 (``robots generate --count 20 --seed 0``) has no limb_params variant free of
    new self-contacts; its other parameters and the other robot still get theirs."""
    suite = tmp_path / "robots"
    generate_suite(suite, count=2, seed=0, indices=[7, 8])
    seen = []
    done = VS.vary_suite(suite, tmp_path / "var", variants=1,
                         parameters=("limb_params", "gear"), on_skip=seen.append)  # fmt: skip
    assert [(s.robot, s.parameter) for s in done.skipped] == [("gen-0-8", "limb_params")]
    assert seen == done.skipped and "self-contacts" in seen[0].reason
    assert [p.stem for p in done.written["kinematics"]] == ["gen-0-7_limb_params_0"]
    assert [p.stem for p in done.written["dynamics"]] == ["gen-0-7_gear_0", "gen-0-8_gear_0"]
    manifest = json.loads((tmp_path / "var" / VS.MANIFEST).read_text())
    assert manifest["skipped"] == [s.to_dict() for s in done.skipped]
    # the CLI: one warning line per skipped pair, exit status 0
    args = ["robots", "vary", str(suite), "--out", str(tmp_path / "cli"), "--variants", "1",
            "--parameters", "limb_params", "gear"]  # fmt: skip
    assert main(args) == 0
    captured = capsys.readouterr()
    warnings = captured.err.strip().splitlines()
    assert len(warnings) == 1 and warnings[0].startswith("modumorph: warning: robot gen-0-8:")
    assert "kinematics: 1 robots" in captured.out and "1 (robot, parameter) pairs" in captured.out
    assert _tree(tmp_path / "cli") == _tree(tmp_path / "var")  # same seed, same bytes


def test_output_is_whole_or_nothing(tmp_path, monkeypatch):
    suite = _suite(tmp_path / "in", {"tiny_a": TINY_XML, "tiny_b": TINY_XML})
    out = tmp_path / "out"
    VS.vary_suite(suite, out, variants=1, parameters=["gear"])
    before = _tree(out)
    real, calls = VS.vary_robot, []

    def interrupted(path, *args):
        calls.append(path)
        if len(calls) == 2:  # Ctrl-C while the second robot is varied
            raise KeyboardInterrupt
        return real(path, *args)

    monkeypatch.setattr(VS, "vary_robot", interrupted)
    with pytest.raises(KeyboardInterrupt):
        VS.vary_suite(suite, out, variants=2, parameters=["gear", "density"])
    assert _tree(out) == before  # the previous output, untouched
    with pytest.raises(KeyboardInterrupt):
        calls.clear()
        VS.vary_suite(suite, tmp_path / "new", variants=1)
    assert not (tmp_path / "new").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in", "out"]  # no temp folders
    monkeypatch.setattr(VS, "vary_robot", real)
    # A complete run replaces the previous output whole: no gear file of the old one is left.
    VS.vary_suite(suite, out, variants=1, parameters=["density"])
    names = sorted(p.name for p in (out / "dynamics" / "xml").iterdir())
    assert names == ["tiny_a_density_0.xml", "tiny_b_density_0.xml"]


def test_the_staging_folder_of_a_killed_write_is_removed_by_the_next(tmp_path):
    """SIGKILL leaves a write's staging folder behind; the next write of the same output
    removes it, and never the staging folder of a writer that is still running."""
    import os
    import subprocess
    import sys

    suite = _suite(tmp_path / "in", {"tiny_a": TINY_XML})
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    killed = tmp_path / f".out.{gone.stdout.strip()}.k3x9.tmp"
    live = tmp_path / f".out.{os.getppid()}.a1b2.tmp"  # the pytest runner's parent: alive
    for folder in (killed, live):
        (folder / "kinematics").mkdir(parents=True)
    VS.vary_suite(suite, tmp_path / "out", variants=1, parameters=["gear"])
    assert not killed.exists() and live.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == [live.name, "in", "out"]


def test_an_output_folder_with_other_files_is_refused(tmp_path):
    suite = _suite(tmp_path / "in", {"tiny": TINY_XML})
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(ModumorphError, match="holds notes.txt") as info:
        VS.vary_suite(suite, mine, variants=1, parameters=["gear"])
    assert "\n" not in str(info.value) and (mine / "notes.txt").read_text() == "keep me"
    (tmp_path / "file").write_text("x")
    with pytest.raises(ModumorphError, match="not a folder"):
        VS.vary_suite(suite, tmp_path / "file", variants=1, parameters=["gear"])
    with pytest.raises(ModumorphError, match="not a robot suite"):
        VS.vary_suite(tmp_path / "mine", tmp_path / "out")
    for bad in (0, -1):
        with pytest.raises(ConfigError, match="variants"):
            VS.vary_suite(suite, tmp_path / "out", variants=bad)
    assert not (tmp_path / "out").exists()


def test_seeded_subsets_are_reproducible_and_nested():
    names = [f"r{i:02d}" for i in range(30)]
    five = VS.select_robots(reversed(names), 5, seed=3)  # listing order does not matter
    assert five == VS.select_robots(names, 5, seed=3) and list(five) == sorted(five)
    assert set(five) < set(VS.select_robots(names, 6, seed=3))
    assert five != VS.select_robots(names, 5, seed=4)
    assert VS.select_robots(names, None, seed=0) == tuple(names)
    for bad in (0, 31):
        with pytest.raises(ConfigError, match="between 1 and the suite's 30 robots"):
            VS.select_robots(names, bad, seed=0)


def test_a_subset_is_varied_and_recorded(tmp_path):
    suite = _suite(tmp_path / "in", {n: TINY_XML for n in ("a", "b", "c")})
    done = VS.vary_suite(suite, tmp_path / "out", seed=5, variants=1, parameters=["gear"],
                         robots_count=2)  # fmt: skip
    chosen = list(VS.select_robots(["a", "b", "c"], 2, seed=5))
    assert done.robots == chosen and done.manifest["robots_count"] == 2
    assert [p.stem for p in done.written["dynamics"]] == [f"{r}_gear_0" for r in chosen]


def _install_official(cache, train_names):
    """A fake installed benchmark: train robots and variant files in the official naming."""
    root = cache / "unimal-100"
    _suite(root / "train", {n: TINY_XML for n in train_names})
    for robot in train_names:
        for parameter, official in (("density", "perturb_density"), ("limb_params", None)):
            group = V.group_of(parameter)
            for variant in V.make_variants(root / "train" / "xml" / f"{robot}.xml", parameter,
                                           3, seed=7):  # fmt: skip
                name = variant.name.replace(f"_{parameter}_", f"_{official or parameter}_")
                _suite_add(root / group, name, variant.xml, variant.metadata)
    splits = {"train": len(train_names), "kinematics": 3, "dynamics": 3}
    (root / "install.json").write_text(json.dumps({"splits": splits}))
    return root


def test_official_variants_are_copied_for_the_chosen_robots(tmp_path, monkeypatch):
    monkeypatch.setenv("MODUMORPH_CACHE", str(tmp_path / "cache"))
    with pytest.raises(ModumorphError, match="modumorph robots download unimal-100"):
        VS.vary_suite(_suite(tmp_path / "in", {"a": TINY_XML}), tmp_path / "x", official=True)
    assert not (tmp_path / "x").exists()
    root = _install_official(tmp_path / "cache", ["a", "b"])
    done = VS.vary_suite("unimal-100/train", tmp_path / "out", seed=0, robots_count=1,
                         official=True, variants=2, on_skip=lambda s: None)  # fmt: skip
    (robot,) = done.robots
    assert [p.stem for p in done.written["dynamics"]] == [
        f"{robot}_perturb_density_{k}" for k in range(2)
    ]
    assert [p.stem for p in done.written["kinematics"]] == [
        f"{robot}_limb_params_{k}" for k in range(2)
    ]
    for path in done.written["dynamics"] + done.written["kinematics"]:
        source = root / path.parts[-3] / "xml" / path.name
        assert path.read_bytes() == source.read_bytes()
    skipped = {s.parameter for s in done.skipped}
    assert skipped == {"armature", "damping", "gear", "joint_angle"}  # not in this install
    assert done.manifest["official"] is True and done.manifest["source"] == "unimal-100/train"
    every = VS.vary_suite("unimal-100/train", tmp_path / "all", official=True, variants=None,
                          parameters=["density"])  # fmt: skip
    assert len(every.written["dynamics"]) == 6  # all the files of both robots
