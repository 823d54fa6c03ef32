"""Zero-shot scores on kinematics and dynamics variants, one per varied parameter.

The paper's ``fig:eval_variation`` has one column per context parameter (armature, density,
damping, gear, limb_params, joint_angle). A variants folder (``modumorph robots vary``, or the
benchmark's own files) holds ``kinematics/`` and ``dynamics/`` suites of robots named
``<robot>_<parameter>_<k>``. Each suite is evaluated like any other (resumable, in
``RUN_DIR/evaluation/<name>/kinematics`` and ``.../dynamics``), and so are the unvaried
originals (``.../originals``), so that every score also comes as a ratio to the same robots
unvaried: how much of its performance a policy keeps under the variation.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.evaluation.evaluate import (
    Evaluation,
    Progress,
    evaluate_run,
    suite_robot_meta,
)
from modumorph.evaluation.stats import ParameterScore, variant_scores
from modumorph.evaluation.zero_shot import EvalProtocol, check_tokens
from modumorph.fileio import write_text_atomic
from modumorph.robots.suites import Suite, benchmark_variants_dir, open_suite, resolve_suite
from modumorph.robots.variant_suites import read_manifest
from modumorph.robots.variations import GROUPS, NAME_ALIASES, PARAMETERS, parse_variant_name

FORMAT = "modumorph-variants/1"
VARIANTS_JSON = "variants.json"
VARIANTS_CSV = "variants.csv"


@dataclass(frozen=True)
class VariantSuites:
    """The two variant suites of a folder and, per variant, (original, parameter)."""

    root: Path
    suites: dict[str, Suite]  # "kinematics" / "dynamics" -> suite
    info: dict[str, tuple[str, str]]  # variant robot -> (variant_of, parameter)

    @property
    def originals(self) -> list[str]:
        return sorted({orig for orig, _ in self.info.values()})


def open_variants(path: str | Path) -> VariantSuites:
    """Open a variants folder (or ``unimal-100``: the benchmark's official variants); a
    one-line error when a subfolder is missing."""
    root = benchmark_variants_dir(path).expanduser()
    if not root.is_dir():
        raise ModumorphError(f"{root}: variants directory does not exist")
    missing = [g for g in GROUPS if not (root / g / "xml").is_dir()]
    if missing:
        raise ModumorphError(
            f"{root}: not a variants directory (no {' or '.join(f'{g}/xml' for g in missing)} "
            "folder; make one with: modumorph robots vary SUITE --out DIR)"
        )
    suites = {g: open_suite(root / g) for g in GROUPS}
    info: dict[str, tuple[str, str]] = {}
    for suite in suites.values():
        meta = suite_robot_meta(suite)
        for name in suite.names:
            info[name] = _variant_info(suite, name, meta.get(name))
    return VariantSuites(root, suites, info)


def _variant_info(suite: Suite, name: str, meta: dict[str, str] | None) -> tuple[str, str]:
    if meta is not None:
        return meta["variant_of"], NAME_ALIASES.get(meta["parameter"], meta["parameter"])
    parsed = parse_variant_name(name)
    if parsed is None:
        raise ModumorphError(
            f"{suite.xml_path(name)}: cannot tell the original robot and the parameter (no "
            "'variant_of'/'parameter' in its metadata, name not <robot>_<parameter>_<k>)"
        )
    return parsed[0], parsed[1]


def originals_suite(variants: VariantSuites, robots: str | None, training: str | None) -> Suite:
    """The unvaried robots: from ``robots`` (a suite), else the run's training suite."""
    wanted = variants.originals
    if robots is not None:
        suite, where = resolve_suite(robots), "--robots"
    elif training is not None:
        try:
            suite, where = resolve_suite(training), "the run's training suite"
        except ModumorphError as exc:
            raise ModumorphError(f"{exc}; pass --robots DIR with the unvaried robots") from None
    else:
        raise ModumorphError("pass --robots DIR with the unvaried robots of the variants")
    absent = [n for n in wanted if n not in suite.names]
    if absent:
        raise ModumorphError(
            f"{suite.root}: {where} has no robot {absent[0]} (the original of "
            f"{len(absent)} variant robot group(s)); pass --robots DIR with the unvaried robots"
        )
    return Suite(suite.root, tuple(wanted))


@dataclass
class VariantReport:
    """Scores per parameter plus the three evaluations they come from."""

    path: Path
    scores: dict[str, ParameterScore]
    evaluations: dict[str, Evaluation]  # kinematics, dynamics, originals
    header: dict

    def to_json(self) -> dict:
        originals = self.evaluations["originals"]
        return {
            "format": FORMAT,
            **self.header,
            "complete": all(ev.complete for ev in self.evaluations.values()),
            "original_score": originals.suite_mean,
            "parameters": {
                p: {
                    "group": _group(p),
                    "score": s.score,
                    "std_over_robots": s.std,
                    "robots": s.robots,
                    "originals": s.originals,
                    "original_score": s.original_score,
                    "ratio": None if math.isnan(s.ratio) else s.ratio,
                }
                for p, s in self.scores.items()
            },
            "evaluations": {k: ev.header["name"] for k, ev in self.evaluations.items()},
        }


def _group(parameter: str) -> str:
    return next(g for g, members in GROUPS.items() if parameter in members)


def evaluate_variants(
    loaded,
    variants_dir: str | Path,
    protocol: EvalProtocol,
    workers: int = 2,
    robots: str | None = None,
    name: str | None = None,
    progress: Progress | None = None,
) -> VariantReport:
    """Evaluate both variant suites and the originals; write ``variants.json``/``.csv``."""
    variants = open_variants(variants_dir)
    originals = originals_suite(variants, robots, loaded.config.robots)
    name = name or f"{variants.root.name}_{protocol.tag}"
    out = loaded.evaluations / name
    evaluations = {}
    jobs = [*((g, s, None) for g, s in variants.suites.items()), ("originals", originals, {})]
    for _, suite, _ in jobs:  # every suite checked before the first worker starts
        check_tokens(suite, loaded.config.num_tokens)
    for group, suite, meta in jobs:
        evaluations[group] = evaluate_run(
            loaded, suite, protocol, workers, name=f"{name}/{group}", robot_meta=meta,
            progress=progress,
        )  # fmt: skip
    means: dict[str, float] = {}
    for group in GROUPS:
        means.update(evaluations[group].robot_means)
    scores = variant_scores(
        means, variants.info, evaluations["originals"].robot_means, parameters=PARAMETERS
    )
    header = {
        "name": name,
        "method": loaded.method,
        "task": loaded.task,
        "train_seed": loaded.seed,
        "checkpoint": loaded.checkpoint,
        "protocol": protocol.to_dict(),
        "variants": str(variants.root.resolve()),
        "originals": str(originals.root.resolve()),
    }
    record = read_manifest(variants.root)  # robots vary's vary.json; none for official folders
    if record is not None:
        header["skipped_variants"] = record.get("skipped", [])
    report = VariantReport(out, scores, evaluations, header)
    write_report(report)
    return report


def write_report(report: VariantReport) -> None:
    write_text_atomic(report.path / VARIANTS_JSON, json.dumps(report.to_json(), indent=1) + "\n")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["parameter", "group", "score", "std_over_robots", "robots", "originals",
                     "original_score", "ratio"])  # fmt: skip
    for p, s in report.scores.items():
        writer.writerow([p, _group(p), repr(s.score), repr(s.std), s.robots, s.originals,
                         repr(s.original_score), "" if math.isnan(s.ratio) else repr(s.ratio)])  # fmt: skip
    write_text_atomic(report.path / VARIANTS_CSV, buf.getvalue())


def format_report(report: VariantReport) -> str:
    """Six columns (one per parameter): score, unvaried score, ratio."""
    params = [p for p in PARAMETERS if p in report.scores]
    width = max(11, *(len(p) for p in params))
    head = f"{'':<9}" + "".join(f"{p:>{width + 2}}" for p in params)
    rows = [head]
    for label, get in (
        ("score", lambda s: f"{s.score:.2f}"),
        ("unvaried", lambda s: f"{s.original_score:.2f}"),
        ("ratio", lambda s: "n/a" if math.isnan(s.ratio) else f"{s.ratio:.3f}"),
        ("robots", lambda s: str(s.robots)),
    ):
        rows.append(
            f"{label:<9}" + "".join(f"{get(report.scores[p]):>{width + 2}}" for p in params)
        )
    originals = report.evaluations["originals"]
    rows.append(
        f"unvaried robots: {len(originals.names)}, mean {originals.suite_mean:.2f}; "
        f"files: {report.path / VARIANTS_JSON}"
    )
    return "\n".join(rows)
