"""The embedded default suite (v2): robots drawn and kept to stand and fall like Unimal-100's.

The selection's random-action episodes are chaotic (another MuJoCo build may end one a few
steps earlier), so the tests check the deterministic parts exactly (which candidates, their
limb counts and spawn heights, the files) and the physics with wide margins.
"""

from __future__ import annotations

import numpy as np
import pytest

from modumorph.envs.stability import (
    RobotStability,
    SuiteStability,
    measure_robot,
    select,
    summarise,
    target_misses,
)
from modumorph.robots import selection as S
from modumorph.robots.generate import generate_suite
from modumorph.robots.genome import robot_from_genome, spawn_height
from modumorph.robots.morphology import load_morphology, morphology_from_xml
from modumorph.robots.suites import DEFAULT_SUITE_VERSION, default_suite


def test_the_selection_is_embedded_for_both_splits():
    assert DEFAULT_SUITE_VERSION == "v2"  # v1 caches (unselected robots) are never reused
    assert set(S.DEFAULT_SELECTION) == {"train", "test"}
    seeds = {split: seed for split, (seed, _) in S.DEFAULT_SELECTION.items()}
    assert seeds == {"train": 1409, "test": 1410}
    for _, indices in S.DEFAULT_SELECTION.values():
        assert len(indices) == 100 and list(indices) == sorted(set(indices))


def test_limb_targets_follow_unimal_100s_histogram():
    assert len(S.LIMB_TARGETS) == 100 and min(S.LIMB_TARGETS) == 4 and max(S.LIMB_TARGETS) == 10
    assert {k: S.LIMB_TARGETS.count(k) for k in set(S.LIMB_TARGETS)} == S.UNIMAL100_LIMB_COUNTS


def test_kept_candidates_pass_the_spawn_check_and_the_first_skipped_ones_fail_a_check():
    seed, indices = S.DEFAULT_SELECTION["train"]
    kept = list(indices[:2])
    rule = S.SelectionRule()
    kept_survival, skipped_survival = [], []
    for i in range(kept[-1] + 1):
        genome = S.candidate_genome(seed, i)
        assert genome.num_limbs >= 4  # the smallest target
        if i in kept:
            assert spawn_height(genome) <= rule.max_spawn_height
        elif spawn_height(genome) > rule.max_spawn_height:
            continue  # rejected without simulation: deterministic
        robot = robot_from_genome(genome, f"c-{i}")
        morph = morphology_from_xml(robot.xml, name=robot.name)
        result = measure_robot(morph, zero_steps=0, random_episodes=rule.survival_episodes,
                               random_steps=rule.survival_steps, seed=rule.seed)  # fmt: skip
        (kept_survival if i in kept else skipped_survival).append(np.mean(result.random_lengths))
    assert skipped_survival, "some candidate before the second kept one passed the spawn check"
    # Wide margins around the threshold (70): the episodes are chaotic across MuJoCo builds.
    assert np.mean(kept_survival) >= 60
    assert np.mean(skipped_survival) < 60


def test_select_applies_the_spawn_rule_in_candidate_order():
    rule = S.SelectionRule(max_spawn_height=0.8, min_mean_survival=0, survival_steps=1)
    kept = select(77, 2, rule)
    expected = [i for i in range(kept[-1] + 1) if spawn_height(S.candidate_genome(77, i)) <= 0.8]
    assert kept == expected[:2]


def test_generate_suite_writes_exactly_the_indexed_robots(tmp_path):
    seed, indices = S.DEFAULT_SELECTION["test"]
    paths = generate_suite(tmp_path, 2, seed, "gentest", indices=indices[:2],
                           limb_counts=S.LIMB_TARGETS)  # fmt: skip
    assert [p.stem for p in paths] == [f"gentest-{seed}-{i}" for i in indices[:2]]
    for p, i in zip(paths, indices[:2], strict=True):
        morph = load_morphology(p)
        assert morph.num_limbs == S.candidate_genome(seed, i).num_limbs
        assert morph.torso_z <= S.SelectionRule().max_spawn_height
    with pytest.raises(Exception, match="distinct indices"):
        generate_suite(tmp_path, 2, seed, indices=[3, 3])


def test_default_suite_builds_the_selected_robots(tmp_path, monkeypatch):
    monkeypatch.setenv("MODUMORPH_CACHE", str(tmp_path))
    monkeypatch.setitem(S.DEFAULT_SELECTION, "test", (1410, S.DEFAULT_SELECTION["test"][1][:3]))
    suite = default_suite("test")
    assert suite.root == tmp_path / "default-suite-v2" / "test"
    seed, indices = S.DEFAULT_SELECTION["test"]
    assert suite.names == tuple(sorted(f"gentest-{seed}-{i}" for i in indices))
    assert [p.name for p in (tmp_path / "default-suite-v2").iterdir()] == ["test"]


def _record(zero_fall, lengths, limbs=8):
    return RobotStability("r", limbs, limbs + 2, 0.6, zero_fall, tuple(lengths))


def test_summary_and_target():
    records = [_record(None, (1000, 1000)), _record(150, (30, 50)), _record(600, (70, 90))]
    s = summarise(records)
    assert (
        s.robots == 3 and s.fall_200 == pytest.approx(1 / 3) and s.fall_1000 == pytest.approx(2 / 3)
    )
    assert s.random_quartiles == (55.0, 80.0, 772.5)
    assert s.limbs == {8: 3} and s.dof == {10: 3}
    ref = SuiteStability(100, 0.38, 0.44, (30.0, 90.0, 1000.0), {}, {})
    assert target_misses(SuiteStability(100, 0.47, 0.53, (0, 73.0, 0), {}, {}), ref) == []
    misses = target_misses(SuiteStability(100, 0.87, 0.90, (0, 34.0, 0), {}, {}), ref)
    assert len(misses) == 3 and "87% vs 38%" in misses[0] and "34 vs 90" in misses[2]


def test_measure_robot_on_a_real_robot(f1_path):
    result = measure_robot(load_morphology(f1_path), zero_steps=30, random_episodes=2,
                           random_steps=25)  # fmt: skip
    assert result.num_limbs == 7 and result.dof == 10
    assert result.zero_fall is None or 1 <= result.zero_fall <= 30
    assert len(result.random_lengths) == 2 and all(1 <= n <= 25 for n in result.random_lengths)
    again = measure_robot(load_morphology(f1_path), zero_steps=30, random_episodes=2,
                          random_steps=25)  # fmt: skip
    assert again == result  # same seed, same arithmetic: identical
