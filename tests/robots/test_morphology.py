"""The morphology loader against the real Unimal-100 files and hand-made bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from modumorph.errors import RobotFileError
from modumorph.robots import features as F
from modumorph.robots.morphology import load_morphology
from modumorph.robots.suites import open_suite
from tests.conftest import shared_suite


@pytest.mark.parametrize("split", ["train", "test"])
def test_every_shared_robot_loads_and_agrees_with_metadata(split):
    suite = open_suite(shared_suite(split))
    assert len(suite) == {"train": 100, "test": 102}[split]
    lo, hi = np.inf, -np.inf
    for path in suite.paths:
        morph = load_morphology(path)
        meta = json.loads(suite.metadata_path(morph.name).read_text())
        assert morph.num_limbs == meta["num_limbs"]
        assert morph.dof == meta["dof"]
        assert 3 <= morph.num_tokens <= 11
        ctx = morph.context()
        assert ctx.shape == (morph.num_tokens, F.CONTEXT_DIM)
        if split == "train":
            lo, hi = min(lo, ctx.min()), max(hi, ctx.max())
    if split == "train":  # the fixed bounds are the training set's min/max (facts 3.5)
        assert lo == pytest.approx(-1.0, abs=1e-6) and hi == pytest.approx(1.0, abs=1e-6)


def test_f1_tree_order_and_joint_slots(f1_path):
    morph = load_morphology(f1_path)
    names = [limb.name for limb in morph.limbs]
    # MuJoCo body order = depth-first pre-order, torso first (facts 3.1).
    assert names == [
        "torso/0",
        "limb/0",
        "limb/1",
        "limb/4",
        "limb/5",
        "limb/7",
        "limb/6",
        "limb/8",
    ]
    assert morph.parents.tolist() == [-1, 0, 1, 0, 3, 4, 3, 6]
    assert morph.joint_mask.astype(int).tolist() == [
        [0, 0],
        [1, 1],
        [0, 1],
        [0, 1],
        [1, 0],
        [1, 1],
        [1, 0],
        [1, 1],
    ]
    limb0 = morph.limbs[1]
    assert limb0.joints[0].name == "limbx/0" and limb0.joints[1].name == "limby/0"
    assert limb0.joints[0].gear == 200 and limb0.joints[1].gear == 250
    assert limb0.joints[0].range == pytest.approx((-np.pi / 3, np.pi / 3))
    assert morph.torso_z == pytest.approx(0.65)
    assert morph.stand_height == pytest.approx(0.45)  # facts 4.5: orig_height of this robot
    assert morph.limb_static[0, 2] == pytest.approx(1.65)  # torso z includes the ground offset
    assert morph.limb_static[0, 14] == pytest.approx(4 / 3 * np.pi * 0.1**3 * 1000)  # mass


def test_joint_slots_do_not_depend_on_file_order(f1_path, tmp_path):
    """A file listing limby before limbx still puts x in slot 0 (the reference broke here)."""
    text = f1_path.read_text()
    x_line = next(ln for ln in text.splitlines() if 'name="limbx/0"' in ln and "<joint" in ln)
    y_line = next(ln for ln in text.splitlines() if 'name="limby/0"' in ln and "<joint" in ln)
    swapped = text.replace(x_line + "\n" + y_line, y_line + "\n" + x_line)
    assert swapped != text
    path = tmp_path / "swapped.xml"
    path.write_text(swapped)
    a, b = load_morphology(f1_path), load_morphology(path)
    assert b.limbs[1].joints[0].name == "limbx/0"
    np.testing.assert_allclose(a.context(), b.context())


def _suite_copy(src, tmp_path):
    root = tmp_path / "suite"
    (root / "xml").mkdir(parents=True)
    (root / "metadata").mkdir()
    shutil.copy(src, root / "xml" / src.name)
    meta = src.parent.parent / "metadata" / f"{src.stem}.json"
    shutil.copy(meta, root / "metadata" / meta.name)
    return root / "xml" / src.name, root / "metadata" / meta.name


def test_bad_inputs_give_one_line_errors(f1_path, tmp_path):
    cases = {}
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body name='x'>")
    cases["malformed MJCF"] = bad
    other = tmp_path / "other.xml"
    other.write_text(
        "<mujoco><worldbody><body name='box'><freejoint/><geom size='1'/></body>"
        "</worldbody></mujoco>"
    )
    cases["not a UNIMAL robot"] = other
    cases["no such robot file"] = tmp_path / "missing.xml"
    for expected, path in cases.items():
        with pytest.raises(RobotFileError) as err:
            load_morphology(path)
        msg = str(err.value)
        assert expected in msg and str(path) in msg and "\n" not in msg

    xml, meta = _suite_copy(f1_path, tmp_path)
    meta.write_text(json.dumps({"dof": 99, "num_limbs": 7}))
    with pytest.raises(RobotFileError, match="dof=99"):
        load_morphology(xml)
    meta.unlink()
    with pytest.raises(RobotFileError, match="missing metadata"):
        load_morphology(xml)
