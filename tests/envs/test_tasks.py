"""Task rules: rewards, terminations, course and obstacle statistics, configuration errors."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from modumorph.envs.tasks import TASK_NAMES, TaskConfig, make_task, task_config
from modumorph.envs.terrain import (
    generate_corridor,
    place_obstacles,
    range_values,
    triangle_wave,
)
from modumorph.errors import ConfigError

from .test_arenas import TORSO_Z, built

DT = 0.02
STAND = TORSO_Z - 0.2  # the env passes torso z in the file - 0.2


def torso_qpos(model):
    return model.jnt_qposadr[model.joint("root").id]


def move_torso(model, data, x=None, y=None, z=None, yaw=None):
    """Teleport the torso (free joint) and recompute positions."""
    a = torso_qpos(model)
    for k, v in enumerate((x, y, z)):
        if v is not None:
            data.qpos[a + k] = v
    if yaw is not None:
        data.qpos[a + 3 : a + 7] = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
    mujoco.mj_kinematics(model, data)
    return data.xpos[model.body("torso/0").id].copy()


def episode(name, seed=0, **overrides):
    task, m, d = built(name, **overrides)
    task.reset(m, d, np.random.default_rng(seed), STAND)
    mujoco.mj_forward(m, d)
    return task, m, d


# -- configuration ----------------------------------------------------------------------------


def test_reference_yaml_values():
    ft, vt, inc, exp, obs = (
        task_config(n) for n in ("ft", "vt", "incline", "exploration", "obstacles")
    )
    assert (ft.size, ft.stand_height_ratio) == ((100, 100, 1), 0.5)
    assert (vt.size, vt.start_flat, vt.stand_height_ratio, vt.boundary_walls) == (
        (55, 20, 1),
        3,
        0.3,
        False,
    )
    assert vt.types == ("curve_slope", "steps", "rugged_square")
    assert (inc.incline_angle, inc.stand_height_ratio, inc.size, inc.start_flat) == (
        -10.0,
        0.2,
        (75, 20, 1),
        75,
    )
    assert (exp.forward_reward_weight, exp.size, exp.boundary_walls) == (0.0, (50, 50, 1), True)
    assert (obs.size, obs.num_obstacles, obs.types, obs.boundary_walls) == (
        (50, 20, 1),
        50,
        ("flat",),
        True,
    )
    assert make_task("vt").uses_height_map and make_task("obstacles").uses_height_map
    assert not any(make_task(n).uses_height_map for n in ("ft", "incline", "exploration"))


def test_unknown_task_name_is_a_one_line_config_error():
    with pytest.raises(ConfigError) as e:
        task_config("fx")
    msg = str(e.value)
    assert msg == (
        "unknown task 'fx'; expected one of ft, incline, exploration, vt, obstacles"
        " (did you mean 'ft'?)"
    )
    with pytest.raises(ConfigError, match="did you mean 'vt'"):
        make_task("csr")
    with pytest.raises(ConfigError, match="did you mean 'obstacles'"):
        make_task("obstacle")


def test_unknown_or_bad_field_is_a_one_line_config_error():
    with pytest.raises(ConfigError) as e:
        task_config("vt", sizee=(1, 2, 3))
    assert "'sizee'" in str(e.value) and "did you mean 'size'" in str(e.value)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="types"):
        task_config("vt", types=("gap", "jump"))  # the reference's unimplemented default
    with pytest.raises(ConfigError, match="size"):
        task_config("vt", size=(55.05, 20, 1))
    with pytest.raises(ConfigError, match="step_length_range"):
        task_config("vt", step_length_range=(12.1, 16, 4))
    with pytest.raises(ConfigError, match="start_flat"):
        task_config("incline", start_flat=3)
    cfg = task_config("vt", flat_length_range=[2, 2, 1])
    assert isinstance(cfg, TaskConfig) and cfg.flat_length_range == (2, 2, 1)
    with pytest.raises(ConfigError):
        make_task(42)


def test_range_values_follow_the_reference_sampler():
    assert range_values((1, 3, 1)) == (1, 2, 3)
    assert range_values((4, 8, 4)) == (4, 8)
    assert range_values((50, 20, 1)) == (20,)
    assert range_values((0.6, 1.2, 0.1)) == (0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2)
    assert range_values((0.2, 0.3, 0.1)) == (0.2, 0.3)
    assert range_values((0.5, 1, 0.1)) == (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def test_triangle_wave_matches_scipy():
    signal = pytest.importorskip("scipy.signal")
    t = np.linspace(0, 15 * np.pi, 777)
    np.testing.assert_allclose(triangle_wave(t), signal.sawtooth(t, width=0.5), atol=1e-12)


# -- rewards and terminations -----------------------------------------------------------------


def test_ft_reward_is_torso_x_velocity_and_fall_threshold():
    task, m, d = episode("ft")
    before = move_torso(m, d, x=0.0, z=1 + TORSO_Z)
    move_torso(m, d, x=0.1, y=0.05)
    reward, terminated, info = task.step(m, d, before, DT)
    assert reward == pytest.approx(0.1 / DT) and info["x_vel"] == pytest.approx(5.0)
    assert info["x_pos"] == pytest.approx(0.1) and info["metric"] == pytest.approx(0.1)
    assert not terminated and info["termination"] is None
    threshold = STAND * 0.5
    assert task.fall_threshold == pytest.approx(threshold)
    move_torso(m, d, z=1 + threshold + 1e-3)
    assert task.step(m, d, before, DT)[1] is False
    move_torso(m, d, z=1 + threshold - 1e-3)
    reward, terminated, info = task.step(m, d, before, DT)
    assert terminated and info["termination"] == "fall"
    # ft has no edge rule: far to the side is fine.
    move_torso(m, d, y=60.0, z=1 + TORSO_Z)
    assert task.step(m, d, before, DT)[1] is False
    # The task always reports a fall; whether it ends the episode is the env's switch
    # (EnvConfig.terminate_on_fall, tested in test_unimal_env).
    move_torso(m, d, z=1.0)
    terminated, info = task.step(m, d, d.xpos[1].copy(), DT)[1:]
    assert terminated and info["fell"] and info["termination"] == "fall"


def test_incline_reward_factor_height_and_edge():
    task, m, d = episode("incline")
    a = math.radians(10)
    x0 = task.start_x
    surface = task.surface_height
    before = move_torso(m, d, x=x0, z=surface(x0) + 0.3)
    move_torso(m, d, x=x0 + 0.05, z=surface(x0 + 0.05) + 0.3)
    reward, terminated, info = task.step(m, d, before, DT)
    assert reward == pytest.approx(0.05 / DT / math.cos(a))
    assert info["metric"] == pytest.approx(0.05 / math.cos(a))
    assert info["torso_height"] == pytest.approx(0.3) and not terminated
    threshold = STAND * 0.2
    for x in (-60.0, 0.0, 50.0):
        move_torso(m, d, x=x, y=0.0, z=surface(x) + threshold + 1e-3)
        assert task.step(m, d, before, DT)[1] is False
        move_torso(m, d, z=surface(x) + threshold - 1e-3)
        assert task.step(m, d, before, DT)[2]["termination"] == "fall"
    for y, edge in ((18.99, False), (19.0, True), (-19.5, True)):
        move_torso(m, d, x=0.0, y=y, z=surface(0.0) + 0.3)
        assert (task.step(m, d, before, DT)[2]["termination"] == "edge") is edge


def test_exploration_counts_new_cells_only():
    task, m, d = episode("exploration")
    before = move_torso(m, d)
    assert before[0] == pytest.approx(50.0)
    path = [(50.2, 0.3), (50.7, 0.9), (51.1, 0.9), (50.5, 0.5), (51.9, -0.1), (51.5, 0.5)]
    rewards = []
    for x, y in path:
        move_torso(m, d, x=x, y=y)
        reward, terminated, info = task.step(m, d, before, DT)
        rewards.append(reward)
        assert not terminated
    # cells (col, row): (50,50) new, same, (51,50) new, revisit, (51,49) new, revisit
    assert rewards == [1, 0, 1, 0, 1, 0]
    assert info["metric"] == 3 and info["x_pos"] == pytest.approx(51.5 - 50)
    # Leaving the arena never wraps around to the far side (the reference's negative index).
    move_torso(m, d, x=-0.3, y=-50.2)
    assert task.step(m, d, before, DT)[0] == 0 and task.visits.sum() == 3
    task.reset(m, d, np.random.default_rng(1), STAND)
    assert task.visited == 0 and not task.visits.any()
    move_torso(m, d, x=99.5, y=49.5)
    assert task.step(m, d, before, DT)[0] == 1 and task.visits[99, 99]
    # Fall rule (ratio 0.5) over the flat arena; no edge rule.
    move_torso(m, d, x=50, y=48.0, z=1 + STAND * 0.5 - 1e-3)
    assert task.step(m, d, before, DT)[2]["termination"] == "fall"


def vt_with_hump():
    """A VT episode whose course has a curve_slope hump, and that hump."""
    task, m, d = built("vt")
    for seed in range(50):
        task.reset(m, d, np.random.default_rng(seed), STAND)
        humps = [s for s in task.course.segments if s.kind == "curve_slope"]
        if humps:
            mujoco.mj_forward(m, d)
            return task, m, d, humps[0]
    raise AssertionError("no curve_slope in 50 courses")


def test_vt_fall_uses_the_ground_under_the_torso_and_edge_rule():
    task, m, d, hump = vt_with_hump()
    grid = task.grid
    threshold = STAND * 0.3
    col = (hump.start + hump.end) // 2
    x = task.x_start + (col + 0.5) / 10
    ground = float(grid.interior_view[200, col])
    assert ground > 1.5  # the top of a 0.6-1.2 m hump
    before = move_torso(m, d, x=x, y=0.05, z=ground + threshold + 1e-3)
    assert task.torso_height(d) == pytest.approx(threshold + 1e-3, abs=1e-6)
    assert task.step(m, d, before, DT)[1] is False
    move_torso(m, d, z=ground + threshold - 1e-3)  # 0.7 m above z = 1, yet fallen
    assert task.step(m, d, before, DT)[2]["termination"] == "fall"
    move_torso(m, d, x=1.0, y=-19.0, z=1 + TORSO_Z)
    assert task.step(m, d, before, DT)[2]["termination"] == "edge"
    move_torso(m, d, y=18.9)
    assert task.step(m, d, before, DT)[1] is False
    # Past the course end the ground is a gap (read as 0, as the reference clamps it).
    move_torso(m, d, x=120.0, y=0.0, z=0.5)
    assert task.torso_height(d) == pytest.approx(0.5)


def test_vt_height_map_sees_the_course_ahead():
    task, m, d, hump = vt_with_hump()
    x_hump = task.x_start + (hump.start + hump.end) / 20
    x = x_hump - 3.95  # the hump's top is 4 m ahead, in the cell of the last sample
    move_torso(m, d, x=x, y=0.0, z=1 + TORSO_Z, yaw=0.0)
    value = task.grid.value
    hm = task.height_map(d).reshape(47, 30)
    mid = list(task.sampler.y_offsets).index(0)
    assert hm[mid, -1] == pytest.approx(value(x + 4.0, 0.0) - value(x, 0.0), abs=1e-6)
    assert hm[mid, -1] > 0.5
    assert hm[mid, 0] == pytest.approx(value(x - 1.0, 0.0) - value(x, 0.0), abs=1e-6)
    # Facing backwards, "4 m ahead" is 4 m towards -x and "1 m behind" is towards the hump.
    move_torso(m, d, yaw=math.pi)
    hm = task.height_map(d).reshape(47, 30)
    assert hm[mid, -1] == pytest.approx(value(x - 4.0, 0.0) - value(x, 0.0), abs=1e-6)
    assert hm[mid, 0] == pytest.approx(value(x + 1.0, 0.0) - value(x, 0.0), abs=1e-6)


def _course_stats(seed):
    cfg = task_config("vt")
    return generate_corridor(cfg, np.random.default_rng(seed))


def test_vt_course_statistics():
    kinds = set()
    for seed in range(12):
        course = _course_stats(seed)
        h = course.heights
        assert h.shape == (400, 1100)
        assert np.all(h[:, :60] == 1.0)  # 6 m start flat at the ground height
        assert h.min() >= 1.0 and h.max() <= 2.2 + 1e-9
        segs = course.segments
        assert segs[0].start == 0 and segs[-1].end == 1100
        assert all(a.end == b.start for a, b in zip(segs, segs[1:], strict=False))
        for i, s in enumerate(segs):
            cells = s.end - s.start
            part = h[:, s.start : s.end]
            kinds.add(s.kind)
            if s.kind == "flat" and i > 0:
                assert cells in (20, 40, 60) or s.end == 1100  # 2/4/6 m, the last truncated
                assert np.all(part == 1.0)
            elif s.kind == "curve_slope":
                assert cells in (80, 160)
                assert s.params["height"] in range_values((0.6, 1.2, 0.1))
                assert part.max() == pytest.approx(1 + s.params["height"], abs=2e-3)
                assert np.all(part == part[:1])  # the same in every row
            elif s.kind == "steps":
                assert cells in (240, 320)
                levels = np.unique(part)
                np.testing.assert_allclose(levels, [1.0, 1.2, 1.4, 1.6])
                assert np.count_nonzero(part[0] == 1.6) == 2 * cells // 8  # top step twice as long
            elif s.kind == "rugged_square":
                assert cells in (80, 160)
                for r0, r1, f, clip in s.params["bands"]:
                    assert 10 <= r1 - r0 <= 19 or r1 == 400
                    assert f in (10, 15) and clip in (0.2, 0.3)
                    assert part[r0:r1].max() == pytest.approx(1 + clip)
                    assert np.all(part[r0:r1] == part[r0])
        # Every non-start flat is followed by a non-flat segment, except when one was skipped.
        assert all(s.kind in ("flat", "curve_slope", "steps", "rugged_square") for s in segs)
    assert kinds == {"flat", "curve_slope", "steps", "rugged_square"}


def test_vt_reset_gives_a_new_course_reproducibly():
    task, m, d = built("vt")
    task.reset(m, d, np.random.default_rng(11), STAND)
    a = task.grid.data.copy()
    task.reset(m, d, np.random.default_rng(12), STAND)
    b = task.grid.data.copy()
    task.reset(m, d, np.random.default_rng(11), STAND)
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(task.grid.data, a)
    np.testing.assert_array_equal(_course_stats(5).heights, _course_stats(5).heights)


def test_obstacle_placement_rules():
    cfg = task_config("obstacles")
    sizes = set()
    for seed in range(5):
        layout = place_obstacles(cfg, np.random.default_rng(seed), 400, 1000)
        assert layout.placed.sum() == 50
        occupied = np.zeros((400, 1000), int)
        for (r, c), (hw, hl) in zip(layout.centre, layout.half, strict=True):
            sizes.update((hw, hl))
            assert 5 <= hw <= 10 and 5 <= hl <= 10
            assert r - hw >= 0 and r + hw <= 400  # inside the corridor, no y buffer
            assert c - hl >= 60 and c + hl <= 940  # 6 m x buffer at each end
            occupied[r - hw : r + hw, c - hl : c + hl] += 1
        assert occupied.max() == 1  # no overlaps
    assert sizes == set(range(5, 11))


def test_obstacle_task_boxes_height_matrix_and_resampling():
    task, m, d = episode("obstacles", seed=2)
    o = task.obstacles
    grid = task.grid.interior_view
    pos, half = o["pos"], o["half_size"]
    assert np.all(pos[:, 2] == pytest.approx(3.1)) and np.all(half[:, 2] == 2.0)
    assert np.all(pos[:, 0] - half[:, 0] >= 3 - 1e-9) and np.all(
        pos[:, 0] + half[:, 0] <= 91 + 1e-9
    )
    assert np.all(np.abs(pos[:, 1]) + half[:, 1] <= 20 + 1e-9)
    # Boxes pairwise disjoint in the plane (touching allowed).
    lo, hi = pos[:, :2] - half[:, :2], pos[:, :2] + half[:, :2]
    overlap = (np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None]) > 1e-9).all(-1)
    assert overlap.sum() == 50  # only each box with itself
    # Cells under boxes read 3 (half height + ground), the rest of the corridor 1.
    under = grid == 3.0
    assert under.sum() == int(round((4 * half[:, 0] * half[:, 1]).sum() * 100))
    assert np.all(grid[~under] == 1.0)
    assert task.grid.value(-3.5, 0) == 4.0 and task.grid.value(98.5, 0) == -10.0
    # The height map shows a box as +2 relative to the ground.
    i = 0
    move_torso(m, d, x=pos[i, 0] - half[i, 0] - 0.55, y=pos[i, 1], z=1 + TORSO_Z, yaw=0.0)
    hm = task.height_map(d).reshape(47, 30)
    assert hm[list(task.sampler.y_offsets).index(0), list(task.sampler.x_offsets).index(10)] == 2.0
    # reset clears the old boxes from the matrix and places new ones.
    task.reset(m, d, np.random.default_rng(3), STAND)
    assert not np.allclose(task.obstacles["pos"], pos)
    assert (task.grid.interior_view == 3.0).sum() == int(
        round(
            (4 * task.obstacles["half_size"][:, 0] * task.obstacles["half_size"][:, 1]).sum() * 100
        )
    )
    # Edge and fall rules as on VT (ratio 0.5).
    before = move_torso(m, d, x=1.0, y=19.2, z=1 + TORSO_Z)
    assert task.step(m, d, before, DT)[2]["termination"] == "edge"
    move_torso(m, d, y=0.0, z=1 + STAND * 0.5 - 1e-3)
    assert task.step(m, d, before, DT)[2]["termination"] == "fall"


@pytest.mark.parametrize("name", TASK_NAMES)
def test_every_task_steps_cleanly_from_its_start(name):
    task, m, d = episode(name)
    t = m.body("torso/0").id
    before = d.xpos[t].copy()
    mujoco.mj_step(m, d, nstep=4)
    reward, terminated, info = task.step(m, d, before, DT)
    assert not terminated and np.isfinite(reward)
    assert set(info) >= {"x_pos", "x_vel", "metric", "termination"}


def test_one_task_registry_for_env_presets_and_training():
    """Every alias of the registry resolves the same everywhere a task is named: the presets
    and the training config take the registry's names, not lists of their own."""
    from modumorph.envs.tasks import TASK_ALIASES, TASK_NAMES, resolve_task
    from modumorph.policies import presets
    from modumorph.runs.train_config import resolve_train_config

    assert presets.TASKS == TASK_NAMES and presets.resolve_task is resolve_task
    for alias, name in TASK_ALIASES.items():
        assert resolve_task(alias.upper()) == name
        assert resolve_train_config("smoke", {"task": alias}).task == name
    with pytest.raises(ConfigError, match="unknown task 'fx'; did you mean"):
        resolve_task("fx")


