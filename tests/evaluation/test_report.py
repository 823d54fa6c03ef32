"""The HTML run report: every section, self-contained files, no broken images in Chromium."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import pytest

from modumorph.commands import main as cli_main
from modumorph.errors import ModumorphError
from modumorph.evaluation import report
from tests.evaluation.test_figures import make_robots, make_run

CHROMIUM = Path("/usr/bin/chromium")


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images: list[str] = []
        self.links: list[str] = []
        self.tags: set[str] = set()

    def handle_starttag(self, tag, attrs):
        self.tags.add(tag)
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        if tag == "a":
            self.links.append(a["href"])
        for key in ("src", "href"):
            assert "://" not in (a.get(key) or ""), f"network or absolute resource: {a}"


def _parse(index: Path) -> _Links:
    p = _Links()
    p.feed(index.read_text(encoding="utf-8"))
    return p


def _add_evaluations(run: Path, robots: list[Path]) -> None:
    ev = run / "evaluation"
    (ev / "held_out").mkdir(parents=True)
    names = [r.stem for r in robots]
    (ev / "zero_shot.json").write_text(json.dumps(
        {"protocol": "2 episodes", "suite": "x", "mean": 3.0,
         "returns": {n: [1.0 + i, 3.0 + i] for i, n in enumerate(names)}}))  # fmt: skip
    (ev / "held_out" / "returns.json").write_text(json.dumps(
        {"format": "modumorph-evaluation/1", "name": "held_out", "suite_name": "test",
         "protocol": {"description": "2 episodes per robot"}, "num_robots": 2,
         "num_evaluated": 2, "complete": True, "suite_mean": 5.0, "suite_std_over_robots": 1.0,
         "suite_mean_distinct_unseen": 4.0, "num_distinct_unseen": 1,
         "identity": {"n_files": 2, "n_distinct": 2, "n_distinct_unseen": 1,
                      "n_files_in_training": 1},
         "robots": {n: {"mean": 4.0 + 2 * i, "std": 0.0, "returns": [4.0 + 2 * i]}
                    for i, n in enumerate(names)}}))  # fmt: skip
    with open(ev / "held_out" / "robots.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([["robot", "mean"], *[[n, 4.0] for n in names]])
    (ev / "vars").mkdir()
    (ev / "vars" / "variants.json").write_text(json.dumps(
        {"format": "modumorph-variants/1", "original_score": 10.0,
         "parameters": {"gear": {"group": "dynamics", "score": 8.0, "std_over_robots": 1.0,
                                 "robots": 4, "ratio": 0.8},
                        "joint_angle": {"group": "kinematics", "score": 2.0, "ratio": None}}}))  # fmt: skip
    (ev / "custom").mkdir()
    (ev / "custom" / "table.csv").write_text("a,b\n1,2\n")
    shutil.copyfile(Path(__file__).parents[2] / "docs" / "contracts.md", ev / "custom" / "n.md")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    robots = make_robots(root / "robots")
    suite_dir = robots[0].parent.parent
    fa = make_run(root / "fa-run", suite_dir, method="modumorph", num_layers=2)
    _add_evaluations(fa, robots)
    mm = make_run(root / "mm-run", suite_dir, method="metamorph-star", seed=1)
    sr = make_run(root / "sr-run", robots[0], method="mlp", total_steps=1_000_000)
    opts = report.ReportOptions(frames=3, steps=12, width=96, height=72, gif=True)
    result = report.build_report([fa, mm, sr], root / "out", opts)
    return result, root


def test_report_sections_and_files(built):
    result, root = built
    out = result.index.parent
    page = result.index.read_text(encoding="utf-8")
    links = _parse(result.index)
    assert "script" not in links.tags and "<script" not in page
    assert page.count("<details>") == 3 and "config.yaml" in page
    for src in links.images + [h for h in links.links if not h.startswith("#")]:
        target = (out / src).resolve()
        assert target.is_file() and target.stat().st_size > 0, src
        assert out.resolve() in target.parents, f"{src} is outside the report folder"
    names = {Path(s).name for s in links.images}
    assert {"curves.png", "variants.png", "curve.png", "zero_shot_returns.png",
            "eval_held_out.png", "rollout_gen-1-0.gif"} <= names  # fmt: skip
    for kind in ("attention", "correlation", "filmstrip"):
        assert f"{kind}_gen-1-0.png" in names
    assert sum(Path(s).name.startswith("attention_") for s in links.images) == 2  # not the MLP
    assert "mlp has no attention" in page
    assert "synergy (mean |off-diagonal action correlation|)" in page
    assert "2 episodes per robot" in page and "0.80" in page and "table.csv" in page
    assert "<td>4 (1 robot)</td>" in page  # the distinct unseen score
    assert (
        "warning: held_out: 1 of the 2 evaluation files are training robots; its suite mean is not"
        in page
    )
    assert [s.name for s in result.runs] == ["fa-run", "mm-run", "sr-run"]
    for section in result.runs:
        assert section.synergy is not None and 0 <= section.synergy.mean <= 1


@pytest.mark.skipif(
    not CHROMIUM.is_file(), reason="/usr/bin/chromium absent (apt-get install chromium)"
)
def test_report_has_no_broken_images_in_chromium(built, tmp_path):
    result, _ = built
    moved = tmp_path / "moved"  # the folder is self-contained: it still works elsewhere
    shutil.copytree(result.index.parent, moved)
    index = moved / "index.html"
    check = (
        "<script>window.addEventListener('load', function () {"
        "var im = document.images, bad = [];"
        "for (var i = 0; i < im.length; i++) {"
        "  if (!(im[i].complete && im[i].naturalWidth > 0)) bad.push(im[i].getAttribute('src'));"
        "}"
        "document.title = 'CHECKED ' + im.length + ' broken:' + bad.join(',');"
        "});</script></body>"
    )
    index.write_text(index.read_text(encoding="utf-8").replace("</body>", check), "utf-8")
    cmd = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
        "--virtual-time-budget=10000", "--dump-dom", index.as_uri(),
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    n = len(_parse(result.index).images)
    assert f"<title>CHECKED {n} broken:</title>" in out.stdout, out.stdout[:500]


def test_report_cli_on_a_trained_run(tmp_path, capsys):
    """End to end: `modumorph train --preset smoke`, then the report prints the synergy."""
    import torch

    from modumorph.commands import main

    robots = make_robots(tmp_path / "robots", count=1)
    run = tmp_path / "trained"
    threads = torch.get_num_threads()
    try:  # one thread: at batch 2 a second one only adds hand-off overhead (3x slower here)
        assert main(["train", "--preset", "smoke", "--robots", str(robots[0].parent.parent),
                     "--out", str(run), "--no-progress", "--no-eval", "--steps", "128",
                     "torch_threads=1"]) == 0  # fmt: skip
    finally:
        torch.set_num_threads(threads)
    capsys.readouterr()
    rc = cli_main(["report", str(run), "--out", str(tmp_path / "rep"),
                                 "--frames", "2", "--steps", "8"])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "trained: synergy (mean |off-diagonal action correlation|) over 1 robot(s):" in text
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "filmstrip_gen-1-0.png" in page and "curve.png" in page


def test_report_notes_unresolvable_training_robots(tmp_path):
    robots = make_robots(tmp_path / "robots", count=2)
    run = make_run(tmp_path / "r", "no/such/suite")
    result = report.build_report([run], tmp_path / "out", report.ReportOptions(steps=4))
    assert any("not found" in n for n in result.notes)
    # explicit robots work for it, and --synergy takes a suite directory
    opts = report.ReportOptions(
        robots=(robots[0],), steps=4, frames=2, synergy=(str(robots[0].parent.parent),)
    )
    result = report.build_report([run], tmp_path / "out2", opts)
    syn = result.runs[0].synergy
    assert not result.notes and set(syn.per_robot) == {"gen-1-0", "gen-1-1"}
    assert 0 <= syn.mean <= 1 and "synergy over 2 robots" in result.index.read_text()


def test_report_bad_input_is_one_line(tmp_path, capsys):
    robots = make_robots(tmp_path / "robots", count=1)
    run = make_run(tmp_path / "r", robots[0].parent.parent)
    (run / "checkpoint.pt").unlink()
    with pytest.raises(ModumorphError, match="no checkpoint") as exc:
        report.build_report([run], tmp_path / "out")
    assert "\n" not in str(exc.value) and not (tmp_path / "out").exists()
    assert cli_main(["report", str(run), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("modumorph: error:") and "\n" not in err
    for opts in (report.ReportOptions(robots=(tmp_path / "x.xml",)),
                 report.ReportOptions(frames=0)):  # fmt: skip
        with pytest.raises(ModumorphError):
            report.build_report([run], tmp_path / "out", opts)
