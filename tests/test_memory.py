"""The memory estimate (``runs/memory.py``) against what the code really allocates.

Each part is compared, on small configurations, with the real thing: the bytes of the
trainer's own rollout storage after its returns, the vector env's shared buffer layout, the
resident memory of real env objects and of one real PPO update (separate processes, so that
the heap of this one does not hide the growth), and a whole smoke run's peak. The tolerance
is 25 %: an estimate, kept true as the code changes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch

from modumorph.envs.factory import suite_env_factory
from modumorph.envs.unimal_env import EnvConfig
from modumorph.envs.vector import MultiRobotVectorEnv
from modumorph.errors import ConfigError
from modumorph.policies.inputs import torch_observation
from modumorph.policies.normalize import ObsNormalizer
from modumorph.robots.generate import generate_suite
from modumorph.robots.suites import resolve_suite
from modumorph.runs import memory
from modumorph.runs.train_config import resolve_train_config
from modumorph.training.storage import RolloutStorage
from tests.conftest import REPO, shared_suite

TOLERANCE = 0.25


def close(estimate: float, real: float) -> bool:
    return abs(estimate - real) <= TOLERANCE * real


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("suite")
    generate_suite(root, count=2, seed=3)
    return root


def _run_python(script: str, timeout: float = 300, env: dict | None = None) -> str:
    """Run ``script`` in a fresh interpreter (``env`` added to this one's); its stdout."""
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), **(env or {})}
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return done.stdout


# Runs ``modumorph`` with the arguments after ``-c`` and writes its peak resident memory
# (VmHWM, kB) to $MODUMORPH_PEAK_FILE at exit. Read from the process itself: the rusage of a
# child also counts the memory of the process it was forked from (pytest, often 1 GB).
_PEAK_WRAPPER = """
import atexit, os, runpy, sys
def _peak():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            open(os.environ["MODUMORPH_PEAK_FILE"], "w").write(line.split()[1])
atexit.register(_peak)
sys.argv = ["modumorph", *sys.argv[1:]]
runpy.run_module("modumorph", run_name="__main__")
"""


def run_modumorph(
    args: list[str], tmp_path: Path, env: dict | None = None, timeout: float = 300
) -> tuple[subprocess.CompletedProcess, float, float]:
    """``modumorph ARGS`` as a process: (its result, seconds, peak resident memory in MB)."""
    peak_file = tmp_path / "peak.kb"
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), **(env or {}),
           "MODUMORPH_PEAK_FILE": str(peak_file)}  # fmt: skip
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", _PEAK_WRAPPER, *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
    return done, time.monotonic() - start, int(peak_file.read_text()) / 1024


# -- the rollout and the shared buffer -------------------------------------------------------


@pytest.mark.parametrize(("method", "task"), [("modumorph", "ft"), ("metamorph", "ft"),
                                              ("modumorph", "vt")])  # fmt: skip
def test_the_rollout_part_is_what_the_trainer_storage_allocates(suite, method, task):
    cfg = resolve_train_config("smoke", {"method": method, "task": task,
                                         "ppo": {"num_envs": 4, "rollout_steps": 64}})  # fmt: skip
    t, n = cfg.ppo.rollout_steps, cfg.ppo.num_envs
    make_env, _ = suite_env_factory(resolve_suite(str(suite)), task, EnvConfig(cfg.num_tokens))
    space = make_env(0).observation_space
    obs = {k: np.stack([space[k].sample() for _ in range(n)]) for k in space}
    example = torch_observation(obs, ObsNormalizer(cfg.num_tokens, cfg.policy.obs_dim))
    seeded = cfg.policy.embed_dropout > 0 and cfg.ppo.consistent_dropout
    assert seeded == (method == "metamorph")
    tracemalloc.start()
    storage = RolloutStorage(t, n, cfg.num_tokens, example, torch.device("cpu"), seeded)
    storage.rewards[:] = np.random.default_rng(0).normal(size=(t, n))
    storage.compute_returns(np.zeros(n, np.float32), 0.99, 0.95, True)
    batch = storage.batch()
    numpy_peak = tracemalloc.get_traced_memory()[1]  # numpy buffers and the GAE temporaries
    tracemalloc.stop()
    tensors = [*storage.obs.values(), storage.actions, storage.log_probs, storage.values,
               storage.robot_ids, *([storage.seeds] if seeded else [])]  # fmt: skip
    real = sum(x.numel() * x.element_size() for x in tensors) + numpy_peak
    real += batch["advantages"].numel() * 4  # the update's normalised copy
    estimate = memory.rollout_bytes(t, n, cfg)
    assert close(estimate, real), (estimate, real)


