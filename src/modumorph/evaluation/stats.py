"""Aggregation of evaluation returns, free of envs and files so that it is tested directly.

The chain is the published script's: episodes -> per-robot mean -> suite mean (the mean of
per-robot means, so every robot weighs the same whatever its episode count) -> mean ± std
over training seeds. The spread over seeds defaults to ``ddof=0`` (numpy's ``std``, what the
published script's aggregation gives); Welch's test always uses sample variances.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np


def fmt_number(x: float, decimals: int = 0, grouping: bool = True) -> str:
    """``x`` with ``decimals`` places (and thousands separators unless not ``grouping``), and
    no minus sign on a value that rounds to zero ("-0" reads as a sign the number does not
    have). Every table of scores formats its numbers here."""
    text = f"{x:{',' if grouping else ''}.{decimals}f}"
    return text[1:] if text.startswith("-") and round(x, decimals) == 0 else text


def robot_means(returns: Mapping[str, Sequence[float]]) -> dict[str, float]:
    """{robot: mean return over its episodes}; a robot without episodes is an error."""
    out = {}
    for name, values in returns.items():
        if len(values) == 0:
            raise ValueError(f"robot {name}: no episodes")
        out[name] = float(np.mean(values))
    return out


def suite_mean(returns: Mapping[str, Sequence[float]]) -> float:
    """Mean over robots of the per-robot mean returns."""
    means = robot_means(returns)
    if not means:
        raise ValueError("no robots")
    return float(np.mean(list(means.values())))


def body_mean(
    robot_means: Mapping[str, float], bodies: Mapping[str, Sequence[str]]
) -> tuple[float, int]:
    """(mean over bodies, number of bodies): each body weighs once, its files averaged first.

    ``bodies`` maps a body to its files; files missing from ``robot_means`` (not evaluated yet)
    are left out, and so is a body with none of its files there. (nan, 0) when none is left.
    """
    values = []
    for files in bodies.values():
        got = [robot_means[f] for f in files if f in robot_means]
        if got:
            values.append(float(np.mean(got)))
    return (float(np.mean(values)), len(values)) if values else (float("nan"), 0)


def mean_std(values: Sequence[float], ddof: int = 0) -> tuple[float, float]:
    """(mean, std) of a sample; std is 0 for a single value."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        raise ValueError("mean_std of no values")
    std = float(arr.std(ddof=ddof)) if arr.size > ddof else 0.0
    return float(arr.mean()), std


@dataclass(frozen=True)
class WelchResult:
    """Welch's unequal-variance t-test of two samples; ``p`` is None when no test is possible."""

    t: float | None
    p: float | None
    reason: str = ""  # why no test was possible

    @property
    def testable(self) -> bool:
        return self.p is not None


def welch(a: Sequence[float], b: Sequence[float]) -> WelchResult:
    """``scipy.stats.ttest_ind(a, b, equal_var=False)``, with the degenerate cases decided.

    Fewer than two values on either side: no test. Two constant samples: identical means give
    p = 1 (not different), different means p = 0 (scipy's own limit, t = ±inf).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.size < 2 or b.size < 2:
        return WelchResult(None, None, "fewer than 2 seeds")
    if np.ptp(a) == 0 and np.ptp(b) == 0:
        if a[0] == b[0]:
            return WelchResult(0.0, 1.0)
        return WelchResult(math.copysign(math.inf, a[0] - b[0]), 0.0)
    from scipy import stats

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        res = stats.ttest_ind(a, b, equal_var=False)
    return WelchResult(float(res.statistic), float(res.pvalue))


@dataclass(frozen=True)
class Marks:
    """The best entry of a column and how each other entry compares with it."""

    best: str
    tests: dict[str, WelchResult] = field(default_factory=dict)  # entry -> test against best
    alpha: float = 0.05

    def not_different(self, key: str) -> bool:
        """Not significantly different from the best (the paper's underline); False if untested."""
        test = self.tests.get(key)
        return key != self.best and test is not None and test.testable and test.p >= self.alpha

    def untestable(self) -> list[str]:
        return [k for k, t in self.tests.items() if not t.testable]


def mark_best(samples: Mapping[str, Sequence[float]], alpha: float = 0.05) -> Marks:
    """Best = highest mean (the first in order on a tie); Welch's test of every other vs it."""
    if not samples:
        raise ValueError("mark_best of no samples")
    means = {k: float(np.mean(v)) for k, v in samples.items()}
    best = max(means, key=lambda k: means[k])  # max keeps the first of equal keys
    tests = {k: welch(v, samples[best]) for k, v in samples.items() if k != best}
    return Marks(best=best, tests=tests, alpha=alpha)


@dataclass(frozen=True)
class ParameterScore:
    """Zero-shot score on the variants of one parameter and its ratio to the unvaried robots."""

    parameter: str
    score: float  # mean over variant robots of their mean return
    std: float  # std over variant robots of their mean return
    robots: int  # variant robots
    originals: int  # distinct unvaried robots they come from
    original_score: float  # mean over those unvaried robots of their mean return
    ratio: float  # score / original_score (nan when the original score is 0)


def variant_scores(
    variant_means: Mapping[str, float],
    variant_info: Mapping[str, tuple[str, str]],
    original_means: Mapping[str, float],
    parameters: Sequence[str] | None = None,
) -> dict[str, ParameterScore]:
    """Per parameter: mean over its variants, and the ratio to the same robots unvaried.

    ``variant_info[name] = (variant_of, parameter)``. The ratio is a ratio of means (a robot
    whose unvaried return is near zero would blow up a mean of per-robot ratios).
    """
    groups: dict[str, list[str]] = {}
    for name in variant_means:
        if name not in variant_info:
            raise ValueError(f"variant {name}: unknown original and parameter")
        groups.setdefault(variant_info[name][1], []).append(name)
    order = list(parameters) if parameters is not None else sorted(groups)
    out = {}
    for parameter in order:
        names = groups.get(parameter, [])
        if not names:
            continue
        origins = sorted({variant_info[n][0] for n in names})
        missing = [o for o in origins if o not in original_means]
        if missing:
            raise ValueError(f"no unvaried result for robot {missing[0]}")
        score, std = mean_std([variant_means[n] for n in names])
        original = float(np.mean([original_means[o] for o in origins]))
        ratio = score / original if original != 0 else float("nan")
        out[parameter] = ParameterScore(
            parameter, score, std, len(names), len(origins), original, ratio
        )
    return out
