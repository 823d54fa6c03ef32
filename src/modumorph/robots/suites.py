"""Robot suites: a directory in the Unimal-100 layout (``xml/<name>.xml``, ``metadata/<name>.json``).

Robots are always listed in sorted name order, never in directory-listing order: the reference
took ``os.listdir`` order, so its seeded robot sampling depended on the filesystem.

The embedded default is a generated suite (100 train + 100 test robots from fixed seeds, kept by
the physical checks of :mod:`modumorph.robots.selection`), built on first use into a cache
directory, so nothing is ever downloaded.

Named suites are accepted wherever a robots folder is: ``default`` (``default:train``) and
``default:test`` for the embedded suite, and ``unimal-100/train``, ``unimal-100/test``,
``unimal-100/kinematics``, ``unimal-100/dynamics`` for the official benchmark once
``modumorph robots download unimal-100`` installed it into the cache. A name wins over a
folder of the same relative path; write ``./unimal-100/train`` to mean the folder.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.robots.morphology import Morphology, load_morphology

# The cache folder's version (default-suite-v2): robots selected to stand and fall like
# Unimal-100's (robots/selection.py), not the first 100 unselected draws of each seed (v1).
# Other robots take a new version, so a cache of other robots is never reused.
DEFAULT_SUITE_VERSION = "v2"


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
    # The name is the file name without ".xml" (dots inside are fine: the loader and the
    # metadata lookup use the same rule); hidden files such as macOS "._x.xml" are not robots.
    names = sorted(p.name[:-4] for p in xml_dir.glob("*.xml") if not p.name.startswith("."))
    if not names:
        raise ModumorphError(f"{xml_dir}: robot suite is empty (no .xml files)")
    return Suite(root=root, names=tuple(names))


def robot_files(paths: list[str | Path]) -> list[Path]:
    """Expand files and suite directories into robot xml paths (suites in sorted order)."""
    out: list[Path] = []
    for spec in paths:
        if is_named_suite(spec):
            out.extend(resolve_suite(spec).paths)
            continue
        p = Path(spec)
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


def default_suite_dir(root: Path | None = None) -> Path:
    """The folder of the embedded suite's splits in the cache (built or not)."""
    return (root or cache_dir()) / f"default-suite-{DEFAULT_SUITE_VERSION}"


def default_suite(split: str = "train", root: Path | None = None) -> Suite:
    """The embedded generated suite, built into the cache on first use (a few seconds)."""
    from modumorph.robots.selection import DEFAULT_SELECTION, LIMB_TARGETS

    if split not in DEFAULT_SELECTION:
        raise ModumorphError(f"unknown default split '{split}'; expected train or test")
    base = default_suite_dir(root)
    target = base / split
    if not (target / "xml").is_dir():
        from modumorph.robots.generate import generate_suite

        seed, indices = DEFAULT_SELECTION[split]
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{split}-", dir=base))
        try:
            generate_suite(tmp, len(indices), seed, f"gen{split}", indices=indices,
                           limb_counts=LIMB_TARGETS)  # fmt: skip
            try:
                os.replace(tmp, target)  # atomic: a half-built suite is never visible
            except OSError:
                if not (target / "xml").is_dir():  # not a concurrent builder that won
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return open_suite(target)


def resolve_suite(spec: str | Path | None, split: str = "train") -> Suite:
    """A suite from a folder or a name.

    ``None`` or ``"default"`` -> the embedded suite's ``split``; ``default:test`` its test
    split; ``unimal-100/<split>`` the installed benchmark (a one-line error naming the
    download command when it is not installed); anything else is a suite folder.
    """
    if spec is None or str(spec) == "default":
        return default_suite(split)
    text = str(spec)
    if text.startswith("default:"):
        return default_suite(text.split(":", 1)[1])
    if isinstance(spec, str) and is_named_suite(spec):  # a Path is always a folder
        return open_suite(benchmark_split_dir(spec))
    return open_suite(spec)


# ------------------------------------------------------------------ the official benchmark
BENCHMARK = "unimal-100"
BENCHMARK_SPLITS = ("train", "test", "kinematics", "dynamics")
BENCHMARK_MANIFEST = "install.json"
DOWNLOAD_COMMAND = f"modumorph robots download {BENCHMARK}"


def is_named_suite(spec: str | Path | None) -> bool:
    """Whether ``spec`` is a suite name rather than a folder (see the module docstring)."""
    if spec is None:
        return True
    if not isinstance(spec, str):
        return False  # a Path is always a folder
    return (
        spec == "default"
        or spec.startswith("default:")
        or spec == BENCHMARK
        or spec.startswith(BENCHMARK + "/")
    )


def benchmark_root(root: Path | None = None) -> Path:
    """Where ``robots download unimal-100`` installs the benchmark: ``<cache>/unimal-100``."""
    return (root or cache_dir()) / BENCHMARK


def benchmark_manifest(root: Path | None = None) -> dict | None:
    """The install record (sha256, source, robots per split), or None if not installed."""
    import json

    path = benchmark_root(root) / BENCHMARK_MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModumorphError(f"{path}: unreadable install record ({exc}); reinstall with: "
                             f"{DOWNLOAD_COMMAND} --force") from None  # fmt: skip
    return data if isinstance(data, dict) else None


