"""The five tasks of the paper, each one declarative :class:`TaskSpec`, in one place.

A task is its rules (the :class:`~.base.Task` class that builds the arena, scores the reward
and ends episodes), its terms (the published per-task settings, on top of the
:class:`~.settings.TaskConfig` defaults), its observation extras (a height map, from the
rules), what the policy's decoder needs, the paper's KL early-stopping threshold per method
(table "ES"), its step budget, the evaluation's fall rule and a one-line description. The
env, the policy presets, the training config, the zero-shot evaluation, the comparison
tables and the command help all read the specs here: adding a task is one entry below (and
its rules class, if none of the existing ones fits).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

from modumorph.envs.tasks.base import Task
from modumorph.envs.tasks.corridor import CorridorTask
from modumorph.envs.tasks.locomotion import ExplorationTask, FlatTask, InclineTask
from modumorph.envs.tasks.settings import FIELDS, TaskConfig, freeze, validate
from modumorph.errors import ConfigError

# The KL early-stopping threshold of the methods that table "ES" leaves out: MetaMorph keeps
# the published code's default (its KL target coefficient 20 gives 0.2) everywhere, and the
# MLP baseline gets the same.
PUBLISHED_KL = 0.2


def _kl(star: float, fa: float, hn: float, modumorph: float) -> dict[str, float]:
    """Table "ES" (Appendix B) for one task: the best threshold of each method."""
    return {"metamorph-star": star, "fa": fa, "hn": hn, "modumorph": modumorph,
            "metamorph": PUBLISHED_KL, "mlp": PUBLISHED_KL}  # fmt: skip


@dataclass(frozen=True)
class TaskSpec:
    """Everything the library knows about one task."""

    name: str
    description: str  # one line, for the command help and the docs
    label: str  # in the comparison tables
    rules: type[Task]
    terms: dict = field(default_factory=dict)  # TaskConfig fields that differ from the defaults
    aliases: tuple[str, ...] = ()  # other names it goes by (any case)
    decoder_dims: tuple[int, ...] | None = (
        None  # the policy decoder's hidden dims (None: the size's)
    )
    kl_threshold: dict[str, float] = field(default_factory=dict)  # per method (table "ES")
    paper_steps: int = 100_000_000  # the paper's multi-robot step budget
    eval_falls_waived: bool = False  # the published evaluation does not end episodes on falls

    @property
    def height_map(self) -> bool:
        """Whether the observation has a height map (and the policy a height-map branch)."""
        return self.rules.uses_height_map


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            "ft", "flat terrain: walk forward (+x) on a 200 x 200 m floor", "FT", FlatTask,
            terms=dict(size=(100, 100, 1)),
            aliases=("flat", "flat_terrain", "locomotion"),
            kl_threshold=_kl(0.05, 0.05, 0.05, 0.05), eval_falls_waived=True,
        ),
        TaskSpec(
            "incline", "walk up a slab tilted by 10 degrees along +x", "Incline", InclineTask,
            terms=dict(stand_height_ratio=0.2, size=(75, 20, 1), start_flat=75,
                       types=("curve_slope",), boundary_walls=False, incline_angle=-10.0),
            kl_threshold=_kl(0.03, 0.05, 0.05, 0.05),
        ),
        TaskSpec(
            "exploration", "visit new 1 m cells of a walled 100 x 100 m arena",
            "Exploration", ExplorationTask,
            terms=dict(forward_reward_weight=0.0, size=(50, 50, 1), start_flat=0,
                       flat_length_range=(50, 50, 1), hfield_length_range=(50, 50, 1),
                       types=("curve_slope",), boundary_walls=True),
            kl_threshold=_kl(0.03, 0.03, 0.03, 0.03),
        ),
        TaskSpec(
            "vt", "variable terrain: a corridor of slopes, steps and rugged squares", "VT",
            CorridorTask,
            terms=dict(stand_height_ratio=0.3, size=(55, 20, 1), start_flat=3,
                       flat_length_range=(1, 3, 1),
                       types=("curve_slope", "steps", "rugged_square"), boundary_walls=False),
            aliases=("csr", "variable_terrain"),  # csr: the published code's config file
            decoder_dims=(64,), kl_threshold=_kl(0.03, 0.03, 0.03, 0.03),
            paper_steps=200_000_000, eval_falls_waived=True,
        ),
        TaskSpec(
            "obstacles", "a flat corridor with 50 boxes in the way", "Obstacles", CorridorTask,
            terms=dict(size=(50, 20, 1), start_flat=3, flat_length_range=(50, 20, 1),
                       types=("flat",), boundary_walls=True),
            aliases=("obstacle",),  # the published code's config file
            decoder_dims=(64, 64), kl_threshold=_kl(0.03, 0.03, 0.03, 0.03),
            paper_steps=200_000_000,
        ),
    )
}  # fmt: skip

# The one list of task names and of the other names they go by; everything that takes a task
# (the env, the policy presets, the training config, the commands) resolves it here.
TASK_NAMES = tuple(TASKS)
TASK_ALIASES = {alias: spec.name for spec in TASKS.values() for alias in spec.aliases}


def _did_you_mean(word: str, options) -> str:
    if word in TASK_ALIASES and TASK_ALIASES[word] in options:
        return f" (did you mean '{TASK_ALIASES[word]}'?)"
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""


def resolve_task(task: str | None) -> str:
    """Canonical task name of a name or alias, any case (``None`` means flat terrain); a
    :class:`ConfigError` names the closest valid one."""
    if task is None:
        return "ft"
    key = str(task).strip().lower()
    key = TASK_ALIASES.get(key, key)
    if key not in TASK_NAMES:
        match = difflib.get_close_matches(key, list(TASK_NAMES), n=1, cutoff=0.0)
        hint = f"; did you mean {match[0]!r}?" if match else ""
        raise ConfigError(f"unknown task {str(task)!r}{hint} (valid: {', '.join(TASK_NAMES)})")
    return key


def task_spec(task: str | None) -> TaskSpec:
    """The spec of a task name or alias (see :func:`resolve_task`)."""
    return TASKS[resolve_task(task)]


def task_config(name: str, **overrides) -> TaskConfig:
    """The reference configuration of task ``name`` with ``overrides`` (field=value) applied."""
    if name not in TASK_NAMES:
        raise ConfigError(
            f"unknown task {name!r}; expected one of {', '.join(TASK_NAMES)}"
            f"{_did_you_mean(str(name), TASK_NAMES)}"
        )
    settable = [f for f in FIELDS if f != "name"]
    for key in overrides:
        if key not in settable:
            raise ConfigError(
                f"unknown task config field {key!r} for task '{name}'"
                f"{_did_you_mean(key, settable)}; fields are {', '.join(settable)}"
            )
    spec = TASKS[name]
    values = {**spec.terms, **{k: freeze(v) for k, v in overrides.items()}}
    cfg = TaskConfig(name=name, **values)
    validate(cfg, spec.rules)
    return cfg


def make_task(config: TaskConfig | str) -> Task:
    """A fresh task object (one per env: it holds per-episode state)."""
    if isinstance(config, str):
        config = task_config(config)
    if not isinstance(config, TaskConfig):
        raise ConfigError(
            f"make_task: expected a TaskConfig or a task name, got {type(config).__name__}"
        )
    if config.name not in TASKS:
        raise ConfigError(
            f"unknown task {config.name!r}; expected one of {', '.join(TASK_NAMES)}"
            f"{_did_you_mean(config.name, TASK_NAMES)}"
        )
    return TASKS[config.name].rules(config)
