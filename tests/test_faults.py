"""Fault injection through the real command line: what a hostile but fair user does to a run.

Every test drives ``modumorph`` (in this process through ``cli.main``, or as a separate
process where the fault needs one: a second writer, a full disk, a read-only folder) and
checks the exit code, that a failure is one line on stderr, and that the run still resumes
afterwards. Runs use the smoke preset and 2-3 generated robots (seconds each).

Disk-full and read-only faults need a private mount (``unshare -m``, as root); elsewhere they
are skipped with the reason. docs/reliability.md counts what this module tries.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from modumorph.commands import main
from modumorph.robots.generate import generate_suite
from modumorph.runs.checkpoint import load_checkpoint, save_checkpoint
from modumorph.runs.logger import MetricsLogger
from modumorph.training import ppo as ppo_mod

SMOKE = ["--preset", "smoke", "--no-progress"]


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("suite")
    generate_suite(root, count=2, seed=3)
    return root


@pytest.fixture(scope="module")
def unstable_suite(tmp_path_factory, suite) -> Path:
    """The two robots plus a copy of one with every gear a million times larger: its
    physics blows up within a step of every reset (observations of 1e8 and more)."""
    root = tmp_path_factory.mktemp("unstable")
    shutil.copytree(suite, root, dirs_exist_ok=True)
    source = sorted((suite / "xml").glob("*.xml"))[1]
    xml = re.sub(r'gear="(\d+)"', lambda m: f'gear="{int(m.group(1)) * 10**6}"',
                 source.read_text())  # fmt: skip
    (root / "xml" / "zz-unstable.xml").write_text(xml)
    shutil.copy(suite / "metadata" / f"{source.stem}.json", root / "metadata" / "zz-unstable.json")
    return root


def cli(capsys, *args) -> tuple[int, str, list[str]]:
    """Run the command; (exit code, stdout, stderr lines)."""
    capsys.readouterr()
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip().splitlines()


def assert_one_line_error(code: int, err: list[str], *fragments: str) -> None:
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("modumorph: error: "), err
    for fragment in fragments:
        assert fragment in err[0], (fragment, err[0])


def iterations(run: Path) -> tuple[list[int], list[int]]:
    """The iteration of every row of metrics.csv and metrics.jsonl."""
    rows = (run / "metrics.csv").read_text().splitlines()[1:]
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [int(r.split(",")[0]) for r in rows], [json.loads(x)["iteration"] for x in lines]


def interrupted_run(monkeypatch, capsys, suite: Path, out: Path, steps: int, at: int, *extra):
    """A run stopped by Ctrl-C during iteration ``at`` (checkpoint after ``at - 1``)."""
    real, calls = ppo_mod.ppo_update, {"n": 0}

    def update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == at:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ppo_mod, "ppo_update", update)
    code, _, _ = cli(capsys, "train", *SMOKE, "--robots", suite, "--out", out, "--steps", steps,
                     *extra)  # fmt: skip
    monkeypatch.setattr(ppo_mod, "ppo_update", real)
    assert code == 130 and load_checkpoint(out / "checkpoint.pt")["iteration"] == at - 1


def _unshare_available() -> str | None:
    """None when this process may mount in a private namespace, else why not."""
    if shutil.which("unshare") is None:
        return "the unshare tool is not installed"
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"no private mount namespace here ({probe.stderr.strip() or 'not root'})"
    return None


def in_private_mount(script: str, timeout: float = 240) -> subprocess.CompletedProcess:
    reason = _unshare_available()
    if reason is not None:
        pytest.skip(f"needs a private mount for a real full or read-only disk: {reason}")
    return subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


# -- 1. two writers ----------------------------------------------------------------------------


def test_a_concurrent_resume_is_refused_and_the_run_resumes_after_a_kill(
    suite, tmp_path, monkeypatch, capsys
):
    run = tmp_path / "run"
    interrupted_run(monkeypatch, capsys, suite, run, 128 * 20, 3, "--no-eval")
    first = subprocess.Popen(
        [sys.executable, "-m", "modumorph", "train", "--resume", str(run), "--no-progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while (run / "run.lock").read_text().strip() != str(first.pid):
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
            time.sleep(0.05)
        code, _, err = cli(capsys, "train", "--resume", run, "--no-progress")
        assert_one_line_error(code, err, f"in use by process {first.pid}")
        os.kill(first.pid, signal.SIGKILL)  # the kernel drops its lock with the process
    finally:
        first.kill()
        first.wait(timeout=30)
    code, _, err = cli(capsys, "train", "--resume", run, "--no-progress")
    assert code == 0, err
    csv_its, jsonl_its = iterations(run)
    assert csv_its == jsonl_its == list(range(1, 21))  # each iteration once, in order


# -- 2 and 14. a crash mid-line ----------------------------------------------------------------


def test_a_line_torn_by_a_crash_is_dropped_and_tensorboard_shows_each_step_once(
    suite, tmp_path, monkeypatch, capsys
):
    """A kill while iteration 4 writes its row (checkpoint after iteration 2): the resume
    says it drops the torn line, logs iterations 3-5 again, once, and TensorBoard's purge
    step hides the events logged after the checkpoint."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = tmp_path / "run"
    real = MetricsLogger.log

    def dies_mid_line(self, row, extras=None):
        if row["iteration"] == 4:
            with open(self.jsonl_path, "a") as fh:
                fh.write('{"iteration": 4, "env_st')
            raise SystemExit(137)  # no handler runs: as a kill -9 would leave it
        real(self, row, extras)

    monkeypatch.setattr(MetricsLogger, "log", dies_mid_line)
    with pytest.raises(SystemExit):
        main(["train", *SMOKE, "--robots", str(suite), "--out", str(run), "--steps", "640",
              "--no-eval", "checkpoint_every=2"])  # fmt: skip
    monkeypatch.setattr(MetricsLogger, "log", real)
    assert (run / "metrics.csv").read_text().count("\n") == 1 + 3
    assert (run / "metrics.jsonl").read_text().endswith('"env_st')  # torn, as a kill leaves it
    code, out, err = cli(capsys, "train", "--resume", run, "--no-progress")
    assert code == 0 and not err, err
    assert "metrics.jsonl: dropped 1 unreadable line(s) (line 4;" in out
    csv_its, jsonl_its = iterations(run)
    assert csv_its == jsonl_its == [1, 2, 3, 4, 5]
    events = EventAccumulator(str(run / "tb"))
    events.Reload()
    steps = [e.step for e in events.Scalars("mean_return")]
    assert steps == [128, 256, 384, 512, 640]


