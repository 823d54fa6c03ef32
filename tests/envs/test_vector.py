"""MultiRobotVectorEnv: buffers, same-step autoreset, robot sampling, workers, failures.

Most tests run a tiny picklable dummy env whose episode length and rewards are known in
closed form, so every returned number can be checked exactly. One test runs the real
UNIMAL env on real robots when both are available.
"""

from __future__ import annotations

import functools
import gc
import os
import platform
import signal
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from modumorph.envs.sampling import BalancedSampler, UniformSampler
from modumorph.envs.unimal_env import action_space, observation_space
from modumorph.envs.vector import MultiRobotVectorEnv
from modumorph.errors import ConfigError, ModumorphError

S = 12  # token count, as in the contract


def episode_length(robot_id: int) -> int:
    return 3 + robot_id


class DummyEnv(gym.Env):
    """One 'robot': episodes of ``3 + robot_id`` steps, reward ``robot_id + 0.5 t + a[0, 0]``.

    Even robots terminate, odd robots are truncated. ``proprioceptive[0, :3]`` holds
    ``(robot_id, t, u)`` with ``u`` drawn from the env's seeded generator at reset, so the
    episode seeding is visible in the observations.
    """

    def __init__(self, robot_id: int, crash_robot: int | None = None, hard: bool | str = False):
        self.robot_id = robot_id
        self.crash_robot = crash_robot
        self.hard = hard
        self.observation_space = observation_space(S)
        self.action_space = action_space(S)
        self.t = 0
        self.u = 0.0

    def _obs(self) -> dict[str, np.ndarray]:
        proprio = np.zeros((S, 52), np.float32)
        proprio[0, :3] = (self.robot_id, self.t, self.u)
        limbs = min(S, 2 + self.robot_id)
        limb_mask = np.zeros(S, np.int8)
        limb_mask[:limbs] = 1
        action_mask = np.zeros((S, 2), np.int8)
        action_mask[1:limbs] = 1
        context = np.full((S, 35), self.robot_id / 10, np.float32) * limb_mask[:, None]
        return {
            "proprioceptive": proprio,
            "context": context,
            "limb_mask": limb_mask,
            "action_mask": action_mask,
        }

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.u = float(self.np_random.random())
        return self._obs(), {"robot_id": self.robot_id, "robot": f"dummy-{self.robot_id}"}

    def step(self, action):
        self.t += 1
        if self.robot_id == self.crash_robot and self.t == 2:
            if self.hard == "hang":
                time.sleep(60)
            elif self.hard:
                os._exit(3)
            raise RuntimeError("simulated physics blow-up")
        reward = self.robot_id + 0.5 * self.t + float(action[0, 0])
        end = self.t >= episode_length(self.robot_id)
        terminated = end and self.robot_id % 2 == 0
        truncated = end and self.robot_id % 2 == 1
        info = {
            "robot_id": self.robot_id,
            "robot": f"dummy-{self.robot_id}",
            "x_pos": 0.25 * self.t,
        }
        if end:
            info["unstable"] = self.robot_id == 2
        return self._obs(), reward, terminated, truncated, info


def make_dummy(robot_id: int, crash_robot: int | None = None, hard: bool | str = False) -> DummyEnv:
    return DummyEnv(robot_id, crash_robot, hard)


def make_broken(robot_id: int) -> DummyEnv:
    if robot_id == 1:
        raise FileNotFoundError("robot-1.xml: no such file")
    return DummyEnv(robot_id)


def expected_return(robot: int) -> float:
    length = episode_length(robot)
    return robot * length + 0.5 * length * (length + 1) / 2


