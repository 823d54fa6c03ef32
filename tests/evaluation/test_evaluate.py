"""Evaluation: exact counts and aggregates, resume, reproducibility, a real run, bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from modumorph.commands import main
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


def test_every_protocol_that_departs_from_the_papers_64_episodes_says_so():
    assert "(the paper's is 64)" in make_protocol("published").describe()
    assert "(the paper's is 64)" in make_protocol("paper", episodes=8).describe()
    mixed = make_protocol("published", episodes=8).describe()
    assert "(the published script's is 32, the paper's 64)" in mixed
    assert "paper's is" not in make_protocol("paper").describe()
    at_64 = make_protocol("published", episodes=64).describe()
    assert "(the published script's is 32)" in at_64 and "paper's" not in at_64


# -- a real tiny run --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from modumorph.commands import main as train_main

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
    assert (
        "protocol: paper: 2 episodes per robot (the paper's is 64), sampled actions, no fall "
        "termination" in out
    )
    assert f"suite mean: {data['suite_mean']:.2f}" in out
    # rerun: nothing left to do, same table
    assert main(args) == 0
    again = capsys.readouterr().out
    assert "resuming: 3 of 3 robots already evaluated" in again
    assert again.splitlines()[-5:] == out.splitlines()[-5:]


def test_json_prints_one_object_with_the_summary(trained, capsys):
    import json

    run, suite = trained
    args = ["evaluate", str(run), "--robots", str(suite), "--episodes", "2", "--workers", "0",
            "--episode-steps", "50", "--no-progress", "--json"]  # fmt: skip
    assert main(args) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)  # stdout is the object alone
    data = read_evaluation(run / "evaluation" / "suite_paper_e2_t50")
    assert summary["suite_mean"] == pytest.approx(data["suite_mean"])
    assert summary["robot_means"] == {n: data["robots"][n]["mean"] for n in data["robots"]}
    assert set(summary["robot_means"]) == set(open_suite(suite).names)
    assert summary["protocol"] == data["protocol"] and summary["complete"] is True
    assert summary["num_robots"] == 3 and summary["task"] == "ft"
    assert "suite mean" in captured.err  # the table went to stderr


def test_the_stepper_evaluates_like_the_plain_path(trained):
    """Evaluation steps through ``RolloutStepper`` when the policy is an ``ActorCritic``; any
    other policy (exported, scripted) acts through its own ``act``. Both give the same episodes up to float32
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
        act = loaded.policy.act
        eval = loaded.policy.eval

    fast = zero_shot.evaluate_robots(loaded.policy, loaded.obs_norm, make_env, names, protocol)
    plain = zero_shot.evaluate_robots(Plain(), loaded.obs_norm, make_env, names, protocol)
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


# -- protocols per task, and what a run is evaluated on --------------------------------------

TASKS = ("ft", "incline", "exploration", "vt", "obstacles")


@pytest.mark.parametrize("name", ["paper", "published"])
def test_falls_are_waived_on_ft_and_vt_only_as_the_published_script(name, tmp_path):
    """The published script's no-fall flag reached flat and variable terrain only; incline,
    exploration and obstacles ended episodes on falls. The rule reaches the envs and is
    recorded in returns.json; ``--terminate-on-fall`` ends episodes on falls everywhere."""
    from modumorph.evaluation.zero_shot import suite_factory

    suite = tmp_path / "suite"
    generate_suite(suite, count=1, seed=2)
    waived = make_protocol(name)
    forced = make_protocol(name, terminate_on_fall=True)
    for task in TASKS:
        expected = task not in ("ft", "vt")
        assert waived.ends_on_fall(task) is expected and forced.ends_on_fall(task) is True
        make_env, _ = suite_factory(open_suite(suite), task, waived, 12)
        assert make_env.keywords["config"].terminate_on_fall is expected
        ev = evaluate_to(tmp_path / task, {**HEADER, "task": task}, ScriptedPolicy(),
                         identity_normalizer(), dummy_factory(), NAMES[:1],
                         make_protocol(name, episodes=1))  # fmt: skip
        recorded = read_evaluation(ev.path)["protocol"]
        assert recorded["ends_on_fall"] is expected and recorded["falls_waived_on"] == ["ft", "vt"]
        words = "episodes end on falls" if expected else "no fall termination"
        own = {"paper": "the paper's is 64",
               "published": "the published script's is 32, the paper's 64"}[name]  # fmt: skip
        assert recorded["description"].startswith(f"{name}: 1 episode per robot ({own}), "
                                                  f"sampled actions, {words} (published rule")  # fmt: skip
    assert (
        forced.to_dict("ft")["ends_on_fall"] is True and forced.to_dict()["falls_waived_on"] == []
    )
    env = make_env(0)  # obstacles: a fall ends the episode
    assert env.config.terminate_on_fall is True
    env.close()