def test_the_shared_buffer_part_is_the_vector_env_layout(suite):
    cfg = resolve_train_config("smoke", {"ppo": {"num_envs": 12}})
    make_env, robots = suite_env_factory(resolve_suite(str(suite)), "ft", EnvConfig(12))
    envs = MultiRobotVectorEnv(make_env, robots, 12, num_workers=0)
    try:
        real = envs._layout.nbytes  # the bytes the workers share
    finally:
        envs.close()
    estimate = memory.shared_buffer_bytes(cfg.ppo.num_envs, cfg.num_tokens, cfg.task)
    assert close(estimate, real), (estimate, real)


# -- resident memory: env objects, one update, a whole run -----------------------------------


@pytest.mark.skipif(not (shared_suite("train") / "xml").is_dir(), reason="no unimal-100 robots")
@pytest.mark.parametrize(("task", "robots"), [("ft", 100), ("vt", 12)])
def test_an_env_object_takes_what_the_estimate_counts_for_it(task, robots):
    """One env per unimal-100 training robot, built, reset and stepped, in a fresh process
    whose allocator returns freed memory (a fixed mmap threshold): the env's own memory."""
    script = f"""
        from modumorph.envs.factory import suite_env_factory
        from modumorph.envs.unimal_env import EnvConfig
        from modumorph.robots.suites import resolve_suite

        def rss():
            for line in open("/proc/self/status"):
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024

        make_env, _ = suite_env_factory(resolve_suite({str(shared_suite("train"))!r}),
                                        {task!r}, EnvConfig(12))
        first = make_env(0)
        first.reset(seed=0)
        before, envs = rss(), []
        for robot in range({robots}):
            env = make_env(robot)
            env.reset(seed=robot)
            for _ in range(20):
                env.step(env.action_space.sample())
            envs.append(env)
        print((rss() - before) / {robots})
    """
    out = _run_python(script, env={"MALLOC_MMAP_THRESHOLD_": "131072"})
    real = float(out.strip().splitlines()[-1])
    assert close(memory.ENV_OWN_BYTES[task], real), (memory.ENV_OWN_BYTES[task], real)


@pytest.mark.parametrize("method", ["modumorph", "metamorph-star"])
def test_the_update_part_is_the_peak_of_a_real_ppo_update(method):
    """One minibatch of the real ``ppo_update`` (forward, backward, Adam step) at the cpu
    preset's model at half its minibatch size: its peak resident memory over the start, after a
    first update (whose one-time costs are the learner's base), in a process whose allocator
    returns what is freed."""
    script = f"""
        import dataclasses, torch
        from modumorph.policies.actor_critic import ActorCritic
        from modumorph.policies.synthetic import random_robots
        from modumorph.runs import memory
        from modumorph.runs.train_config import resolve_train_config
        from modumorph.training.ppo import make_optimizer, ppo_update

        def status(key):
            for line in open("/proc/self/status"):
                if line.startswith(key):
                    return int(line.split()[1]) * 1024

        cfg = resolve_train_config("cpu", {{"method": {method!r}, "bf16": False,
                                            "ppo": {{"minibatch_size": 512}}}})
        b, robots = cfg.ppo.minibatch_size, 100
        ppo = dataclasses.replace(cfg.ppo, epochs=1, num_envs=1, rollout_steps=b)
        policy = ActorCritic(cfg.policy)
        optimizer = make_optimizer(policy, ppo, torch.device("cpu"))
        gen = torch.Generator().manual_seed(0)
        ids = torch.arange(b) % robots
        obs = random_robots(robots, generator=gen).observe(ids, gen)
        actions = torch.rand(b, 12, 2, generator=gen) * 2 - 1
        with torch.no_grad():
            log_probs, _, values = policy.evaluate_actions(obs, actions, ids)
        batch = {{"obs": obs, "actions": actions, "log_probs": log_probs, "values": values,
                  "advantages": torch.randn(b, generator=gen), "returns": values + 1,
                  "robot_ids": ids}}
        ppo_update(policy, optimizer, batch, ppo, gen)  # first-use costs: the learner's base
        open("/proc/self/clear_refs", "w").write("5")  # the peak starts here
        before = status("VmRSS:")
        ppo_update(policy, optimizer, batch, ppo, gen)
        real = status("VmHWM:") - before
        _, activations = memory.learner_bytes(cfg, robots, b)
        print(activations + b * memory.rollout_bytes(1, 1, cfg), real)
    """
    out = _run_python(script, env={"MALLOC_MMAP_THRESHOLD_": "131072"})  # freed goes back
    estimate, real = map(float, out.split())
    assert close(estimate, real), (estimate, real)