@pytest.fixture
def alarm():
    """Fail instead of hanging the suite if a vector env deadlocks."""

    def _timeout(signum, frame):
        raise TimeoutError("test exceeded its time limit (vector env hang?)")

    old = signal.signal(signal.SIGALRM, _timeout)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def test_shapes_and_dtypes_of_everything_returned():
    envs = MultiRobotVectorEnv(
        make_dummy, num_robots=4, num_envs=3, sampler="uniform", in_process=True
    )
    obs, info = envs.reset(seed=0)
    want = {
        "proprioceptive": ((3, S, 52), np.float32),
        "context": ((3, S, 35), np.float32),
        "limb_mask": ((3, S), np.int8),
        "action_mask": ((3, S, 2), np.int8),
    }
    assert {k: (v.shape, v.dtype) for k, v in obs.items()} == want
    assert info["robot_id"].dtype == np.int64 and info["robot_id"].shape == (3,)
    assert envs.observation_space["proprioceptive"].shape == (3, S, 52)
    assert envs.action_space.shape == (3, S, 2)
    assert envs.num_workers == 0
    # one build per distinct robot, the parent's probe of robot 0 serving robot 0
    cached = set(info["robot_id"].tolist()) | {0}
    concurrent = 3 - len(set(info["robot_id"].tolist()))  # the same robot in two envs
    assert envs.envs_built == len(cached) + concurrent
    assert envs.preload() == 4 + concurrent  # robots not cached yet get built
    assert envs.preload() == 4 + concurrent  # nothing left to build
    assert envs.preload(copies=2) == 8

    obs, reward, terminated, truncated, info = envs.step(np.zeros((3, S, 2)))
    assert {k: (v.shape, v.dtype) for k, v in obs.items()} == want
    assert reward.dtype == np.float32 and reward.shape == (3,)
    assert terminated.dtype == np.bool_ and truncated.dtype == np.bool_
    assert terminated.shape == truncated.shape == (3,)
    assert info["robot_id"].dtype == np.int64
    assert info["_final_obs"].dtype == np.bool_
    assert {k: (v.shape, v.dtype) for k, v in info["final_obs"].items()} == want
    assert info["episode"]["r"].dtype == np.float64
    assert info["episode"]["l"].dtype == np.int64
    assert info["episode"]["robot_id"].dtype == np.int64
    # copies by default: the next step must not change what was returned
    before = obs["proprioceptive"].copy()
    envs.step(np.zeros((3, S, 2)))
    np.testing.assert_array_equal(obs["proprioceptive"], before)
    with pytest.raises(ModumorphError, match=r"must have shape \(3, 12, 2\).*got \(2, 12, 2\)"):
        envs.step(np.zeros((2, S, 2)))
    envs.close()


def test_same_step_autoreset_final_obs_episode_stats_and_sampled_robots():
    num_envs, num_robots = 3, 4
    envs = MultiRobotVectorEnv(
        make_dummy, num_robots, num_envs, sampler=UniformSampler(num_robots, rng=5), in_process=True
    )
    replica = UniformSampler(num_robots, rng=5)  # draws the same robots in the same order
    obs, info = envs.reset()
    robots = replica.sample(num_envs)
    np.testing.assert_array_equal(info["robot_id"], robots)
    np.testing.assert_array_equal(obs["proprioceptive"][:, 0, 0], robots)
    t = np.zeros(num_envs, dtype=int)
    finished = 0
    for _ in range(25):
        action = np.zeros((num_envs, S, 2), np.float32)
        obs, reward, terminated, truncated, info = envs.step(action)
        t += 1
        np.testing.assert_allclose(reward, robots + 0.5 * t)
        end = t == [episode_length(r) for r in robots]
        np.testing.assert_array_equal(terminated, end & (robots % 2 == 0))
        np.testing.assert_array_equal(truncated, end & (robots % 2 == 1))
        np.testing.assert_array_equal(info["_final_obs"], end)
        np.testing.assert_array_equal(info["_episode"], end)
        final = info["final_obs"]["proprioceptive"][:, 0, :2]
        np.testing.assert_array_equal(final, np.stack([robots, t], axis=1))  # true last obs
        for i in np.flatnonzero(end):
            assert info["episode"]["l"][i] == episode_length(robots[i])
            assert info["episode"]["r"][i] == pytest.approx(expected_return(robots[i]))
            assert info["episode"]["robot_id"][i] == robots[i]
            assert info["_unstable"][i] and info["unstable"][i] == (robots[i] == 2)
            assert info["x_pos"][i] == pytest.approx(0.25 * t[i])
            finished += 1
        assert (info["episode"]["robot_id"][~end] == -1).all()
        if end.any():
            robots = robots.copy()
            robots[end] = replica.sample(int(end.sum()))  # parent draws, in env order
            t[end] = 0
        else:
            assert "unstable" not in info
        np.testing.assert_array_equal(info["robot_id"], robots)
        # obs rows of reset envs already show the new episode (t = 0, new robot)
        np.testing.assert_array_equal(obs["proprioceptive"][:, 0, :2], np.stack([robots, t], 1))
    assert finished >= 8
    envs.close()