# -- 3. disk full ------------------------------------------------------------------------------


def test_a_full_disk_keeps_the_last_checkpoint_leaves_no_temp_file_and_resumes(
    suite, tmp_path, capsys
):
    run = tmp_path / "probe"
    assert cli(capsys, "train", *SMOKE, "--robots", suite, "--out", run, "--no-eval")[0] == 0
    size = (run / "checkpoint.pt").stat().st_size  # room for one checkpoint, not two
    mnt, saved = tmp_path / "mnt", tmp_path / "saved"
    mnt.mkdir()
    script = (
        f"mount -t tmpfs -o size={size * 3 // 2} tmpfs {mnt} && "
        f"{sys.executable} -m modumorph train {' '.join(SMOKE)} --robots {suite} "
        f"--out {mnt}/run --no-eval --steps 1024 > {tmp_path}/out 2> {tmp_path}/err; "
        f"echo $? > {tmp_path}/rc; ls -a {mnt}/run > {tmp_path}/ls; cp -a {mnt}/run {saved}"
    )
    done = in_private_mount(script)
    assert done.returncode == 0, done.stderr
    err = (tmp_path / "err").read_text().strip().splitlines()
    assert_one_line_error(int((tmp_path / "rc").read_text()), err, "No space left on device",
                          "the checkpoint of iteration 1", "is kept")  # fmt: skip
    assert not [n for n in (tmp_path / "ls").read_text().split() if ".tmp" in n]
    assert load_checkpoint(saved / "checkpoint.pt")["iteration"] == 1
    code, _, err = cli(capsys, "train", "--resume", saved, "--no-progress")
    assert code == 0, err
    assert load_checkpoint(saved / "checkpoint.pt")["iteration"] == 8
    assert iterations(saved)[1] == list(range(1, 9))


