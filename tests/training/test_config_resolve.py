"""``resolve_run``: a run's layers in their order, and its refusals before anything is written."""

from __future__ import annotations

import pytest

from modumorph.errors import ModumorphError
from modumorph.robots.generate import generate_suite
from modumorph.runs.resolve import resolve_run
from modumorph.runs.run_dir import RunDir
from modumorph.runs.train_config import resolve_train_config


@pytest.fixture(scope="module")
def suites(tmp_path_factory):
    """A 2-robot training suite with a sibling test split, and a 1-robot suite."""
    root = tmp_path_factory.mktemp("suites")
    generate_suite(root / "two" / "train", count=2, seed=3)
    generate_suite(root / "two" / "test", count=1, seed=4)
    generate_suite(root / "one", count=1, seed=5)
    return root


def test_later_layers_win_preset_file_flags_overrides(tmp_path):
    file = tmp_path / "c.yaml"
    file.write_text("seed: 1\ntotal_steps: 512\nworkers: 0\nppo:\n  epochs: 1\n")
    plan = resolve_run("smoke", config_file=file, flags={"seed": 2, "total_steps": 1024},
                       overrides=["seed=3", "ppo.lr=1e-4"], dry_run=True)  # fmt: skip
    cfg = plan.config
    assert (cfg.seed, cfg.total_steps, cfg.workers, cfg.ppo.epochs) == (3, 1024, 0, 1)
    assert cfg.ppo.lr == pytest.approx(1e-4) and cfg.ppo.num_envs == 2  # the smoke preset's
    assert plan.suite is None and plan.resume is None  # a dry run checks no suite
    assert resolve_run(dry_run=True).config == resolve_train_config("cpu")  # the default


def test_a_new_run_is_checked_and_knows_its_evaluation_suite(suites, tmp_path):
    plan = resolve_run("smoke", flags={"robots": str(suites / "two" / "train")},
                       out=tmp_path / "run")  # fmt: skip
    assert len(plan.suite) == 2 and plan.eval_suite == str(suites / "two" / "test")
    assert not (tmp_path / "run").exists()  # nothing is written while resolving
    with pytest.raises(ModumorphError, match=r"^--out RUN_DIR is required"):
        resolve_run("smoke", flags={"robots": str(suites / "two" / "train")})
    with pytest.raises(ModumorphError, match="5 limb tokens but the model takes 2"):
        resolve_run("smoke", flags={"robots": str(suites / "two" / "train")},
                    overrides=["num_tokens=2"], out=tmp_path / "run")  # fmt: skip


def test_single_robot_budget_method_and_suite(suites, tmp_path):
    one = resolve_run("smoke", flags={"robots": str(suites / "one")}, single_robot="sr-fair",
                      out=tmp_path / "run")  # fmt: skip
    assert (one.config.total_steps, one.config.method) == (1_000_000, "mlp")
    named = resolve_run("smoke", flags={"method": "fa"}, single_robot="sr-10m", dry_run=True)
    assert (named.config.total_steps, named.config.method) == (10_000_000, "fa")
    assert resolve_run("smoke", single_robot="sr-10m", overrides=["total_steps=64"],
                       dry_run=True).config.total_steps == 64  # fmt: skip
    with pytest.raises(ModumorphError, match="^--single-robot needs one robot, the suite has 2$"):
        resolve_run("smoke", flags={"robots": str(suites / "two" / "train")},
                    single_robot="sr-fair", out=tmp_path / "run")  # fmt: skip


def test_a_resume_takes_its_saved_config_and_refuses_what_would_change_it(suites, tmp_path):
    saved = resolve_train_config("smoke", {"robots": str(suites / "two" / "train"),
                                           "deterministic": True})  # fmt: skip
    RunDir.create(tmp_path / "run", saved).close()
    plan = resolve_run(resume=tmp_path / "run", overrides=["workers=0"])
    assert plan.resume == tmp_path / "run" and plan.config == saved and len(plan.suite) == 2
    assert resolve_run(resume=tmp_path / "run", overrides=["device=cpu"]).config.device == "cpu"
    allowed = ("only device=..., workers=..., torch_threads=..., keep_freed_memory=..., "
               "dist_timeout_s=..., --no-eval and --no-progress may be given")  # fmt: skip
    for kwargs, got in (({"preset": "cpu"}, "--preset"), ({"out": "x"}, "--out"),
                        ({"config_file": "c.yaml", "dry_run": True}, "--config, --dry-run"),
                        ({"flags": {"total_steps": 5}, "overrides": ["seed=3"]},
                         "seed, total_steps")):  # fmt: skip
        with pytest.raises(ModumorphError) as err:
            resolve_run(resume=tmp_path / "run", **kwargs)
        assert str(err.value) == (f"--resume continues a run with its saved config; {allowed} "
                                  f"(got {got})")  # fmt: skip
    with pytest.raises(ModumorphError, match=r"torch_threads=3 would break the bitwise resume "
                       r"of this deterministic run \(it ran with torch_threads=1\)"):  # fmt: skip
        resolve_run(resume=tmp_path / "run", overrides=["torch_threads=3"])
    with pytest.raises(ModumorphError, match="not a run directory"):
        resolve_run(resume=tmp_path / "nothing")