def test_finished_episodes_feed_the_balanced_sampler():
    sampler = BalancedSampler(3, rng=0, warmup_iters=1, init_episodes=2)
    envs = MultiRobotVectorEnv(make_dummy, 3, 4, sampler=sampler, in_process=True)
    envs.reset()
    finished = 0
    for _ in range(40):
        finished += int(envs.step(np.zeros((4, S, 2)))[4]["_episode"].sum())
    assert sampler.episode_counts.sum() == finished
    np.testing.assert_allclose(sampler.probabilities(), 1 / 3)  # still warming up
    envs.end_iteration()
    lengths = np.array([episode_length(r) for r in range(3)], dtype=float)
    np.testing.assert_allclose(sampler.lengths(), lengths)  # the dummy's exact lengths
    np.testing.assert_allclose(envs.sampler.probabilities(), (1 / lengths) / (1 / lengths).sum())
    envs.close()


def test_options_robot_ids_and_reset_seed_are_reproducible():
    envs = MultiRobotVectorEnv(make_dummy, 5, 4, sampler="balanced", in_process=True)
    obs, info = envs.reset(options={"robot_ids": [4, 4, 0, 1]})
    np.testing.assert_array_equal(info["robot_id"], [4, 4, 0, 1])
    assert obs["proprioceptive"][0, 0, 2] != obs["proprioceptive"][1, 0, 2]  # own seed streams

    def rollout(seed):
        obs, info = envs.reset(seed=seed)
        trace = [info["robot_id"], obs["proprioceptive"]]
        for _ in range(12):
            obs, _, _, _, info = envs.step(np.zeros((4, S, 2)))
            trace += [info["robot_id"], obs["proprioceptive"]]
        return trace

    first, second, other = rollout(3), rollout(3), rollout(4)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(first, other, strict=True))
    with pytest.raises(ConfigError, match="robot_ids"):
        envs.reset(options={"robot_ids": [0, 9, 0, 0]})
    envs.close()


def _trace(envs: MultiRobotVectorEnv, steps: int, nan_every: int = 0) -> list[np.ndarray]:
    """Everything returned over ``steps`` random steps (with a NaN action entry in a padded
    token of env 1, which every path ignores, at every ``nan_every``-th step)."""
    rng = np.random.default_rng(0)
    obs, info = envs.reset(seed=11)
    out = [*obs.values(), info["robot_id"]]
    for t in range(steps):
        action = rng.uniform(-1, 1, (envs.num_envs, S, 2))
        if nan_every and t % nan_every == 0:
            action[1, S - 1, t % 2] = np.nan  # no test robot has S tokens: padding
        obs, reward, terminated, truncated, info = envs.step(action)
        out += [
            *obs.values(),
            reward,
            terminated,
            truncated,
            info["robot_id"],
            *info["final_obs"].values(),
            info["episode"]["r"],
            info["episode"]["l"],
        ]
    return out


def test_slots_of_one_robot_reset_together_keep_their_envs():
    """Two slots of one robot reset at once (a block of an evaluation, envs truncated at
    the same step) reuse their own env objects: no env is closed and compiled again."""
    envs = MultiRobotVectorEnv(make_dummy, 3, 2, in_process=True)
    envs.reset(options={"robot_ids": [2, 2]})
    built = envs.envs_built
    envs.reset_envs([0, 1], [2, 2], [5, 6])
    envs.reset(seed=1, options={"robot_ids": [2, 2]})
    assert envs.envs_built == built
    envs.reset_envs([0, 1], [1, 2], [7, 8])  # robot 1 is new: one build
    assert envs.envs_built == built + 1
    envs.close()