# -- 4. NaN --------------------------------------------------------------------------------------


def test_a_diverging_update_stops_at_once_and_nan_weights_are_never_evaluated(
    suite, tmp_path, capsys
):
    run = tmp_path / "run"
    code, _, err = cli(capsys, "train", *SMOKE, "--robots", suite, "--out", run, "--no-eval",
                       "ppo.lr=1e30")  # fmt: skip
    assert_one_line_error(code, err, "iteration 1: non-finite gradient", "no step was taken",
                          "the state after iteration 0 is saved")  # fmt: skip
    state = load_checkpoint(run / "checkpoint.pt")
    assert state["iteration"] == 0
    assert all(torch.isfinite(v).all() for v in state["model"].values())
    code, _, again = cli(capsys, "train", "--resume", run, "--no-progress")
    assert_one_line_error(code, again, "iteration 1: non-finite gradient")  # same settings
    # settings that can only diverge are refused before anything is created
    for override, message in (("ppo.gamma=5", "ppo.gamma: expected a number > 0 and <= 1"),
                              ("ppo.clip_eps=-1", "ppo.clip_eps: expected a number > 0")):  # fmt: skip
        out = tmp_path / override
        code, _, err = cli(capsys, "train", *SMOKE, "--robots", suite, "--out", out, override)
        assert_one_line_error(code, err, message)
        assert not out.exists()
    # a checkpoint whose weights are NaN (as a diverged run once saved) is not evaluated
    name = next(k for k, v in state["model"].items() if v.is_floating_point())
    state["model"][name] = torch.full_like(state["model"][name], float("nan"))
    save_checkpoint(state, run / "checkpoint.pt")
    code, _, err = cli(capsys, "evaluate", run, "--robots", suite, "--episodes", "1")
    assert_one_line_error(code, err, f"model entry {name} holds NaN", "diverged")
    assert not (run / "evaluation").exists()


# -- 5. an unstable robot ------------------------------------------------------------------------


