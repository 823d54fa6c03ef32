"""Shipped controllers, named ``pretrained:NAME``, so that a user can watch one in one command.

Why: a trained policy is the product of hours of training; a user who only wants to see what
it does should not have to train one. A shipped controller is a folder inside the installed
package, ``modumorph/pretrained/NAME/``, laid out like a run directory as far as evaluation
reads one (``config.yaml``, ``checkpoint.pt``), plus ``card.json`` with its provenance. So
``evaluate``, ``render`` and ``report`` take ``pretrained:NAME`` wherever they take a run
directory; the package folder is read-only, so whatever they would write into a run
directory goes to their ``--out``.

:func:`pack_pretrained` writes such a folder from a finished run: the config with its
training robots as a suite *name* users can resolve (``unimal-100/train``, ``default``), and
a slim checkpoint holding only what evaluation reads (no optimizer or sampler state).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.fileio import write_text_atomic
from modumorph.runs.run_dir import CHECKPOINT, CONFIG, STUDY_COMMITS, RunDir
from modumorph.typed_config import save_yaml

PREFIX = "pretrained:"
CARD = "card.json"
CARD_FORMAT = "modumorph-pretrained/1"
# The installed controllers; tests and other packers pass ``root`` instead.
ROOT = Path(__file__).resolve().parents[1] / "pretrained"
# What evaluation reads from a checkpoint (evaluation/loading.py); nothing else is shipped.
KEEP = ("iteration", "env_steps", "method", "task", "robots", "model")
_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]*(\.[a-z0-9_-]+)*$")
# Folder names of the Unimal-100 archive's unpacked layout (``.../unimals_100/train``).
_BENCHMARK_FOLDERS = ("unimals_100", "unimal-100", "unimal_100")


def is_pretrained(spec: object) -> bool:
    return isinstance(spec, str) and spec.startswith(PREFIX)


def available(root: Path | None = None) -> list[str]:
    """The names of the complete controllers under ``root`` (default: the package's)."""
    root = ROOT if root is None else Path(root)
    if not root.is_dir():
        return []
    need = (CONFIG, CHECKPOINT, CARD)
    return sorted(p.name for p in root.iterdir() if all((p / f).is_file() for f in need))


def resolve_pretrained(spec: str, root: Path | None = None) -> Path:
    """The folder of ``pretrained:NAME``; a one-line error listing the names otherwise."""
    name = spec[len(PREFIX) :] if is_pretrained(spec) else spec
    names = available(root)
    if name not in names:
        shown = ", ".join(f"{PREFIX}{n}" for n in names) or "none (no controller is shipped yet)"
        raise ModumorphError(f"{PREFIX}{name}: no such pretrained controller; available: {shown}")
    return (ROOT if root is None else Path(root)) / name


def read_card(folder: Path) -> dict:
    try:
        data = json.loads((folder / CARD).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModumorphError(f"{folder / CARD}: unreadable card ({exc})") from None
    return data if isinstance(data, dict) else {}


def suite_name(spec: str | None) -> str | None:
    """The suite name users can resolve for a training-robots spec, or None when it is a
    folder with no name (``.../unimals_100/train`` or the installed benchmark's split ->
    ``unimal-100/train``; a name stays a name)."""
    from modumorph.robots.suites import BENCHMARK, BENCHMARK_SPLITS, benchmark_root, is_named_suite

    if spec is None or is_named_suite(spec):
        return spec
    path = Path(spec).expanduser()
    if path.name in BENCHMARK_SPLITS and (
        path.parent.name in _BENCHMARK_FOLDERS
        or path.resolve() == (benchmark_root() / path.name).resolve()
    ):
        return f"{BENCHMARK}/{path.name}"
    return None


@dataclass
class Packed:
    path: Path
    checkpoint_bytes: int
    card: dict


def pack_pretrained(
    run_dir: str | Path,
    name: str,
    root: Path | None = None,
    scores: dict | None = None,
    commit: str | None = None,
    force: bool = False,
    commit_of: str = "training",
    trained_at: Sequence[str] = (),
) -> Packed:
    """Write ``root/NAME/`` (config, slim checkpoint, card) from the run in ``run_dir``;
    the folder appears whole or not at all. ``commit_of`` says whose commit ``commit`` is
    (``training`` or ``packing``); ``trained_at``: every commit the training ran on."""
    from modumorph.policies.actor_critic import trainable_parameters
    from modumorph.policies.normalize import with_normalizer
    from modumorph.robots.suites import held_out_split
    from modumorph.runs.checkpoint import first_non_finite, load_checkpoint, save_checkpoint

    name = name[len(PREFIX) :] if is_pretrained(name) else name
    if not _NAME.match(name):
        raise ModumorphError(f"--name {name!r}: use lower-case letters, digits, '-', '_', '.'")
    root = ROOT if root is None else Path(root)
    target = root / name
    if target.exists() and not force:
        raise ModumorphError(f"{target}: already exists; pass --force to replace it")
    run, cfg = RunDir.open(run_dir, with_logger=False)
    ckpt = run.path / CHECKPOINT
    state = load_checkpoint(ckpt)
    if not isinstance(state.get("model"), dict):
        raise ModumorphError(f"{ckpt}: not a training checkpoint (no 'model')")
    state["model"] = with_normalizer(state["model"], state.get("obs_norm"), str(ckpt))
    if first_non_finite(state["model"]) is not None:
        raise ModumorphError(f"{ckpt}: weights hold NaN or infinite values")
    slim = {k: state[k] for k in KEEP if k in state}

    named = suite_name(cfg.robots)
    eval_robots = cfg.eval_robots
    if eval_robots not in (None, "auto"):
        eval_robots = suite_name(eval_robots) or eval_robots
    robots = named or _absolute(cfg.robots, run.path)
    packed_cfg = dataclasses.replace(cfg, robots=robots, eval_robots=eval_robots)
    card = {
        "format": CARD_FORMAT,
        "name": name,
        "method": cfg.method,
        "task": cfg.task,
        "seed": cfg.seed,
        "parameters": trainable_parameters(cfg.policy),
        "iteration": int(state.get("iteration", 0)),
        "env_steps": int(state.get("env_steps", 0)),
        "source_commit": commit,
        "commit_of": commit_of,
        **({"trained_at_commits": list(trained_at)} if trained_at else {}),
        # Names only, never a path of the machine that packed it: a suite name users can
        # resolve, else the folder's name (the config keeps the path evaluation needs).
        "training_suite": named or Path(robots).name,
        "trained_on": named or Path(cfg.robots).name,
        "training_robots": len(state.get("robots", ())),
        "held_out": held_out_split(packed_cfg.robots) if named else None,
        "run": run.path.name,
        "scores": scores or {},
    }
    if named is None:
        card["note"] = (f"trained on the folder {Path(robots).name}, which is not a named "
                        "suite; pass --robots to evaluate it elsewhere")  # fmt: skip

    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=root))
    try:
        save_checkpoint(slim, tmp / CHECKPOINT)
        save_yaml(packed_cfg, tmp / CONFIG)
        write_text_atomic(tmp / CARD, json.dumps(card, indent=1) + "\n")
        os.chmod(tmp, 0o755)  # mkdtemp makes it private
        old = root / f".{name}.old{os.getpid()}" if target.exists() else None
        if old is not None:
            os.replace(target, old)
        try:
            os.replace(tmp, target)
        except OSError:
            if old is not None:
                os.replace(old, target)  # the previous controller stays
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return Packed(target, (target / CHECKPOINT).stat().st_size, card)