def test_bounded_env_cache_evicts_and_changes_nothing_else():
    unbounded = MultiRobotVectorEnv(make_dummy, 6, 2, in_process=True)
    bounded = MultiRobotVectorEnv(make_dummy, 6, 2, in_process=True, max_cached_envs=3)
    for a, b in zip(_trace(unbounded, 40), _trace(bounded, 40), strict=True):
        np.testing.assert_array_equal(a, b)
    assert bounded._cores[0].pool.total <= 3
    assert bounded.envs_built > unbounded.envs_built  # evicted robots were rebuilt
    unbounded.close()
    bounded.close()


def test_the_env_pool_stays_bounded_by_slots_plus_robots_and_changes_nothing(monkeypatch):
    """A robot run in several slots at once leaves one free env behind, not every copy: over
    many episodes a worker holds at most its slots' envs plus one per robot; the episodes
    are those of a pool that kept every copy (the same trajectories). Each close offers the
    freed pages back to the system (HeapTrimmer)."""
    from modumorph.allocator import HeapTrimmer

    frees = []
    monkeypatch.setattr(HeapTrimmer, "after_free", lambda self: frees.append(1))
    alive = []

    class Counted(DummyEnv):
        def __init__(self, robot_id):
            super().__init__(robot_id)
            alive.append(self)

        def close(self):
            alive.remove(self)

    robots, slots = 3, 6  # 6 slots on 3 robots: every robot runs in several slots at once
    envs = MultiRobotVectorEnv(Counted, robots, slots, sampler="uniform", in_process=True)
    most = 0
    rng = np.random.default_rng(0)
    envs.reset(seed=3)
    for _ in range(200):
        envs.step(rng.uniform(-1, 1, (slots, S, 2)))
        most = max(most, len(alive))
    assert most <= slots + robots, most
    assert envs.envs_built > slots + robots  # copies were closed and built again
    assert len(frees) == envs.envs_built - len(alive) > 0  # every close
    expected = MultiRobotVectorEnv(make_dummy, robots, slots, sampler="uniform", in_process=True)
    expected.preload(copies=slots)  # every copy any episode can need: nothing is closed
    bounded = MultiRobotVectorEnv(Counted, robots, slots, sampler="uniform", in_process=True)
    for a, b in zip(_trace(expected, 60), _trace(bounded, 60), strict=True):
        np.testing.assert_array_equal(a, b)
    for e in (envs, expected, bounded):
        e.close()
    assert not alive


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="malloc_trim is glibc's",
)
def test_a_worker_gives_freed_heap_pages_back_while_it_waits(alarm):
    """Closed copies leave holes in a worker's heap; once they add up past the trimmer's
    slack, the worker hands them back when no step comes (the learner's update), not in the
    middle of a rollout."""
    from ._heavy_env import HeavyFactory

    def rss_mb(pid: int) -> float:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        raise AssertionError("no VmRSS")

    envs = MultiRobotVectorEnv(HeavyFactory(), 3, 6, sampler="uniform", num_workers=1)
    pid = envs._procs[0].pid
    rng = np.random.default_rng(0)
    envs.reset(seed=3)
    for _ in range(60):
        envs.step(rng.uniform(-1, 1, (6, S, 2)))
    busy = rss_mb(pid)
    time.sleep(0.5)  # idle: longer than IDLE_TRIM_S
    idle = rss_mb(pid)
    envs.close()
    assert envs.envs_built > 6 + 3  # copies were closed
    assert busy - idle > 40, (busy, idle)