def test_an_unstable_robot_is_reported_and_kept_out_of_the_statistics(
    unstable_suite, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT here
    run = tmp_path / "run"
    code, out, _ = cli(capsys, "train", *SMOKE, "--robots", unstable_suite, "--out", run,
                       "--no-eval", "--steps", "640")  # fmt: skip
    assert code == 0
    line = next(x for x in out.splitlines() if x.startswith("unstable physics:"))
    bad, total = map(int, re.search(r"zz-unstable in (\d+) of (\d+) episodes", line).groups())
    assert bad == total > 0
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert sum(r["unstable"].get("zz-unstable", 0) for r in rows) == bad
    assert sum(r["unstable_episodes"] for r in rows) == bad
    model = load_checkpoint(run / "checkpoint.pt")["model"]  # the normaliser is in the policy
    norm = {key: model[f"obs_norm.{key}"].numpy() for key in ("mean", "var")}
    # the two good robots alone give |mean| ~ 3e2 and var ~ 2e4; with the unstable robot's
    # observations they were ~1e7 and ~1e15
    assert np.abs(norm["mean"]).max() < 1e4 and norm["var"].max() < 1e6
    assert cli(capsys, "train", "--resume", run, "--no-progress")[0] == 0


# -- 6. bad values -------------------------------------------------------------------------------

BAD_VALUES = [
    ("ppo=3", "ppo: expected a mapping of ppo settings"),
    ("ppo.lr=-1", "ppo.lr: expected a number > 0"),
    ("ppo.lr=.nan", "ppo.lr: expected a number > 0, got nan"),
    ("ppo.gae_lambda=1.5", "ppo.gae_lambda: expected a number >= 0 and <= 1"),
    ("ppo.max_grad_norm=0", "ppo.max_grad_norm: expected a number > 0"),
    ("ppo.value_clip=-0.2", "ppo.value_clip: expected a number > 0"),
    ("ppo.kl_threshold=0", "ppo.kl_threshold: expected a number > 0"),
    ("ppo.minibatch_size=0", "ppo.minibatch_size: must be at least 1"),
    ("checkpoint_every=0", "checkpoint_every: expected a number >= 1"),
    ("eval_episodes=-1", "eval_episodes: expected a number >= 1"),
    ("workers=-2", "workers: expected a number >= 0"),
    ("num_tokens=0", "num_tokens: expected a number >= 1"),
    ("seed=-1", "seed: expected a number >= 0"),
    ("--steps=-5", "total_steps: expected a number >= 1, got -5"),
    ("--steps=0", "total_steps: expected a number >= 1, got 0"),
]


@pytest.mark.parametrize(("arg", "message"), BAD_VALUES, ids=[a for a, _ in BAD_VALUES])
def test_a_bad_value_is_one_line_before_anything_is_created(suite, tmp_path, capsys, arg, message):
    out = tmp_path / "run"
    code, _, err = cli(capsys, "train", *SMOKE, "--robots", suite, "--out", out, arg)
    assert_one_line_error(code, err, message)
    assert not out.exists()  # so a corrected rerun needs no --force


# -- 7. read-only output locations ---------------------------------------------------------------


def test_a_read_only_location_is_one_line_in_every_writing_command(suite, tmp_path, capsys):
    """train, resume, evaluate, report, compare and robots generate, as a separate process
    with the folder bind-mounted read-only; the run resumes once it is writable again."""
    ro = tmp_path / "ro"
    run = ro / "run"
    ro.mkdir()
    assert cli(capsys, "train", *SMOKE, "--robots", suite, "--out", run, "--no-eval",
               "--steps", "128")[0] == 0  # fmt: skip
    assert cli(capsys, "evaluate", run, "--robots", suite, "--episodes", "1",
               "--workers", "0")[0] == 0  # fmt: skip
    (name,) = [p.name for p in (run / "evaluation").iterdir()]
    commands = {
        "train": ["train", *SMOKE, "--robots", str(suite), "--out", str(ro / "new"), "--no-eval"],
        "resume": ["train", "--resume", str(run), "--no-progress"],
        "evaluate": ["evaluate", str(run), "--robots", str(suite), "--episodes", "1",
                     "--out", "again"],
        "report": ["report", str(run), "--out", str(ro / "report")],
        "compare": ["compare", str(run), "--eval", name, "--out", str(ro / "table.md")],
        "generate": ["robots", "generate", "--count", "1", "--out", str(ro / "robots")],
    }  # fmt: skip
    driver = tmp_path / "driver.py"
    driver.write_text(
        "import contextlib, io, json, sys\n"
        "from modumorph.commands import main\n"
        f"out = {{}}\nfor name, args in {commands!r}.items():\n"
        "    err = io.StringIO()\n"
        "    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):\n"
        "        code = main(args)\n"
        "    out[name] = [code, err.getvalue()]\n"
        f"open({str(tmp_path / 'results.json')!r}, 'w').write(json.dumps(out))\n"
    )
    script = f"mount --bind {ro} {ro} && mount -o remount,ro,bind {ro} && " \
        f"{sys.executable} {driver}"  # fmt: skip
    done = in_private_mount(script)
    assert done.returncode == 0, done.stderr
    results = json.loads((tmp_path / "results.json").read_text())
    assert sorted(results) == sorted(commands)
    for command, (code, err) in results.items():
        assert_one_line_error(code, err.strip().splitlines(), "Read-only file system"), command
    assert cli(capsys, "train", "--resume", run, "--no-progress")[0] == 0
    # a report --out that is a file
    (tmp_path / "file").write_text("x")
    code, _, err = cli(capsys, "report", run, "--out", tmp_path / "file")
    assert_one_line_error(code, err, "exists and is not a folder")


# -- 8. the resume guard -------------------------------------------------------------------------


def test_a_hand_edited_config_and_ignored_flags_are_refused_and_no_eval_is_kept(
    suite, tmp_path, monkeypatch, capsys
):
    run = tmp_path / "run"
    interrupted_run(monkeypatch, capsys, suite, run, 384, 2, "--no-eval",
                    f"eval_robots={suite}", "eval_episodes=1")  # fmt: skip
    config = run / "config.yaml"
    text = config.read_text()
    config.write_text(text.replace("lr: 0.0003", "lr: 0.49"))
    code, _, err = cli(capsys, "train", "--resume", run, "--no-progress")
    assert_one_line_error(code, err, "config.yaml: changed since the checkpoint was written",
                          "ppo.lr: 0.0003 -> 0.49")  # fmt: skip
    config.write_text(text)
    for flags in (["--preset", "cpu"], ["--out", str(tmp_path / "elsewhere")], ["--force"]):
        code, _, err = cli(capsys, "train", "--resume", run, "--no-progress", *flags)
        assert_one_line_error(code, err, f"(got {flags[0]})")
    code, _, err = cli(capsys, "train", "--resume", run, "--no-progress")
    assert code == 0, err
    assert load_checkpoint(run / "checkpoint.pt")["iteration"] == 3
    assert not (run / "evaluation").exists()  # --no-eval of the first command still holds


# -- 9. messages that keep what the user needs ---------------------------------------------------


class _Payload:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_messages_keep_line_numbers_blocked_globals_and_mismatched_keys(
    suite, tmp_path, monkeypatch, capsys
):
    broken = tmp_path / "broken.xml"
    broken.write_text("<mujoco>\n<worldbody>\n<body>\n</worldbody>\n</mujoco>\n")
    code, _, err = cli(capsys, "robots", "inspect", broken)
    assert_one_line_error(code, err, "malformed MJCF", "Line number=3")
    run = tmp_path / "run"
    interrupted_run(monkeypatch, capsys, suite, run, 384, 2, "--no-eval")
    good = (run / "checkpoint.pt").read_bytes()
    torch.save({"format_version": 1, "model": _Payload()}, run / "checkpoint.pt")
    code, _, err = cli(capsys, "train", "--resume", run, "--no-progress")
    assert_one_line_error(code, err, f"Python object {os.system.__module__}.system",
                          "arbitrary code")  # fmt: skip
    (run / "checkpoint.pt").write_text("iteration,env_steps\n1,128\n")
    code, _, err = cli(capsys, "evaluate", run, "--robots", suite)
    assert_one_line_error(code, err, "not a PyTorch checkpoint file (it starts with 'iteration")
    (run / "checkpoint.pt").write_bytes(good)
    state = load_checkpoint(run / "checkpoint.pt")
    key = next(k for k, v in state["model"].items() if v.ndim == 2)
    state["model"][key] = state["model"][key][:, :-1]
    save_checkpoint(state, run / "checkpoint.pt")
    code, _, err = cli(capsys, "train", "--resume", run, "--no-progress")
    assert_one_line_error(code, err, f"checkpoint does not fit this model ({key} has shape")
    (run / "checkpoint.pt").write_bytes(good)
    assert cli(capsys, "train", "--resume", run, "--no-progress")[0] == 0


# -- 10, 11, 15, 16. order of flags, broken robots, killed workers, existing suites -------------


def test_flags_may_follow_overrides(suite, capsys):
    code, out, _ = cli(capsys, "train", "--preset", "smoke", "ppo.epochs=1", "--dry-run",
                       "workers=1", "--robots", suite, "seed=7")  # fmt: skip
    assert code == 0
    assert "workers: 1\n" in out and "seed: 7\n" in out and "epochs: 1\n" in out
    with pytest.raises(SystemExit):
        main(["train", "ppo.epochs=1", "--bogus"])
    assert "unrecognized arguments: --bogus" in capsys.readouterr().err


def test_a_broken_robot_is_named_before_any_episode(suite, tmp_path, monkeypatch, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(suite, broken)
    (broken / "xml" / "zz-broken.xml").write_text("<mujoco><worldbody><body></mujoco>")
    metadata = sorted((suite / "metadata").glob("*.json"))[0]
    shutil.copy(metadata, broken / "metadata" / "zz-broken.json")  # its metadata is fine
    code, _, err = cli(capsys, "rollout", "--robots", broken, "--steps", "5", "--workers", "0")
    assert_one_line_error(code, err, "zz-broken.xml: malformed MJCF")
    run = tmp_path / "run"
    interrupted_run(monkeypatch, capsys, suite, run, 384, 2, "--no-eval")
    code, _, err = cli(capsys, "evaluate", run, "--robots", broken, "--episodes", "1")
    assert_one_line_error(code, err, "zz-broken.xml: malformed MJCF")
    assert not (run / "evaluation").exists()  # no incomplete folder for compare to find


def test_a_killed_env_worker_names_the_signal_and_the_run_resumes(
    suite, tmp_path, monkeypatch, capsys
):
    from modumorph.envs import vector

    real, calls = vector.MultiRobotVectorEnv.step_wait, {"n": 0}

    def killing_step_wait(self):
        calls["n"] += 1
        if calls["n"] == 100:  # during iteration 2
            os.kill(self._procs[0].pid, signal.SIGKILL)
        return real(self)

    monkeypatch.setattr(vector.MultiRobotVectorEnv, "step_wait", killing_step_wait)
    run = tmp_path / "run"
    code, _, err = cli(capsys, "train", *SMOKE, "--robots", suite, "--out", run, "--no-eval",
                       "--steps", "384", "workers=1")  # fmt: skip
    monkeypatch.setattr(vector.MultiRobotVectorEnv, "step_wait", real)
    assert_one_line_error(code, err, "iteration 2: vector env: worker 0", "killed by SIGKILL",
                          "the state after iteration 1 is saved")  # fmt: skip
    assert cli(capsys, "train", "--resume", run, "--no-progress")[0] == 0
    assert iterations(run)[1] == [1, 2, 3]


def test_generate_refuses_an_existing_suite_without_force(suite, tmp_path, capsys):
    out = tmp_path / "robots"
    assert cli(capsys, "robots", "generate", "--count", "1", "--out", out)[0] == 0
    code, _, err = cli(capsys, "robots", "generate", "--count", "2", "--out", out, "--seed", "1")
    assert_one_line_error(code, err, "already holds a suite (1 robots)", "--force")
    assert len(list((out / "xml").glob("*.xml"))) == 1
    assert cli(capsys, "robots", "generate", "--count", "2", "--out", out, "--seed", "1",
               "--force")[0] == 0  # fmt: skip
    assert len(list((out / "xml").glob("*.xml"))) == 3


def test_the_update_stops_on_a_nan_loss_before_stepping(monkeypatch):
    """The unit under the NaN fault: a NaN loss raises before the optimizer steps."""
    from modumorph.runs.train_config import PPOConfig

    policy = torch.nn.Linear(2, 1)
    before = {k: v.clone() for k, v in policy.state_dict().items()}

    class Policy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = policy

        def evaluate_actions(self, obs, actions, robot_ids, dropout_seeds=None):
            out = self.net(obs["x"]).squeeze(-1) * float("nan")
            return out, torch.zeros_like(out), out

    n = 8
    batch = {"obs": {"x": torch.ones(n, 2)}, "actions": torch.zeros(n, 1),
             "log_probs": torch.zeros(n), "values": torch.zeros(n),
             "advantages": torch.ones(n), "returns": torch.ones(n),
             "robot_ids": torch.zeros(n, dtype=torch.long)}  # fmt: skip
    cfg = PPOConfig(num_envs=1, rollout_steps=n, epochs=1, minibatch_size=4)
    opt = torch.optim.Adam(policy.parameters(), lr=0.1)
    with pytest.raises(ppo_mod.NonFiniteError, match="epoch 0, minibatch 0"):
        ppo_mod.ppo_update(Policy(), opt, batch, cfg, torch.Generator().manual_seed(0))
    for k, v in policy.state_dict().items():
        assert torch.equal(v, before[k])  # no step was taken


# -- 17. runs and archives too large for the machine -------------------------------------------

TOO_LARGE = [
    ("ppo.num_envs=200000", "ppo.num_envs=200000: the env pool (200002 envs) needs about"),
    ("ppo.rollout_steps=10000000",
     "ppo.num_envs=2 x ppo.rollout_steps=10000000: the rollout needs about"),
]  # fmt: skip


@pytest.mark.parametrize(("arg", "message"), TOO_LARGE, ids=[a for a, _ in TOO_LARGE])
def test_a_run_too_large_for_the_memory_is_one_line_before_anything_is_created(
    suite, tmp_path, capsys, monkeypatch, arg, message
):
    from modumorph.runs import memory

    monkeypatch.setattr(memory, "available_memory", lambda: 16 * 10**9)
    out = tmp_path / "run"
    code, _, err = cli(capsys, "train", *SMOKE, "--robots", suite, "--out", out, arg)
    assert_one_line_error(code, err, message, "this machine has 16.0 GB available")
    assert not out.exists()


def _bomb_archive(suite: Path, out: Path, nbytes: int) -> Path:
    """The download's layout (train and test: the suite's robots) plus one robot file of
    ``nbytes`` blanks, a few hundred kB compressed."""
    import zipfile

    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for split in ("train", "test"):
            for path in sorted(suite.rglob("*.*")):
                zf.write(path, f"unimals_100/{split}/{path.relative_to(suite).as_posix()}")
        meta = next((suite / "metadata").glob("*.json"))
        zf.write(meta, "unimals_100/train/metadata/zz-bomb.json")
        with zf.open("unimals_100/train/xml/zz-bomb.xml", "w") as fh:
            for _ in range(nbytes >> 20):
                fh.write(b" " * (1 << 20))
    return out


def test_the_zip_bomb_download_is_one_line_and_installs_nothing(suite, tmp_path, capsys,
                                                                 monkeypatch):  # fmt: skip
    archive = _bomb_archive(suite, tmp_path / "bomb.zip", 64 << 20)
    monkeypatch.setenv("MODUMORPH_CACHE", str(tmp_path / "cache"))
    code, _, err = cli(capsys, "robots", "download", "unimal-100", "--from", archive,
                       "--no-progress")  # fmt: skip
    assert_one_line_error(code, err, "unimals_100/train/xml/zz-bomb.xml: 67,108,864 bytes",
                          "more than the 8 MB allowed for a robot file", "nothing was installed")  # fmt: skip
    assert not any((tmp_path / "cache").rglob("*"))


@pytest.mark.parametrize("case", ["num_envs", "rollout_steps", "zip_bomb"])
def test_the_refusals_take_seconds_and_little_memory_as_processes(suite, tmp_path, case):
    """Each refusal above as the user meets it, a separate process: one line within 30 s,
    under 1 GB of resident memory, nothing left behind."""
    from modumorph.runs import memory
    from modumorph.runs.train_config import resolve_train_config
    from tests.test_memory import run_modumorph

    out, cache = tmp_path / "big", tmp_path / "cache"
    if case == "zip_bomb":
        args = ["robots", "download", "unimal-100", "--no-progress", "--from",
                str(_bomb_archive(suite, tmp_path / "bomb.zip", 256 << 20))]  # fmt: skip
    else:
        override = {"num_envs": "ppo.num_envs=200000", "rollout_steps":
                    "ppo.rollout_steps=10000000"}[case]  # fmt: skip
        key, value = override.split("=")
        cfg = resolve_train_config("smoke", {"ppo": {key.split(".")[1]: int(value)}})
        if memory.estimate_memory(cfg, 2).peak < (memory.available_memory() or 0):
            pytest.skip(f"this machine has the memory for {override}")
        args = ["train", *SMOKE, "--robots", str(suite), "--out", str(out), override]
    done, seconds, peak_mb = run_modumorph(args, tmp_path, env={"MODUMORPH_CACHE": str(cache)})
    assert_one_line_error(done.returncode, done.stderr.strip().splitlines())
    assert seconds < 30 and peak_mb < 1024, (seconds, peak_mb)
    assert not out.exists() and not any(cache.rglob("*"))
