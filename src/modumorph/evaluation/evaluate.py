"""Evaluating a run on a suite: output folder, resume, files, and the printed table.

Files of one evaluation (``RUN_DIR/evaluation/<name>/``, format in ``docs/evaluation.md``):

- ``progress.jsonl``: one line per finished robot, appended and fsynced as soon as the robot
  is done. This is what a resumed evaluation reads; a torn last line (a kill while writing)
  is dropped and that robot is evaluated again.
- ``returns.json``: header (protocol, task, checkpoint, suite) and every episode of every
  robot, plus the aggregates; ``returns.csv`` (one row per episode) and ``robots.csv`` (one
  row per robot). These three are rewritten atomically (temporary file, fsync, rename) at
  the start, at the end and on interruption, so a reader never sees a torn file.

An existing evaluation is continued only if its header matches (same protocol, task,
checkpoint and suite); anything else is a one-line error, never a silent mix. Every robot is
loaded before the first episode, so a broken robot file is named up front; an evaluation that
fails before any robot finished leaves no folder, one that fails later keeps its finished
robots (``complete: false``) for a rerun to continue, and ``compare`` never scores it.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from modumorph.errors import ModumorphError
from modumorph.evaluation.stats import mean_std
from modumorph.evaluation.unseen import evaluation_identity, split_means, training_suite
from modumorph.evaluation.zero_shot import (
    EvalProtocol,
    RobotResult,
    check_tokens,
    evaluate_robots,
    suite_factory,
)
from modumorph.fileio import write_text_atomic
from modumorph.robots.identity import SuiteIdentity
from modumorph.robots.suites import Suite, suite_label

FORMAT = "modumorph-evaluation/1"
RETURNS_JSON = "returns.json"
RETURNS_CSV = "returns.csv"
ROBOTS_CSV = "robots.csv"
PROGRESS = "progress.jsonl"
# Header keys that must match for an evaluation to be continued.
HEADER_KEYS = ("protocol", "task", "method", "checkpoint", "suite")


class Progress(Protocol):
    """Told when an evaluation starts (with what is already done) and after each robot."""

    def start(self, ev: Evaluation) -> None: ...

    def robot(self, done: int, total: int, result: RobotResult) -> None: ...


@dataclass
class Evaluation:
    """One evaluation's header and per-robot results (in suite order)."""

    path: Path
    header: dict[str, Any]
    names: tuple[str, ...]  # the robots requested, in order
    results: dict[str, RobotResult]
    robot_meta: dict[str, dict[str, str]]  # robot -> {"variant_of", "parameter"} if varied
    identity: SuiteIdentity | None = None  # duplicates and training robots (docs/evaluation.md)

    @property
    def complete(self) -> bool:
        return all(n in self.results for n in self.names)

    @property
    def robot_means(self) -> dict[str, float]:
        return {n: self.results[n].mean for n in self.names if n in self.results}

    @property
    def suite_mean(self) -> float:
        means = list(self.robot_means.values())
        return float(np.mean(means)) if means else float("nan")

    def to_json(self) -> dict[str, Any]:
        robots = {}
        for name in self.names:
            if name not in self.results:
                continue
            r = self.results[name]
            mean, std = mean_std(r.returns)
            robots[name] = {
                "returns": r.returns,
                "lengths": r.lengths,
                "mean": mean,
                "std": std,
                "unstable": r.unstable,
                **self.robot_meta.get(name, {}),
                **(self.identity.robot_fields(name) if self.identity is not None else {}),
            }
        means = list(self.robot_means.values())
        mean, std = mean_std(means) if means else (None, None)
        out = {
            "format": FORMAT,
            **self.header,
            "num_robots": len(self.names),
            "num_evaluated": len(robots),
            "complete": self.complete,
            "suite_mean": mean,
            "suite_std_over_robots": std,
        }
        split = self.split
        if split is not None:
            unseen = split["distinct_unseen"]
            out["suite_mean_distinct_unseen"] = unseen if split["n_distinct_unseen"] else None
            out["num_distinct_unseen"] = split["n_distinct_unseen"]
            out["identity"] = self.identity.summary()
        return {**out, "robots": robots}

    @property
    def split(self) -> dict[str, Any] | None:
        """Both suite means (all files, distinct unseen robots) and their counts, over the
        robots finished so far; None when no identity was computed."""
        if self.identity is None:
            return None
        return split_means(self.robot_means, self.identity)


