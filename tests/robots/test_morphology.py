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
    if (
        split == "train"
    ):  # the fixed bounds are the training set's min/max (as the published code fixes them)
        assert lo == pytest.approx(-1.0, abs=1e-6) and hi == pytest.approx(1.0, abs=1e-6)


def test_f1_tree_order_and_joint_slots(f1_path):
    morph = load_morphology(f1_path)
    names = [limb.name for limb in morph.limbs]
    # MuJoCo body order = depth-first pre-order, torso first, as the published code orders limbs.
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
    assert morph.stand_height == pytest.approx(
        0.45
    )  # the published code's standing height of this robot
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


def test_loading_skips_builtin_textures_but_keeps_them_for_rendering(f1_path, tmp_path):
    morph = load_morphology(f1_path)
    assert morph.xml.count("<texture") == 8  # the text is kept whole
    from modumorph.envs.unimal_env import UnimalEnv

    assert UnimalEnv(morph, "ft", render_mode="rgb_array").model.ntex == 8

    robot = tmp_path / "image.xml"  # a texture from a file is still compiled at load
    xml = f1_path.read_text().replace(
        "<asset>", '<asset><texture name="photo" type="2d" file="missing.png"/>', 1
    )
    robot.write_text(xml)
    with pytest.raises(RobotFileError) as err:
        load_morphology(robot)
    msg = str(err.value)
    assert str(robot) in msg and "missing.png" in msg and "\n" not in msg


def _robot_with_include(folder, f1_path):
    """F1 split in two: the robot file includes its <actuator> block from a sibling file."""
    import re

    xml = f1_path.read_text()
    block = re.search(r"<actuator>.*?</actuator>", xml, re.S).group(0)
    (folder / "xml").mkdir(parents=True)
    (folder / "xml" / "motors.xml").write_text(f"<mujoco>{block}</mujoco>")
    robot = folder / "xml" / "split.xml"
    robot.write_text(xml.replace(block, '<include file="motors.xml"/>'))
    return robot


def test_include_paths_resolve_against_the_robot_files_folder(tmp_path, f1_path, monkeypatch):
    robot = _robot_with_include(tmp_path / "suite", f1_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # MuJoCo would look for motors.xml here
    morph = load_morphology(robot)
    whole = load_morphology(f1_path)
    assert (morph.num_limbs, morph.dof) == (whole.num_limbs, whole.dof)
    np.testing.assert_array_equal(morph.joint_static, whole.joint_static)
    assert "<include" not in morph.xml  # self-contained: an env elsewhere needs no motors.xml
    from modumorph.envs.unimal_env import UnimalEnv

    env = UnimalEnv(morph, "ft")
    assert env.model.nu == whole.dof


def test_a_missing_include_names_the_file_and_the_folder_rule(tmp_path, f1_path):
    robot = _robot_with_include(tmp_path / "suite", f1_path)
    (robot.parent / "motors.xml").unlink()
    with pytest.raises(RobotFileError) as exc:
        load_morphology(robot)
    message = str(exc.value)
    assert message.startswith(f"{robot}: <include file='motors.xml'>")
    assert "relative to the robot file's folder" in message and "malformed" not in message


def test_a_suite_with_dotted_robot_names_opens(tmp_path, f1_path):
    suite = tmp_path / "suite"
    for kind in ("xml", "metadata"):
        (suite / kind).mkdir(parents=True)
    shutil.copy(f1_path, suite / "xml" / "dot.name.xml")
    shutil.copy(f1_path.parent.parent / "metadata" / f"{f1_path.stem}.json",
                suite / "metadata" / "dot.name.json")  # fmt: skip
    (suite / "xml" / "._dot.name.xml").write_bytes(b"\x00")  # macOS junk is not a robot
    opened = open_suite(suite)
    assert opened.names == ("dot.name",)
    assert load_morphology(opened.paths[0]).name == "dot.name"