def benchmark_split_dir(spec: str, root: Path | None = None) -> Path:
    """The folder of ``unimal-100/<split>``; one-line errors for unknown or missing splits."""
    split = spec[len(BENCHMARK) + 1 :] if spec.startswith(BENCHMARK + "/") else ""
    if split not in BENCHMARK_SPLITS:
        choices = ", ".join(f"{BENCHMARK}/{s}" for s in BENCHMARK_SPLITS)
        got = f"unknown split '{split}'" if split else "a benchmark, not a suite"
        raise ModumorphError(f"{spec}: {got}; name one of {choices}")
    manifest = benchmark_manifest(root)
    if manifest is None:
        raise ModumorphError(f"{spec}: the benchmark is not downloaded yet; run: "
                             f"{DOWNLOAD_COMMAND} (or add --from PATH for a local copy)")  # fmt: skip
    if split not in manifest.get("splits", {}):
        raise ModumorphError(f"{spec}: the installed archive had no {split} robots "
                             f"(installed: {', '.join(manifest.get('splits', {}))}); install "
                             f"an archive that has them with: {DOWNLOAD_COMMAND} --from "
                             "PATH_OR_URL")  # fmt: skip
    return benchmark_root(root) / split


def suite_label(root: str | Path) -> str:
    """How records name a suite folder: its name when it is an installed one
    (``unimal-100/test``, ``default:train``), else its absolute path. A name reads back on any
    machine (:func:`open_recorded_suite`); a cache path would name only this one. A name
    stays a name, so labels of old and new records compare equal."""
    if isinstance(root, str) and is_named_suite(root):
        return root
    path = Path(root).expanduser().resolve()
    for split in BENCHMARK_SPLITS:
        if path == (benchmark_root() / split).resolve():
            return f"{BENCHMARK}/{split}"
    default = default_suite_dir().resolve()
    if path.parent == default and path.name in ("train", "test"):
        return "default" if path.name == "train" else "default:test"
    return str(path)


def variants_label(root: str | Path) -> str:
    """How records name a variants folder: ``unimal-100`` for the installed official
    variants, else its absolute path."""
    path = Path(root).expanduser().resolve()
    return BENCHMARK if path == benchmark_root().resolve() else str(path)


def open_recorded_suite(label: str | None) -> Suite | None:
    """The suite a record names (a :func:`suite_label` or a folder), or None when it is not
    on this machine (a name not installed, a folder that is gone): readers fall back on what
    the record itself holds."""
    if not label:
        return None
    try:
        if is_named_suite(label):
            if label.startswith(BENCHMARK + "/"):
                return open_suite(benchmark_split_dir(label))  # never builds anything
            split = "test" if label == "default:test" else "train"
            target = default_suite_dir() / split
            return open_suite(target) if (target / "xml").is_dir() else None
        return open_suite(label) if Path(label).expanduser().is_dir() else None
    except ModumorphError:
        return None


def benchmark_variants_dir(spec: str | Path) -> Path:
    """A variants folder (``kinematics/`` and ``dynamics/`` inside) for ``evaluate --variants``:
    ``unimal-100`` -> the installed benchmark's official variants; anything else as given."""
    if str(spec) != BENCHMARK:
        return Path(spec)
    for split in ("kinematics", "dynamics"):
        benchmark_split_dir(f"{BENCHMARK}/{split}")
    return benchmark_root()


def held_out_split(spec: str | Path | None) -> str | None:
    """The test split that belongs to the training suite ``spec``, or None when it has none.

    Training's final evaluation uses it: a run must be scored on the robots held out from
    *the suite it trained on*; scoring a run trained on real robots on generated ones would say
    nothing about it. Rules, first match wins:

    - the embedded suite (``default``, ``default:train``, None): ``default:test``;
    - ``unimal-100/<train, kinematics or dynamics>``: ``unimal-100/test``;
    - another split of a named suite (``default:test``, ``unimal-100/test``): None, since
      nothing is held out from a test split;
    - a suite folder, or a robot file in a suite's ``xml/``, whose sibling folder ``test/`` is
      a suite (``unimals_100/train`` -> ``unimals_100/test``).
    """
    if is_named_suite(spec):
        text = "default" if spec is None else str(spec)
        if text in ("default", "default:train"):
            return "default:test"
        if text.startswith(BENCHMARK + "/") and text != f"{BENCHMARK}/test":
            return f"{BENCHMARK}/test"
        return None
    path = Path(spec).expanduser()
    root = path.parent.parent if path.suffix == ".xml" else path
    sibling = root.parent / "test"
    if (sibling / "xml").is_dir() and sibling.resolve() != root.resolve():
        return str(sibling)
    return None


_ROBOT_IN_SUITE = re.compile(r"^(?P<suite>default(?::\w+)?|unimal-100/\w+)/(?P<name>[^/]+)$")


def resolve_robot(spec: str | Path) -> Path:
    """One robot file: a path, or ``<named suite>/<robot name>`` (e.g.
    ``unimal-100/train/floor-1409-1-6-01-07-43-16``, ``default:test/gentest-1410-20``)."""
    if not isinstance(spec, str) or spec.endswith(".xml"):
        return Path(spec)  # a file path (a robot name never ends in .xml)
    match = _ROBOT_IN_SUITE.match(spec)
    if match is not None:
        suite = resolve_suite(match["suite"])
        if match["name"] not in suite.names:
            raise ModumorphError(f"{spec}: no robot '{match['name']}' in {match['suite']} "
                                 f"({suite.root})")  # fmt: skip
        return suite.xml_path(match["name"])
    if is_named_suite(spec):
        suite = resolve_suite(spec)
        raise ModumorphError(f"{spec}: a suite of {len(suite)} robots; name one robot, "
                             f"e.g. {spec}/{suite.names[0]}")  # fmt: skip
    return Path(spec)
