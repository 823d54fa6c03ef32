"""The distinct unseen robots of an evaluation, beside the published split.

A zero-shot score should measure robots the policy has not trained on, each counted once. The
published Unimal-100 test split does not hold that: 102 files are 90 robots, and 5 files are
training robots (``docs/unimal100.md``). An evaluation therefore records, per robot, the file
it duplicates and the training robots it is (:mod:`modumorph.robots.identity`, by content), and
two suite means: over all files (the paper's, comparable with published numbers) and over the
distinct unseen robots (the files of one robot averaged first, training robots left out).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from modumorph.errors import ModumorphError
from modumorph.evaluation.stats import body_mean
from modumorph.robots.identity import SuiteIdentity, fingerprint_files, suite_identity
from modumorph.robots.suites import (
    Suite,
    default_suite_dir,
    open_recorded_suite,
    open_suite,
    resolve_suite,
)


def training_suite(spec: str | Path | None, names: tuple[str, ...] = ()) -> Suite | None:
    """The suite a run trained on (only its ``names`` when given); None when it cannot be
    found here (a shipped controller trained elsewhere, a suite not installed)."""
    if spec is None:
        spec = "default"
    text = str(spec)
    try:
        if isinstance(spec, str) and (text == "default" or text.startswith("default:")):
            # read from the cache, never built here: what is not there was not trained on here
            split = text.split(":", 1)[1] if ":" in text else "train"
            suite = open_suite(default_suite_dir() / split)
        else:
            suite = resolve_suite(spec)
    except ModumorphError:
        return None
    if names and all(n in suite.names for n in names):
        return Suite(suite.root, tuple(sorted(names)))
    return suite


def evaluation_identity(
    suite: Suite, training: Suite | None, training_label: str | None = None
) -> SuiteIdentity:
    """Duplicates of ``suite`` and its robots that are in ``training`` (None: not checked)."""
    prints = fingerprint_files(suite.paths)
    train = fingerprint_files(training.paths) if training is not None else []
    label = None if training is None else (training_label or str(training.root))
    return suite_identity(prints, train, label)


def split_means(robot_means: Mapping[str, float], identity: SuiteIdentity) -> dict[str, Any]:
    """{"all", "distinct_unseen", "n_all", "n_distinct_unseen", "n_distinct", "n_in_training"}
    over the robots in ``robot_means`` (an incomplete evaluation: those finished)."""
    present = {n: float(m) for n, m in robot_means.items() if n in identity.duplicate_of}
    bodies = identity.bodies
    unseen = {b: bodies[b] for b in identity.distinct_unseen}
    mean_all, n_all = body_mean(present, {n: [n] for n in present})
    mean_unseen, n_unseen = body_mean(present, unseen)
    return {
        "all": mean_all,
        "distinct_unseen": mean_unseen,
        "n_all": n_all,
        "n_distinct_unseen": n_unseen,
        "n_distinct": len(bodies),
        "n_in_training": len(identity.overlaps_training),
        "training_suite": identity.training,
    }


def overlap_phrase(
    in_training: int, files: int | None, distinct: int | None, training: str | None = None
) -> str:
    """How an evaluation suite overlaps training, in the one wording every output uses:
    "5 of the 102 evaluation files are training robots (of unimal-100/train) and 12 repeat
    another file's robot" (the parenthesis with ``training``; the repeats when ``distinct``
    robots are fewer than ``files``)."""
    whole = "the evaluation files" if files is None else f"the {files} evaluation files"
    of = f" (of {training})" if training else ""
    repeats = (f" and {files - distinct} repeat another file's robot"
               if files is not None and distinct is not None and files > distinct else "")  # fmt: skip
    return f"{in_training} of {whole} are training robots{of}{repeats}"


def overlap_warning(identity: SuiteIdentity) -> str | None:
    """One line when the evaluation suite overlaps the training suite, else None."""
    seen = identity.overlaps_training
    if not seen:
        return None
    what = overlap_phrase(len(seen), len(identity.names), len(identity.bodies), identity.training)
    return (
        f"warning: {what}; the suite mean over all files is not a zero-shot score; "
        f"{len(identity.distinct_unseen)} distinct unseen robots are scored apart "
        "(suite_mean_distinct_unseen in returns.json)"
    )


def zero_shot_means(
    returns_json: str | Path | Mapping[str, Any],
    training_suite: str | Path | Suite | None = None,
) -> dict[str, Any]:
    """Both suite means of an evaluation: the published split (all files) and the distinct
    unseen robots, e.g. ``{"all": 31.2, "distinct_unseen": 24.0, "n_all": 102,
    "n_distinct_unseen": 86, ...}`` (see :func:`split_means`).

    ``returns_json``: an evaluation's ``returns.json`` (its path, its folder, or its content).
    ``training_suite``: the run's training suite. Without it, the per-robot ``duplicate_of`` and
    ``in_training`` recorded in the file are used; a file written without them needs it, and
    the identity is then computed from the robot files of the suite named in its header.
    """
    data = _read(returns_json)
    means = {name: float(r["mean"]) for name, r in data.get("robots", {}).items()}
    recorded = recorded_identity(data)
    if training_suite is None and recorded is not None:
        return split_means(means, recorded)
    if training_suite is None:
        raise ModumorphError(
            f"{_where(returns_json)}: records no identity of its robots; pass the run's "
            "training suite"
        )
    suite = open_recorded_suite(data.get("suite"))
    if suite is None:
        raise ModumorphError(f"{_where(returns_json)}: its suite {data.get('suite')} is not "
                             "here, so its robots cannot be compared by content")  # fmt: skip
    names = tuple(n for n in suite.names if n in means) or suite.names
    train = (training_suite if isinstance(training_suite, Suite)
             else resolve_suite(training_suite))  # fmt: skip
    label = str(train.root) if isinstance(training_suite, Suite) else str(training_suite)
    return split_means(means, evaluation_identity(Suite(suite.root, names), train, label))


def recorded_identity(data: Mapping[str, Any]) -> SuiteIdentity | None:
    """The identity recorded in a ``returns.json`` (per robot ``duplicate_of`` and
    ``in_training``); None for files written without it."""
    robots = data.get("robots", {})
    if "identity" not in data or not all("duplicate_of" in r for r in robots.values()):
        return None
    names = tuple(robots)
    return SuiteIdentity(
        names=names,
        duplicate_of={n: robots[n]["duplicate_of"] for n in names},
        in_training={n: tuple(robots[n].get("in_training") or ()) for n in names},
        kinds={},
        training=data["identity"].get("training_suite"),
    )


def _read(source) -> Mapping[str, Any]:
    if isinstance(source, Mapping):
        return source
    path = Path(source)
    file = path / "returns.json" if path.is_dir() else path
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModumorphError(f"{file}: unreadable evaluation ({exc})") from None


def _where(source) -> str:
    return "the evaluation" if isinstance(source, Mapping) else str(source)