def test_a_whole_smoke_run_peaks_near_the_estimate(suite, tmp_path):
    sizes = ["ppo.num_envs=4", "ppo.rollout_steps=256", "ppo.minibatch_size=512"]
    cfg = resolve_train_config("smoke", {"ppo": {"num_envs": 4, "rollout_steps": 256,
                                                 "minibatch_size": 512}})  # fmt: skip
    done, _, peak_mb = run_modumorph(["train", "--preset", "smoke", "--robots", suite, "--out",
                                      tmp_path / "run", "--no-eval", "--no-progress", *sizes],
                                     tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    estimate = memory.estimate_memory(cfg, 2).peak
    assert close(estimate, peak_mb * 2**20), (estimate, peak_mb * 2**20)


# -- the check ----------------------------------------------------------------------------------


@pytest.fixture
def no_policy(monkeypatch):
    """The naming and splitting tests need no policy measured: the learner's part is 0."""
    monkeypatch.setattr(memory, "learner_bytes", lambda cfg, robots, minibatch: (0.0, 0.0))


def test_check_refuses_naming_the_setting_and_warns_above_half(no_policy, capsys):
    cfg = resolve_train_config("smoke", {"ppo": {"rollout_steps": 100_000}})
    est = memory.estimate_memory(cfg, 3)
    assert est.largest.what == "the rollout"
    with pytest.raises(ConfigError) as exc:
        memory.check_memory(cfg, 3, available=int(est.peak * 0.9))
    line = str(exc.value)
    assert "\n" not in line and line.startswith("ppo.num_envs=2 x ppo.rollout_steps=100000: ")
    assert "the rollout needs about" in line and "available" in line
    memory.check_memory(cfg, 3, available=int(est.peak * 1.5))
    warning = capsys.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and warning[0].startswith("modumorph: warning: the run needs about")
    memory.check_memory(cfg, 3, available=int(est.peak * 3))
    assert capsys.readouterr().err == ""


def test_envs_and_workers_are_named_by_their_settings(no_policy):
    envs = memory.estimate_memory(resolve_train_config("smoke", {"ppo": {"num_envs": 50_000}}), 3)
    assert envs.largest.field == "ppo.num_envs=50000" and "env pool" in envs.largest.what
    many = memory.estimate_memory(resolve_train_config("cpu", {"workers": 1000,
                                                              "ppo": {"num_envs": 1000}}), 3)  # fmt: skip
    assert {"workers=1000", "ppo.num_envs=1000"} >= {many.largest.field}


def test_local_ranks_multiply_and_a_global_batch_is_split(no_policy):
    cfg = resolve_train_config("smoke", {"ppo": {"num_envs": 4, "rollout_steps": 4096}})
    one = memory.estimate_memory(cfg, 3).part("the rollout").nbytes
    two = memory.estimate_memory(cfg, 3, world_size=2, local_ranks=2).part("the rollout").nbytes
    assert two == pytest.approx(2 * one)
    split = resolve_train_config("smoke", {"global_batch": True, "ppo": {
        "num_envs": 4, "rollout_steps": 4096, "minibatch_size": 64}})  # fmt: skip
    shared = memory.estimate_memory(split, 3, world_size=2, local_ranks=2)
    assert shared.part("the rollout").nbytes == pytest.approx(one)