def test_multiprocess_matches_in_process_and_closes_cleanly(alarm):
    envs = MultiRobotVectorEnv(make_dummy, 6, 5, sampler="uniform", in_process=True)
    expected = _trace(envs, 30)
    envs.close()
    envs = MultiRobotVectorEnv(make_dummy, 6, 5, sampler="uniform", num_workers=2)
    assert envs.num_workers == 2
    # compiled-env caching must not change results: preload every robot in both workers
    assert envs.preload() == 1 + 2 * 6  # parent's probe + every robot in both workers
    procs = list(envs._procs)
    got = _trace(envs, 30)
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(a, b)
    envs.close()
    envs.close()  # idempotent
    assert all(not p.is_alive() for p in procs)
    with pytest.raises(ModumorphError, match="after close"):
        envs.step(np.zeros((5, S, 2)))


def test_garbage_collection_stops_the_workers(alarm):
    envs = MultiRobotVectorEnv(make_dummy, 2, 2, num_workers=2)
    procs = list(envs._procs)
    assert all(p.is_alive() for p in procs)
    del envs
    gc.collect()
    assert all(not p.is_alive() for p in procs)


@pytest.mark.parametrize(
    ("hard", "timeout"),
    [(False, None), (True, None), (True, 30.0), ("hang", 1.0)],
    ids=["raises", "process-dies", "process-dies-with-timeout", "hangs"],
)
def test_a_crashing_env_raises_a_one_line_error_and_stops_the_workers(alarm, hard, timeout):
    factory = functools.partial(make_dummy, crash_robot=2, hard=hard)
    envs = MultiRobotVectorEnv(
        factory, 3, 4, sampler="uniform", num_workers=2, step_timeout_s=timeout
    )
    procs = list(envs._procs)
    envs.reset(seed=0, options={"robot_ids": [0, 1, 2, 0]})
    start = time.monotonic()
    with pytest.raises(ModumorphError) as excinfo:
        for _ in range(5):
            envs.step(np.zeros((4, S, 2)))
    message = str(excinfo.value)
    assert "\n" not in message
    if hard == "hang":
        assert "worker 1 (envs 2-3, robots [0, 2]) did not answer step within 1.0 s" in message
    elif hard:
        assert "worker 1 (envs 2-3, robots [0, 2]) died during step (exit code 3)" in message
    else:
        assert "env 2 (robot 2) failed in step: RuntimeError: simulated physics blow-up" in message
    assert time.monotonic() - start < 20
    assert all(not p.is_alive() for p in procs)
    assert envs.closed
    envs.close()


def test_in_process_failure_and_unpicklable_factory():
    envs = MultiRobotVectorEnv(functools.partial(make_dummy, crash_robot=1), 2, 2, in_process=True)
    envs.reset(options={"robot_ids": [0, 1]})
    envs.step(np.zeros((2, S, 2)))
    with pytest.raises(ModumorphError, match=r"env 1 \(robot 1\) failed in step"):
        envs.step(np.zeros((2, S, 2)))
    envs = MultiRobotVectorEnv(make_broken, 2, 2, in_process=True)
    with pytest.raises(
        ModumorphError,
        match=r"env 1 \(robot 1\) failed in make_env: "
        r"FileNotFoundError: robot-1.xml: no such file",
    ):
        envs.reset(options={"robot_ids": [0, 1]})
    with pytest.raises(ConfigError, match="unknown option"):
        MultiRobotVectorEnv(make_dummy, 2, 2, in_process=True, copy_obz=False)
    with pytest.raises(ConfigError, match="picklable"):
        MultiRobotVectorEnv(lambda r: DummyEnv(r), 2, 2, num_workers=1)


REAL_ROBOTS = Path("/work/shared/unimals_100/train/xml")


def _real_env_or_skip():
    if not REAL_ROBOTS.is_dir():
        pytest.skip(f"{REAL_ROBOTS} is absent (the shared UNIMAL-100 suite)")
    try:
        from modumorph.envs import unimal_env  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"modumorph.envs.unimal_env is not importable yet: {exc}")
    from modumorph.commands.bench.env import real_env_factory

    try:
        return real_env_factory(REAL_ROBOTS.parent, "ft", limit=3)
    except Exception as exc:  # the lead's env may still be in progress
        pytest.skip(f"the real env cannot be built yet: {type(exc).__name__}: {exc}")


