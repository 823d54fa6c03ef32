"""Which generated robots make the embedded default suite, and why.

Unimal-100's robots are the survivors of an evolution for locomotion; robots drawn straight
from the design space are not. Unselected, 87 of 100 generated robots fall within 200 steps
with their motors off (Unimal-100's train robots: 38) and random torques topple them in a
median of 34 steps (Unimal-100: 67), so a policy trained on them learns to lunge and fall.
The default suite therefore draws and keeps robots so that they stand and fall like
Unimal-100's train robots (``benchmarks/bench_suite_stats.py`` prints both side by side):

1. **Limb count.** Evolution grew the bodies: Unimal-100's train robots have 4 to 10 limbs
   (median 8), DERL's initial population 2 to 8. The target limb count T of a candidate is
   drawn from Unimal-100's train histogram (:data:`UNIMAL100_LIMB_COUNTS`) instead of {2..8};
   the candidate is then grown exactly as :func:`~modumorph.robots.generate.generate_genome`
   grows every robot.
2. **Spawn height** (no simulation): the torso spawns at most :attr:`SelectionRule.
   max_spawn_height` above the floor; 94 of Unimal-100's 100 train robots do, against a
   third of the candidates.
3. **Random-action survival**: two episodes of uniform random torques on flat terrain, each
   at most 300 steps, must last 70 steps or more on average (the env's own fall rule). A
   body that survives a policy's first random attempts long enough to learn from them is
   what the evolution kept.

About one candidate in 15 passes (train: 100 of 1,418, test: 100 of 1,654). The checks ran
once, offline (:func:`modumorph.envs.stability.select`, which runs the env); the indices of the kept candidates are stored in
:data:`DEFAULT_SELECTION`, so building the suite on first use only generates those robots
(seconds), and every machine gets the same files whatever its MuJoCo build does with chaotic
random-action episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modumorph.robots.genome import Genome

# Limb counts of Unimal-100's 100 train robots (limbs -> robots), measured on the files.
UNIMAL100_LIMB_COUNTS = {4: 1, 5: 5, 6: 8, 7: 16, 8: 28, 9: 26, 10: 16}
# The same as a sequence that a uniform pick samples with those weights.
LIMB_TARGETS = tuple(k for k, n in UNIMAL100_LIMB_COUNTS.items() for _ in range(n))


@dataclass(frozen=True)
class SelectionRule:
    """The physical checks of a candidate (see the module docstring)."""

    max_spawn_height: float = 1.0  # torso z in the file, m
    survival_episodes: int = 2
    survival_steps: int = 300  # per episode
    min_mean_survival: float = 70.0  # steps, mean over the episodes
    seed: int = 1000  # env seed of the survival test (not the benchmark's seeds)


def candidate_genome(seed: int, index: int) -> Genome:
    """Candidate ``index`` of a selection with ``seed``: child ``index`` of
    ``SeedSequence(seed)``, grown to a target limb count from :data:`LIMB_TARGETS`."""
    from modumorph.robots.generate import generate_genome

    child = np.random.SeedSequence(seed).spawn(index + 1)[index]
    return generate_genome(np.random.default_rng(child), LIMB_TARGETS)


# The default suite (suite version v2): split -> (seed, the candidates kept by select(seed, 100)
# with the default rule; train tried 1,418 candidates, test 1,654).
DEFAULT_SELECTION: dict[str, tuple[int, tuple[int, ...]]] = {
    "train": (
        1409,
        (
            18,
            24,
            50,
            53,
            60,
            77,
            108,
            127,
            132,
            134,
            136,
            142,
            154,
            157,
            158,
            160,
            189,
            194,
            210,
            236,
            238,
            241,
            262,
            297,
            305,
            314,
            318,
            320,
            321,
            335,
            336,
            338,
            339,
            347,
            355,
            365,
            383,
            390,
            400,
            428,
            482,
            558,
            570,
            592,
            598,
            607,
            612,
            655,
            673,
            675,
            682,
            688,
            704,
            737,
            746,
            755,
            778,
            794,
            810,
            821,
            825,
            853,
            877,
            878,
            898,
            914,
            936,
            958,
            977,
            982,
            986,
            1037,
            1061,
            1063,
            1072,
            1108,
            1127,
            1159,
            1161,
            1188,
            1196,
            1212,
            1214,
            1217,
            1219,
            1224,
            1225,
            1248,
            1268,
            1306,
            1308,
            1339,
            1340,
            1371,
            1374,
            1382,
            1384,
            1394,
            1413,
            1417,
        ),
    ),
    "test": (
        1410,
        (
            20,
            106,
            113,
            185,
            241,
            252,
            272,
            277,
            282,
            299,
            322,
            326,
            397,
            419,
            429,
            434,
            449,
            459,
            475,
            515,
            516,
            555,
            558,
            577,
            587,
            592,
            605,
            606,
            695,
            698,
            709,
            721,
            724,
            737,
            761,
            775,
            782,
            838,
            854,
            866,
            878,
            883,
            909,
            911,
            925,
            947,
            948,
            954,
            980,
            982,
            991,
            1020,
            1037,
            1040,
            1051,
            1055,
            1062,
            1078,
            1080,
            1092,
            1103,
            1137,
            1141,
            1144,
            1166,
            1245,
            1246,
            1268,
            1280,
            1297,
            1303,
            1318,
            1319,
            1336,
            1350,
            1351,
            1362,
            1381,
            1389,
            1404,
            1427,
            1436,
            1438,
            1455,
            1457,
            1472,
            1476,
            1479,
            1492,
            1501,
            1510,
            1572,
            1586,
            1605,
            1620,
            1642,
            1644,
            1646,
            1648,
            1653,
        ),
    ),
}
