"""MultiRobotVectorEnv.reset_envs: new episodes in some envs only, with explicit seeds."""

from __future__ import annotations

import numpy as np
import pytest

from modumorph.envs.vector import MultiRobotVectorEnv, first_episode_seed
from modumorph.errors import ConfigError, ModumorphError
from tests.envs.test_vector import DummyEnv, S, episode_length, make_dummy


def _u(robot: int, seed: int) -> float:
    """The seeded draw a dummy env of ``robot`` shows in its first observation."""
    obs, _ = DummyEnv(robot).reset(seed=seed)
    return float(obs["proprioceptive"][0, 2])


def test_first_episode_seed_is_the_seed_of_each_envs_episode_at_reset():
    envs = MultiRobotVectorEnv(make_dummy, 5, 3, in_process=True)
    obs, _ = envs.reset(seed=7, options={"robot_ids": [4, 1, 4]})
    for k, robot in enumerate([4, 1, 4]):
        assert obs["proprioceptive"][k, 0, 2] == np.float32(_u(robot, first_episode_seed(7, k)))
    envs.close()


class RobotTwo:
    """Every autoreset onto robot 2 (the shared sampler's draws then do not depend on
    which envs finished when)."""

    num_robots = 5

    def sample(self, n):
        return np.full(n, 2, np.int64)

    def update(self, robot_ids, lengths):
        pass

    def end_iteration(self):
        pass

    def probabilities(self):
        return np.eye(5)[2]

    def reseed(self, seed):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


@pytest.mark.parametrize("workers", [0, 2])
def test_only_the_given_envs_restart_with_the_given_robots_and_seeds(workers):
    envs = MultiRobotVectorEnv(make_dummy, 5, 4, RobotTwo(), num_workers=workers, seed=3)
    plain = MultiRobotVectorEnv(make_dummy, 5, 4, RobotTwo(), in_process=True, seed=3)
    robots = [0, 1, 2, 3]
    for e in (envs, plain):
        e.reset(seed=7, options={"robot_ids": robots})
        e.step(np.zeros((4, S, 2)))
    obs = envs.reset_envs([3, 1], [4, 0], [11, 12])
    np.testing.assert_array_equal(envs.robot_ids, [0, 0, 2, 4])
    assert tuple(obs["proprioceptive"][3, 0, :3]) == (4, 0, np.float32(_u(4, 11)))
    assert tuple(obs["proprioceptive"][1, 0, :3]) == (0, 0, np.float32(_u(0, 12)))
    ended = {}
    for _ in range(12):  # the untouched envs carry on exactly as without reset_envs
        obs, _, _, _, info = envs.step(np.zeros((4, S, 2)))
        ref, _, _, _, ref_info = plain.step(np.zeros((4, S, 2)))
        for i in (0, 2):
            np.testing.assert_array_equal(obs["proprioceptive"][i], ref["proprioceptive"][i])
            assert info["robot_id"][i] == ref_info["robot_id"][i]
        for i in (1, 3):
            if info["_episode"][i] and i not in ended:
                ended[i] = int(info["episode"]["l"][i])
    # the restarted episodes count their steps from the new start
    assert ended == {1: episode_length(0), 3: episode_length(4)}
    envs.close()
    plain.close()


def test_bad_arguments_are_one_line_errors():
    envs = MultiRobotVectorEnv(make_dummy, 5, 3, in_process=True)
    with pytest.raises(ModumorphError, match="before reset_envs"):
        envs.reset_envs([0], [1], [2])
    envs.reset()
    for args in (([0, 0], [1, 1], [2, 3]), ([0], [5], [2]), ([3], [1], [2]), ([0], [1], [])):
        with pytest.raises(ConfigError, match="reset_envs: expected distinct env indices"):
            envs.reset_envs(*args)
    assert envs.reset_envs([], [], [])["proprioceptive"].shape == (3, S, 52)
    envs.close()