def test_real_unimal_env_in_workers(alarm):
    factory, num_robots = _real_env_or_skip()
    envs = MultiRobotVectorEnv(factory, num_robots, 4, sampler="uniform", num_workers=2)
    obs, info = envs.reset(seed=0)
    assert obs["proprioceptive"].shape[0] == 4 and obs["proprioceptive"].dtype == np.float32
    assert set(obs) >= {"proprioceptive", "context", "limb_mask", "action_mask"}
    assert set(info["robot_id"].tolist()) <= set(range(num_robots))
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, reward, terminated, truncated, info = envs.step(
            rng.uniform(-1, 1, envs.action_space.shape)
        )
        assert np.isfinite(reward).all()
        assert np.isfinite(obs["proprioceptive"]).all()
        # rows of a robot's padded tokens stay zero
        pad = obs["limb_mask"] == 0
        assert (obs["proprioceptive"][pad] == 0).all()
    envs.close()


class _PlainStep(gym.Wrapper):
    """A wrapper that changes nothing but hides the fast-step contract: the generic worker
    path."""


def _blow_up_sometimes(robot_id: int, paths, task, config):
    """A real UNIMAL env whose physics is made to blow up at every 9th step."""
    from modumorph.envs.unimal_env import UnimalEnv

    class Unstable(UnimalEnv):
        def step_state(self, action, *args):
            if self._steps % 9 == 8:
                self.data.qvel[:] = 1e12  # MuJoCo flags this state and resets it
            return super().step_state(action, *args)

    return Unstable(paths[robot_id], task, robot_id=robot_id, config=config)


def _short_episode_factory(task: str = "ft", unstable: bool = False):
    _real_env_or_skip()
    from modumorph.envs.factory import make_unimal_env
    from modumorph.envs.unimal_env import EnvConfig

    paths = tuple(str(p) for p in sorted(REAL_ROBOTS.glob("*.xml"))[:3])
    config = EnvConfig(max_episode_steps=15)  # many resets in a short run
    make = _blow_up_sometimes if unstable else make_unimal_env
    return functools.partial(make, paths=paths, task=task, config=config), 3


@pytest.mark.parametrize(
    ("task", "unstable"), [("ft", False), ("vt", False), ("ft", True)], ids=["ft", "vt", "unstable"]
)
def test_unimal_batched_and_per_env_paths_match_the_generic_step_path(alarm, task, unstable):
    factory, num_robots = _short_episode_factory(task, unstable)
    generic = MultiRobotVectorEnv(lambda r: _PlainStep(factory(r)), num_robots, 4, in_process=True)
    expected = _trace(generic, 40, nan_every=3)
    generic.close()
    # batched (every env a UNIMAL env), in-process and in workers; per env
    # (one env of the worker is wrapped, which turns the batch off for that worker)
    mixed = functools.partial(_wrap_robot, factory=factory, robot=1)
    for make, workers in ((factory, 0), (factory, 2), (mixed, 0)):
        fast = MultiRobotVectorEnv(make, num_robots, 4, num_workers=workers)
        got = _trace(fast, 40, nan_every=3)
        if workers == 0:
            core = fast._cores[0]
            assert (len(core.batched) == 4) == (make is factory)
        fast.close()
        assert len(got) == len(expected)
        for a, b in zip(expected, got, strict=True):
            np.testing.assert_array_equal(a, b)


def test_a_nan_action_on_a_real_joint_is_refused_on_every_step_path(alarm):
    """A diverged policy's NaN actions end the run with a one-line error naming the env and
    its robot, whether the env steps batched, on its own or in a worker."""
    factory, num_robots = _short_episode_factory()
    mixed = functools.partial(_wrap_robot, factory=factory, robot=1)
    for make, workers in ((factory, 0), (factory, 2), (mixed, 0)):
        envs = MultiRobotVectorEnv(make, num_robots, 4, num_workers=workers)
        envs.reset(seed=0, options={"robot_ids": [0, 1, 2, 1]})
        action = np.zeros((4, S, 2))
        action[3, 1, 0] = np.nan  # token 1 of robot 1: a real limb's first joint
        with pytest.raises(ModumorphError) as excinfo:
            envs.step(action)
        message = str(excinfo.value)
        assert "\n" not in message and "env 3 (robot 1) failed in step" in message
        assert "action is not finite (nan at token 1, joint slot 0)" in message
        assert envs.closed
        envs.close()


