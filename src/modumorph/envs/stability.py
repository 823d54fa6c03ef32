"""How a robot stands and falls on flat terrain: the statistics that compare suites.

Unimal-100's robots were selected by evolution for locomotion; robots drawn from the design
space without selection mostly topple over at once. Three measurements tell the two apart,
all on the ``ft`` arena with the env's own fall rule (torso below half its standing height):

- **zero actions**: the step at which the robot falls with every motor off (or ``None`` if
  it stands for the whole test) - does the body hold itself up passively?
- **uniform random actions**: the lengths of episodes driven by random torques - does it
  survive flailing, as a policy's first attempts are?
- the **limb count** and **degrees of freedom** of the body.

:func:`measure_robot` runs one robot, :func:`summarise` turns many into the suite figures
that ``benchmarks/bench_suite_stats.py`` prints and that the default suite's selection
(:mod:`modumorph.robots.selection`) was tuned against. :func:`select` is that selection's
offline search: it lives here, above the robots, because its check runs the env.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from modumorph.envs.unimal_env import UnimalEnv
from modumorph.errors import ConfigError
from modumorph.robots.generate import generate_genome
from modumorph.robots.genome import GeneratedRobot, Genome, robot_from_genome, spawn_height
from modumorph.robots.morphology import Morphology, morphology_from_xml
from modumorph.robots.selection import LIMB_TARGETS, SelectionRule


@dataclass(frozen=True)
class RobotStability:
    """One robot's measurements (episode lengths in env steps of 4 physics steps)."""

    name: str
    num_limbs: int
    dof: int
    torso_z: float
    zero_fall: int | None  # step of the fall with zero actions, None = stood throughout
    random_lengths: tuple[int, ...]  # one per random-action episode, capped at its length


def measure_robot(
    morph: Morphology,
    *,
    zero_steps: int = 1000,
    random_episodes: int = 2,
    random_steps: int = 1000,
    seed: int = 0,
) -> RobotStability:
    """Zero-action and random-action episodes of ``morph`` on flat terrain.

    Uses :class:`~modumorph.envs.unimal_env.UnimalEnv` itself (reset noise, fall rule,
    physics blow-ups ending an episode), so the figures are what training sees. Episode
    ``k`` of the random test resets with seed ``seed + 1 + k`` and draws its actions from
    ``default_rng(seed)``; the zero-action episode resets with ``seed``.
    """
    env = UnimalEnv(morph, "ft")
    shape = env.action_space.shape
    env.reset(seed=seed)
    zero = np.zeros(shape, np.float32)
    zero_fall = None
    for t in range(1, zero_steps + 1):
        _, terminated, _, _, _ = env.step_state(zero, True)
        if terminated:
            zero_fall = t
            break
    rng = np.random.default_rng(seed)
    lengths = []
    for k in range(random_episodes):
        env.reset(seed=seed + 1 + k)
        t = 0
        while t < random_steps:
            t += 1
            _, terminated, _, _, _ = env.step_state(rng.uniform(-1.0, 1.0, shape), True)
            if terminated:
                break
        lengths.append(t)
    env.close()
    return RobotStability(
        name=morph.name,
        num_limbs=morph.num_limbs,
        dof=morph.dof,
        torso_z=morph.torso_z,
        zero_fall=zero_fall,
        random_lengths=tuple(lengths),
    )


@dataclass(frozen=True)
class SuiteStability:
    """The suite figures: fall fractions, random-action episode quartiles, body histograms."""

    robots: int
    fall_200: float  # fraction falling within 200 zero-action steps
    fall_1000: float  # ... within 1000
    random_quartiles: tuple[float, float, float]  # 25/50/75 % of random-action episode lengths
    limbs: dict[int, int]  # limb count -> robots
    dof: dict[int, int]

    def to_dict(self) -> dict:
        return {
            "robots": self.robots,
            "fall_200": self.fall_200,
            "fall_1000": self.fall_1000,
            "random_length_q25_q50_q75": list(self.random_quartiles),
            "limbs": {str(k): v for k, v in self.limbs.items()},
            "dof": {str(k): v for k, v in self.dof.items()},
        }


