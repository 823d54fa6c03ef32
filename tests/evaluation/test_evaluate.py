"""Evaluation: exact counts and aggregates, resume, reproducibility, a real run, bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from modumorph.cli import main
from modumorph.errors import ModumorphError
from modumorph.evaluation import zero_shot
from modumorph.evaluation.evaluate import (
    PROGRESS,
    RETURNS_CSV,
    RETURNS_JSON,
    ROBOTS_CSV,
    evaluate_to,
    read_evaluation,
)
from modumorph.evaluation.loading import load_run_policy
from modumorph.evaluation.zero_shot import EvalProtocol, RobotResult, make_protocol, robot_tokens
from modumorph.robots.generate import generate_suite
from modumorph.robots.suites import open_suite
from tests.evaluation import ScriptedPolicy, dummy_factory, fake_run, identity_normalizer

NAMES = ("r0", "r1", "r2", "r3")
HEADER = {"name": "t", "method": "scripted", "task": "dummy", "checkpoint": {}, "suite": "x"}
FILES = (RETURNS_JSON, RETURNS_CSV, ROBOTS_CSV, PROGRESS)


def _evaluate(directory, protocol, workers=0, jitter=0.0, mean=0.0, progress=None):
    return evaluate_to(directory, HEADER, ScriptedPolicy(mean), identity_normalizer(),
                       dummy_factory(length=4, jitter=jitter), NAMES, protocol, workers,
                       progress=progress)  # fmt: skip


def _files(directory: Path) -> dict[str, bytes]:
    return {name: (directory / name).read_bytes() for name in FILES}


class Recorder:
    def __init__(self, stop_after: int | None = None):
        self.started_with: list[str] = []
        self.evaluated: list[str] = []
        self.stop_after = stop_after

    def start(self, ev) -> None:
        self.started_with = sorted(ev.results)

    def robot(self, done, total, result) -> None:
        self.evaluated.append(result.name)
        if self.stop_after is not None and len(self.evaluated) == self.stop_after:
            raise KeyboardInterrupt


def test_counts_and_aggregates_are_exact(tmp_path):
    # 5 episodes in blocks of 2: two full blocks and one partial one per robot
    protocol = EvalProtocol(episodes=5, deterministic=True, envs_per_robot=2, name="paper")
    ev = _evaluate(tmp_path, protocol)
    expected = {n: 4.0 * (i + 1) for i, n in enumerate(NAMES)}
    data = read_evaluation(tmp_path)
    assert data["complete"] and data["num_robots"] == data["num_evaluated"] == 4
    for name, value in expected.items():
        robot = data["robots"][name]
        assert robot["returns"] == [value] * 5 and robot["lengths"] == [4] * 5
        assert robot["mean"] == value and robot["std"] == 0.0
    assert data["suite_mean"] == ev.suite_mean == np.mean(list(expected.values())) == 10.0
    assert data["protocol"]["deterministic"] is True and data["protocol"]["episodes"] == 5
    rows = list(csv.DictReader((tmp_path / RETURNS_CSV).open()))
    assert len(rows) == 4 * 5 and {r["episode"] for r in rows} == {str(k) for k in range(5)}
    assert all(float(r["return"]) == expected[r["robot"]] for r in rows)
    summary = list(csv.DictReader((tmp_path / ROBOTS_CSV).open()))
    assert [r["robot"] for r in summary] == list(NAMES)
    assert [float(r["mean"]) for r in summary] == list(expected.values())


def test_action_mean_and_noise_reach_the_env(tmp_path):
    det = _evaluate(tmp_path / "d", EvalProtocol(episodes=3, deterministic=True), mean=0.25)
    assert det.results["r0"].returns == [4 * 1.25] * 3  # a[1, 0] = mean on every step
    sampled = _evaluate(tmp_path / "s", EvalProtocol(episodes=3), mean=0.25)
    returns = sampled.results["r0"].returns
    assert len(set(returns)) == 3 and all(r != 5.0 for r in returns)


def test_resume_evaluates_only_missing_robots_and_equals_a_fresh_run(tmp_path):
    protocol = make_protocol("published", episodes=3)
    _evaluate(tmp_path / "fresh", protocol, jitter=1.0)
    part = tmp_path / "resumed"
    first = Recorder(stop_after=2)
    with pytest.raises(KeyboardInterrupt):
        _evaluate(part, protocol, jitter=1.0, progress=first)
    assert first.evaluated == ["r0", "r1"]
    partial = read_evaluation(part)
    assert not partial["complete"] and sorted(partial["robots"]) == ["r0", "r1"]
    with open(part / PROGRESS, "ab") as fh:  # a kill in the middle of writing a line
        fh.write(b'{"robot": "r2", "returns": [1.0')
    second = Recorder()
    _evaluate(part, protocol, jitter=1.0, progress=second)
    assert second.started_with == ["r0", "r1"] and second.evaluated == ["r2", "r3"]
    assert _files(part) == _files(tmp_path / "fresh")


def test_same_seed_gives_identical_files_whatever_the_workers(tmp_path):
    protocol = make_protocol("paper", episodes=3, seed=7)
    _evaluate(tmp_path / "a", protocol, jitter=1.0)
    _evaluate(tmp_path / "b", protocol, jitter=1.0)
    _evaluate(tmp_path / "c", protocol, workers=2, jitter=1.0)
    assert _files(tmp_path / "a") == _files(tmp_path / "b") == _files(tmp_path / "c")
    other = _evaluate(tmp_path / "d", make_protocol("paper", episodes=3, seed=8), jitter=1.0)
    assert other.results["r0"].returns != read_evaluation(tmp_path / "a")["robots"]["r0"]["returns"]
    # a robot's returns do not depend on the other robots evaluated with it
    alone = evaluate_to(tmp_path / "e", HEADER, ScriptedPolicy(), identity_normalizer(),
                        dummy_factory(jitter=1.0), ["r2"], protocol, env_names=NAMES)  # fmt: skip
    assert alone.results["r2"].returns == read_evaluation(tmp_path / "a")["robots"]["r2"]["returns"]


def test_an_evaluation_with_another_protocol_is_not_continued(tmp_path):
    _evaluate(tmp_path, make_protocol("paper", episodes=2))
    with pytest.raises(ModumorphError, match="another protocol"):
        _evaluate(tmp_path, make_protocol("paper", episodes=3))


def test_protocol_description_and_tag():
    p = make_protocol("paper", deterministic=True, terminate_on_fall=True)
    assert p.episodes == 64 and p.tag == "paper_det_fall"
    assert "deterministic (mean) actions" in p.describe() and "end on falls" in p.describe()
    q = make_protocol("published")
    assert q.episodes == 32 and q.block == 32 and q.tag == "published"
    assert "sampled actions" in q.describe() and "no fall termination" in q.describe()
    assert EvalProtocol.from_dict(p.to_dict()) == p
    with pytest.raises(ModumorphError, match="unknown protocol"):
        make_protocol("papr")
    # the training command's call still works
    assert isinstance(RobotResult("x", [1.0], [1]).mean, float)


# -- a real tiny run --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from modumorph.cli import main as train_main

    root = tmp_path_factory.mktemp("real")
    suite = root / "suite"
    generate_suite(suite, count=3, seed=1)
    run = root / "run"
    args = ["train", "--preset", "smoke", "--robots", str(suite), "--out", str(run),
            "--no-progress", "--no-eval", "torch_threads=1"]  # fmt: skip
    assert train_main(args) == 0
    return run, suite


def test_end_to_end_on_a_trained_run(trained, capsys):
    run, suite = trained
    loaded = load_run_policy(run)
    assert loaded.obs_norm.frozen and not loaded.policy.training
    assert loaded.robots == open_suite(suite).names and loaded.iteration == 2
    args = ["evaluate", str(run), "--robots", str(suite), "--episodes", "2", "--workers", "0",
            "--episode-steps", "100", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    folder = run / "evaluation" / "suite_paper_e2_t100"
    for name in FILES:
        assert (folder / name).is_file()
    data = read_evaluation(folder)
    assert data["complete"] and data["method"] == "modumorph" and data["task"] == "ft"
    assert data["checkpoint"] == {"iteration": 2, "env_steps": 256}
    for robot in open_suite(suite).names:
        assert len(data["robots"][robot]["returns"]) == 2
        assert data["robots"][robot]["lengths"] == [100, 100]  # no fall termination
        assert robot in out
    assert "protocol: paper: 2 episodes per robot, sampled actions, no fall termination" in out
    assert f"suite mean: {data['suite_mean']:.2f}" in out
    # rerun: nothing left to do, same table
    assert main(args) == 0
    again = capsys.readouterr().out
    assert "resuming: 3 of 3 robots already evaluated" in again
    assert again.splitlines()[-5:] == out.splitlines()[-5:]


def test_the_rollout_fast_path_evaluates_like_the_plain_path(trained):
    """Evaluation steps through ``RolloutStepper`` when the policy has it; a policy without
    it (exported, scripted) takes ``prepare``. Both give the same episodes up to float32
    rounding: the two paths do the same arithmetic in other matrix shapes, whose last bits
    may differ on another CPU or library build (and then so do the sampled actions)."""
    from modumorph.evaluation.zero_shot import suite_factory

    run, suite = trained
    loaded = load_run_policy(run)
    protocol = make_protocol("paper", episodes=2, seed=3, episode_steps=60)
    make_env, _ = suite_factory(open_suite(suite), "ft", protocol, 12)
    names = open_suite(suite).names

    class Plain:  # the same policy without the fast path
        log_std = loaded.policy.log_std
        prepare = loaded.policy.prepare
        action_mean = loaded.policy.action_mean
        eval = loaded.policy.eval

    fast = zero_shot.rollout_robots(loaded.policy, loaded.obs_norm, make_env, names, protocol)
    plain = zero_shot.rollout_robots(Plain(), loaded.obs_norm, make_env, names, protocol)
    assert [r.name for r in fast] == [r.name for r in plain] == list(names)
    for f, p in zip(fast, plain, strict=True):
        np.testing.assert_allclose(f.returns, p.returns, rtol=1e-5, atol=1e-6, err_msg=f.name)
    assert [r.lengths for r in fast] == [r.lengths for r in plain] != []


# -- bad input --------------------------------------------------------------------------------


def _one_line_error(capsys, args, match):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err, err
    return err


def test_bad_runs_give_one_line_errors(tmp_path, capsys):
    suite = tmp_path / "suite"
    generate_suite(suite, count=2, seed=3)
    no_ckpt = fake_run(tmp_path / "no_ckpt", suite, checkpoint=False)
    _one_line_error(capsys, ["evaluate", str(no_ckpt), "--robots", str(suite)], "no checkpoint")
    corrupt = fake_run(tmp_path / "corrupt", suite)
    (corrupt / "checkpoint.pt").write_bytes(b"not a checkpoint")
    _one_line_error(capsys, ["evaluate", str(corrupt), "--robots", str(suite)], "corrupt")
    other = fake_run(tmp_path / "other", suite)
    mismatched = fake_run(tmp_path / "mismatched", suite, **{"policy": {"ff_dim": 32}})
    (mismatched / "checkpoint.pt").write_bytes((other / "checkpoint.pt").read_bytes())
    _one_line_error(capsys, ["evaluate", str(mismatched), "--robots", str(suite)],
                    "weights do not match")  # fmt: skip
    _one_line_error(capsys, ["evaluate", str(tmp_path / "nothing")], "not a run directory")
    plain = tmp_path / "plain"
    (plain / "xml").mkdir(parents=True)
    _one_line_error(capsys, ["evaluate", str(other), "--variants", str(plain)],
                    "not a variants directory")  # fmt: skip


def test_robots_larger_than_the_model_fail_before_any_worker(tmp_path, capsys, monkeypatch):
    suite = tmp_path / "suite"
    generate_suite(suite, count=3, seed=5)
    opened = open_suite(suite)
    tokens = {n: robot_tokens(opened, n) for n in opened.names}
    limit = max(tokens.values()) - 1
    first = next(n for n in opened.names if tokens[n] > limit)
    run = fake_run(tmp_path / "run", suite, num_tokens=limit)

    def no_env(*args, **kwargs):
        raise AssertionError("a vector env was started")

    monkeypatch.setattr(zero_shot, "MultiRobotVectorEnv", no_env)
    err = _one_line_error(capsys, ["evaluate", str(run), "--robots", str(suite)],
                          f"robot {first} has {tokens[first]} limb tokens but the model takes "
                          f"{limit}")  # fmt: skip
    assert str(opened.xml_path(first)) in err
    assert not (run / "evaluation").exists()


def test_help_lists_the_options(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    text = capsys.readouterr().out
    for flag in ("--robots", "--variants", "--episodes", "--deterministic", "--terminate-on-fall",
                 "--protocol", "--workers", "--seed", "--out"):  # fmt: skip
        assert flag in text
    json.dumps(make_protocol().to_dict())  # JSON-safe


def test_token_counts_from_metadata_match_the_mjcf_on_real_robots():
    from modumorph.robots.morphology import load_morphology
    from tests.conftest import shared_suite

    suite = open_suite(shared_suite("test"))  # skips with a reason when ../shared is absent
    for name in suite.names[:5]:
        assert robot_tokens(suite, name) == load_morphology(suite.xml_path(name)).num_tokens
