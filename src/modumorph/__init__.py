"""modumorph: one policy for many robot bodies (ModuMorph, MetaMorph and baselines on UNIMAL).

Importing the package registers the gymnasium env ``modumorph/Unimal-v0`` (the entry point is
a string, so nothing heavy is imported until an env is made).
"""

import gymnasium as _gym

__version__ = "0.1.0"

ENV_ID = "modumorph/Unimal-v0"

if ENV_ID not in _gym.registry:
    # Episodes are truncated by the env itself at 1000 steps (EnvConfig.max_episode_steps),
    # so vector workers that build envs directly get the same semantics as gym.make.
    _gym.register(id=ENV_ID, entry_point="modumorph.envs.unimal_env:UnimalEnv")
