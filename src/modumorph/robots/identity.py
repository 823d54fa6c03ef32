"""Which robot files hold the same robot: a content fingerprint, duplicates and overlaps.

A suite's file names say nothing about its bodies: the published Unimal-100 test split holds
the same body under several names, and some of its files are training robots
(``docs/unimal100.md``). Identity is therefore decided by content.

**Two files hold the same robot when their MJCF is equal after normalisation:** the XML is
parsed (``<include>`` files expanded), comments and whitespace between elements are dropped,
the ``model`` attribute of ``<mujoco>`` (a label, not the body) is ignored, attributes are
sorted, whitespace inside attribute values is collapsed, and every number is written in one
form (``0.10`` and ``.1`` are the same value). Element order and names are kept: they are the
robot's tree and the names the policy's tokens follow. The metadata json is not part of it
(everything the policy and the physics see is in the MJCF). Whether the two files are also
byte-identical is recorded beside, so a report can say which kind of duplicate it found.
"""

from __future__ import annotations

import hashlib
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from modumorph.errors import RobotFileError
from modumorph.robots.morphology import expand_includes

_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


BYTES = "byte-identical"
NORMALISED = "identical after normalisation"
BTM_POS = "identical but for btm_pos sites"


@dataclass(frozen=True)
class RobotPrint:
    """A robot file's content hashes: ``fingerprint`` (the robot), ``text`` (the normalised
    MJCF with the ``btm_pos`` sites kept) and ``sha256`` (the bytes)."""

    name: str
    path: Path
    fingerprint: str
    text: str
    sha256: str


def kind(a: RobotPrint, b: RobotPrint) -> str | None:
    """How two files of one robot are equal (BYTES, NORMALISED, BTM_POS); None: two robots."""
    if a.fingerprint != b.fingerprint:
        return None
    return BYTES if a.sha256 == b.sha256 else NORMALISED if a.text == b.text else BTM_POS


def normalised_mjcf(xml: str, where: str | Path = "<string>", btm_pos: bool = False) -> str:
    """The canonical text of an MJCF (see the module docstring): equal iff the same robot.
    ``btm_pos=True`` keeps the ``btm_pos`` site positions (the text, not the robot)."""
    try:
        root = ET.fromstring(xml)  # the default parser drops comments and the prolog
    except ET.ParseError as exc:
        raise RobotFileError(where, f"malformed MJCF ({exc})") from None
    root.attrib.pop("model", None)
    parts: list[str] = []
    _write(root, parts, btm_pos)
    return "".join(parts)


def fingerprint_file(path: str | Path) -> RobotPrint:
    """Fingerprint one robot file (its name is the file name without ``.xml``)."""
    path = Path(path)
    try:
        data = path.read_bytes()
        xml = expand_includes(data.decode("utf-8"), path)
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotFileError(path, f"cannot read file ({exc})") from None

    def digest(text: str) -> str:
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    return RobotPrint(
        name=path.name[:-4] if path.name.endswith(".xml") else path.stem,
        path=path,
        fingerprint=digest(normalised_mjcf(xml, path)),
        text=digest(normalised_mjcf(xml, path, btm_pos=True)),
        sha256=hashlib.sha256(data).hexdigest(),
    )


def fingerprint_files(paths: Iterable[str | Path]) -> list[RobotPrint]:
    return [fingerprint_file(p) for p in paths]


@dataclass(frozen=True)
class DuplicateGroup:
    """Files of one suite that hold one robot; ``names[0]`` (sorted first) stands for it."""

    names: tuple[str, ...]
    fingerprint: str
    kind: str  # the loosest kind of equality between the first file and the others


def duplicate_groups(prints: Sequence[RobotPrint]) -> list[DuplicateGroup]:
    """Groups of two or more files with the same robot, in order of their first name."""
    groups: dict[str, list[RobotPrint]] = {}
    for p in prints:
        groups.setdefault(p.fingerprint, []).append(p)
    out = []
    for fingerprint, members in groups.items():
        if len(members) > 1:
            members = sorted(members, key=lambda p: p.name)
            kinds = {kind(members[0], p) for p in members[1:]}
            loosest = next(k for k in (BTM_POS, NORMALISED, BYTES) if k in kinds)
            out.append(DuplicateGroup(tuple(p.name for p in members), fingerprint, loosest))
    return sorted(out, key=lambda g: g.names[0])


def matches(
    prints: Sequence[RobotPrint], others: Sequence[RobotPrint]
) -> dict[str, list[RobotPrint]]:
    """{name: the files of ``others`` with the same robot, by name}, for files that have some."""
    by_print: dict[str, list[RobotPrint]] = {}
    for p in others:
        by_print.setdefault(p.fingerprint, []).append(p)
    return {
        p.name: sorted(by_print[p.fingerprint], key=lambda o: o.name)
        for p in prints
        if p.fingerprint in by_print
    }


