"""Variant suites: the ``kinematics/`` and ``dynamics/`` folders of a robot suite, written whole.

:mod:`modumorph.robots.variations` makes the variants of one robot; this module makes the
folder a zero-shot evaluation reads (``modumorph robots vary``):

- **Whole or nothing.** The folder is built in a hidden temporary folder beside the target and
  renamed into place at the end, so a failure or Ctrl-C leaves the previous output (or
  nothing), never half-written suites. A previous output is replaced whole; a folder that holds
  anything else is refused.
- **A robot without a valid variant does not fail the suite.** Some robots have no
  ``limb_params`` variant that adds no self-contact; such a (robot, parameter) contributes no
  file, is reported through ``on_skip`` and is recorded under ``skipped`` in ``vary.json``.
  A robot contributes either all K variants of a parameter or none of them.
- **A seeded subset.** ``robots_count=N`` varies N robots of the suite chosen by ``seed``:
  the first N of a seeded permutation of the sorted names, so the subset of N is part of the
  subset of N + 1 and does not depend on the filesystem.
- **The official variants.** ``official=True`` takes the benchmark's own variant files
  (``unimal-100/kinematics`` and ``unimal-100/dynamics``, present when the installed archive
  had them) for the chosen robots instead of generating them; generated variants are a
  reconstruction (``docs/variants.md``).

``vary.json`` in the output records the source suite, seed, variants per parameter, the chosen
robots, the file counts per suite and the skipped (robot, parameter) pairs.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from modumorph.errors import ConfigError, ModumorphError
from modumorph.fileio import make_folder
from modumorph.robots.suites import (
    BENCHMARK,
    Suite,
    benchmark_split_dir,
    open_suite,
    resolve_suite,
)
from modumorph.robots.variations import (
    GROUPS,
    PARAMETERS,
    Variant,
    check_index,
    check_parameters,
    group_of,
    parse_variant_name,
    variant_rng,
    vary_robot,
)

MANIFEST = "vary.json"
FORMAT = "modumorph-vary/1"
DEFAULT_VARIANTS = 4
_SUBSET_STREAM = "robot-subset"  # keeps the subset's draws apart from the variants' draws


@dataclass(frozen=True)
class Skipped:
    """A robot that contributes no variant of one parameter, and why."""

    robot: str
    parameter: str
    reason: str

    def to_dict(self) -> dict:
        return {"robot": self.robot, "parameter": self.parameter, "reason": self.reason}

    def line(self) -> str:
        """The one-line warning: robot, parameter, reason."""
        return f"robot {self.robot}: {self.parameter} skipped ({self.reason})"


@dataclass
class VaryResult:
    """What ``vary_suite`` wrote: xml paths per suite, skipped pairs, the manifest."""

    out_dir: Path
    written: dict[str, list[Path]]
    skipped: list[Skipped] = field(default_factory=list)
    manifest: dict = field(default_factory=dict)

    @property
    def robots(self) -> list[str]:
        return list(self.manifest.get("robots", []))


def select_robots(names: Iterable[str], count: int | None, seed: int) -> tuple[str, ...]:
    """``count`` of ``names`` chosen by ``seed`` (all when None), in sorted order.

    The first ``count`` of a seeded permutation of the sorted names: reproducible, independent
    of listing order, and nested (the subset of N is inside the subset of N + 1).
    """
    ordered = sorted(names)
    if count is None:
        return tuple(ordered)
    count = check_index("robots_count", count)
    if not 1 <= count <= len(ordered):
        raise ConfigError(f"robots_count must be between 1 and the suite's {len(ordered)} "
                          f"robots, got {count}")  # fmt: skip
    order = variant_rng(check_index("seed", seed), _SUBSET_STREAM, _SUBSET_STREAM, 0).permutation(
        len(ordered)
    )
    return tuple(sorted(ordered[i] for i in order[:count]))


def vary_suite(
    suite: str | Path | Suite,
    out_dir: str | Path,
    seed: int = 0,
    variants: int | None = DEFAULT_VARIANTS,
    parameters: Iterable[str] = PARAMETERS,
    robots_count: int | None = None,
    official: bool = False,
    on_skip: Callable[[Skipped], None] | None = None,
) -> VaryResult:
    """Write ``out_dir/{kinematics,dynamics}/{xml,metadata}/<robot>_<parameter>_<k>`` whole.

    ``suite``: a folder, a named suite (``unimal-100/train``) or a ``Suite``. ``variants``:
    K per robot and parameter (with ``official``, the first K official files of each, all of
    them when None). Returns the written xml paths per suite (the final paths, in sorted robot
    order) only for the suites of ``parameters``.
    """
    params = check_parameters(parameters)
    seed = check_index("seed", seed)
    if variants is None and not official:
        variants = DEFAULT_VARIANTS
    if variants is not None:
        variants = check_index("variants", variants)
        if variants == 0:
            raise ConfigError("variants must be at least 1")
    source = _open(suite)
    chosen = select_robots(source.names, robots_count, seed)
    out_dir = Path(out_dir).expanduser()
    _check_target(out_dir)
    make_folder(out_dir.parent, str(out_dir.parent), "the parent of the output folder")
    _remove_stale(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.{os.getpid()}.", suffix=".tmp",
                                dir=out_dir.parent))  # fmt: skip
    try:
        os.chmod(tmp, 0o755)  # mkdtemp makes owner-only folders; suites are meant to be shared
        groups = [g for g in GROUPS if set(GROUPS[g]) & set(params)]
        for group in groups:
            for sub in ("xml", "metadata"):
                (tmp / group / sub).mkdir(parents=True)
        if official:
            names, skipped = _copy_official(tmp, chosen, params, variants, on_skip)
        else:
            names, skipped = _generate(tmp, source, chosen, params, variants, seed, on_skip)
        empty = [g for g in groups if not names[g]]
        if empty:
            raise ModumorphError(
                f"{source.root}: no robot of the {len(chosen)} chosen has a valid "
                f"{empty[0]} variant; nothing written to {out_dir}"
            )
        manifest = {
            "format": FORMAT,
            "source": str(suite) if isinstance(suite, str) else str(source.root),
            "source_dir": str(source.root.resolve()),
            "official": official,
            "seed": seed,
            "variants": variants,
            "parameters": list(params),
            "suite_robots": len(source),
            "robots_count": None if robots_count is None else len(chosen),
            "robots": list(chosen),
            "counts": {g: len(names[g]) for g in groups},
            "skipped": [s.to_dict() for s in skipped],
        }
        _write(tmp / MANIFEST, json.dumps(manifest, indent=1) + "\n")
        _replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    written = {g: [out_dir / g / "xml" / f"{n}.xml" for n in names[g]] for g in groups}
    return VaryResult(out_dir, written, skipped, manifest)


def read_manifest(out_dir: str | Path) -> dict | None:
    """The ``vary.json`` of a variants folder, or None when it has none (official or older)."""
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModumorphError(f"{path}: unreadable variants record ({exc})") from None
    return data if isinstance(data, dict) else None


# --- the two sources ---------------------------------------------------------------------------


def _generate(tmp, source, chosen, params, variants, seed, on_skip):
    names: dict[str, list[str]] = {g: [] for g in GROUPS}
    skipped: list[Skipped] = []
    for robot in chosen:
        for parameter, made in vary_robot(source.xml_path(robot), params, variants, seed).items():
            if isinstance(made, Exception):
                skipped.append(_skip(Skipped(robot, parameter, _reason(made, robot)), on_skip))
                continue
            for variant in made:
                _write_variant(variant, tmp)
                names[variant.group].append(variant.name)
    return names, skipped


def _copy_official(tmp, chosen, params, variants, on_skip):
    """The installed benchmark's variant files of the chosen robots, copied byte for byte."""
    found: dict[tuple[str, str], list[tuple[int, str, Suite]]] = {}
    wanted = set(chosen)
    for group in sorted({group_of(p) for p in params}):
        official = open_suite(benchmark_split_dir(f"{BENCHMARK}/{group}"))
        for name in official.names:
            parsed = parse_variant_name(name)
            if parsed is None:
                raise ModumorphError(f"{official.xml_path(name)}: not named "
                                     "<robot>_<parameter>_<k>")  # fmt: skip
            robot, parameter, k = parsed
            if robot in wanted and parameter in params:
                found.setdefault((robot, parameter), []).append((k, name, official))
    names: dict[str, list[str]] = {g: [] for g in GROUPS}
    skipped: list[Skipped] = []
    for robot in chosen:
        for parameter in params:
            files = sorted(found.get((robot, parameter), []))
            if not files:
                reason = "the installed benchmark has no variant file of it"
                skipped.append(_skip(Skipped(robot, parameter, reason), on_skip))
                continue
            group = group_of(parameter)
            for _, name, official in files[:variants] if variants is not None else files:
                shutil.copyfile(official.xml_path(name), tmp / group / "xml" / f"{name}.xml")
                meta = official.metadata_path(name)
                if meta.is_file():
                    shutil.copyfile(meta, tmp / group / "metadata" / f"{name}.json")
                names[group].append(name)
    for group in GROUPS:
        for path in (tmp / group).rglob("*"):
            if path.is_file():
                os.chmod(path, 0o644)
    return names, skipped