# -- files ----------------------------------------------------------------------------------


def read_progress(path: Path) -> dict[str, RobotResult]:
    """Robots finished so far; a torn final line is cut off the file and ignored."""
    if not path.is_file():
        return {}
    data = path.read_bytes()
    out: dict[str, RobotResult] = {}
    good = 0
    for line in data.splitlines(keepends=True):
        try:
            if not line.endswith(b"\n"):
                raise ValueError("torn line")
            rec = json.loads(line)
            result = RobotResult(
                rec["robot"],
                [float(x) for x in rec["returns"]],
                [int(x) for x in rec["lengths"]],
                int(rec.get("unstable", 0)),
            )
        except (ValueError, KeyError, TypeError):
            break
        out[result.name] = result
        good += len(line)
    if good < len(data):
        with open(path, "r+b") as fh:
            fh.truncate(good)
    return out


def append_progress(path: Path, result: RobotResult) -> None:
    line = json.dumps(
        {
            "robot": result.name,
            "returns": result.returns,
            "lengths": result.lengths,
            "unstable": result.unstable,
        }
    )
    with open(path, "ab") as fh:
        fh.write((line + "\n").encode("utf-8"))
        fh.flush()
        os.fsync(fh.fileno())


def write_files(ev: Evaluation) -> None:
    """``returns.json``, ``returns.csv`` and ``robots.csv``, each atomically."""
    write_text_atomic(ev.path / RETURNS_JSON, json.dumps(ev.to_json(), indent=1) + "\n")
    episodes, robots = io.StringIO(), io.StringIO()
    ew, rw = csv.writer(episodes, lineterminator="\n"), csv.writer(robots, lineterminator="\n")
    ew.writerow(["robot", "episode", "return", "length"])
    rw.writerow(["robot", "episodes", "mean", "std", "min", "max", "unstable", "variant_of",
                 "parameter", "duplicate_of", "in_training"])  # fmt: skip
    for name in ev.names:
        if name not in ev.results:
            continue
        r = ev.results[name]
        for k, (ret, length) in enumerate(zip(r.returns, r.lengths, strict=True)):
            ew.writerow([name, k, repr(ret), length])
        mean, std = mean_std(r.returns)
        meta = ev.robot_meta.get(name, {})
        ident = ev.identity.robot_fields(name) if ev.identity is not None else {}
        rw.writerow([name, len(r.returns), repr(mean), repr(std), repr(min(r.returns)),
                     repr(max(r.returns)), r.unstable, meta.get("variant_of", ""),
                     meta.get("parameter", ""), ident.get("duplicate_of") or "",
                     ";".join(ident.get("in_training", []))])  # fmt: skip
    write_text_atomic(ev.path / RETURNS_CSV, episodes.getvalue())
    write_text_atomic(ev.path / ROBOTS_CSV, robots.getvalue())


