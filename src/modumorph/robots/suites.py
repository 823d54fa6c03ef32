"""Robot suites: a directory in the Unimal-100 layout (``xml/<name>.xml``, ``metadata/<name>.json``).

Robots are always listed in sorted name order, never in directory-listing order: the reference
took ``os.listdir`` order, so its seeded robot sampling depended on the filesystem.

The embedded default is a generated suite (100 train + 100 test robots from fixed seeds), built
on first use into a cache directory, so nothing is ever downloaded.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from modumorph.errors import ModumorphError, RobotFileError
from modumorph.robots.morphology import Morphology, load_morphology

DEFAULT_SUITE_VERSION = "v1"
DEFAULT_SPLITS = {"train": (1409, 100), "test": (1410, 100)}  # split -> (seed, count)


@dataclass(frozen=True)
class Suite:
    """A set of robots in the Unimal-100 layout, in sorted name order."""

    root: Path
    names: tuple[str, ...]

    def xml_path(self, name: str) -> Path:
        return self.root / "xml" / f"{name}.xml"

    def metadata_path(self, name: str) -> Path:
        return self.root / "metadata" / f"{name}.json"

    @property
    def paths(self) -> list[Path]:
        return [self.xml_path(n) for n in self.names]

    def __len__(self) -> int:
        return len(self.names)

    def load(self) -> list[Morphology]:
        """Load every robot (metadata required: this is a suite)."""
        return [load_morphology(p, require_metadata=True) for p in self.paths]


def open_suite(path: str | Path) -> Suite:
    """Open a suite directory; a clear one-line error when it is missing or empty."""
    root = Path(path).expanduser()
    if not root.exists():
        raise ModumorphError(f"{root}: robot directory does not exist")
    if not root.is_dir():
        raise ModumorphError(f"{root}: expected a robot suite directory with an xml/ folder")
    xml_dir = root / "xml"
    if not xml_dir.is_dir():
        raise ModumorphError(f"{root}: not a robot suite (expected a folder {xml_dir})")
    names = sorted(p.stem for p in xml_dir.glob("*.xml"))
    if not names:
        raise ModumorphError(f"{xml_dir}: robot suite is empty (no .xml files)")
    bad = [n for n in names if "." in n]
    if bad:
        raise RobotFileError(xml_dir / f"{bad[0]}.xml", "robot names must not contain '.'")
    return Suite(root=root, names=tuple(names))


def robot_files(paths: list[str | Path]) -> list[Path]:
    """Expand files and suite directories into robot xml paths (suites in sorted order)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(open_suite(p).paths)
        elif p.is_file():
            out.append(p)
        else:
            raise ModumorphError(f"{p}: no such robot file or suite directory")
    return out


def cache_dir() -> Path:
    """Where generated data is cached: ``$MODUMORPH_CACHE`` or ``~/.cache/modumorph``."""
    env = os.environ.get("MODUMORPH_CACHE")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", "~/.cache")) / "modumorph"
    return base.expanduser()


def default_suite(split: str = "train", root: Path | None = None) -> Suite:
    """The embedded generated suite, built into the cache on first use."""
    if split not in DEFAULT_SPLITS:
        raise ModumorphError(f"unknown default split '{split}'; expected train or test")
    base = (root or cache_dir()) / f"default-suite-{DEFAULT_SUITE_VERSION}"
    target = base / split
    if not (target / "xml").is_dir():
        from modumorph.robots.generate import generate_suite

        seed, count = DEFAULT_SPLITS[split]
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{split}-", dir=base))
        try:
            generate_suite(tmp, count=count, seed=seed, prefix=f"gen{split}")
            try:
                os.replace(tmp, target)  # atomic: a half-built suite is never visible
            except OSError:
                if not (target / "xml").is_dir():  # not a concurrent builder that won
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return open_suite(target)


def resolve_suite(spec: str | Path | None, split: str = "train") -> Suite:
    """``None`` or ``"default"`` -> the embedded suite (``default:test`` for its test split)."""
    if spec is None or str(spec) == "default":
        return default_suite(split)
    if str(spec).startswith("default:"):
        return default_suite(str(spec).split(":", 1)[1])
    return open_suite(spec)