def _wrap_robot(robot_id: int, factory, robot: int):
    env = factory(robot_id)
    return _PlainStep(env) if robot_id == robot else env


def test_views_instead_of_copies_are_read_only():
    views = MultiRobotVectorEnv(make_dummy, 3, 2, in_process=True, copy_obs=False)
    copies = MultiRobotVectorEnv(make_dummy, 3, 2, in_process=True)
    for envs in (views, copies):
        envs.reset(seed=1)
    for _ in range(6):
        a = views.step(np.zeros((2, S, 2)))[0]
        b = copies.step(np.zeros((2, S, 2)))[0]
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
            assert not a[key].flags.writeable and b[key].flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        a["context"][0] = 0
    views.close()
    copies.close()


def test_the_worker_steps_any_env_that_offers_the_fast_step_contract():
    """The worker relies on the protocol of envs/contract.py, not on the UNIMAL env's class:
    an env with only the three members is stepped through them, and a wrapper that hides
    them goes through the generic ``step``."""
    from modumorph.envs.contract import fast_steps
    from modumorph.envs.vector_worker import _stepper

    class Contract(gym.Env):
        calls: list = []

        def step(self, action):
            raise AssertionError("the generic step must not be used")

        @property
        def proprio_writer(self):
            return None

        def step_state(self, action, finite=False):
            self.calls.append("step_state")
            return 1.5, False, True, {}, True

        def write_obs(self, out, safe=False, statics=True, proprio=True):
            self.calls.append(("write_obs", safe, statics, proprio))
            out["x"][...] = 3

    assert fast_steps(Contract()) and not fast_steps(_PlainStep(Contract()))
    env, rows = Contract(), {"x": np.zeros(2)}
    assert _stepper(env)(np.zeros(2), rows) == (1.5, False, True, {})
    assert env.calls == ["step_state", ("write_obs", True, False, True)]
    assert (rows["x"] == 3).all()


def test_a_polling_first_worker_changes_timing_only():
    """``spin_wait_s`` (the first worker polls before it blocks) gives the same episodes as
    workers that block at once; a negative budget is a config error."""
    out = []
    for spin in (0.0, 0.05):
        envs = MultiRobotVectorEnv(make_dummy, 3, 4, num_workers=2, seed=5, spin_wait_s=spin)
        try:
            obs, _ = envs.reset(seed=5)
            rows = [obs["proprioceptive"].copy()]
            for t in range(6):
                time.sleep(0.01 * (t % 2))  # idle gaps longer and shorter than the budget
                obs, reward, *_ = envs.step(np.full((4, S, 2), 0.1 * t))
                rows += [obs["proprioceptive"].copy(), reward.copy()]
        finally:
            envs.close()
        out.append(rows)
    for a, b in zip(*out, strict=True):
        assert np.array_equal(a, b)
    with pytest.raises(ConfigError, match="spin_wait_s"):
        MultiRobotVectorEnv(make_dummy, 2, 2, num_workers=1, spin_wait_s=-1.0)


def test_no_worker_polls_on_a_single_cpu(monkeypatch):
    """With one CPU a polling worker would take it from the parent while the policy acts."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    envs = MultiRobotVectorEnv(make_dummy, 2, 2, in_process=True, spin_wait_s=0.05)
    assert envs._spin_s == 0.0
    envs.close()
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    envs = MultiRobotVectorEnv(make_dummy, 2, 2, in_process=True, spin_wait_s=0.05)
    assert envs._spin_s == 0.05
    envs.close()
