"""What every measurement script shares: the machine a figure comes from, and its record.

A measurement is only worth quoting with the machine and code it was measured on, and a ratio
is only worth quoting against a baseline measured in the same run (machines drift, and the
project's are shared VMs). So every script of ``benchmarks/`` measures its baseline beside
the figure, prints the ratio, and with ``--record`` appends one JSON object to
``benchmarks/results/<what>.jsonl``, the file named after what is measured::

    {"what": ..., "command": ..., "commit": ..., "cpu_model": ..., "cpu_flags": [...],
     "precision": ..., "torch": ..., "mujoco": ..., "date": ..., "numbers": {...},
     "baseline": ..., "ratio": ...}

``numbers`` holds the measured figures (both sides of the ratio included); ``baseline`` says
what the ratio divides by. A new measurement appends a line; docs quote the last line of a
file and link to it, and the older lines stay as data.
"""

from __future__ import annotations

import datetime
import json
import os
import re
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
FIELDS = ("what", "command", "commit", "cpu_model", "cpu_flags", "precision", "torch",
          "mujoco", "date", "numbers", "baseline", "ratio")  # fmt: skip
_WHAT = re.compile(r"^[a-z0-9][a-z0-9_]*$")


def git_commit(repo: Path = ROOT) -> str | None:
    """HEAD of the checkout the script runs from, ``+dirty`` with uncommitted tracked files."""
    from modumorph.runs.pretrained import source_commit

    return source_commit(repo)


def machine() -> dict:
    """The machine and software fields of a record."""
    import torch

    from modumorph.runs.devices import cpu_model, cpu_simd_flags

    try:
        import mujoco

        mj = mujoco.__version__
    except ImportError:
        mj = None
    return {"commit": git_commit(), "cpu_model": cpu_model(), "cpu_flags": cpu_simd_flags(),
            "torch": torch.__version__, "mujoco": mj, "threads": torch.get_num_threads(),
            "cpus": os.cpu_count()}  # fmt: skip


def this_command() -> str:
    """The command line that ran this script, as a user would type it."""
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(ROOT)
    except ValueError:
        pass
    return shlex.join(["python", str(script), *sys.argv[1:]])


def make_record(what: str, numbers: dict, *, baseline: str | None, ratio: float | None,
                precision: str | None, command: str | None = None) -> dict:  # fmt: skip
    """A record of this run on this machine (see the module's docstring for the fields)."""
    if not _WHAT.match(what):
        raise ValueError(f"record name {what!r}: lower-case letters, digits and '_' only")
    info = machine()
    record = {
        "what": what,
        "command": command or this_command(),
        "commit": info["commit"],
        "cpu_model": info["cpu_model"],
        "cpu_flags": info["cpu_flags"],
        "precision": precision,
        "torch": info["torch"],
        "mujoco": info["mujoco"],
        "date": datetime.date.today().isoformat(),
        "numbers": {**numbers, "threads": info["threads"], "cpus": info["cpus"]},
        "baseline": baseline,
        "ratio": None if ratio is None else float(ratio),
    }
    return record


def write_record(record: dict, results: Path | None = None) -> Path:
    """Append ``record`` to ``results/<what>.jsonl`` (default :data:`RESULTS`); the file is
    replaced whole, so a reader never sees half a line."""
    missing = [f for f in FIELDS if f not in record]
    if missing:
        raise ValueError(f"record without {', '.join(missing)}")
    results = Path(os.environ.get("MODUMORPH_RESULTS", RESULTS) if results is None else results)
    results.mkdir(parents=True, exist_ok=True)
    path = results / f"{record['what']}.jsonl"
    old = path.read_text(encoding="utf-8") if path.exists() else ""
    if old and not old.endswith("\n"):
        old += "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(old + json.dumps(record) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def read_records(what: str, results: Path | None = None) -> list[dict]:
    """Every record of ``results/<what>.jsonl``, oldest first."""
    path = Path(RESULTS if results is None else results) / f"{what}.jsonl"
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]


def add_record_flag(parser) -> None:
    """``--record``: append this run's record to ``benchmarks/results/``."""
    parser.add_argument("--record", action="store_true",
                        help="append this run's record to benchmarks/results/<what>.jsonl "
                        "(MODUMORPH_RESULTS=DIR writes elsewhere)")  # fmt: skip


def record(args, what: str, numbers: dict, *, baseline: str | None, ratio: float | None,
           precision: str | None) -> dict:  # fmt: skip
    """Print the ratio against the same run's baseline and, with ``--record``, append the
    record; returns it."""
    rec = make_record(what, numbers, baseline=baseline, ratio=ratio, precision=precision)
    if ratio is not None:
        print(f"{what}: ratio {ratio:.3f} against {baseline}", file=sys.stderr)
    if getattr(args, "record", False):
        path = write_record(rec)
        print(f"recorded in {path}", file=sys.stderr)
    return rec


def split_record_flag(argv: list[str] | None) -> tuple[list[str], bool]:
    """``argv`` without ``--record``, and whether it was there: for the scripts that wrap a
    ``modumorph bench`` command, whose own parser does not know the flag."""
    argv = list(sys.argv[1:] if argv is None else argv)
    return [a for a in argv if a != "--record"], "--record" in argv


def json_lines_of(main, argv: list[str]) -> tuple[int, list[dict]]:
    """Run a ``main(argv)`` that prints JSON lines with ``--json`` (added if missing), echo
    its output and return its exit status and the parsed lines."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = int(main([*argv, *([] if "--json" in argv else ["--json"])]) or 0)
    text = buf.getvalue()
    sys.stdout.write(text)
    lines = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{"):
            with contextlib.suppress(ValueError):
                lines.append(json.loads(line))
    return rc, lines


def checkout(base: str, where: Path | None) -> tuple[Path, str]:
    """A detached git worktree of ``base`` (at ``where``, or in a new temporary folder) and
    the commit it holds; a kept worktree must already hold that commit."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", base], check=True,
                         capture_output=True, text=True).stdout.strip()  # fmt: skip
    path = where or Path(tempfile.mkdtemp(prefix="bench-base-")) / "tree"
    if not (path / ".git").exists():
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), sha],
                       check=True, capture_output=True)  # fmt: skip
    else:  # a kept worktree must hold the commit asked for, or the ratios mean nothing
        held = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip()  # fmt: skip
        if held != sha:
            raise SystemExit(f"{Path(sys.argv[0]).stem}: the kept worktree {path} holds "
                             f"{held[:10]}, not {base} ({sha[:10]}); remove it or give "
                             "another folder")  # fmt: skip
    return path, sha