def test_the_run_is_evaluated_with_its_own_torso_start_pose(tmp_path, monkeypatch):
    """A run trained with the start-pose context is evaluated with it, one trained without
    (``torso_start_pose=false``, or saved before the switch existed) without it."""
    from modumorph.evaluation import evaluate as evaluate_mod
    from modumorph.runs.train_config import config_from_saved

    suite = tmp_path / "suite"
    generate_suite(suite, count=1, seed=2)
    seen = []

    def spy(directory, header, policy, obs_norm, make_env, *args, **kwargs):
        env = make_env(0)
        seen.append(float(env.reset(seed=0)[0]["context"][0, 0]))
        env.close()

    monkeypatch.setattr(evaluate_mod, "evaluate_to", spy)
    for pose in (True, False):
        run = fake_run(tmp_path / f"run{pose}", suite, task="incline", torso_start_pose=pose)
        loaded = load_run_policy(run)
        assert loaded.config.torso_start_pose is pose
        evaluate_mod.evaluate_run(loaded, open_suite(suite), make_protocol("paper", episodes=1))
    np.testing.assert_allclose(seen, [-143.78, 0.0], atol=0.01)
    assert config_from_saved({"task": "incline"}).torso_start_pose is False  # an older run


def test_evaluate_defaults_to_the_test_split_of_the_training_suite(tmp_path, capsys):
    """Without --robots a run is evaluated on the robots held out from its own training suite
    (the sibling test/ of a train/ folder), and a run whose suite has none is told so."""
    train, test = tmp_path / "bench" / "train", tmp_path / "bench" / "test"
    generate_suite(train, count=1, seed=2)
    generate_suite(test, count=1, seed=3)
    run = fake_run(tmp_path / "run", train, eval_robots="auto")
    args = ["evaluate", str(run), "--episodes", "1", "--episode-steps", "5", "--workers", "0",
            "--no-progress"]  # fmt: skip
    assert main(args) == 0
    data = read_evaluation(run / "evaluation" / "test_paper_e1_t5")
    assert data["suite"] == str(test.resolve()) and tuple(data["robots"]) == open_suite(test).names
    capsys.readouterr()
    alone = tmp_path / "alone"
    generate_suite(alone, count=1, seed=4)
    lone_run = fake_run(tmp_path / "lone", alone, eval_robots="auto")
    _one_line_error(capsys, ["evaluate", str(lone_run)], f"trained on {alone}, which has no "
                    "test split; pass --robots DIR")  # fmt: skip


def test_a_checkpoint_with_the_normaliser_beside_the_model_is_evaluated(tmp_path):
    """Checkpoints of older versions keep the observation statistics in an 'obs_norm' entry
    beside the model; loading maps them into the policy."""
    from modumorph.runs.checkpoint import load_checkpoint, save_checkpoint

    run = fake_run(tmp_path / "run")
    state = load_checkpoint(run / "checkpoint.pt")
    model = state["model"]
    state["obs_norm"] = {k: model.pop(f"obs_norm.{k}").numpy() for k in ("mean", "var", "count")}
    state["obs_norm"]["mean"] = np.full_like(state["obs_norm"]["mean"], 0.5)
    save_checkpoint(state, run / "checkpoint.pt")
    loaded = load_run_policy(run)
    np.testing.assert_array_equal(loaded.obs_norm.rms.mean, state["obs_norm"]["mean"])
    assert loaded.obs_norm is loaded.policy.obs_norm and loaded.obs_norm.frozen
    del state["obs_norm"]  # neither layout: a one-line error naming the file
    save_checkpoint(state, run / "checkpoint.pt")
    with pytest.raises(ModumorphError, match="checkpoint.pt: not a training checkpoint"):
        load_run_policy(run)