@dataclass(frozen=True)
class SuiteIdentity:
    """Per file of an evaluation suite: the file it duplicates and the training robots it is.

    ``duplicate_of[name]`` is the group's first name, or None for that first file and for files
    without duplicates; ``in_training[name]`` the training robots with the same body (empty:
    unseen). ``bodies`` maps each body (its first name) to its files.
    """

    names: tuple[str, ...]
    duplicate_of: Mapping[str, str | None]
    in_training: Mapping[str, tuple[str, ...]]
    kinds: Mapping[str, str]  # per duplicated or matched file: how equal (BYTES, ...)
    training: str | None = None  # what the training suite was (a label)

    @property
    def bodies(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for name in self.names:
            out.setdefault(self.duplicate_of[name] or name, []).append(name)
        return out

    @property
    def distinct_unseen(self) -> list[str]:
        """The bodies (first names) not in the training suite."""
        return [body for body in self.bodies if not self.in_training[body]]

    @property
    def overlaps_training(self) -> list[str]:
        """The files whose robot is a training robot."""
        return [n for n in self.names if self.in_training[n]]

    def robot_fields(self, name: str) -> dict:
        """The per-robot fields recorded with results."""
        return {"duplicate_of": self.duplicate_of[name],
                "in_training": list(self.in_training[name])}  # fmt: skip

    def summary(self) -> dict:
        """Counts and groups, as recorded in ``returns.json`` (``identity``)."""
        return {
            "definition": "same MJCF after normalisation (modumorph.robots.identity)",
            "training_suite": self.training,
            "n_files": len(self.names),
            "n_distinct": len(self.bodies),
            "n_distinct_unseen": len(self.distinct_unseen),
            "n_files_in_training": len(self.overlaps_training),
            "duplicate_groups": [
                {"files": files, "kind": self.kinds.get(files[0])}
                for files in self.bodies.values()
                if len(files) > 1
            ],
            "in_training": {
                n: {"robots": list(self.in_training[n]), "kind": self.kinds.get(n)}
                for n in self.overlaps_training
            },
        }


def suite_identity(
    prints: Sequence[RobotPrint],
    training: Sequence[RobotPrint] = (),
    training_label: str | None = None,
) -> SuiteIdentity:
    """Duplicates within ``prints`` and matches against ``training`` (by content)."""
    duplicate_of: dict[str, str | None] = {p.name: None for p in prints}
    kinds: dict[str, str] = {}
    by_name = {p.name: p for p in prints}
    for group in duplicate_groups(prints):
        first = by_name[group.names[0]]
        kinds[first.name] = group.kind
        for name in group.names[1:]:
            duplicate_of[name] = first.name
            kinds[name] = kind(first, by_name[name])
    found = matches(prints, training)
    for name, others in found.items():  # a match against training: its loosest kind wins
        kinds[name] = _loosest([kind(by_name[name], o) for o in others], kinds.get(name))
    return SuiteIdentity(
        names=tuple(p.name for p in prints),
        duplicate_of=duplicate_of,
        in_training={p.name: tuple(o.name for o in found.get(p.name, ())) for p in prints},
        kinds=kinds,
        training=training_label,
    )


def _loosest(found: Sequence[str | None], other: str | None = None) -> str:
    present = {k for k in (*found, other) if k is not None}
    return next(k for k in (BTM_POS, NORMALISED, BYTES) if k in present)


# --- canonical writing -------------------------------------------------------------------------


def _write(element: ET.Element, parts: list[str], btm_pos: bool) -> None:
    if not btm_pos and element.tag == "site" and _is_btm_pos(element):
        element.attrib.pop("pos", None)
    attrs = "".join(f' {k}="{_value(v)}"' for k, v in sorted(element.attrib.items()))
    parts.append(f"<{element.tag}{attrs}>")
    text = (element.text or "").strip()
    if text:
        parts.append(_escape(" ".join(text.split())))
    for child in element:
        _write(child, parts, btm_pos)
    parts.append(f"</{element.tag}>")


def _is_btm_pos(site: ET.Element) -> bool:
    return site.get("class") == "btm_pos_site" or "btm_pos" in (site.get("name") or "")


def _value(value: str) -> str:
    return _escape(" ".join(_number(tok) for tok in value.split()))


def _number(token: str) -> str:
    return repr(float(token) + 0.0) if _NUMBER.match(token) else token  # + 0.0: -0 is 0


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace('"', "&quot;")
