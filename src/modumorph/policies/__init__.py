"""Controllers: MetaMorph / MetaMorph* transformers, ModuMorph's FA and HN modulation, the
single-robot MLP baseline, the actor-critic wrapper and deployment export.

Typical use::

    from modumorph.policies import make_policy
    policy = make_policy("modumorph", task="vt")            # paper size
    action, log_prob, value = policy.act(obs, robot_ids)     # obs: contract dict, batched
    log_prob, entropy, value = policy.evaluate_actions(obs, action, robot_ids)
"""

from .actor_critic import ActorCritic
from .controller import TokenController
from .export import (
    DeployedMLP,
    DeployedPolicy,
    export_policy,
    load_deployed,
    save_deployed,
    to_exported_program,
    to_torchscript,
)
from .grouping import RobotGroups, grouped_linear
from .inputs import PolicyInput
from .mlp import MLPController
from .policy_config import HEIGHT_MAP_DIM, HeightMapConfig, PolicyConfig
from .presets import (
    METHODS,
    SIZES,
    TASKS,
    make_config,
    make_policy,
    resolve_method,
    resolve_task,
)
from .stepper import RolloutStepper
from .synthetic import SyntheticRobots, random_robots

__all__ = [
    "ActorCritic",
    "PolicyInput",
    "RolloutStepper",
    "PolicyConfig",
    "HeightMapConfig",
    "HEIGHT_MAP_DIM",
    "TokenController",
    "MLPController",
    "RobotGroups",
    "grouped_linear",
    "DeployedPolicy",
    "DeployedMLP",
    "export_policy",
    "to_exported_program",
    "to_torchscript",
    "save_deployed",
    "load_deployed",
    "METHODS",
    "TASKS",
    "SIZES",
    "make_config",
    "make_policy",
    "resolve_method",
    "resolve_task",
    "SyntheticRobots",
    "random_robots",
]
