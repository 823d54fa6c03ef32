"""End-to-end training on tiny budgets: files, resume, interruption and bad input."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from modumorph.commands import main
from modumorph.errors import ConfigError, ModumorphError
from modumorph.robots.generate import generate_suite
from modumorph.robots.suites import open_suite
from modumorph.runs.run_dir import RunDir
from modumorph.runs.train_config import resolve_train_config
from modumorph.training import ppo as ppo_mod
from modumorph.training.metrics import EpisodeLog
from modumorph.training.trainer import Trainer


@pytest.fixture(scope="module")
def tiny_suite(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("suite")
    generate_suite(root, count=3, seed=11)
    return root


def _cfg(suite: Path, **extra):
    layer = {"robots": str(suite), "total_steps": 512, "eval_robots": None, **extra}
    return resolve_train_config("smoke", layer)


def _params(policy) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def test_train_command_writes_a_complete_run(tiny_suite, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--preset", "smoke", "--robots", str(tiny_suite), "--out", str(out),
            "--method", "metamorph-star", "--no-progress", "--no-eval", "ppo.epochs=1"]  # fmt: skip
    assert main(args) == 0
    assert (out / "config.yaml").is_file() and (out / "checkpoint.pt").is_file()
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2  # header + 2 iterations of 2 envs x 64 steps
    header = rows[0].split(",")
    for column in ("env_steps", "mean_return", "policy_loss", "value_loss", "approx_kl",
                   "early_stop_epoch", "clip_fraction", "explained_variance", "lr",
                   "time_sim", "time_inference", "time_update"):  # fmt: skip
        assert column in header
    record = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])
    assert len(record["ratio_hist"]) >= 1  # ratio distribution per epoch
    assert list((out / "tb").iterdir())  # TensorBoard event file
    _, cfg = RunDir.open(out, with_logger=False)
    assert cfg.method == "metamorph-star" and cfg.ppo.epochs == 1 and cfg.ppo.kl_threshold == 0.05


def test_interrupted_and_resumed_run_equals_uninterrupted(tiny_suite, tmp_path, monkeypatch):
    cfg = _cfg(tiny_suite, deterministic=True, checkpoint_every=2)
    full = Trainer(cfg, open_suite(tiny_suite), RunDir.create(tmp_path / "a", cfg), False)
    full.train()
    expected = _params(full.policy)

    calls = {"n": 0}
    real_update = ppo_mod.ppo_update

    def interrupting_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # Ctrl-C during the third iteration's update
            raise KeyboardInterrupt
        return real_update(*args, **kwargs)

    monkeypatch.setattr(ppo_mod, "ppo_update", interrupting_update)
    run_b = RunDir.create(tmp_path / "b", cfg)
    first = Trainer(cfg, open_suite(tiny_suite), run_b, False)
    result = first.train()
    assert result.interrupted and result.iterations == 2
    monkeypatch.setattr(ppo_mod, "ppo_update", real_update)

    run_b, cfg_b = RunDir.open(tmp_path / "b")
    resumed = Trainer(cfg_b, open_suite(tiny_suite), run_b, False)
    resumed.load_state_dict(run_b.latest_checkpoint())
    assert resumed.iteration == 2
    resumed.train()
    assert resumed.iteration == 4
    assert resumed.episodes.windows == full.episodes.windows  # the per-robot curve goes on
    assert resumed.alg.optimizer.param_groups[0]["fused"]
    for key, value in _params(resumed.policy).items():
        torch.testing.assert_close(value, expected[key], rtol=0, atol=0, msg=key)


def test_bad_input(tiny_suite, tmp_path, capsys):
    out = tmp_path / "run"
    base = ["train", "--preset", "smoke", "--robots", str(tiny_suite), "--no-progress",
            "--no-eval"]  # fmt: skip
    assert main([*base, "--out", str(out), "ppo.epochs=1"]) == 0
    capsys.readouterr()
    # a run dir that already holds a run is not overwritten without --force
    assert main([*base, "--out", str(out)]) == 2
    assert "already holds a run" in capsys.readouterr().err
    # unknown keys name the closest valid one
    with pytest.raises(ConfigError, match="did you mean 'kl_threshold'"):
        resolve_train_config("smoke", {"ppo": {"kl_treshold": 0.1}})
    for args, message in [
        (["--out", str(tmp_path / "x"), "--method", "modumorf"], "did you mean 'modumorph'"),
        (["--out", str(tmp_path / "y"), "--task", "flatt"], "unknown task"),
        (["--out", str(tmp_path / "z"), "--robots", str(tmp_path / "none")], "does not exist"),
    ]:
        assert main([*base, *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]
    # a corrupt checkpoint and a checkpoint of another method
    (out / "checkpoint.pt").write_bytes(b"not a checkpoint")
    assert main(["train", "--resume", str(out), "--no-progress", "--no-eval"]) == 2
    assert (
        "not a PyTorch checkpoint file (it starts with 'not a checkpoint')"
        in capsys.readouterr().err
    )
    run, cfg = RunDir.open(out, with_logger=False)
    other = _cfg(tiny_suite, method="metamorph")
    trainer = Trainer(other, open_suite(tiny_suite), RunDir.create(tmp_path / "o", other), False)
    state = trainer.state_dict()
    trainer.envs.close()
    mine = Trainer(cfg, open_suite(tiny_suite), run, False)
    with pytest.raises(ModumorphError, match="checkpoint is for method 'metamorph'"):
        mine.load_state_dict(state)
    mine.envs.close()


def test_metamorph_dropout_is_replayed_in_the_update(tiny_suite, tmp_path, monkeypatch):
    """The first minibatch of an update sees ratio 1 exactly when masks are replayed."""
    seen = {}
    real_update = ppo_mod.ppo_update

    def spy(policy, optimizer, batch, cfg, generator, bf16=False, dist=None):
        obs = {k: v[:64] for k, v in batch["obs"].items()}
        policy.train()  # as ppo_update does
        with torch.no_grad():
            lp, _, _ = policy.evaluate_actions(
                obs, batch["actions"][:64], batch["robot_ids"][:64],
                dropout_seeds=batch.get("dropout_seeds", torch.zeros(0))[:64]
                if "dropout_seeds" in batch else None,
            )  # fmt: skip
        seen[cfg.consistent_dropout] = float((lp - batch["log_probs"][:64]).abs().max())
        return real_update(policy, optimizer, batch, cfg, generator, bf16, dist)

    monkeypatch.setattr(ppo_mod, "ppo_update", spy)
    for consistent in (True, False):
        cfg = _cfg(tiny_suite, method="metamorph", total_steps=128,
                   ppo={"consistent_dropout": consistent})  # fmt: skip
        run = RunDir.create(tmp_path / f"r{consistent}", cfg)
        Trainer(cfg, open_suite(tiny_suite), run, False).train()
    assert seen[True] < 1e-4  # same sub-network as in the rollout
    assert seen[False] > 1e-3  # the reference's fresh masks: the ratio is already off


def test_single_robot_budget_and_mlp_default(tiny_suite, capsys):
    robot = sorted((tiny_suite / "xml").glob("*.xml"))[0]
    args = ["train", "--preset", "smoke", "--single-robot", "sr-fair", "--robots", str(robot),
            "--dry-run"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "method: mlp" in out and "total_steps: 1000000" in out
    assert main([*args[:-1], "--single-robot", "sr-10m", "--dry-run"]) == 0
    assert "total_steps: 10000000" in capsys.readouterr().out


def test_resume_after_a_kill_logs_each_iteration_once(tiny_suite, tmp_path, monkeypatch):
    """Rows logged after the last checkpoint are redone on resume, not duplicated."""
    cfg = _cfg(tiny_suite, checkpoint_every=2)  # 4 iterations, checkpoints at 2 and 4
    out = tmp_path / "run"
    real_collect = Trainer.collect

    def killed_in_fourth(self, obs, robot_ids):  # the start of iteration 4
        if self.iteration == 3:  # iteration 3 is logged, its checkpoint never written
            raise SystemExit("killed")  # like SIGKILL: no handler saves anything
        return real_collect(self, obs, robot_ids)

    monkeypatch.setattr(Trainer, "collect", killed_in_fourth)
    with pytest.raises(SystemExit):
        Trainer(cfg, open_suite(tiny_suite), RunDir.create(out, cfg), False).train()
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 3
    monkeypatch.setattr(Trainer, "collect", real_collect)
    assert main(["train", "--resume", str(out), "--no-progress", "--no-eval"]) == 0
    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == [1, 2, 3, 4]
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in records] == [1, 2, 3, 4]
    for r in records:  # NaN where no episode ended in the iteration
        assert r["fall_fraction"] != r["fall_fraction"] or 0.0 <= r["fall_fraction"] <= 1.0


def test_resume_takes_only_the_overrides_that_do_not_change_the_run(
    tiny_suite, tmp_path, monkeypatch, capsys
):
    """Where and how fast a run goes may change on resume (a GPU run continued on a CPU
    machine, more workers); what it trains may not."""
    cfg = _cfg(tiny_suite, checkpoint_every=1)
    out = tmp_path / "run"
    real_collect = Trainer.collect

    def killed_in_second(self, obs, robot_ids):
        if self.iteration == 1:
            raise SystemExit("killed")
        return real_collect(self, obs, robot_ids)

    monkeypatch.setattr(Trainer, "collect", killed_in_second)
    with pytest.raises(SystemExit):
        Trainer(cfg, open_suite(tiny_suite), RunDir.create(out, cfg), False).train()
    monkeypatch.setattr(Trainer, "collect", real_collect)
    resume = ["train", "--resume", str(out), "--no-progress", "--no-eval"]
    for extra, named in ((["ppo.lr=1.0"], "ppo"), (["--task", "incline"], "task")):
        assert main([*resume, *extra]) == 2
        err = capsys.readouterr().err
        assert f"(got {named})" in err and "device=..." in err and "Traceback" not in err
    assert main([*resume, "dist_timeout_s=-1"]) == 2
    assert "dist_timeout_s: expected seconds > 0" in capsys.readouterr().err
    seen = []
    real_init = Trainer.__init__

    def spy(self, cfg, *args, **kwargs):
        seen.append(cfg)
        real_init(self, cfg, *args, **kwargs)

    monkeypatch.setattr(Trainer, "__init__", spy)
    assert main([*resume, "device=cpu", "dist_timeout_s=99", "torch_threads=1"]) == 0
    assert (seen[0].device, seen[0].dist_timeout_s, seen[0].torch_threads) == ("cpu", 99, 1)
    assert dataclasses.replace(seen[0], device=cfg.device, dist_timeout_s=cfg.dist_timeout_s,
                               torch_threads=cfg.torch_threads) == cfg  # fmt: skip
    rows = (out / "metrics.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, cfg.iterations + 1))


def test_resume_keeps_the_thread_count_of_a_deterministic_run(tiny_suite, tmp_path, capsys):
    cfg = _cfg(tiny_suite, deterministic=True, torch_threads=1)
    RunDir.create(tmp_path / "det", cfg)
    args = ["train", "--resume", str(tmp_path / "det"), "--no-progress", "--no-eval"]
    assert main([*args, "torch_threads=2"]) == 2
    assert "would break the bitwise resume" in capsys.readouterr().err


def test_training_sees_the_start_pose_context_and_the_chosen_statistics(tiny_suite, tmp_path):
    """``torso_start_pose`` and ``ppo.norm_padded_tokens`` reach the training envs and the
    observation normaliser. On incline the torso starts at x = -71.89: context -143.8."""
    slot = 11  # generated robots have at most 11 tokens: slot 11 is always padding
    for pose, padded in ((True, False), (False, True)):
        cfg = _cfg(tiny_suite, task="incline", total_steps=128, torso_start_pose=pose,
                   ppo={"norm_padded_tokens": padded})  # fmt: skip
        trainer = Trainer(cfg, open_suite(tiny_suite), RunDir.create(tmp_path / f"{pose}", cfg),
                          False)  # fmt: skip
        obs, _ = trainer.envs.reset(seed=0)
        expected = -143.78 if pose else 0.0
        np.testing.assert_allclose(obs["context"][:, 0, 0], expected, atol=0.01)
        trainer.train()
        count = trainer.policy.obs_norm.rms.count[slot]  # from its initial 1e-4
        # padded zeros counted: 2 envs x (the reset observation + 63 steps); the 64th step's
        # observation enters the statistics when a next iteration starts
        assert count == pytest.approx(128 if padded else 0, abs=1e-3), count


@pytest.mark.parametrize("task, steps", [("ft", 1_000_000), ("incline", 1_000_000),
                                         ("exploration", 1_000_000), ("vt", 2_000_000),
                                         ("obstacles", 2_000_000)])  # fmt: skip
def test_sr_fair_is_the_tasks_multi_robot_budget_per_training_robot(tiny_suite, tmp_path,
                                                                    capsys, task, steps):  # fmt: skip
    """The paper's rule: 100M (200M for vt and obstacles) over its 100 training robots; the
    task may come from a flag or from the config file."""
    robot = sorted((tiny_suite / "xml").glob("*.xml"))[0]
    base = ["train", "--preset", "smoke", "--single-robot", "sr-fair", "--robots", str(robot),
            "--dry-run"]  # fmt: skip
    assert main([*base, "--task", task]) == 0
    assert f"total_steps: {steps}\n" in capsys.readouterr().out
    config = tmp_path / "task.yaml"
    config.write_text(f"task: {task}\n")
    assert main([*base, "--config", str(config)]) == 0
    assert f"total_steps: {steps}\n" in capsys.readouterr().out
    assert main([*base, "--task", task, "total_steps=5"]) == 0  # an override still wins
    assert "total_steps: 5\n" in capsys.readouterr().out


def test_held_out_split_belongs_to_the_training_suite(tmp_path):
    from modumorph.robots.suites import held_out_split

    train, test = tmp_path / "bench" / "train", tmp_path / "bench" / "test"
    for folder in (train / "xml", test / "xml", tmp_path / "alone" / "xml"):
        folder.mkdir(parents=True)
    assert held_out_split(str(train)) == str(test)
    assert held_out_split(str(train / "xml" / "robot.xml")) == str(test)  # one robot of it
    assert held_out_split(str(test)) is None  # its sibling test/ is itself
    assert held_out_split(str(tmp_path / "alone")) is None
    assert held_out_split("default") == held_out_split("default:train") == "default:test"
    assert held_out_split("default:test") is None


def test_training_evaluates_on_its_own_suites_test_split(tmp_path, monkeypatch, capsys):
    """Not on the generated default:test whatever the run trained on; with no test split the
    command says so and evaluates nothing."""
    from modumorph.evaluation import evaluate as evaluate_mod

    monkeypatch.setenv("MODUMORPH_CACHE", str(tmp_path / "cache"))  # never the user's cache
    calls = []

    class Result:
        robot_means = {"r": 1.0}
        path = tmp_path
        split = identity = None

    def spy(loaded, suite, protocol, workers=2, *args, **kwargs):
        calls.append((suite.root, protocol))
        return Result()

    monkeypatch.setattr(evaluate_mod, "evaluate_run", spy)
    train, test = tmp_path / "bench" / "train", tmp_path / "bench" / "test"
    generate_suite(train, count=1, seed=2)
    generate_suite(test, count=1, seed=3)
    base = ["train", "--preset", "smoke", "--no-progress", "ppo.epochs=1", "total_steps=128"]
    assert main([*base, "--robots", str(train), "--out", str(tmp_path / "a")]) == 0
    assert capsys.readouterr().out.count(f"zero-shot on {test}") == 1
    assert [root for root, _ in calls] == [test]
    assert calls[0][1].name == "paper" and calls[0][1].episodes == 1  # the smoke preset's
    alone = tmp_path / "alone"
    generate_suite(alone, count=1, seed=4)
    assert main([*base, "--robots", str(alone), "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert f"no test split for the training suite {alone}" in out
    assert f"no zero-shot evaluation: the training suite {alone} has no test split" in out
    assert len(calls) == 1  # nothing evaluated
    # --no-eval is remembered: a resume (here, to a larger budget) neither evaluates nor says so
    assert main([*base, "--robots", str(train), "--out", str(tmp_path / "c"), "--no-eval"]) == 0
    capsys.readouterr()
    assert main(["train", "--resume", str(tmp_path / "c"), "--no-progress"]) == 0
    assert "zero-shot" not in capsys.readouterr().out and len(calls) == 1


def test_a_checkpoint_with_the_normaliser_beside_the_model_resumes(tiny_suite):
    """Checkpoints of older versions hold the observation statistics in an 'obs_norm' entry
    beside the model; resuming maps them into the policy."""
    cfg = _cfg(tiny_suite)
    first = Trainer(cfg, open_suite(tiny_suite), None, False)
    try:
        rng = np.random.default_rng(0)
        first.policy.obs_norm.update(rng.normal(1.0, 2.0, (2, 12, 52)), np.ones((2, 12), np.int8))
        state = first.state_dict()
    finally:
        first.envs.close()
    model = state["model"]
    state["obs_norm"] = {k: model.pop(f"obs_norm.{k}").numpy() for k in ("mean", "var", "count")}
    second = Trainer(cfg, open_suite(tiny_suite), None, False)
    try:
        second.load_state_dict(state)
        for key in ("mean", "var", "count"):
            np.testing.assert_array_equal(
                getattr(second.policy.obs_norm.rms, key), getattr(first.policy.obs_norm.rms, key)
            )
        assert second.collector.obs_norm is second.policy.obs_norm
    finally:
        second.envs.close()


def test_episodes_are_logged_with_how_they_ended():
    """A fall is an episode the task ended; the time limit and a physics blow-up are not."""
    from types import SimpleNamespace

    log = EpisodeLog(np.array([5, 7]), tuple(f"r{i}" for i in range(8)))
    dist = SimpleNamespace(gather=lambda mine, what: [mine])
    infos = {
        "_episode": np.array([True, True, False]),
        "episode": {
            "r": np.array([3.0, 9.0, 0.0]),
            "l": np.array([40, 1000, 0]),
            "robot_id": np.array([0, 1, 0]),
        },  # fmt: skip
    }
    terminated = np.array([True, False, False])  # env 0 fell, env 1 reached the time limit
    assert log.record(infos, terminated) is None
    blowup = {**infos, "_episode": np.array([True, False, False]),
              "_unstable": np.array([True, False, False]), "unstable": np.array([1, 0, 0])}  # fmt: skip
    assert log.record(blowup, terminated).tolist() == [True, False, False]
    episodes, robots, unstable = log.gather(dist)
    assert [(e.ret, e.length, e.unstable, e.fell) for e in episodes] == [
        (3.0, 40, False, True), (3.0, 40, True, False), (9.0, 1000, False, False)
    ]  # fmt: skip
    assert robots == {"r5": [3.0, 40.0], "r7": [9.0, 1000.0]}
    assert unstable == {"r5": 1} and log.unstable == {"r5": [1, 2], "r7": [0, 1]}
    assert log.iteration == {} and log.returns == [3.0, 3.0, 9.0]
    assert {rid: len(w) for rid, w in log.windows.items()} == {5: 2, 7: 1}


def test_the_per_robot_curve_weights_every_robot_alike():
    """Ten short falls of one robot and one 1000-step walk of another: the per-episode mean
    follows the faller, the per-robot curve is the mean of the two robots; a robot's window
    keeps its last ROBOT_WINDOW episodes."""
    from collections import deque

    from modumorph.training.metrics import ROBOT_WINDOW, Episode, robot_curve

    faller = deque((Episode(1.0, 50, False, True) for _ in range(12)), maxlen=ROBOT_WINDOW)
    walker = deque([Episode(500.0, 1000, False, False)], maxlen=ROBOT_WINDOW)
    assert len(faller) == ROBOT_WINDOW == 10
    curve = robot_curve([faller, walker, deque(maxlen=ROBOT_WINDOW)])
    assert curve == {"robot_return": 250.5, "robot_length": 525.0,
                     "robot_fall_fraction": 0.5, "robots_seen": 2}  # fmt: skip
    assert robot_curve([])["robots_seen"] == 0 and np.isnan(robot_curve([])["robot_return"])
