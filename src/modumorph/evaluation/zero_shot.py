"""Zero-shot rollouts: the raw return of fresh episodes of a frozen policy on every robot.

The unit of work is one robot. Its ``episodes`` slots are grouped in blocks of
``envs_per_robot`` envs of that robot (the published script ran 32 envs per robot); every
env contributes the return of its *first* episode, which starts from its own random initial
state. All randomness of a block (the envs' reset seeds and the action noise) is derived
from ``(protocol.seed, robot name, block index)`` alone, so a robot's returns do not depend
on which other robots are evaluated, in which order, with how many workers or how many
robots step together. That is what makes an evaluation both reproducible and resumable
robot by robot.

How the episodes are scheduled is :mod:`.zero_shot_engines` (both engines step through the
one episode loop, :mod:`.episode_loop`): by default the blocks of several robots
side by side in one vector env (``batch``), one policy call per step for all of them, each
finished env slot refilled with the next episode; ``batch=1`` runs one robot's block at a
time. This module holds the protocol, the entry point and the suite helpers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import torch

from modumorph.envs.factory import suite_env_factory
from modumorph.envs.tasks import TASKS
from modumorph.envs.unimal_env import EnvConfig
from modumorph.envs.vector import MultiRobotVectorEnv
from modumorph.errors import ConfigError, ModumorphError
from modumorph.evaluation.episode_loop import EpisodeLoop
from modumorph.evaluation.zero_shot_engines import (
    EpisodeQueue,
    EvalSampler,
    RobotResult,
    run_batched,
    run_per_robot,
)
from modumorph.evaluation.zero_shot_engines import block_seeds as block_seeds
from modumorph.policies.normalize import ObsNormalizer
from modumorph.robots.suites import Suite

PROTOCOL_EPISODES = {"paper": 64, "published": 32}
"""Default episodes per robot: the paper's 64 rollouts, the published script's 32 envs."""

FALL_WAIVED_TASKS = tuple(name for name, spec in TASKS.items() if spec.eval_falls_waived)
"""Tasks whose evaluation episodes do not end on falls unless ``terminate_on_fall`` is set.