def _copy_robot(src_suite: Path, name: str, dest_suite: Path, new_name: str, edit=None) -> None:
    for sub, ext in (("xml", ".xml"), ("metadata", ".json")):
        (dest_suite / sub).mkdir(parents=True, exist_ok=True)
        text = (src_suite / sub / f"{name}{ext}").read_text()
        if edit is not None and sub == "xml":
            text = edit(text)
        (dest_suite / sub / f"{new_name}{ext}").write_text(text)


def test_training_robots_and_duplicates_are_recorded_and_scored_apart(tmp_path, capsys):
    """A test split with a training robot and one robot in two files: returns.json says which
    files they are, the distinct-unseen mean averages the two files of one robot and leaves
    the training robot out, and one warning line says so before the first episode."""
    from modumorph.evaluation.unseen import zero_shot_means

    train, new, test = tmp_path / "train", tmp_path / "new", tmp_path / "test"
    generate_suite(train, count=2, seed=2)
    generate_suite(new, count=1, seed=3)
    _copy_robot(train, "gen-2-1", test, "a-seen")
    _copy_robot(new, "gen-3-0", test, "b-new")
    _copy_robot(new, "gen-3-0", test, "c-twin", edit=lambda t: t.replace(
        '<mujoco model="unimal">', '<mujoco model="twin">\n<!-- same body -->'))  # fmt: skip
    _copy_robot(train, "gen-2-0", test, "d-new", edit=lambda t: t.replace('gear="', 'gear="1'))
    run = fake_run(tmp_path / "run", train)
    args = ["evaluate", str(run), "--robots", str(test), "--episodes", "1", "--episode-steps",
            "5", "--workers", "0", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    captured = capsys.readouterr()
    warnings = [line for line in captured.err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and warnings[0].startswith(
        "modumorph: warning: 1 of the 4 evaluation files are training robots (of "
    )
    assert " and 1 repeat another file's robot; " in warnings[0]
    data = read_evaluation(run / "evaluation" / "test_paper_e1_t5")
    robots = data["robots"]
    assert {n: (r["duplicate_of"], r["in_training"]) for n, r in robots.items()} == {
        "a-seen": (None, ["gen-2-1"]), "b-new": (None, []), "c-twin": ("b-new", []),
        "d-new": (None, []),
    }  # fmt: skip
    means = {n: r["mean"] for n, r in robots.items()}
    unseen = np.mean([np.mean([means["b-new"], means["c-twin"]]), means["d-new"]])
    assert data["suite_mean"] == pytest.approx(np.mean(list(means.values())))
    assert data["suite_mean_distinct_unseen"] == pytest.approx(unseen)
    assert data["num_distinct_unseen"] == 2
    ident = data["identity"]
    assert (ident["n_files"], ident["n_distinct"], ident["n_files_in_training"]) == (4, 3, 1)
    assert "distinct unseen robots: " in captured.out
    rows = {r["robot"]: r for r in csv.DictReader((run / "evaluation" / "test_paper_e1_t5" /
                                                   ROBOTS_CSV).open())}  # fmt: skip
    assert rows["c-twin"]["duplicate_of"] == "b-new" and rows["a-seen"]["in_training"] == "gen-2-1"
    # The library function a study calls: the recorded fields, or (older files) the suites.
    both = zero_shot_means(run / "evaluation" / "test_paper_e1_t5")
    assert both["all"] == pytest.approx(data["suite_mean"]) and both["n_all"] == 4
    assert both["distinct_unseen"] == pytest.approx(unseen) and both["n_distinct_unseen"] == 2
    old = {k: v for k, v in data.items() if k not in ("identity", "suite_mean_distinct_unseen",
                                                      "num_distinct_unseen")}  # fmt: skip
    old["robots"] = {n: {k: v for k, v in r.items() if k not in ("duplicate_of", "in_training")}
                     for n, r in robots.items()}  # fmt: skip
    again = zero_shot_means(old, training_suite=str(train))
    assert again["distinct_unseen"] == pytest.approx(unseen) and again["n_in_training"] == 1
    with pytest.raises(ModumorphError, match="pass the run's training suite"):
        zero_shot_means(old)
    # A suite apart from the training robots: no warning, both means equal.
    capsys.readouterr()
    assert main([*args[:3], str(new), *args[4:]]) == 0
    assert "warning" not in capsys.readouterr().err
    data = read_evaluation(run / "evaluation" / "new_paper_e1_t5")
    assert data["suite_mean_distinct_unseen"] == pytest.approx(data["suite_mean"])
