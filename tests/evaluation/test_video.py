"""Videos and filmstrips: frame counts read back, filmstrip width, writers and their errors."""

from __future__ import annotations

import argparse
import sys

import numpy as np
import pytest
from PIL import Image

from modumorph.commands import main as cli_main
from modumorph.commands import report as report_cli
from modumorph.errors import ModumorphError
from modumorph.evaluation import analysis, video
from tests.evaluation.test_figures import make_robots, make_run

W, H, STEPS = 96, 72, 10


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    robots = make_robots(tmp_path_factory.mktemp("robots"), count=1)
    run_dir = make_run(tmp_path_factory.mktemp("runs") / "run", robots[0].parent.parent)
    return analysis.load_run(run_dir), robots[0], run_dir


def _frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(n)]


def test_gif_video_and_filmstrip_of_a_trajectory(tmp_path, setup):
    run, robot, _ = setup
    res = video.render(
        run, robot, video=tmp_path / "v.gif", filmstrip=tmp_path / "strip.png",
        filmstrip_frames=4, steps=STEPS, width=W, height=H,
    )  # fmt: skip
    assert res.frames == STEPS and res.trajectory.steps == STEPS
    assert video.count_frames(res.video) == STEPS
    with Image.open(res.video) as im:
        assert im.size == (W, H)
        assert im.info.get("duration") == 20  # real time: 50 Hz control
    with Image.open(res.filmstrip) as im:
        assert im.size == (4 * W, H)


def test_filmstrip_alone_renders_only_its_frames(tmp_path, setup):
    run, robot, _ = setup
    res = video.render(run, robot, filmstrip=tmp_path / "s.png", filmstrip_frames=3,
                       steps=STEPS, width=W, height=H)  # fmt: skip
    assert res.video is None and res.trajectory.frame_steps == [0, 4, 9] == analysis.evenly_spaced(
        STEPS, 3
    )
    with Image.open(res.filmstrip) as im:
        assert im.size == (3 * W, H)


def test_writers(tmp_path):
    frames = _frames(5)
    gif = video.write_video(frames, tmp_path / "a.gif", fps=25)
    assert video.count_frames(gif) == 5
    strip = video.write_filmstrip(frames, tmp_path / "f.png", count=3, gap=2)
    with Image.open(strip) as im:
        assert im.size == (3 * W + 2 * 2, H)
    with pytest.raises(ModumorphError, match=r"\.gif or \.mp4"):
        video.write_video(frames, tmp_path / "a.avi")
    with pytest.raises(ModumorphError, match="no frames"):
        video.write_gif([], tmp_path / "b.gif")
    with pytest.raises(ModumorphError, match="uint8"):
        video.write_gif([frames[0], frames[1][:10]], tmp_path / "c.gif")


@pytest.mark.skipif(video.ffmpeg_executable() is None, reason="no ffmpeg (imageio-ffmpeg or PATH)")
def test_mp4_frame_count(tmp_path):
    frames = [f[:-1, :-1].copy() for f in _frames(7)]  # odd size: padded to even by ffmpeg
    path = video.write_mp4(frames, tmp_path / "v.mp4", fps=50)
    assert path.stat().st_size > 0
    assert video.count_frames(path) == 7


def test_mp4_without_ffmpeg_is_a_one_line_error(tmp_path, setup, monkeypatch):
    monkeypatch.setattr(video, "ffmpeg_executable", lambda: None)
    run, robot, _ = setup
    with pytest.raises(ModumorphError, match="imageio-ffmpeg") as exc:
        video.render(run, robot, video=tmp_path / "v.mp4", steps=2, width=W, height=H)
    assert "\n" not in str(exc.value)
    with pytest.raises(ModumorphError, match="imageio-ffmpeg"):
        video.write_mp4(_frames(2), tmp_path / "w.mp4")


def _cli(argv: list[str]) -> int:
    return cli_main(argv)


def test_render_cli(tmp_path, setup, capsys):
    _, robot, run_dir = setup
    out = tmp_path / "cli.gif"
    rc = _cli(["render", str(run_dir), "--robot", str(robot), "--out", str(out),
               "--steps", "4", "--width", str(W), "--height", str(H), "--deterministic"])  # fmt: skip
    assert rc == 0 and video.count_frames(out) == 4
    assert "wrote" in capsys.readouterr().out


def test_render_cli_bad_input_is_one_line(tmp_path, setup, capsys):
    _, robot, run_dir = setup
    empty = tmp_path / "norun"
    empty.mkdir()
    (empty / "config.yaml").write_text((run_dir / "config.yaml").read_text())
    for argv in (
        ["render", str(empty), "--robot", str(robot), "--out", str(tmp_path / "x.gif")],
        ["render", str(run_dir), "--robot", str(tmp_path / "none.xml"), "--out", "x.gif"],
        ["render", str(run_dir), "--robot", str(robot), "--out", str(tmp_path / "x.webm")],
        ["render", str(run_dir), "--robot", str(robot)],
        ["render", str(run_dir), "--robot", "unimal-100/test/nope", "--out", "x.gif"],
    ):
        assert _cli(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("modumorph: error:") and "\n" not in err, err
        if argv[1] == str(empty):
            assert "no checkpoint" in err


def test_register_adds_render_and_report():
    parser = argparse.ArgumentParser(prog="modumorph")
    report_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["render", "RUN", "--out", "v.gif"])
    assert args.handler is report_cli._render and args.steps == 200
    args = parser.parse_args(["report", "A", "B", "--out", "DIR", "--frames", "3"])
    assert args.handler is report_cli._report and args.run_dirs == ["A", "B"]


def test_registering_imports_nothing_heavy():
    import subprocess

    code = (
        "import argparse, sys; from modumorph.commands import report as report_cli; "
        "report_cli.register(argparse.ArgumentParser().add_subparsers()); "
        "print('mujoco' in sys.modules, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
