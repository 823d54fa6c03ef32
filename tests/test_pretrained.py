"""Shipped controllers, ``pretrained:NAME``: packing a trained run, resolving the name, and
``evaluate``/``render``/``report`` on it writing to ``--out`` and never into the package."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from modumorph.commands import main
from modumorph.errors import ModumorphError
from modumorph.evaluation.evaluate import read_evaluation
from modumorph.robots.generate import generate_suite
from modumorph.runs import pretrained
from modumorph.runs.checkpoint import load_checkpoint
from tests.conftest import SHARED

EVAL = ["--episodes", "2", "--episode-steps", "20", "--workers", "0", "--no-progress"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A smoke run on one robot of a folder named like Unimal-100's (``unimals_100/train``,
    with a one-robot ``test/`` beside it), evaluated, then packed as ``pretrained:tiny``."""
    root = tmp_path_factory.mktemp("pretrained")
    train, test = root / "unimals_100" / "train", root / "unimals_100" / "test"
    generate_suite(train, count=1, seed=1)
    generate_suite(test, count=1, seed=2)
    run, pkg = root / "run", root / "pkg"
    threads = torch.get_num_threads()
    try:  # one thread: at this batch size a second one only adds overhead
        assert main(["train", "--preset", "smoke", "--robots", str(train), "--out", str(run),
                     "--no-progress", "--no-eval", "--steps", "128", "torch_threads=1"]) == 0  # fmt: skip
        assert main(["evaluate", str(run), "--out", "base", *EVAL]) == 0  # on test/, held out
    finally:
        torch.set_num_threads(threads)
    assert main(["pretrained", "pack", str(run), "--name", "tiny", "--root", str(pkg),
                 "--commit", "abc1", "--zero-shot", str(run / "evaluation" / "base")]) == 0  # fmt: skip
    return {"run": run, "pkg": pkg, "train": train, "test": test}


@pytest.fixture(autouse=True)
def isolated(monkeypatch, tmp_path, request):
    """No installed benchmark (an empty cache) and the tmp package root for the commands."""
    monkeypatch.setenv("MODUMORPH_CACHE", str(tmp_path / "cache"))
    if "trained" in request.fixturenames:
        monkeypatch.setattr(pretrained, "ROOT", request.getfixturevalue("trained")["pkg"])


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}  # fmt: skip


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("modumorph: error:") and "\n" not in err, err
    return err


def test_suite_names_users_can_resolve(tmp_path):
    assert pretrained.suite_name("default") == "default"
    assert pretrained.suite_name("default:train") == "default:train"
    assert pretrained.suite_name("unimal-100/train") == "unimal-100/train"
    assert pretrained.suite_name("/data/unimals_100/train") == "unimal-100/train"
    assert pretrained.suite_name("/data/unimals_100/dynamics") == "unimal-100/dynamics"
    installed = tmp_path / "cache" / "unimal-100" / "train"  # the benchmark's own folder
    installed.mkdir(parents=True)
    assert pretrained.suite_name(str(installed)) == "unimal-100/train"
    assert pretrained.suite_name("/data/my_robots/train") is None
    assert pretrained.suite_name("/data/unimals_100/other") is None


