"""Videos and filmstrips of a trained policy, rendered headless on the CPU.

Frames come from :func:`.analysis.record_trajectory` (the evaluation's one episode loop) with the env's tracking camera (MuJoCo's
offscreen renderer; on a machine without a display set ``MUJOCO_GL=egl`` before mujoco is
imported and install Debian's ``libegl1 libegl-mesa0 libgl1``: Mesa's llvmpipe renders on
the CPU).

Writers, chosen by the file suffix:

* ``.gif``: Pillow (a matplotlib dependency), so it always works. Pillow merges a frame that is
  pixel-identical to the previous one into it (their durations add up), so a scene that stands
  perfectly still can give fewer GIF frames than steps; playback time is unchanged.
* ``.mp4``: H.264 through an ``ffmpeg`` executable, fed raw frames on a pipe: the one shipped
  with the ``imageio-ffmpeg`` package when it is installed, else ``ffmpeg`` on ``PATH``.

A filmstrip is one PNG of N evenly spaced frames side by side (the paper's ``fig:locomotion``).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from modumorph.errors import ModumorphError

from .analysis import LoadedRun, Trajectory, evenly_spaced, load_run, record_trajectory

VIDEO_SUFFIXES = (".gif", ".mp4")


def ffmpeg_executable() -> str | None:
    """The ffmpeg binary of ``imageio-ffmpeg`` if installed, else ``ffmpeg`` on PATH."""
    try:
        import imageio_ffmpeg  # type: ignore[import-not-found]

        return str(imageio_ffmpeg.get_ffmpeg_exe())
    except Exception:  # not installed, or its binary is missing for this platform
        return shutil.which("ffmpeg")


def _check_frames(frames: Sequence[np.ndarray]) -> tuple[int, int]:
    if not frames:
        raise ModumorphError("no frames to write")
    h, w = frames[0].shape[:2]
    for f in frames:
        if f.shape != (h, w, 3) or f.dtype != np.uint8:
            raise ModumorphError(f"frames must all be ({h}, {w}, 3) uint8, got {f.shape} {f.dtype}")
    return h, w


def write_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 50.0) -> Path:
    """An endlessly looping GIF (per-frame adaptive palette)."""
    from PIL import Image

    _check_frames(frames)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    duration = max(10, int(round(1000.0 / fps / 10.0)) * 10)  # GIF counts centiseconds
    images[0].save(
        path, save_all=True, append_images=images[1:], duration=duration, loop=0, disposal=1
    )
    return path


def write_mp4(frames: Sequence[np.ndarray], path: str | Path, fps: float = 50.0) -> Path:
    """H.264 MP4 (yuv420p, odd sizes padded to even) through an ffmpeg executable."""
    h, w = _check_frames(frames)
    exe = ffmpeg_executable()
    if exe is None:
        raise ModumorphError(
            f"{path}: writing MP4 needs ffmpeg (pip install imageio-ffmpeg, or apt-get install "
            "ffmpeg); write a .gif instead"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [
        exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
        "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-",
        "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264", "-pix_fmt", "yuv420p",
        "-preset", "fast", "-crf", "23", "-movflags", "+faststart", str(path),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        assert proc.stdin is not None
        for f in frames:
            proc.stdin.write(np.ascontiguousarray(f).tobytes())
        proc.stdin.close()
    except BrokenPipeError:
        pass
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if proc.wait() != 0:
        last = (err.strip().splitlines() or ["unknown error"])[-1][:200]
        raise ModumorphError(f"{path}: ffmpeg failed ({last})")
    return path


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: float = 50.0) -> Path:
    """Write ``frames`` as GIF or MP4, by the suffix of ``path``."""
    suffix = Path(path).suffix.lower()
    if suffix == ".gif":
        return write_gif(frames, path, fps)
    if suffix == ".mp4":
        return write_mp4(frames, path, fps)
    raise ModumorphError(f"{path}: video must end in .gif or .mp4")


def count_frames(path: str | Path) -> int:
    """Frames in a GIF (Pillow) or MP4 (ffmpeg, decoding the stream); one-line errors."""
    path = Path(path)
    if not path.is_file():
        raise ModumorphError(f"{path}: no such video")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        with Image.open(path) as im:
            return int(getattr(im, "n_frames", 1))
    exe = ffmpeg_executable()
    if exe is None:
        raise ModumorphError(f"{path}: counting MP4 frames needs ffmpeg")
    out = subprocess.run(
        [exe, "-nostats", "-i", str(path), "-map", "0:v:0", "-f", "null", "-"],
        capture_output=True,
        text=True,
    )
    found = re.findall(r"frame=\s*(\d+)", out.stderr)
    if out.returncode != 0 or not found:
        raise ModumorphError(f"{path}: ffmpeg could not read the video")
    return int(found[-1])


def write_filmstrip(
    frames: Sequence[np.ndarray], path: str | Path, count: int | None = None, gap: int = 0
) -> Path:
    """``count`` evenly spaced frames of ``frames`` side by side in one PNG (all if None),
    separated by ``gap`` white pixels: width = count * frame width + (count - 1) * gap."""
    from PIL import Image

    h, w = _check_frames(frames)
    picks = evenly_spaced(len(frames), count or len(frames))
    strip = np.full((h, len(picks) * w + (len(picks) - 1) * gap, 3), 255, dtype=np.uint8)
    for i, k in enumerate(picks):
        strip[:, i * (w + gap) : i * (w + gap) + w] = frames[k]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(strip).save(path)
    return path


@dataclass
class RenderResult:
    """What :func:`render` wrote, and the trajectory it came from."""

    trajectory: Trajectory
    video: Path | None = None
    filmstrip: Path | None = None
    frames: int = 0  # frames written to the video


def render(
    run: LoadedRun | str | Path,
    robot: str | Path,
    *,
    video: str | Path | None = None,
    filmstrip: str | Path | None = None,
    filmstrip_frames: int = 6,
    steps: int = 200,
    task: str | None = None,
    seed: int = 0,
    deterministic: bool = False,
    width: int = 320,
    height: int = 240,
    fps: float | None = None,
) -> RenderResult:
    """Record the run's policy on ``robot`` and write a video and/or a filmstrip.

    A video holds one frame after each of the ``steps`` steps; with only a filmstrip asked for,
    just its ``filmstrip_frames`` frames are rendered. ``fps`` defaults to real time (the
    env's control rate, 50 Hz).
    """
    if video is None and filmstrip is None:
        raise ModumorphError("render: give a video file (--out) and/or --filmstrip FILE.png")
    if video is not None and Path(video).suffix.lower() not in VIDEO_SUFFIXES:
        raise ModumorphError(f"{video}: video must end in .gif or .mp4")
    if video is not None and Path(video).suffix.lower() == ".mp4" and ffmpeg_executable() is None:
        raise ModumorphError(
            f"{video}: writing MP4 needs ffmpeg (pip install imageio-ffmpeg, or apt-get install "
            "ffmpeg); write a .gif instead"
        )
    if filmstrip is not None and Path(filmstrip).suffix.lower() != ".png":
        raise ModumorphError(f"{filmstrip}: the filmstrip is a .png")
    if filmstrip_frames < 1:
        raise ModumorphError(f"filmstrip frames must be at least 1, got {filmstrip_frames}")
    loaded = run if isinstance(run, LoadedRun) else load_run(run)
    strip_steps = evenly_spaced(steps, filmstrip_frames)
    frames_at: bool | list[int] = True if video is not None else strip_steps
    ro = record_trajectory(
        loaded, robot, task=task, steps=steps, seed=seed, deterministic=deterministic,
        render=frames_at, width=width, height=height,
    )  # fmt: skip
    result = RenderResult(trajectory=ro)
    if fps is None:
        from modumorph.envs.unimal_env import EnvConfig

        env_cfg = EnvConfig()
        fps = 1.0 / (env_cfg.timestep * env_cfg.frame_skip)
    rate = fps
    if video is not None:
        result.video = write_video(ro.frames, video, rate)
        result.frames = len(ro.frames)
    if filmstrip is not None:
        index = {s: i for i, s in enumerate(ro.frame_steps)}
        picked = [ro.frames[index[s]] for s in strip_steps]
        result.filmstrip = write_filmstrip(picked, filmstrip)
    return result
