"""Pack a finished run as a shipped controller, ``pretrained:NAME``.

python benchmarks/make_pretrained.py RUN_DIR --name NAME [--zero-shot FILE.json]
    [--commit SHA] [--root DIR] [--force]

Writes ``src/modumorph/pretrained/NAME/`` (or ``--root DIR/NAME/``): ``config.yaml`` with the
training robots as a suite name users can resolve (``unimal-100/train``, ``default``),
``checkpoint.pt`` with only what evaluation reads (weights with the observation normaliser,
method, task, iteration, env steps; no optimizer state), and ``card.json`` (provenance and the
``--zero-shot`` scores: an evaluation's ``returns.json`` of this checkpoint). Afterwards
``modumorph evaluate pretrained:NAME --out DIR`` works, and so do ``render`` and ``report``.
``--commit`` defaults to this checkout's ``git rev-parse HEAD`` (``+dirty`` with uncommitted
changes): runs do not record the commit that trained them, so pass it when you know it.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.runs.pretrained import pack_pretrained

REPO = Path(__file__).resolve().parents[1]


def git_commit(repo: Path = REPO) -> str | None:
    """HEAD of ``repo``, with ``+dirty`` when tracked files changed; None outside git."""
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain",
                                "--untracked-files=no"], check=True, capture_output=True,
                               text=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{head}+dirty" if dirty else head


def zero_shot_scores(path: Path, checkpoint: dict) -> dict:
    """The card's summary of an evaluation file, which must be of the packed checkpoint."""
    from modumorph.evaluation.evaluate import read_evaluation

    data = read_evaluation(path)
    if data.get("checkpoint") != checkpoint:
        raise ModumorphError(f"{path}: evaluates checkpoint {data.get('checkpoint')}, not the "
                             f"packed {checkpoint}")  # fmt: skip
    protocol = data.get("protocol") or {}
    return {
        "suite": data.get("suite_name"),
        "suite_mean": data.get("suite_mean"),
        "suite_std_over_robots": data.get("suite_std_over_robots"),
        "num_robots": data.get("num_robots"),
        "complete": data.get("complete"),
        "protocol": protocol.get("description") if isinstance(protocol, dict) else protocol,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", metavar="RUN_DIR", help="a finished training run directory")
    p.add_argument("--name", required=True, help="the controller's name (pretrained:NAME)")
    p.add_argument("--zero-shot", metavar="FILE.json", type=Path,
                   help="an evaluation of this checkpoint (returns.json or its folder)")  # fmt: skip
    p.add_argument("--commit", help="source commit of the training (default: this checkout's)")
    p.add_argument("--root", type=Path, help="where to write NAME/ (default: the package's)")
    p.add_argument("--force", action="store_true", help="replace an existing NAME")
    args = p.parse_args(argv)

    scores = {}
    if args.zero_shot is not None:
        from modumorph.evaluation.loading import load_run_policy

        scores["zero_shot"] = zero_shot_scores(args.zero_shot,
                                               load_run_policy(args.run_dir).checkpoint)  # fmt: skip
    packed = pack_pretrained(args.run_dir, args.name, args.root, scores,
                             args.commit or git_commit(), args.force)  # fmt: skip
    size = packed.checkpoint_bytes / 1e6
    was = (Path(args.run_dir) / "checkpoint.pt").stat().st_size / 1e6
    print(f"wrote {packed.path} (checkpoint.pt {size:.2f} MB, the run's {was:.2f} MB; training "
          f"suite {packed.card['training_suite']})")  # fmt: skip
    if "note" in packed.card:
        print(f"note: {packed.card['note']}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (ModumorphError, OSError) as exc:  # OSError: e.g. a read-only package folder
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