def test_pack_writes_a_slim_checkpoint_config_and_card(trained, capsys):
    folder = trained["pkg"] / "tiny"
    assert sorted(p.name for p in folder.iterdir()) == ["card.json", "checkpoint.pt",
                                                         "config.yaml"]  # fmt: skip
    raw = torch.load(folder / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert set(raw) == {"format_version", *pretrained.KEEP}  # no optimizer, sampler, rng
    slim = load_checkpoint(folder / "checkpoint.pt")
    full = load_checkpoint(trained["run"] / "checkpoint.pt")
    assert "optimizer" in full and "optimizer" not in slim
    assert slim["model"].keys() == full["model"].keys() and "obs_norm.mean" in slim["model"]
    assert all(torch.equal(slim["model"][k], full["model"][k]) for k in full["model"])
    sizes = [(f / "checkpoint.pt").stat().st_size for f in (folder, trained["run"])]
    assert sizes[0] < sizes[1] / 2
    text = (folder / "config.yaml").read_text()
    assert "robots: unimal-100/train\n" in text  # a name users can resolve, not this tmp path
    card = json.loads((folder / "card.json").read_text())
    assert card["training_suite"] == "unimal-100/train" and card["held_out"] == "unimal-100/test"
    assert card["trained_on"] == "unimal-100/train" and card["source_commit"] == "abc1"
    assert card["run"] == "run"  # the run folder's name: no path of the packing machine
    assert not any(str(trained["run"].parent) in str(v) for v in card.values())
    assert (card["method"], card["task"], card["seed"]) == ("modumorph", "ft", 1409)
    assert (card["iteration"], card["env_steps"]) == (full["iteration"], full["env_steps"])
    # the policy's size: every trainable weight, not the normalizer's statistics
    weights = sum(v.numel() for k, v in slim["model"].items() if not k.startswith("obs_norm."))
    assert 0 < card["parameters"] <= weights
    base = read_evaluation(trained["run"] / "evaluation" / "base")
    assert card["scores"]["zero_shot"]["suite_mean"] == base["suite_mean"]
    assert "note" not in card
    with pytest.raises(ModumorphError, match="already exists"):
        pretrained.pack_pretrained(trained["run"], "tiny", trained["pkg"])
    with pytest.raises(ModumorphError, match="--name"):
        pretrained.pack_pretrained(trained["run"], "../up", trained["pkg"])


def test_a_folder_without_a_name_is_kept_and_said_so(trained, tmp_path):
    import dataclasses
    import shutil

    from modumorph.runs.train_config import config_from_saved
    from modumorph.typed_config import load_yaml, save_yaml

    run = tmp_path / "run"
    shutil.copytree(trained["run"], run, ignore=shutil.ignore_patterns("run.lock"))
    cfg = config_from_saved(load_yaml(run / "config.yaml"))
    save_yaml(dataclasses.replace(cfg, robots="default"), run / "config.yaml")
    card = pretrained.pack_pretrained(run, "emb", tmp_path / "pkg").card
    assert card["training_suite"] == "default" and card["held_out"] == "default:test"
    other = tmp_path / "mine"
    shutil.copytree(trained["train"], other)
    save_yaml(dataclasses.replace(cfg, robots=str(other)), run / "config.yaml")
    card = pretrained.pack_pretrained(run, "mine", tmp_path / "pkg").card
    assert card["training_suite"] == card["trained_on"] == "mine"  # its name, not its path
    assert "not a named suite" in card["note"] and str(tmp_path) not in json.dumps(card)
    assert f"robots: {other}" in (tmp_path / "pkg" / "mine" / "config.yaml").read_text()


def test_names_resolve_and_unknown_names_are_one_line(trained, tmp_path, capsys):
    assert pretrained.available() == ["tiny"]
    assert pretrained.resolve_pretrained("pretrained:tiny") == trained["pkg"] / "tiny"
    with pytest.raises(ModumorphError) as exc:
        pretrained.resolve_pretrained("pretrained:nope")
    assert "\n" not in str(exc.value) and "available: pretrained:tiny" in str(exc.value)
    assert pretrained.available(tmp_path / "none") == []
    with pytest.raises(ModumorphError, match="none"):
        pretrained.resolve_pretrained("pretrained:ft-cpu", tmp_path / "none")
    for cmd in (["evaluate", "pretrained:nope", "--out", str(tmp_path / "o")],
                ["render", "pretrained:nope", "--out", str(tmp_path / "v.gif")],
                ["report", "pretrained:nope", "--out", str(tmp_path / "r")]):  # fmt: skip
        assert main(cmd) == 2
        assert "no such pretrained controller" in _one_line_error(capsys)


def test_evaluate_writes_to_out_and_equals_the_run(trained, tmp_path, capsys):
    before = _snapshot(trained["pkg"])
    out = tmp_path / "ev"
    rc = main(["evaluate", "pretrained:tiny", "--robots", str(trained["test"]), "--out",
               str(out), "--json", *EVAL])  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["run"] == "pretrained:tiny"
    assert summary["evaluation"] == str(out.resolve()) and summary["complete"]
    # the same weights, seed, robots and arithmetic: the very same returns
    mine, base = read_evaluation(out), read_evaluation(trained["run"] / "evaluation" / "base")
    assert mine["robots"] == base["robots"] and mine["suite_mean"] == base["suite_mean"]
    assert summary["suite_mean"] == base["suite_mean"]
    assert json.loads((out / "returns.json").read_text())["name"] == "ev"  # the folder's name
    assert _snapshot(trained["pkg"]) == before


def test_evaluate_needs_out_and_installed_held_out_robots(trained, tmp_path, capsys):
    assert main(["evaluate", "pretrained:tiny", *EVAL]) == 2
    assert "--out DIR" in _one_line_error(capsys)
    out = tmp_path / "ev"
    assert main(["evaluate", "pretrained:tiny", "--out", str(out), *EVAL]) == 2
    err = _one_line_error(capsys)
    assert "unimal-100/test" in err and "--robots" in err
    assert "modumorph robots download unimal-100" in err and not out.exists()


def test_render_and_report_write_to_out(trained, tmp_path, capsys):
    before = _snapshot(trained["pkg"])
    robot = str(next((trained["test"] / "xml").glob("*.xml")))
    video = tmp_path / "walk.gif"
    rc = main(["render", "pretrained:tiny", "--robot", robot, "--out", str(video), "--steps",
               "4", "--width", "64", "--height", "48"])  # fmt: skip
    assert rc == 0 and video.is_file(), capsys.readouterr().err
    rep = tmp_path / "rep"
    rc = main(["report", "pretrained:tiny", "--out", str(rep), "--robots", robot, "--frames",
               "2", "--steps", "4"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    page = (rep / "index.html").read_text()
    assert "tiny" in page and "filmstrip_" in page
    assert _snapshot(trained["pkg"]) == before
    capsys.readouterr()
    assert main(["render", "pretrained:tiny", "--robot", robot]) == 2
    assert "--out" in _one_line_error(capsys)
    assert main(["report", "pretrained:tiny"]) == 2
    assert "--out DIR" in _one_line_error(capsys)


def test_pack_prints_the_size_and_replaces_with_force(trained, tmp_path, capsys):
    args = ["pretrained", "pack", str(trained["run"]), "--name", "tiny", "--root", str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert " MB" in out and "pretrained:tiny" in out
    assert main(args) == 2
    assert "--force" in _one_line_error(capsys)
    assert main([*args, "--force"]) == 0
    assert pretrained.available(tmp_path) == ["tiny"]  # no temporary folders left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny"]
    card = json.loads((tmp_path / "tiny" / "card.json").read_text())
    assert card["source_commit"] == pretrained.source_commit()  # the code at hand by default
    assert card["commit_of"] == "packing" and "trained_at_commits" not in card
    # a run of the study driver says which commits trained it: the card takes the last
    (trained["run"] / "study_commits.txt").write_text("aaa1 workers=2\nbbb2 workers=1\n")
    try:
        assert main([*args, "--force"]) == 0
    finally:
        (trained["run"] / "study_commits.txt").unlink()
    card = json.loads((tmp_path / "tiny" / "card.json").read_text())
    assert card["source_commit"] == "bbb2" and card["commit_of"] == "training"
    assert card["trained_at_commits"] == ["aaa1", "bbb2"]


def test_pack_refuses_an_evaluation_of_another_checkpoint(trained, tmp_path, capsys):
    other = tmp_path / "returns.json"
    data = json.loads((trained["run"] / "evaluation" / "base" / "returns.json").read_text())
    other.write_text(json.dumps({**data, "checkpoint": {**data["checkpoint"], "iteration": -1}}))
    assert main(["pretrained", "pack", str(trained["run"]), "--name", "x", "--root",
                 str(tmp_path / "pkg"), "--zero-shot", str(other)]) == 2  # fmt: skip
    assert "not the packed" in _one_line_error(capsys) and not (tmp_path / "pkg" / "x").exists()


def test_list_shows_each_controller_with_its_card(trained, capsys):
    assert main(["pretrained", "list", "--root", str(trained["pkg"])]) == 0
    (line,) = capsys.readouterr().out.strip().splitlines()
    card = json.loads((trained["pkg"] / "tiny" / "card.json").read_text())
    assert line.startswith(f"pretrained:tiny  modumorph ({card['parameters']:,} parameters) on ft")
    assert "commit abc1" in line
    assert main(["pretrained", "list", "--json", "--root", str(trained["pkg"])]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["parameters"] == card["parameters"]
    assert row["env_steps"] == card["env_steps"] and row["training_suite"] == "unimal-100/train"
    assert row["zero_shot"] == round(card["scores"]["zero_shot"]["suite_mean"], 1)


SHIPPED = pretrained.available()


def test_the_installed_package_ships_ft_cpu(capsys):
    assert "ft-cpu" in SHIPPED
    card = pretrained.read_card(pretrained.resolve_pretrained("pretrained:ft-cpu"))
    assert card["method"] == "modumorph" and card["task"] == "ft"
    assert main(["pretrained", "list"]) == 0
    out = capsys.readouterr().out
    assert "pretrained:ft-cpu  modumorph (622,211 parameters) on ft, 5.0M steps" in out
    assert "zero-shot 373.4 on unimal-100/test (102 robots), 330.8 on its 86 distinct" in out


def test_the_shipped_capacity_control_is_modumorphs_size_and_says_so():
    """pretrained:ft-cpu-metamorph-star-wide is the study's MetaMorph* widened to within 10 %
    of ModuMorph's parameter count (the study's d_model and feedforward overrides)."""
    if "ft-cpu-metamorph-star-wide" not in SHIPPED:
        pytest.skip("the capacity control is not shipped in this package")
    import yaml

    cards = {n: pretrained.read_card(pretrained.resolve_pretrained(f"pretrained:{n}"))
             for n in ("ft-cpu", "ft-cpu-metamorph-star-wide")}  # fmt: skip
    wide = cards["ft-cpu-metamorph-star-wide"]
    assert wide["method"] == "metamorph-star" and wide["run"].startswith("metamorph-star-wide-")
    assert abs(wide["parameters"] / cards["ft-cpu"]["parameters"] - 1) < 0.10
    folder = pretrained.resolve_pretrained("pretrained:ft-cpu-metamorph-star-wide")
    policy = yaml.safe_load((folder / "config.yaml").read_text())["policy"]
    assert (policy["d_model"], policy["ff_dim"]) == (128, 336)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_controller_is_slim_and_names_no_machine_path(name):
    import yaml

    from modumorph.policies.actor_critic import trainable_parameters
    from modumorph.policies.presets import METHODS
    from modumorph.runs.train_config import config_from_saved

    folder = pretrained.resolve_pretrained(f"pretrained:{name}")
    card = pretrained.read_card(folder)
    assert card["name"] == name and card["method"] in METHODS
    cfg = config_from_saved(yaml.safe_load((folder / "config.yaml").read_text()))
    assert card["parameters"] == trainable_parameters(cfg.policy)
    assert card["training_suite"] == "unimal-100/train" and card["held_out"] == "unimal-100/test"
    zero_shot = card["scores"]["zero_shot"]
    assert zero_shot["complete"] and zero_shot["num_robots"] == 102  # the published test split
    assert zero_shot["num_distinct_unseen"] == 86  # and its distinct robots unseen in training
    assert zero_shot["suite_mean_distinct_unseen"] > 0
    for text in (json.dumps(card), (folder / "config.yaml").read_text()):
        assert "/work" not in text and "/home" not in text and "/tmp" not in text
    ckpt = torch.load(folder / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert not any("optim" in key for key in ckpt), sorted(ckpt)


SHARED_TEST = SHARED / "unimals_100" / "test"
WALKER = "floor-1409-7-12-01-11-47-40"  # the held-out robot of the README's filmstrip


@pytest.mark.skipif(not SHARED_TEST.is_dir(), reason=f"needs the real robots in {SHARED_TEST}")
@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_controller_runs_zero_shot_on_real_held_out_robots(name, tmp_path, capsys):
    """Each shipped controller, loaded from the installed package, on two real Unimal-100 test
    robots it never trained on. pretrained:ft-cpu moves both forward: a return above 100 in
    150 steps (the reward is forward velocity; a policy that stands or falls scores near 0)."""
    import shutil

    suite = tmp_path / "two"
    other = "floor-1409-0-14-01-12-42-39"
    for robot in (WALKER, other):
        for sub, ext in (("xml", "xml"), ("metadata", "json")):
            (suite / sub).mkdir(parents=True, exist_ok=True)
            shutil.copy(SHARED_TEST / sub / f"{robot}.{ext}", suite / sub)
    out = tmp_path / "ev"
    rc = main(["evaluate", f"pretrained:{name}", "--robots", str(suite), "--out", str(out),
               "--episodes", "1", "--episode-steps", "150", "--workers", "0", "--no-progress",
               "--deterministic", "--json"])  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["complete"] and summary["run"] == f"pretrained:{name}"
    means = summary["robot_means"]
    assert sorted(means) == sorted([WALKER, other])
    assert summary["suite_mean"] == pytest.approx(sum(means.values()) / 2, rel=1e-6)
    if name == "ft-cpu":
        assert min(means.values()) > 100, means
