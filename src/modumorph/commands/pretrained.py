"""The ``pretrained`` subcommand: ``list`` the shipped controllers, ``pack`` a run as one.

A shipped controller (``pretrained:NAME``, :mod:`modumorph.runs.pretrained`) is what a user
watches without training; ``pack`` is how a finished run becomes one, so that the folder
inside the package is always written the same way: a slim checkpoint, the config with its
robots as a suite name, and a card with the provenance and the zero-shot score.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from modumorph.errors import ModumorphError

PACK_USAGE = """\
modumorph pretrained pack RUN_DIR --name NAME [--zero-shot RUN_DIR/evaluation/E]
                          [--commit SHA] [--root DIR] [--force]"""


def register(subparsers) -> None:
    """Add ``pretrained list`` and ``pretrained pack`` to the main CLI's subparsers."""
    pre = subparsers.add_parser("pretrained", help="list the shipped controllers, or pack a run")
    psub = pre.add_subparsers(dest="pretrained_command", required=True, metavar="ACTION")
    lst = psub.add_parser("list", help="the shipped controllers with their cards")
    lst.add_argument("--json", action="store_true", help="one JSON object per controller")
    lst.add_argument("--root", type=Path, help=argparse.SUPPRESS)  # tests: another folder
    lst.set_defaults(handler=run_list)

    pack = psub.add_parser(
        "pack",
        help="pack a finished run as pretrained:NAME",
        usage=PACK_USAGE,
        description="Write NAME/ into the package's pretrained folder (or --root): config.yaml "
        "with the training robots as a suite name (unimal-100/train, default), checkpoint.pt "
        "with only what evaluation reads (no optimizer state) and card.json (method, task, "
        "seed, steps, training suite, commit and the --zero-shot score). Afterwards "
        "pretrained:NAME works in evaluate, render and report.",
    )
    pack.add_argument("run_dir", metavar="RUN_DIR", help="a finished training run directory")
    pack.add_argument("--name", required=True, help="the controller's name (pretrained:NAME)")
    pack.add_argument("--zero-shot", metavar="EVALUATION", type=Path,
                      help="an evaluation of this checkpoint (returns.json or its folder)")  # fmt: skip
    pack.add_argument("--commit", help="the commit that trained it (default: the last one the "
                      "study driver recorded in the run, else this source tree's, recorded "
                      "as the packing's)")  # fmt: skip
    pack.add_argument("--root", type=Path, help="where to write NAME/ (default: the package's)")
    pack.add_argument("--force", action="store_true", help="replace an existing NAME")
    pack.set_defaults(handler=run_pack)


def zero_shot_scores(path: Path, checkpoint: dict) -> dict:
    """The card's summary of an evaluation, which must be of the packed checkpoint."""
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
        # the zero-shot score proper: each distinct robot once, training robots left out
        "suite_mean_distinct_unseen": data.get("suite_mean_distinct_unseen"),
        "num_distinct_unseen": data.get("num_distinct_unseen"),
        "complete": data.get("complete"),
        "protocol": protocol.get("description") if isinstance(protocol, dict) else protocol,
    }


def run_pack(args) -> int:
    from modumorph.runs.pretrained import pack_pretrained, source_commit, training_commits

    scores = {}
    if args.zero_shot is not None:
        from modumorph.evaluation.loading import load_run_policy

        checkpoint = load_run_policy(args.run_dir).checkpoint
        scores["zero_shot"] = zero_shot_scores(args.zero_shot, checkpoint)
    trained = training_commits(args.run_dir)
    if args.commit or trained:
        commit, of = args.commit or trained[-1], "training"
    else:  # the run does not say which code trained it: the code at hand, said so
        commit, of = source_commit(), "packing"
    packed = pack_pretrained(args.run_dir, args.name, args.root, scores, commit, args.force,
                             commit_of=of, trained_at=trained)  # fmt: skip
    size = packed.checkpoint_bytes / 1e6
    was = (Path(args.run_dir) / "checkpoint.pt").stat().st_size / 1e6
    print(f"wrote {packed.path} (checkpoint.pt {size:.2f} MB, the run's {was:.2f} MB; training "
          f"suite {packed.card['training_suite']}); use it as pretrained:{packed.path.name}")  # fmt: skip
    if "note" in packed.card:
        print(f"note: {packed.card['note']}")
    return 0


def run_list(args) -> int:
    from modumorph.runs.pretrained import available, describe, read_card, resolve_pretrained

    rows = [describe(n, read_card(resolve_pretrained(n, args.root))) for n in available(args.root)]
    if args.json:
        for row in rows:
            print(json.dumps(row))
        return 0
    if not rows:
        print("no pretrained controller is shipped")
        return 0
    for row in rows:
        steps = row["env_steps"]
        budget = f"{steps / 1e6:.1f}M steps" if isinstance(steps, int) else "steps unknown"
        score = ("no zero-shot score" if row["zero_shot"] is None else
                 f"zero-shot {row['zero_shot']} on {row['zero_shot_on']} "
                 f"({row['zero_shot_robots']} robots)")  # fmt: skip
        if row["zero_shot"] is not None and row["zero_shot_distinct_unseen"] is not None:
            score += (f", {row['zero_shot_distinct_unseen']} on its "
                      f"{row['distinct_unseen_robots']} distinct robots unseen in training")  # fmt: skip
        commit = (row["commit"] or "unknown")[:12]
        trained_at = row.get("trained_at_commits") or []
        if row.get("commit_of") == "packing":
            commit += (f" (of the packing; trained on {', '.join(c[:12] for c in trained_at)})"
                       if trained_at else " (of the packing; the run does not record the "
                       "commit that trained it)")  # fmt: skip
        size = f" ({row['parameters']:,} parameters)" if row.get("parameters") else ""
        print(f"{row['name']}  {row['method']}{size} on {row['task']}, {budget} on "
              f"{row['training_suite']}; {score}; commit {commit}")  # fmt: skip
    return 0