def summarise(records: list[RobotStability]) -> SuiteStability:
    """Suite figures; fall fractions count robots, quartiles pool all random episodes."""
    if not records:
        raise ValueError("no robots to summarise")
    falls = [r.zero_fall for r in records]
    lengths = np.concatenate([np.asarray(r.random_lengths, dtype=float) for r in records])
    q = np.percentile(lengths, [25, 50, 75])
    return SuiteStability(
        robots=len(records),
        fall_200=float(np.mean([f is not None and f <= 200 for f in falls])),
        fall_1000=float(np.mean([f is not None and f <= 1000 for f in falls])),
        random_quartiles=(float(q[0]), float(q[1]), float(q[2])),
        limbs=dict(sorted(Counter(r.num_limbs for r in records).items())),
        dof=dict(sorted(Counter(r.dof for r in records).items())),
    )


# The target of the default suite: each fall fraction within 10 points of the reference suite
# and the median random-action episode within 20 %.
FRACTION_TOLERANCE = 0.10
MEDIAN_TOLERANCE = 0.20


def target_misses(ours: SuiteStability, reference: SuiteStability) -> list[str]:
    """What keeps ``ours`` from standing like ``reference`` ([] = within the target)."""
    out = []
    for label, a, b in (
        ("fall within 200 steps", ours.fall_200, reference.fall_200),
        ("fall within 1000 steps", ours.fall_1000, reference.fall_1000),
    ):
        if abs(a - b) > FRACTION_TOLERANCE + 1e-12:
            out.append(f"{label}: {a:.0%} vs {b:.0%} (more than 10 points apart)")
    med_a, med_b = ours.random_quartiles[1], reference.random_quartiles[1]
    if abs(med_a - med_b) > MEDIAN_TOLERANCE * med_b + 1e-12:
        out.append(f"median random-action episode: {med_a:g} vs {med_b:g} steps (over 20 %)")
    return out


# The offline search that made robots.selection.DEFAULT_SELECTION.


def check_candidate(robot: GeneratedRobot, rule: SelectionRule) -> str | None:
    """None if ``robot`` passes the simulated check of ``rule``, else why not."""
    morph = morphology_from_xml(robot.xml, name=robot.name)
    result = measure_robot(
        morph,
        zero_steps=0,
        random_episodes=rule.survival_episodes,
        random_steps=rule.survival_steps,
        seed=rule.seed,
    )
    mean = float(np.mean(result.random_lengths))
    if mean < rule.min_mean_survival:
        return f"survives random actions {mean:g} steps on average (< {rule.min_mean_survival:g})"
    return None


def select(
    seed: int,
    count: int,
    rule: SelectionRule | None = None,
    *,
    prefix: str = "gen",
    progress: Callable[[int, int], None] | None = None,
) -> list[int]:
    """Indices of the first ``count`` candidates of ``seed`` that pass every check.

    ``progress(tried, kept)`` is called after each candidate. Takes minutes for 100 robots:
    this is how :data:`DEFAULT_SELECTION` was made, not something run on first use.
    """
    rule = rule or SelectionRule()
    if count < 0:
        raise ConfigError(f"count must be >= 0, got {count}")
    children = iter(())
    kept: list[int] = []
    index = -1
    batch = 256
    while len(kept) < count:
        index += 1
        if index % batch == 0:  # spawn children in blocks: candidate i is child i either way
            children = iter(np.random.SeedSequence(seed).spawn(index + batch)[index:])
        genome = _grow(next(children))
        if spawn_height(genome) <= rule.max_spawn_height:
            robot = robot_from_genome(genome, f"{prefix}-{seed}-{index}")
            if check_candidate(robot, rule) is None:
                kept.append(index)
        if progress is not None:
            progress(index + 1, len(kept))
    return kept


def _grow(child: np.random.SeedSequence) -> Genome:
    return generate_genome(np.random.default_rng(child), LIMB_TARGETS)