def training_commits(run_dir: str | Path) -> list[str]:
    """The commits a run trained on, in order, as the study driver records them in the run
    (each start or resume); empty for a run trained outside the study."""
    try:
        lines = (Path(run_dir) / STUDY_COMMITS).read_text(encoding="utf-8").splitlines()
    except OSError:
        return []
    out: list[str] = []
    for line in lines:
        commit = line.split(" ", 1)[0].strip()
        if commit and commit not in out:
            out.append(commit)
    return out


def source_commit(repo: Path | None = None) -> str | None:
    """The commit of the source tree this package is imported from (``+dirty`` when tracked
    files changed), or None when it is not a git checkout (an installed wheel). Runs do not
    record the commit that trained them, so packing defaults to the code at hand."""
    import subprocess

    repo = Path(__file__).resolve().parents[3] if repo is None else repo
    try:
        git = ["git", "-C", str(repo)]
        head = subprocess.run([*git, "rev-parse", "HEAD"], check=True, capture_output=True,
                              text=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"],
                               check=True, capture_output=True, text=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{head}+dirty" if dirty else head


def describe(name: str, card: dict) -> dict:
    """One row of ``modumorph pretrained list``: what a shipped controller is, from its card."""
    zero_shot = (card.get("scores") or {}).get("zero_shot") or {}
    mean = zero_shot.get("suite_mean")
    return {
        "name": f"{PREFIX}{name}",
        "method": card.get("method"),
        "parameters": card.get("parameters"),
        "task": card.get("task"),
        "env_steps": card.get("env_steps"),
        "training_suite": card.get("training_suite"),
        "zero_shot": _rounded(mean),
        "zero_shot_on": card.get("held_out") if mean is not None else None,
        "zero_shot_robots": zero_shot.get("num_robots"),
        "zero_shot_distinct_unseen": _rounded(zero_shot.get("suite_mean_distinct_unseen")),
        "distinct_unseen_robots": zero_shot.get("num_distinct_unseen"),
        "commit": card.get("source_commit"),
        "commit_of": card.get("commit_of"),
        "trained_at_commits": card.get("trained_at_commits"),
    }


def _rounded(x: object) -> float | None:
    return round(float(x), 1) if isinstance(x, int | float) else None


def _absolute(spec: str, run_dir: Path) -> str:
    """A relative robots path as the run's readers find it (evaluation/analysis.py:
    the working directory, the run's parent, the run), made absolute; else as it is."""
    raw = Path(spec).expanduser()
    for cand in [raw] if raw.is_absolute() else [raw, run_dir.parent / raw, run_dir / raw]:
        if cand.exists():
            return str(cand.resolve())
    return spec
