"""The one episode loop: what it records equals a plain replay through ``ActorCritic.act``
with a seeded generator (the acting call's own sampling), it runs its inference on one
thread, and it is the only evaluation module that sets torch's thread count."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

from modumorph.evaluation import analysis
from modumorph.evaluation.episode_loop import EpisodeLoop
from modumorph.policies.inputs import torch_observation
from modumorph.policies.stepper import RolloutStepper
from tests.evaluation import ScriptedPolicy, identity_normalizer, make_dummy
from tests.evaluation.test_figures import make_robots, make_run

STEPS = 8


@pytest.fixture(scope="module")
def robots(tmp_path_factory) -> list[Path]:
    return make_robots(tmp_path_factory.mktemp("robots"), count=2, seed=4)


def _plain_replay(run, robot: Path, steps: int, seed: int, deterministic: bool):
    """Controls, rewards and first-step attention of a step-by-step replay of the policy on
    a single env, sampling through ``act``'s generator."""
    from modumorph.envs.unimal_env import EnvConfig, UnimalEnv
    from modumorph.robots.morphology import load_morphology

    morph = load_morphology(robot, require_metadata=False)
    cfg = EnvConfig(num_tokens=run.config.num_tokens, terminate_on_fall=False,
                    torso_start_pose=run.config.torso_start_pose)  # fmt: skip
    env = UnimalEnv(morph, run.config.task, config=cfg)
    b = env.obs_builder
    lo, hi = (env.model.actuator_ctrlrange[b.ctrl_ids, i] for i in (0, 1))
    gen = torch.Generator().manual_seed(seed)
    controls, rewards, record = [], [], []
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        tobs = torch_observation({k: v[None] for k, v in obs.items()}, run.policy.obs_norm)
        with torch.no_grad():
            action = run.policy.act(tobs, torch.zeros(1, dtype=torch.long), deterministic,
                                    generator=gen, with_value=False,
                                    record=record if t == 0 else None)[0][0].numpy()  # fmt: skip
        controls.append(np.clip(action[b.ctrl_token, b.ctrl_slot], lo, hi))
        obs, reward, _, _, _ = env.step(action)
        rewards.append(reward)
    env.close()
    n = morph.num_tokens
    attention = np.stack([a[0, :, :n, :n].float().numpy() for a in record]) if record else None
    return np.array(controls), np.array(rewards), attention


@pytest.mark.parametrize("method", ["modumorph", "metamorph-star", "mlp"])
@pytest.mark.parametrize("deterministic", [False, True])
def test_a_trajectory_equals_a_plain_replay_through_act(tmp_path, robots, method, deterministic):
    run = analysis.load_run(make_run(tmp_path / "run", robots[0].parent.parent, method=method))
    got = analysis.record_trajectory(run, robots[1], steps=STEPS, seed=3,
                                     deterministic=deterministic)  # fmt: skip
    controls, rewards, attention = _plain_replay(run, robots[1], STEPS, 3, deterministic)
    np.testing.assert_allclose(got.controls, controls, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.rewards, rewards, rtol=1e-5, atol=1e-6)
    assert got.steps == STEPS and not got.frames
    if method == "mlp":
        assert attention is None and got.attention is None
    else:
        np.testing.assert_allclose(got.attention, attention, rtol=1e-5, atol=1e-6)


def test_zero_shot_per_robot_returns_equal_a_plain_replay_through_act(tmp_path, robots):
    """The robot-by-robot engine's sampled returns: each block's envs reset from its seed
    and acting through ``act`` with the block's generator, until every recorded episode ends."""
    from modumorph.envs.vector import MultiRobotVectorEnv
    from modumorph.evaluation.zero_shot import EvalProtocol, evaluate_robots, suite_factory
    from modumorph.evaluation.zero_shot_engines import EvalSampler, block_seeds
    from modumorph.robots.suites import open_suite

    run = analysis.load_run(make_run(tmp_path / "run", robots[0].parent.parent))
    suite = open_suite(robots[0].parent.parent)
    protocol = EvalProtocol(episodes=2, episode_steps=STEPS, seed=11)
    make_env, _ = suite_factory(suite, run.task, protocol, run.config.num_tokens)
    got = evaluate_robots(run.policy, run.obs_norm, make_env, suite.names, protocol, batch=1)
    envs = MultiRobotVectorEnv(make_env, len(suite.names), 2, EvalSampler(len(suite.names)),
                               seed=protocol.seed)  # fmt: skip
    stepper = RolloutStepper(run.policy)
    try:
        for robot, result in enumerate(got):
            env_seed, noise_seed = block_seeds(protocol.seed, result.name, 0)
            gen = torch.Generator().manual_seed(noise_seed)
            envs.sampler.robot = robot
            obs, info = envs.reset(seed=env_seed, options={"robot_ids": [robot] * 2})
            returns = [None, None]
            while None in returns:
                with torch.inference_mode():
                    action = stepper.act(torch_observation(obs, run.obs_norm),
                                         torch.as_tensor(info["robot_id"]), generator=gen,
                                         with_value=False)[0].numpy()  # fmt: skip
                obs, _, _, _, info = envs.step(action)
                for i in np.flatnonzero(info.get("_episode", [])):
                    if returns[i] is None:
                        returns[i] = info["episode"]["r"][i]
            np.testing.assert_allclose(result.returns, returns, rtol=1e-5, atol=1e-6)
    finally:
        envs.close()


class _Threads:
    """An observer of two steps of a batch of one that notes torch's thread count."""

    def __init__(self):
        self.seen: list[int] = []

    def start(self, env):
        obs, info = env.reset(seed=0)
        return {k: v[None] for k, v in obs.items()}, [0]

    def noise(self, shape):
        self.seen.append(torch.get_num_threads())
        return torch.zeros(shape)

    def record(self):
        return None

    def stepped(self, env, action, obs, reward, terminated, truncated, info):
        return None if len(self.seen) == 2 else ({k: v[None] for k, v in obs.items()}, [0])


class _One:
    def __init__(self, env):
        self.env = env

    def reset(self, seed):
        return self.env.reset(seed=seed)

    def step(self, action):
        return self.env.step(action[0])


def test_the_loop_acts_on_one_thread_and_puts_the_count_back():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        observer = _Threads()
        EpisodeLoop(ScriptedPolicy(), identity_normalizer()).run(_One(make_dummy(0)), observer)
        assert observer.seen == [1, 1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_only_the_episode_loop_sets_the_thread_count():
    folder = Path(analysis.__file__).parent
    setters = set()
    for path in folder.glob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        names = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        names |= {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        names |= {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
        if names & {"set_num_threads", "inference_threads"}:
            setters.add(path.name)
    assert setters == {"episode_loop.py"}