def test_height_map_length_has_one_source():
    from modumorph.envs import tasks
    from modumorph.envs.heightmap import HeightMapSampler
    from modumorph.policies.policy_config import HEIGHT_MAP_DIM, HeightMapConfig

    assert HEIGHT_MAP_DIM == tasks.HEIGHT_MAP_DIM == HeightMapSampler().size == 47 * 30
    assert HeightMapConfig().input_dim == HEIGHT_MAP_DIM
    assert tasks.observation_space(4, height_map=True)["height_map"].shape == (HEIGHT_MAP_DIM,)


def test_task_config_holds_only_what_the_tasks_read():
    """Falls are the env's switch (EnvConfig.terminate_on_fall); fields that no code read
    (the published file names, model sizes, seeds) are gone, so setting one is an error."""
    for field in ("terminate_on_fall", "rng_seed", "decoder_dims", "ext_mix", "keys_to_keep"):
        with pytest.raises(ConfigError, match=f"unknown task config field '{field}'"):
            task_config("ft", **{field: 1})


def test_every_reader_of_a_task_takes_it_from_its_spec():
    """The env, the presets, the training config, the evaluation and the comparison tables
    read one TaskSpec per task: its terms, observation extras, decoder fields, KL thresholds,
    budget, fall rule and label."""
    from modumorph.envs.tasks import TASKS, observation_space
    from modumorph.evaluation.compare import TASK_LABELS
    from modumorph.evaluation.zero_shot import EvalProtocol
    from modumorph.policies.presets import METHODS, make_config
    from modumorph.runs.train_config import kl_threshold, resolve_train_config

    assert TASK_NAMES == tuple(TASKS) and len(TASKS) == 5
    for name, spec in TASKS.items():
        assert spec.description and "\n" not in spec.description
        cfg = task_config(name)
        assert all(getattr(cfg, k) == v for k, v in spec.terms.items())
        task = make_task(name)
        assert type(task) is spec.rules and task.uses_height_map == spec.height_map
        assert ("height_map" in observation_space(4, spec.height_map).spaces) == spec.height_map
        policy = make_config("modumorph", name)
        assert (policy.height_map is not None) == spec.height_map
        assert policy.decoder_dims == (spec.decoder_dims or make_config("modumorph").decoder_dims)
        assert {m: kl_threshold(m, name) for m in METHODS} == spec.kl_threshold
        assert resolve_train_config("paper", {"task": name}).total_steps == spec.paper_steps
        assert EvalProtocol().ends_on_fall(name) == (not spec.eval_falls_waived)
        assert TASK_LABELS[name] == spec.label
    assert [n for n, s in TASKS.items() if s.height_map] == ["vt", "obstacles"]