The published evaluation script's no-fall-termination flag reached only the locomotion tasks
(flat and variable terrain); incline, exploration and obstacles always ended episodes on
falls. Both protocols follow that rule: the paper does not say how it handled falls, and that
script is the only evaluation code its authors released."""

OBS_KEYS = ("context", "limb_mask", "action_mask", "height_map")


@dataclass(frozen=True)
class EvalProtocol:
    """How a policy is evaluated; every field is recorded with the results.

    ``paper``: 64 rollouts per robot from random initial states (the paper's Evaluation Setup;
    it does not say whether actions were sampled, so ``deterministic`` chooses).
    ``published``: the published evaluation script: the first episode of each of 32 envs.
    Both default to the published script's other choices: sampled actions, and falls end
    episodes on incline, exploration and obstacles but not on ft and vt
    (:data:`FALL_WAIVED_TASKS`, :meth:`ends_on_fall`).
    """

    episodes: int = 32
    deterministic: bool = False  # True: the Gaussian's mean; False: sampled actions
    # True: falls end episodes in every task; False: not on ft and vt (the published rule)
    terminate_on_fall: bool = False
    seed: int = 1409
    name: str = "published"
    envs_per_robot: int = 32  # envs run together per robot (block size)
    episode_steps: int = 1000  # the env's time limit (1000 in the reference)

    def __post_init__(self) -> None:
        for key in ("episodes", "envs_per_robot", "episode_steps"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"evaluation {key}: expected a positive integer, got {value!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"evaluation seed: expected a non-negative integer, got {self.seed}")

    @property
    def block(self) -> int:
        """Envs stepped together for one robot."""
        return min(self.envs_per_robot, self.episodes)

    def ends_on_fall(self, task: str) -> bool:
        """Whether a fall ends an evaluation episode on ``task`` (a canonical task name)."""
        return self.terminate_on_fall or task not in FALL_WAIVED_TASKS

    def falls(self, task: str | None = None) -> str:
        """The fall rule in words, for ``task`` or for every task."""
        if self.terminate_on_fall:
            return "episodes end on falls"
        rule = "published rule: falls waived on ft and vt only"
        if task is None:
            return f"no fall termination on ft and vt, episodes end on falls elsewhere ({rule})"
        if self.ends_on_fall(task):
            return f"episodes end on falls ({rule})"
        return f"no fall termination ({rule})"

    def describe(self, task: str | None = None) -> str:
        """The protocol in words; a count of episodes other than the paper's 64 per robot
        says so (and other than the published script's 32 under its name)."""
        paper = PROTOCOL_EPISODES["paper"]
        own = PROTOCOL_EPISODES.get(self.name)
        notes = []
        if self.name == "published" and own != self.episodes:
            notes.append(f"the published script's is {own}")
        if self.episodes != paper:
            notes.append(f"the paper's is {paper}" if not notes else f"the paper's {paper}")
        departs = f" ({', '.join(notes)})" if notes else ""
        return (
            f"{self.name}: {_plural(self.episodes, 'episode')} per robot{departs}, "
            f"{'deterministic (mean) actions' if self.deterministic else 'sampled actions'}, "
            f"{self.falls(task)}, "
            f"seed {self.seed}, {_plural(self.block, 'env')} per robot, "
            f"{self.episode_steps}-step limit"
        )

    @property
    def tag(self) -> str:
        """Short name for output folders: the protocol plus every non-default flag."""
        parts = [self.name]
        if self.episodes != PROTOCOL_EPISODES.get(self.name, self.episodes):
            parts.append(f"e{self.episodes}")
        if self.deterministic:
            parts.append("det")
        if self.terminate_on_fall:
            parts.append("fall")
        if self.seed != EvalProtocol.seed:
            parts.append(f"s{self.seed}")
        if self.envs_per_robot != EvalProtocol.envs_per_robot:
            parts.append(f"b{self.envs_per_robot}")
        if self.episode_steps != EvalProtocol.episode_steps:
            parts.append(f"t{self.episode_steps}")
        return "_".join(parts)

    def to_dict(self, task: str | None = None) -> dict[str, Any]:
        """The fields, the tasks whose falls are waived, and the description; with ``task``
        also ``ends_on_fall``, the rule this evaluation ran under."""
        out = {
            **asdict(self),
            "falls_waived_on": [] if self.terminate_on_fall else list(FALL_WAIVED_TASKS),
        }
        if task is not None:
            out["ends_on_fall"] = self.ends_on_fall(task)
        out["description"] = self.describe(task)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalProtocol:
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def make_protocol(
    name: str = "paper",
    episodes: int | None = None,
    deterministic: bool = False,
    terminate_on_fall: bool = False,
    seed: int = 1409,
    episode_steps: int = 1000,
) -> EvalProtocol:
    """A named protocol (``paper`` or ``published``) with the flags given."""
    if name not in PROTOCOL_EPISODES:
        raise ConfigError(f"unknown protocol {name!r}; expected paper or published")
    return EvalProtocol(
        episodes=PROTOCOL_EPISODES[name] if episodes is None else episodes,
        deterministic=deterministic,
        terminate_on_fall=terminate_on_fall,
        seed=seed,
        name=name,
        episode_steps=episode_steps,
    )


class Actor(Protocol):
    """What the evaluator needs of a policy (``ActorCritic`` has it; tests script it): its
    one acting call, whose mean (``deterministic=True``) the episode loop takes and adds
    ``exp(log_std) * noise`` to, with each episode's own noise rows."""

    log_std: torch.Tensor

    def act(
        self,
        obs: dict[str, torch.Tensor],
        robot_ids: torch.Tensor | None = None,
        deterministic: bool = False,
        *,
        with_value: bool = True,
        record: list[torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]: ...

    def eval(self): ...


def default_batch(protocol: EvalProtocol) -> int:
    """Robots stepped together by default: ``envs_per_robot`` env slots in all, in whole
    blocks (1 with 32 or more episodes per robot: then one robot's block fills them)."""
    return max(1, protocol.envs_per_robot // protocol.block)


def even_slots(episodes: int, most: int) -> int:
    """Env slots of a batched evaluation of ``episodes`` episodes, at most ``most``: the
    fewest that run them in as many rounds as ``most`` slots would. Why: every slot steps
    until the last episode ends, so with episodes of equal length (FT's 1,000 steps) 80
    episodes in 32 slots step 96 slot-episodes (the last round half idle), in 27 slots 81."""
    rounds = -(-episodes // most)
    return -(-episodes // rounds)


def evaluate_robots(
    policy: Actor,
    obs_norm: ObsNormalizer,
    make_env: Callable,
    names: Sequence[str],
    protocol: EvalProtocol,
    workers: int = 0,
    todo: Sequence[int] | None = None,
    on_result: Callable[[RobotResult], None] | None = None,
    batch: int | None = None,
) -> list[RobotResult]:
    """Evaluate robots ``todo`` (indices into ``names``, default all) of an env factory.

    ``make_env(robot_id) -> env`` must be picklable when ``workers > 0``. ``batch``: the
    robots whose blocks step side by side (default :func:`default_batch`); 1 runs the
    robots one after the other (:mod:`.zero_shot_engines`). The returns are the same either
    way.
    ``on_result`` is called after each robot, in ``todo`` order (the evaluator writes it to
    disk there). Returns the results in order.
    """
    todo = list(range(len(names)) if todo is None else todo)
    batch = default_batch(protocol) if batch is None else batch
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ConfigError(f"evaluation batch: expected a positive integer, got {batch!r}")
    if not todo:
        return []
    loop = EpisodeLoop(policy, obs_norm)  # one per evaluation: its per-slot cache serves all
    queue = None if batch == 1 else EpisodeQueue(names, protocol, todo)
    sampler = EvalSampler(len(names), None if queue is None else queue.upcoming)
    slots = protocol.block if queue is None else even_slots(len(queue), batch * protocol.block)
    per_worker = -(-slots // max(1, workers))
    envs = MultiRobotVectorEnv(
        make_env, len(names), slots, sampler, num_workers=workers, seed=protocol.seed,
        max_cached_envs=2 * per_worker, auto_update_sampler=queue is not None,
    )  # fmt: skip
    try:
        if queue is None:
            return run_per_robot(loop, envs, names, protocol, todo, on_result)
        return run_batched(loop, envs, queue, on_result)
    finally:
        envs.close()


# -- suites -------------------------------------------------------------------------------------


def robot_tokens(suite: Suite, name: str) -> int:
    """Limb tokens (torso included) of a suite robot: from its metadata, else from the MJCF."""
    import json

    meta = suite.metadata_path(name)
    if meta.is_file():
        try:
            num_limbs = json.loads(meta.read_text(encoding="utf-8")).get("num_limbs")
        except (OSError, ValueError):
            num_limbs = None
        if isinstance(num_limbs, int):
            return num_limbs + 1
    from modumorph.robots.morphology import load_morphology

    return load_morphology(suite.xml_path(name)).num_tokens


def check_tokens(suite: Suite, num_tokens: int) -> None:
    """One-line error for the first robot with more limb tokens than the model takes."""
    for name in suite.names:
        tokens = robot_tokens(suite, name)
        if tokens > num_tokens:
            raise ModumorphError(
                f"{suite.xml_path(name)}: robot {name} has {tokens} limb tokens but the model "
                f"takes {num_tokens}"
            )


def suite_factory(
    suite: Suite,
    task: str,
    protocol: EvalProtocol,
    num_tokens: int,
    torso_start_pose: bool = True,
):
    """``(make_env, num_robots)`` of a suite with the protocol's env options for ``task``.

    ``torso_start_pose`` must be the run's (``TrainConfig.torso_start_pose``), so that the
    policy sees the context it was trained with."""
    env_cfg = EnvConfig(
        num_tokens=num_tokens,
        terminate_on_fall=protocol.ends_on_fall(task),
        max_episode_steps=protocol.episode_steps,
        torso_start_pose=torso_start_pose,
    )
    return suite_env_factory(suite, task, env_cfg)