def read_evaluation(path: str | Path) -> dict[str, Any]:
    """The ``returns.json`` of an evaluation folder (or the file itself), checked."""
    path = Path(path)
    file = path / RETURNS_JSON if path.is_dir() else path
    if not file.is_file():
        raise ModumorphError(f"{path}: no evaluation ({RETURNS_JSON} missing)")
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModumorphError(f"{file}: unreadable evaluation ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ModumorphError(f"{file}: not a modumorph evaluation (format {FORMAT} expected)")
    return data


def list_evaluations(run_dir: str | Path) -> dict[str, Path]:
    """{name: folder} of a run's evaluations (names are paths under ``evaluation/``)."""
    root = Path(run_dir) / "evaluation"
    if not root.is_dir():
        return {}
    found = sorted(root.rglob(RETURNS_JSON))
    return {f.parent.relative_to(root).as_posix(): f.parent for f in found}


# -- running --------------------------------------------------------------------------------


def evaluate_to(
    directory: str | Path,
    header: dict[str, Any],
    policy,
    obs_norm,
    make_env: Callable,
    names: Sequence[str],
    protocol: EvalProtocol,
    workers: int = 0,
    robot_meta: dict[str, dict[str, str]] | None = None,
    progress: Progress | None = None,
    env_names: Sequence[str] | None = None,
    identity: SuiteIdentity | None = None,
) -> Evaluation:
    """Evaluate (or finish evaluating) ``names`` into ``directory``; returns every result.

    ``make_env(i)`` builds robot ``env_names[i]`` (default ``names``). ``header`` must hold
    ``HEADER_KEYS`` except ``protocol``, which is added from ``protocol``.
    """
    directory = Path(directory)
    header = {**header, "protocol": protocol.to_dict(header.get("task"))}
    env_names = tuple(env_names or names)
    old = directory / RETURNS_JSON
    if old.is_file():
        _check_header(read_evaluation(old), header, directory)
    fresh = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    done = read_progress(directory / PROGRESS)
    ev = Evaluation(directory, header, tuple(names), {n: done[n] for n in names if n in done},
                    robot_meta or {}, identity)  # fmt: skip
    write_files(ev)
    if progress is not None:
        progress.start(ev)
    index = {n: i for i, n in enumerate(env_names)}
    todo = [index[n] for n in names if n not in ev.results]
    count = len(ev.results)

    def record(result: RobotResult) -> None:
        nonlocal count
        append_progress(directory / PROGRESS, result)
        ev.results[result.name] = result
        count += 1
        if progress is not None:
            progress.robot(count, len(names), result)

    try:
        evaluate_robots(policy, obs_norm, make_env, env_names, protocol, workers, todo, record)
    except Exception:
        if fresh and not ev.results:  # nothing to continue: leave no incomplete folder
            shutil.rmtree(directory, ignore_errors=True)
        else:  # finished robots stay, marked incomplete, for a rerun to continue
            write_files(ev)
        raise
    except BaseException:
        write_files(ev)
        raise
    write_files(ev)
    return ev


def check_robots(suite: Suite) -> None:
    """Load (and compile) every robot before the first episode: a broken robot file is a
    one-line error naming it up front, not a failure when the evaluation reaches it."""
    from modumorph.robots.morphology import load_morphology

    for path in suite.paths:
        load_morphology(path, require_metadata=False)


def _check_header(old: dict, new: dict, directory: Path) -> None:
    for key in HEADER_KEYS:
        if old.get(key) != new.get(key):
            if key == "protocol":
                what = f"protocol '{old[key].get('description')}'"
            else:
                what = f"{key} {old.get(key)!r}, now {new.get(key)!r}"
            raise ModumorphError(
                f"{directory}: holds an evaluation with another {what}; choose another --out "
                "name or delete the folder"
            )


def default_name(suite: Suite, protocol: EvalProtocol) -> str:
    return f"{suite.root.name}_{protocol.tag}"


def suite_robot_meta(suite: Suite) -> dict[str, dict[str, str]]:
    """{robot: {variant_of, parameter}} for varied robots (from their metadata)."""
    out = {}
    for name in suite.names:
        path = suite.metadata_path(name)
        if not path.is_file():
            continue
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if isinstance(meta, dict) and "variant_of" in meta and "parameter" in meta:
            out[name] = {"variant_of": str(meta["variant_of"]), "parameter": str(meta["parameter"])}
    return out


def evaluate_run(
    loaded,
    suite: Suite,
    protocol: EvalProtocol,
    workers: int = 2,
    name: str | None = None,
    names: Sequence[str] | None = None,
    robot_meta: dict[str, dict[str, str]] | None = None,
    progress: Progress | None = None,
    identity: bool = True,
) -> Evaluation:
    """Evaluate a :class:`~modumorph.evaluation.loading.LoadedRun` on ``suite`` (or the
    robots ``names`` of it) into ``<loaded.evaluations>/<name>`` (``RUN_DIR/evaluation``).

    ``identity``: record which robots duplicate another file's and which are the run's
    training robots (by content), and the suite mean over the distinct unseen robots."""
    cfg = loaded.config
    names = tuple(suite.names if names is None else names)
    subset = Suite(suite.root, names)
    check_tokens(subset, cfg.num_tokens)
    check_robots(subset)
    if cfg.policy.node_wise and names != tuple(loaded.robots):
        raise ModumorphError(
            f"{loaded.path}: {cfg.method} has node-wise parameters per training robot and can "
            "only be evaluated on its own training suite"
        )
    make_env, _ = suite_factory(subset, loaded.task, protocol, cfg.num_tokens,
                               cfg.torso_start_pose)  # fmt: skip
    header = {
        "name": name or default_name(suite, protocol),
        "method": loaded.method,
        "task": loaded.task,
        "train_seed": loaded.seed,
        "checkpoint": loaded.checkpoint,
        "suite": suite_label(suite.root),
        "suite_name": suite.root.name,
    }
    directory = loaded.evaluations / header["name"]
    meta = suite_robot_meta(subset) if robot_meta is None else robot_meta
    ident = None
    if identity:
        train = training_suite(cfg.robots, tuple(loaded.robots))
        ident = evaluation_identity(subset, train, None if train is None else str(cfg.robots))
    return evaluate_to(directory, header, loaded.policy, loaded.obs_norm, make_env, names,
                       protocol, workers, meta, progress, identity=ident)  # fmt: skip


# -- printing -------------------------------------------------------------------------------


def format_header(ev: Evaluation) -> str:
    h = ev.header
    ck = h.get("checkpoint", {})
    return (
        f"evaluation {ev.path}\n"
        f"  policy:   {h.get('method')} on {h.get('task')}, checkpoint iteration "
        f"{ck.get('iteration')} ({ck.get('env_steps')} env steps)\n"
        f"  suite:    {h.get('suite')} ({len(ev.names)} robots)\n"
        f"  protocol: {h['protocol']['description']}"
    )


def format_table(ev: Evaluation) -> str:
    """Per-robot table and the suite mean."""
    width = max([len("robot"), *(len(n) for n in ev.names)])
    lines = [f"{'robot':<{width}}  {'episodes':>8}  {'mean':>10}  {'std':>9}  {'unstable':>8}"]
    for name in ev.names:
        if name not in ev.results:
            lines.append(f"{name:<{width}}  {'-':>8}  {'not run':>10}")
            continue
        r = ev.results[name]
        mean, std = mean_std(r.returns)
        lines.append(
            f"{name:<{width}}  {len(r.returns):>8}  {mean:>10.2f}  {std:>9.2f}  {r.unstable:>8}"
        )
    means = list(ev.robot_means.values())
    if means:
        mean, std = mean_std(means)
        status = "" if ev.complete else f" (incomplete: {len(means)} of {len(ev.names)} robots)"
        lines.append(
            f"suite mean: {mean:.2f} (std over robots {std:.2f}, {len(means)} robots){status}"
        )
        split = ev.split
        if split is not None:
            lines.append(split_line(split))
    return "\n".join(lines)


def split_line(split: dict[str, Any]) -> str:
    """The distinct-unseen line under a suite mean."""
    if split["training_suite"] is None:
        where = "training suite not found here, so training robots are not excluded"
    else:
        where = f"{split['n_in_training']} files of training robots left out"
    value = "n/a" if not split["n_distinct_unseen"] else f"{split['distinct_unseen']:.2f}"
    return (f"distinct unseen robots: {value} over {split['n_distinct_unseen']} robots "
            f"(files of one robot averaged; {where})")  # fmt: skip
