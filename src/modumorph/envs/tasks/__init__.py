"""The five tasks of the paper: their specs, settings, arenas, rewards and termination rules.

:mod:`.registry` holds each task as one declarative :class:`TaskSpec` (read by the env, the
policy presets, the training config, the evaluation and the commands); :mod:`.settings` the
published per-task keys and the observation spec; :mod:`.base`, :mod:`.locomotion` and
:mod:`.corridor` the rules. The rules are the reference's (the published MetaMorph/ModuMorph
code) with the deliberate differences listed in ``docs/tasks.md``.
"""

from modumorph.envs.tasks.base import Task
from modumorph.envs.tasks.registry import (
    PUBLISHED_KL,
    TASK_ALIASES,
    TASK_NAMES,
    TASKS,
    TaskSpec,
    make_task,
    resolve_task,
    task_config,
    task_spec,
)
from modumorph.envs.tasks.settings import (
    HEIGHT_MAP_DIM,
    TaskConfig,
    action_space,
    observation_space,
)

__all__ = [
    "HEIGHT_MAP_DIM",
    "PUBLISHED_KL",
    "TASKS",
    "TASK_ALIASES",
    "TASK_NAMES",
    "Task",
    "TaskConfig",
    "TaskSpec",
    "action_space",
    "make_task",
    "observation_space",
    "resolve_task",
    "task_config",
    "task_spec",
]
