"""Every command of README.md, as written and in order, on a fresh cache.

The README is the user's first contact: each of its shell commands (and its Python snippet)
runs here in one working folder, one after the other as a reader would type them, with
``MODUMORPH_CACHE`` in a tmp folder so that the default suite is built on first use. Only
budgets are cut: training commands get ``--preset smoke`` and a small step count appended
(later flags win), evaluations, renders, reports, rollouts and benchmarks a few steps. What
needs the Unimal-100 download (unless ``../shared`` holds the robots, which then stand in for
it through ``--from``), a GPU or a second node is skipped with that reason, and so are the
install and the test command itself.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys

import pytest

from tests.conftest import REPO, SHARED

README = REPO / "README.md"
UNIMAL = SHARED / "unimals_100"
SMOKE_TRAIN = ["--preset", "smoke", "--steps", "128", "--no-progress"]


def readme_blocks() -> list[tuple[str, str]]:
    """The README's fenced ``bash`` and ``python`` blocks, in order: (language, text)."""
    return re.findall(r"^```(bash|python)\n(.*?)^```", README.read_text(), re.M | re.S)


def readme_commands() -> list[str]:
    """Each shell command of the README: comments dropped, continuations joined, ``a && b``
    split into its commands (each runs only after the one before it passed)."""
    out = []
    for lang, text in readme_blocks():
        if lang != "bash":
            continue
        joined = re.sub(r"\\\n\s*", " ", text)
        for line in joined.splitlines():
            if line.lstrip().startswith("#"):
                continue
            line = re.sub(r"\s+#.*$", "", line).strip()
            out.extend(c.strip() for c in line.split("&&") if c.strip())
    return out


def prepare(cmd: str, ws: dict) -> tuple[str | None, str | None]:
    """The command to run for a README command, with its budget cut, or a reason to skip."""
    words = shlex.split(cmd)
    if words[:2] == ["pip", "install"]:
        return None, "installs the package: the suite runs in an installed checkout"
    if words[:3] == ["python", "-m", "pytest"]:
        return None, "the test suite itself"
    if words[0] == "torchrun" and "paper" in words:
        return None, "needs 8 GPUs"
    if words[:3] == ["modumorph", "robots", "download"]:
        if not UNIMAL.is_dir():
            return None, f"needs the Unimal-100 download (no copy in {UNIMAL})"
        words = [w for i, w in enumerate(words) if w != "--from" and words[i - 1] != "--from"]
        return shlex.join([*words, "--from", str(UNIMAL), "--no-progress"]), None
    if ("unimal-100" in cmd or "pretrained:ft-cpu" in cmd) and not UNIMAL.is_dir():
        if words[:3] != ["modumorph", "pretrained", "list"]:
            return None, f"needs the Unimal-100 robots (no copy in {UNIMAL})"
    sub = words[words.index("modumorph") + 1] if "modumorph" in words else words[0]
    line = cmd  # shell syntax (globs) stays: the command runs through bash
    if words[0] == "torchrun":
        line = f"{shlex.quote(sys.executable)} -m torch.distributed.run {cmd.split(' ', 1)[1]}"
    extra: list[str] = []
    if sub == "train" and "--resume" not in words:
        extra = [*SMOKE_TRAIN, f"eval_robots={ws['eval']}"]
    elif sub == "evaluate":
        extra = ["--episodes", "1", "--episode-steps", "20", "--workers", "0", "--no-progress"]
    elif sub == "render":
        extra = ["--steps", "4", "--width", "64", "--height", "48"]
    elif sub == "report":
        extra = ["--steps", "4", "--frames", "2"]
    elif sub == "rollout":
        extra = ["--steps", "20", "--workers", "0"]
    elif sub == "bench" and words[-1] == "env":
        extra = ["--seconds", "0.3", "--rounds", "1", "--max-robots", "4", "--num-envs", "4"]
    return line + "".join(f" {shlex.quote(x)}" for x in extra), None


COMMANDS = readme_commands()


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    """The reader's working folder: a fresh cache, ``modumorph`` on PATH as this checkout's,
    and one generated robot for the cut-down trainings to evaluate on."""
    root = tmp_path_factory.mktemp("readme")
    work, bin_dir = root / "work", root / "bin"
    work.mkdir()
    bin_dir.mkdir()
    tool = bin_dir / "modumorph"
    tool.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m modumorph "$@"\n')
    tool.chmod(0o755)
    env = {**os.environ, "MODUMORPH_CACHE": str(root / "cache"), "MUJOCO_GL": "egl",
           "PYTHONPATH": str(REPO / "src"), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
           "MPLBACKEND": "Agg"}  # fmt: skip
    subprocess.run([str(tool), "robots", "generate", "--count", "1", "--seed", "7", "--out",
                    str(root / "eval")], env=env, check=True, capture_output=True)  # fmt: skip
    return {"work": work, "env": env, "eval": root / "eval", "failed": []}


def test_the_readme_has_the_two_set_up_commands():
    assert COMMANDS[:4] == ["pip install torch==2.13.0", 'pip install -e ".[test]"',
                            "modumorph train --preset cpu --out runs/cpu", "python -m pytest"]  # fmt: skip


@pytest.mark.parametrize("index", range(len(COMMANDS)),
                         ids=[f"{i:02d}-{c.split(' #')[0][:60]}" for i, c in enumerate(COMMANDS)])  # fmt: skip
def test_readme_command(index, ws):
    cmd, reason = prepare(COMMANDS[index], ws)
    if cmd is None:
        pytest.skip(reason)
    if ws["failed"]:
        pytest.skip(f"an earlier README command failed: {ws['failed'][0]}")
    proc = subprocess.run(["bash", "-c", cmd], cwd=ws["work"], env=ws["env"],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    if proc.returncode != 0:
        ws["failed"].append(COMMANDS[index])
    tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
    assert proc.returncode == 0, f"{COMMANDS[index]}\n(ran: {cmd})\n" + "\n".join(tail)


def test_readme_python_snippet(ws):
    """The Python snippet, in the same folder after the commands (it uses their robots)."""
    (code,) = [text for lang, text in readme_blocks() if lang == "python"]
    if not (ws["work"] / "my_robots").is_dir():
        pytest.skip("the README commands that generate my_robots did not run")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ws["work"], env=ws["env"],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