# --- files -------------------------------------------------------------------------------------


def _open(suite) -> Suite:
    if isinstance(suite, Suite):
        return suite
    if isinstance(suite, str):
        return resolve_suite(suite)
    return open_suite(suite)


def _check_target(out_dir: Path) -> None:
    """The output folder may be new, empty, or a previous output (replaced whole)."""
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise ModumorphError(f"{out_dir}: exists and is not a folder (the variants output is "
                             "a folder)")  # fmt: skip
    own = {MANIFEST, *GROUPS}
    other = sorted(p.name for p in out_dir.iterdir() if p.name not in own)
    if other:
        raise ModumorphError(
            f"{out_dir}: holds {other[0]}, which robots vary did not write; it replaces its "
            "output folder whole, so choose a new --out"
        )


def _remove_stale(out_dir: Path) -> None:
    """Remove the staging folders of earlier writes of ``out_dir`` whose process is gone (a
    write killed with SIGKILL leaves its ``.<name>.<pid>.*.tmp``); a live writer's stays."""
    for path in out_dir.parent.glob(f".{out_dir.name}.*.tmp"):
        pid = path.name[len(out_dir.name) + 2 :].split(".", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except (PermissionError, OverflowError):
            continue  # alive under another user, or not a pid


def _replace(tmp: Path, out_dir: Path) -> None:
    """Rename ``tmp`` to ``out_dir``; a previous output is moved aside first, then removed."""
    if not out_dir.exists():
        os.replace(tmp, out_dir)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".old", dir=out_dir.parent))
    os.replace(out_dir, old / "previous")
    try:
        os.replace(tmp, out_dir)
    except BaseException:
        os.replace(old / "previous", out_dir)
        os.rmdir(old)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _write_variant(variant: Variant, root: Path) -> None:
    suite = root / variant.group
    _write(
        suite / "metadata" / f"{variant.name}.json", json.dumps(variant.metadata, indent=2) + "\n"
    )
    _write(suite / "xml" / f"{variant.name}.xml", variant.xml)


def _write(path: Path, text: str) -> None:
    """A plain write: the folder around it becomes visible only once complete."""
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)
    os.chmod(path, 0o644)


def _skip(item: Skipped, on_skip) -> Skipped:
    if on_skip is not None:
        on_skip(item)
    return item


def _reason(exc: Exception, robot: str) -> str:
    text = str(exc)
    prefix = f"robot {robot}: "
    return text[len(prefix) :] if text.startswith(prefix) else text
