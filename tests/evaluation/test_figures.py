"""Figures: every file written (PNG + PDF), PNGs decode at the expected size, panel counts,
attention rows of a real FA model sum to 1, action correlation and synergy are well formed.

Runs are built directly (config.yaml + a checkpoint of freshly initialised weights +
metrics.csv), which is what the figures read, in well under a second; ``make_run`` is shared
with the video and report tests.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from modumorph.errors import ModumorphError
from modumorph.evaluation import analysis, figures

STEPS = 12


# -- shared helpers (also imported by test_video / test_report) --------------------------------
def make_robots(root: Path, count: int = 2, seed: int = 1) -> list[Path]:
    from modumorph.robots.generate import generate_suite

    return generate_suite(root, count=count, seed=seed)


def make_run(
    root: Path,
    robots: str | Path,
    method: str = "modumorph",
    seed: int = 0,
    task: str = "ft",
    total_steps: int = 256,
    returns: list[float] | None = None,
    **policy: object,
) -> Path:
    """A run directory as the trainer leaves it: config, checkpoint, metrics.csv."""
    import torch

    from modumorph.policies.actor_critic import ActorCritic
    from modumorph.policies.normalize import ObsNormalizer
    from modumorph.runs.checkpoint import save_checkpoint
    from modumorph.runs.train_config import resolve_train_config
    from modumorph.typed_config import save_yaml

    layer = {"robots": str(robots), "method": method, "seed": seed, "task": task,
             "total_steps": total_steps, "policy": dict(policy)}  # fmt: skip
    cfg = resolve_train_config("smoke", layer)
    root.mkdir(parents=True, exist_ok=True)
    save_yaml(cfg, root / "config.yaml")
    torch.manual_seed(seed)
    model = ActorCritic(cfg.policy)
    norm = ObsNormalizer(cfg.num_tokens, cfg.policy.obs_dim)
    names = [Path(robots).stem] if str(robots).endswith(".xml") else []
    save_checkpoint(
        {"iteration": 2, "env_steps": 256, "method": cfg.method, "task": cfg.task,
         "robots": names, "model": model.state_dict(), "obs_norm": norm.state_dict()},
        root / "checkpoint.pt",
    )  # fmt: skip
    ys = returns if returns is not None else [10.0 * i + seed for i in range(8)]
    with open(root / "metrics.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["iteration", "env_steps", "mean_return", "mean_length"])
        for i, y in enumerate(ys):
            w.writerow([i + 1, 128 * (i + 1), "" if y is None else y, 20.0])
    return root


def check_figure(fig: figures.FigurePaths, size: tuple[int, int] | None = None) -> None:
    for path in (fig.png, fig.pdf):
        assert path.is_file() and path.stat().st_size > 0, path
    assert fig.pdf.read_bytes()[:5] == b"%PDF-"
    with Image.open(fig.png) as im:
        im.load()
        assert im.format == "PNG"
        if size is not None:
            assert im.size == size


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> list[Path]:
    return make_robots(tmp_path_factory.mktemp("robots"))


@pytest.fixture(scope="module")
def fa_run(tmp_path_factory, suite) -> analysis.LoadedRun:
    root = tmp_path_factory.mktemp("runs") / "fa"
    return analysis.load_run(make_run(root, suite[0].parent.parent, num_layers=2))


# -- training curves -----------------------------------------------------------------------------
def test_training_curves_seeds_methods_and_sr_levels(tmp_path, suite):
    suite_dir = suite[0].parent.parent
    runs = [make_run(tmp_path / f"{m}-{s}", suite_dir, method=m, seed=s)
            for m in ("modumorph", "metamorph-star") for s in (0, 1)]  # fmt: skip
    sr = make_run(tmp_path / "sr", suite[0], method="mlp", total_steps=1_000_000)
    sr10 = make_run(tmp_path / "sr10", suite[0], method="mlp", total_steps=10_000_000)
    curves = [figures.read_curve(r) for r in [*runs, sr, sr10]]
    assert [c.sr_kind for c in curves[-2:]] == ["sr-fair", "sr-10m"]
    assert curves[0].final_level() == pytest.approx(70.0)
    fig = figures.plot_training_curves(curves, tmp_path / "out" / "curves")
    check_figure(fig, (600, 456))  # 5.0 x 3.8 in at 120 dpi
    assert fig.panels == 1
    # the explicit SR options and a second task give a second panel
    other = make_run(tmp_path / "vt", suite_dir, task="vt")
    fig2 = figures.plot_training_curves(
        [figures.read_curve(other), *curves[:2]], tmp_path / "out" / "two.png",
        sr_fair=[curves[-2]],
    )  # fmt: skip
    assert fig2.panels == 2 and fig2.png.name == "two.png"
    check_figure(fig2)


def test_training_curves_have_one_title_a_panel_and_steps_in_millions(tmp_path, suite):
    suite_dir = suite[0].parent.parent
    curve = figures.read_curve(make_run(tmp_path / "r", suite_dir))
    one = figures.training_curves_figure([curve], title="ft: 5,000,000 steps per run")
    (ax,) = one.axes
    assert ax.get_title() == "" and one.get_suptitle() == "ft: 5,000,000 steps per run"
    assert ax.get_xlabel() == "environment steps (millions)"
    assert max(ax.get_lines()[0].get_xdata()) == pytest.approx(curve.env_steps.max() / 1e6)
    # a title that does not name the task gets it; without a title the panel keeps it
    named = figures.training_curves_figure([curve], title="run a: training curve")
    assert named.get_suptitle() == "run a: training curve (ft)"
    assert figures.training_curves_figure([curve]).axes[0].get_title() == "ft"
    other = figures.read_curve(make_run(tmp_path / "vt", suite_dir, task="vt"))
    two = figures.training_curves_figure([curve, other], title="two tasks")
    assert [a.get_title() for a in two.axes] == ["ft", "vt"]
    assert two.get_suptitle() == "two tasks"


def test_seed_band_mean_and_std_on_common_grid():
    a = figures.RunCurve("a", "fa", "ft", 1, False, np.array([0.0, 10.0]), np.array([0.0, 10.0]))
    b = figures.RunCurve("b", "fa", "ft", 1, False, np.array([0.0, 5.0, 10.0]),
                         np.array([2.0, math.nan, 12.0]))  # fmt: skip
    x, mean, std = figures.seed_band([a, b], points=3)
    np.testing.assert_allclose(x, [0, 5, 10])
    np.testing.assert_allclose(mean, [1, 6, 11])
    np.testing.assert_allclose(std, [1, 1, 1])


def test_curve_of_a_run_without_metrics_is_a_one_line_error(tmp_path, suite):
    run = make_run(tmp_path / "r", suite[0].parent.parent)
    (run / "metrics.csv").unlink()
    with pytest.raises(ModumorphError, match="no metrics.csv") as exc:
        figures.read_curve(run)
    assert "\n" not in str(exc.value)


# -- variants grid -------------------------------------------------------------------------------
def test_learning_progress_reads_length_falls_and_wall_clock(tmp_path, suite):
    run = make_run(tmp_path / "walk", suite[0].parent.parent)
    with open(run / "metrics.csv", "w", newline="") as fh:  # the columns the trainer logs
        w = csv.writer(fh)
        w.writerow(["iteration", "env_steps", "mean_return", "mean_length", "fall_fraction",
                    "steps_per_s"])  # fmt: skip
        w.writerow([1, 100, 1.0, 50.0, 1.0, 50.0])
        w.writerow([2, 200, "", "", "", 100.0])  # no episode ended
        w.writerow([3, 300, 9.0, 900.0, 0.25, 25.0])
    curve = figures.read_curve(run)
    np.testing.assert_allclose(curve.wall_s, [2.0, 3.0, 7.0])  # 100/50, +100/100, +100/25
    np.testing.assert_allclose(curve.fall_fraction, [1.0, np.nan, 0.25])
    np.testing.assert_allclose(curve.mean_length, [50.0, np.nan, 900.0])
    old = figures.read_curve(make_run(tmp_path / "old", suite[0].parent.parent))
    assert np.isnan(old.fall_fraction).all() and np.isnan(old.wall_s).all()  # older logs
    fig = figures.plot_learning_progress({"walk": curve, "old": old}, tmp_path / "progress")
    check_figure(fig)
    assert fig.panels == 6
    with pytest.raises(ModumorphError, match="no runs"):
        figures.plot_learning_progress({}, tmp_path / "none")


def test_variants_grid_one_row_and_rows_per_task(tmp_path):
    scores = {m: {p: [100.0 + i, 120.0 + i, 90.0] for i, p in enumerate(figures.VARIANT_PARAMETERS)}
              for m in ("metamorph-star", "modumorph")}  # fmt: skip
    scores["fa"] = {"armature": [50.0]}  # missing parameters leave empty bars, not an error
    fig = figures.plot_variants_grid(scores, tmp_path / "grid")
    check_figure(fig)
    assert fig.panels == 6
    by_task = {"ft": scores, "vt": {"modumorph": {"gear": [1.0, 2.0], "extra": [3.0]}}}
    fig2 = figures.plot_variants_grid(by_task, tmp_path / "grid2")
    assert fig2.panels == 2 * 7  # the six parameters plus "extra"
    check_figure(fig2)
    for bad in ({}, {"modumorph": [1, 2]}, {"modumorph": {"gear": "high"}}):
        with pytest.raises(ModumorphError):
            figures.plot_variants_grid(bad, tmp_path / "bad")


# -- attention -----------------------------------------------------------------------------------
def test_fa_attention_maps_rows_sum_to_one_over_real_tokens(tmp_path, fa_run, suite):
    from modumorph.robots.morphology import load_morphology

    morph = load_morphology(suite[1])
    ro = analysis.record_trajectory(fa_run, suite[1], steps=3, seed=0)
    maps = analysis.attention_maps(ro)
    n = morph.num_tokens
    assert maps.fixed and maps.weights.shape == (2, 2, n, n)
    assert maps.limb_names == [limb.name for limb in morph.limbs]
    np.testing.assert_allclose(maps.weights.sum(-1), 1.0, atol=1e-5)
    assert (maps.weights >= 0).all()
    fig = figures.plot_attention(maps, tmp_path / "attention")
    check_figure(fig)
    assert fig.panels == maps.layers * maps.heads == 4


def test_fa_attention_does_not_depend_on_the_state(fa_run, suite):
    a = analysis.record_trajectory(fa_run, suite[1], steps=1, seed=0).attention
    b = analysis.record_trajectory(fa_run, suite[1], steps=1, seed=7).attention
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_non_fa_attention_is_the_first_observation_and_mlp_has_none(tmp_path, suite):
    mm = analysis.load_run(
        make_run(tmp_path / "mm", suite[0].parent.parent, method="metamorph-star")
    )
    ro = analysis.record_trajectory(mm, suite[0], steps=2)
    maps = analysis.attention_maps(ro)
    assert not maps.fixed
    np.testing.assert_allclose(maps.weights.sum(-1), 1.0, atol=1e-5)
    fig = figures.plot_attention(maps, tmp_path / "mm_attention")
    assert fig.panels == 1 * 2
    check_figure(fig)
    mlp = analysis.load_run(make_run(tmp_path / "mlp", suite[0], method="mlp"))
    ro = analysis.record_trajectory(mlp, suite[0], steps=2)
    with pytest.raises(ModumorphError, match="no attention"):
        analysis.attention_maps(ro)


# -- action correlation --------------------------------------------------------------------------
def test_action_correlation_matrix_and_synergy(tmp_path, fa_run, suite):
    from modumorph.robots.morphology import load_morphology

    ro = analysis.record_trajectory(fa_run, suite[1], steps=STEPS * 3, seed=1)
    corr = analysis.action_correlation(ro)
    dof = load_morphology(suite[1]).dof
    assert corr.matrix.shape == (dof, dof) and len(corr.joint_names) == dof
    np.testing.assert_allclose(corr.matrix, corr.matrix.T)
    np.testing.assert_allclose(np.diag(corr.matrix), 1.0)
    assert np.all(np.abs(corr.matrix) <= 1.0)
    assert 0.0 <= corr.synergy <= 1.0
    fig = figures.plot_action_correlation(corr, tmp_path / "corr")
    check_figure(fig)
    result = analysis.suite_synergy(fa_run, suite, steps=STEPS)
    assert set(result.per_robot) == {p.stem for p in suite}
    assert 0.0 <= result.mean <= 1.0


def test_correlation_edge_cases():
    t = np.linspace(0, 6, 50)
    x = np.stack([np.sin(t), 2 * np.sin(t) + 1, -np.sin(t), np.zeros_like(t)], axis=1)
    c = analysis.correlation_matrix(x)
    np.testing.assert_allclose(c[:3, :3], [[1, 1, -1], [1, 1, -1], [-1, -1, 1]], atol=1e-12)
    np.testing.assert_allclose(c[3], [0, 0, 0, 1])  # a constant control: 0 off the diagonal
    assert analysis.synergy(c) == pytest.approx(6 / 12)
    assert analysis.synergy(np.eye(3)) == 0.0
    assert math.isnan(analysis.synergy(np.eye(1)))
    with pytest.raises(ModumorphError):
        analysis.correlation_matrix(x[:1])


def test_correlation_on_a_real_unimal_robot(fa_run, f1_path):
    from modumorph.robots.morphology import load_morphology

    ro = analysis.record_trajectory(fa_run, f1_path, steps=STEPS)
    corr = analysis.action_correlation(ro)
    assert corr.matrix.shape == (load_morphology(f1_path).dof,) * 2 == (10, 10)
    assert 0.0 <= corr.synergy <= 1.0


# -- per-robot returns ---------------------------------------------------------------------------
def test_robot_returns_bar_chart(tmp_path):
    fig = figures.plot_robot_returns({"b": 2.0, "a": 5.0, "c": float("nan"), "d": -1.0},
                                     tmp_path / "returns")  # fmt: skip
    check_figure(fig)
    with pytest.raises(ModumorphError):
        figures.plot_robot_returns({"a": float("nan")}, tmp_path / "none")


def test_importing_figures_imports_neither_torch_nor_mujoco():
    import subprocess
    import sys

    code = (
        "import sys; import modumorph.evaluation.figures; "
        "print('mujoco' in sys.modules, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
