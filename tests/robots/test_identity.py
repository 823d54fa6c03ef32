"""Robot identity by content: formatting never makes two robots, a changed value always does,
and the real Unimal-100 test split's duplicates and training robots are found."""

from __future__ import annotations

import json

import pytest

from modumorph.commands import main
from modumorph.errors import RobotFileError
from modumorph.robots import identity as I
from tests.conftest import shared_suite
from tests.robots.test_variations import TINY_XML, _suite

# The same robot written differently: another model name, comments, attribute order, spacing
# and number formats.
SAME = (
    TINY_XML.replace('<mujoco model="unimal">', '<mujoco  model="other">\n<!-- a note -->')
    .replace('size="0.1" density="800"', 'density="800.0"   size=".10"')
    .replace('pos="0 0 0.77"', 'pos="0  0 7.7e-1"')
)
BTM = TINY_XML.replace('name="limb/btm_pos/0" class="btm_pos_site" pos="0.0 0.0 -0.3"',
                       'name="limb/btm_pos/0" class="btm_pos_site" pos="0.0 0.0 -0.25"')  # fmt: skip
OTHERS = {
    "density": TINY_XML.replace('size="0.1" density="800"', 'size="0.1" density="801"'),
    "range": TINY_XML.replace('range="-45 45"', 'range="-45 46"'),
    "limb name": TINY_XML.replace('"limb/3"', '"limb/7"'),
    "touch site": TINY_XML.replace(
        'name="torso/touch/0" class="touch_site" size="0.11"',
        'name="torso/touch/0" class="touch_site" size="0.12"',
    ),
}


def _prints(tmp_path, robots: dict[str, str]) -> list[I.RobotPrint]:
    root = _suite(tmp_path / "s", robots)
    return I.fingerprint_files(sorted((root / "xml").glob("*.xml")))


def test_formatting_is_not_a_robot_and_values_are(tmp_path):
    assert SAME != TINY_XML and BTM != TINY_XML
    for changed in OTHERS.values():
        assert changed != TINY_XML  # every replacement above matched
    robots = {"a": TINY_XML, "b": TINY_XML, "c": SAME, "d": BTM, **{f"x{i}": x for i, x in
              enumerate(OTHERS.values())}}  # fmt: skip
    prints = {p.name: p for p in _prints(tmp_path, robots)}
    assert I.kind(prints["a"], prints["b"]) == I.BYTES
    assert I.kind(prints["a"], prints["c"]) == I.NORMALISED
    assert I.kind(prints["a"], prints["d"]) == I.BTM_POS
    for i in range(len(OTHERS)):
        assert I.kind(prints["a"], prints[f"x{i}"]) is None
    (group,) = I.duplicate_groups(list(prints.values()))
    assert group.names == ("a", "b", "c", "d") and group.kind == I.BTM_POS


def test_suite_identity_against_training(tmp_path):
    test = _prints(tmp_path / "t", {"t1": TINY_XML, "t2": SAME, "t3": OTHERS["density"],
                                    "t4": OTHERS["range"]})  # fmt: skip
    train = _prints(tmp_path / "r", {"r1": OTHERS["range"], "r2": OTHERS["range"]})
    ident = I.suite_identity(test, train, "train")
    assert dict(ident.duplicate_of) == {"t1": None, "t2": "t1", "t3": None, "t4": None}
    assert ident.in_training["t4"] == ("r1", "r2") and ident.in_training["t1"] == ()
    assert ident.bodies == {"t1": ["t1", "t2"], "t3": ["t3"], "t4": ["t4"]}
    assert ident.distinct_unseen == ["t1", "t3"] and ident.overlaps_training == ["t4"]
    assert ident.robot_fields("t2") == {"duplicate_of": "t1", "in_training": []}
    summary = ident.summary()
    assert (summary["n_files"], summary["n_distinct"], summary["n_distinct_unseen"]) == (4, 3, 2)
    assert summary["duplicate_groups"] == [{"files": ["t1", "t2"], "kind": I.NORMALISED}]
    assert summary["in_training"] == {"t4": {"robots": ["r1", "r2"], "kind": I.BYTES}}
    alone = I.suite_identity(test)
    assert alone.distinct_unseen == ["t1", "t3", "t4"] and alone.training is None


def test_a_malformed_file_is_a_one_line_error(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody>")
    with pytest.raises(RobotFileError, match="malformed MJCF") as info:
        I.fingerprint_file(bad)
    assert "\n" not in str(info.value)


def test_unimal100_test_split_duplicates_and_training_robots(capsys):
    """The counts of docs/unimal100.md: 102 files, 90 robots, 5 files of training robots."""
    test, train = shared_suite("test"), shared_suite("train")
    assert main(["robots", "inspect", str(test), "--against", str(train), "--json"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(records) == 102
    assert sum(r["duplicate_of"] is None for r in records) == 90
    leaked = sorted(r["name"] for r in records if r["in_against"])
    assert leaked == ["floor-5506-12-12-01-15-33-01", "floor-5506-12-14-01-15-22-01",
                      "floor-5506-2-0-01-11-27-44", "floor-5506-4-14-01-14-32-47",
                      "floor-5506-9-7-01-13-40-02"]  # fmt: skip
    by_name = {r["name"]: r for r in records}
    assert by_name["floor-5506-2-0-01-11-27-44"]["in_against"] == ["floor-5506-12-12-01-15-33-01"]
    assert by_name["floor-5506-15-5-01-15-48-13"]["duplicate_of"] == "floor-5506-14-11-01-14-36-23"
    assert main(["robots", "inspect", str(test), "--against", str(train)]) == 0
    out = capsys.readouterr().out
    assert "102 files, 90 distinct robots" in out
    assert "5 files hold a robot of it; 86 distinct robots are not in it" in out
    assert "(identical but for btm_pos sites)" in out
