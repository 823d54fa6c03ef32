"""Which robot an env runs next: episode-level robot samplers.

The reference drew robots in the learner, wrote the list to ``sampling.json`` and let the env
workers read it one iteration late. Here the sampler is a
plain object that lives in the process driving the vector env: the vector env calls
:meth:`RobotSampler.sample` at the moment an episode ends, so there is no file and no lag.

Two samplers:

* :class:`UniformSampler`: i.i.d. uniform over the suite.
* :class:`BalancedSampler`: the reference's "balanced replay buffer". After ``warmup_iters``
  iterations, ``p_i ∝ (1000 / L_i) ** prob_alpha`` where ``L_i`` is an exponential moving
  average of robot *i*'s episode length, so robots whose episodes end early are drawn more
  often and every robot contributes about the same number of env steps.

Probabilities are a snapshot taken at :meth:`~RobotSampler.end_iteration` (and at
construction / load), as in the reference, where one list was drawn per iteration: episode
statistics fed in through :meth:`~RobotSampler.update` during an iteration change the EMA
at once but the draws only at the next iteration boundary. That keeps the distribution
fixed within an iteration and makes it a function of the iteration count, not of the
interleaving of steps.

All state, including the generator, round-trips through ``state_dict`` / ``load_state_dict``
so that a resumed run draws exactly the robots the original would have drawn.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from modumorph.errors import ConfigError

__all__ = [
    "BalancedSampler",
    "BalancedSamplerOptions",
    "RobotSampler",
    "SAMPLER_NAMES",
    "UniformSampler",
    "make_sampler",
]

SeedLike = int | np.random.SeedSequence | np.random.Generator | None

#: Episode length a robot is assumed to have before it has ``init_episodes`` episodes.
DEFAULT_LENGTH = 1000.0


def _as_generator(rng: SeedLike) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def _check_num_robots(num_robots: int) -> int:
    if int(num_robots) != num_robots or num_robots < 1:
        raise ConfigError(f"num_robots: expected a positive integer, got {num_robots!r}")
    return int(num_robots)


@runtime_checkable
class RobotSampler(Protocol):
    """What :class:`~modumorph.envs.vector.MultiRobotVectorEnv` needs from a sampler."""

    num_robots: int

    def sample(self, n: int) -> np.ndarray:
        """``n`` robot ids (int64, shape ``(n,)``) drawn from :meth:`probabilities`."""
        ...

    def update(self, robot_ids: np.ndarray, lengths: np.ndarray) -> None:
        """Feed finished episodes: their robot ids and lengths, in the order they ended."""
        ...

    def end_iteration(self) -> None:
        """Mark the end of a training iteration (advances warm-up, refreshes probabilities)."""
        ...

    def probabilities(self) -> np.ndarray:
        """The distribution :meth:`sample` currently draws from (float64, sums to 1)."""
        ...

    def reseed(self, seed: SeedLike) -> None:
        """Replace the generator; learned statistics are kept."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class UniformSampler:
    """Every robot with probability ``1 / num_robots``, independent of any statistics."""

    name = "uniform"

    def __init__(self, num_robots: int, rng: SeedLike = None):
        self.num_robots = _check_num_robots(num_robots)
        self.rng = _as_generator(rng)
        self.iteration = 0

    def sample(self, n: int) -> np.ndarray:
        return self.rng.integers(0, self.num_robots, size=int(n), dtype=np.int64)

    def update(self, robot_ids: np.ndarray, lengths: np.ndarray) -> None:
        """Nothing to learn; accepted so that both samplers are interchangeable."""

    def end_iteration(self) -> None:
        self.iteration += 1

    def probabilities(self) -> np.ndarray:
        return np.full(self.num_robots, 1.0 / self.num_robots)

    def reseed(self, seed: SeedLike) -> None:
        self.rng = _as_generator(seed)

    def state_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "num_robots": self.num_robots,
            "iteration": self.iteration,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_state(self, state)
        self.iteration = int(state["iteration"])
        self.rng.bit_generator.state = state["rng"]


@dataclass(frozen=True)
class BalancedSamplerOptions:
    """Knobs of :class:`BalancedSampler`; defaults are the reference's (``TASK_SAMPLING``)."""

    ema_alpha: float = 0.1
    """Weight of a new episode in the length EMA: ``L <- a * new + (1 - a) * L``."""
    prob_alpha: float = 1.0
    """Exponent on ``1000 / L`` (``PROB_ALPHA``); 0 gives uniform sampling."""
    warmup_iters: int = 30
    """Iterations of uniform sampling before the lengths are used."""
    init_episodes: int = 10
    """The EMA starts as the mean of a robot's first this-many episodes."""

    def __post_init__(self) -> None:
        if not 0.0 < self.ema_alpha <= 1.0:
            raise ConfigError(f"ema_alpha: expected a value in (0, 1], got {self.ema_alpha}")
        if self.prob_alpha < 0:
            raise ConfigError(f"prob_alpha: expected a value >= 0, got {self.prob_alpha}")
        if self.warmup_iters < 0:
            raise ConfigError(f"warmup_iters: expected an integer >= 0, got {self.warmup_iters}")
        if self.init_episodes < 1:
            raise ConfigError(f"init_episodes: expected an integer >= 1, got {self.init_episodes}")


class BalancedSampler:
    """The reference's balanced replay: ``p_i ∝ (1000 / L_i) ** prob_alpha`` after warm-up.

    ``L_i`` is 1000 until robot *i* has ``init_episodes`` finished episodes; it then becomes
    their mean and, from the next episode on, ``ema_alpha * length + (1 - ema_alpha) * L_i``
    (per episode, in the order :meth:`update` receives them). (The reference used an
    uninitialised EMA of -1 for robots without 10 episodes; 1000 is the sane reading.)
    For the first ``warmup_iters`` calls of :meth:`end_iteration` sampling is uniform.
    """

    name = "balanced"

    def __init__(
        self,
        num_robots: int,
        rng: SeedLike = None,
        ema_alpha: float = 0.1,
        prob_alpha: float = 1.0,
        warmup_iters: int = 30,
        init_episodes: int = 10,
    ):
        self.num_robots = _check_num_robots(num_robots)
        self.options = BalancedSamplerOptions(ema_alpha, prob_alpha, warmup_iters, init_episodes)
        self.rng = _as_generator(rng)
        self.iteration = 0
        self.episode_counts = np.zeros(self.num_robots, dtype=np.int64)
        self.ema_lengths = np.full(self.num_robots, DEFAULT_LENGTH)
        # Sum of the first init_episodes lengths, for the EMA's initial value.
        self._first_sums = np.zeros(self.num_robots)
        self._probs = self._compute_probabilities()

    # -- statistics --------------------------------------------------------------------------

    def update(self, robot_ids: np.ndarray, lengths: np.ndarray) -> None:
        ids = np.asarray(robot_ids, dtype=np.int64).reshape(-1)
        lens = np.asarray(lengths, dtype=np.float64).reshape(-1)
        if ids.shape != lens.shape:
            raise ValueError(f"update: {ids.size} robot ids but {lens.size} lengths")
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_robots):
            raise ValueError(f"update: robot ids must lie in [0, {self.num_robots})")
        a = self.options.ema_alpha
        k = self.options.init_episodes
        for rid, length in zip(ids.tolist(), lens.tolist(), strict=True):
            self.episode_counts[rid] += 1
            count = self.episode_counts[rid]
            if count < k:
                self._first_sums[rid] += length
            elif count == k:
                self.ema_lengths[rid] = (self._first_sums[rid] + length) / k
            else:
                self.ema_lengths[rid] = a * length + (1.0 - a) * self.ema_lengths[rid]

    def lengths(self) -> np.ndarray:
        """``L_i`` as used by the probabilities (1000 for robots without enough episodes)."""
        return self.ema_lengths.copy()

    def end_iteration(self) -> None:
        self.iteration += 1
        self._probs = self._compute_probabilities()

    # -- sampling ----------------------------------------------------------------------------

    def _compute_probabilities(self) -> np.ndarray:
        if self.iteration < self.options.warmup_iters:
            return np.full(self.num_robots, 1.0 / self.num_robots)
        lengths = np.maximum(self.ema_lengths, 1e-6)  # an episode has at least one step
        weights = np.power(DEFAULT_LENGTH / lengths, self.options.prob_alpha)
        return weights / weights.sum()

    def probabilities(self) -> np.ndarray:
        return self._probs.copy()

    def sample(self, n: int) -> np.ndarray:
        return self.rng.choice(self.num_robots, size=int(n), p=self._probs).astype(np.int64)

    def reseed(self, seed: SeedLike) -> None:
        self.rng = _as_generator(seed)

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "num_robots": self.num_robots,
            "options": {
                "ema_alpha": self.options.ema_alpha,
                "prob_alpha": self.options.prob_alpha,
                "warmup_iters": self.options.warmup_iters,
                "init_episodes": self.options.init_episodes,
            },
            "iteration": self.iteration,
            "episode_counts": self.episode_counts.tolist(),
            "ema_lengths": self.ema_lengths.tolist(),
            "first_sums": self._first_sums.tolist(),
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        _check_state(self, state)
        self.options = BalancedSamplerOptions(**state["options"])
        self.iteration = int(state["iteration"])
        self.episode_counts = np.asarray(state["episode_counts"], dtype=np.int64).copy()
        self.ema_lengths = np.asarray(state["ema_lengths"], dtype=np.float64).copy()
        self._first_sums = np.asarray(state["first_sums"], dtype=np.float64).copy()
        self.rng.bit_generator.state = state["rng"]
        self._probs = self._compute_probabilities()


def _check_state(sampler: UniformSampler | BalancedSampler, state: dict[str, Any]) -> None:
    if state.get("name") != sampler.name:
        raise ConfigError(
            f"sampler state: expected a {sampler.name!r} sampler state, got {state.get('name')!r}"
        )
    if int(state.get("num_robots", -1)) != sampler.num_robots:
        raise ConfigError(
            f"sampler state: saved for {state.get('num_robots')} robots, "
            f"this sampler has {sampler.num_robots}"
        )
    if state["rng"]["bit_generator"] != sampler.rng.bit_generator.state["bit_generator"]:
        raise ConfigError(
            f"sampler state: saved with a {state['rng']['bit_generator']} generator, this "
            f"sampler uses {sampler.rng.bit_generator.state['bit_generator']}"
        )


SAMPLER_NAMES = ("uniform", "balanced")


def make_sampler(
    name: str, num_robots: int, rng: SeedLike = None, **options: Any
) -> UniformSampler | BalancedSampler:
    """Build a sampler by name (``"uniform"`` or ``"balanced"``); ``options`` go to its constructor.

    Raises :class:`~modumorph.errors.ConfigError` for an unknown name or an option the
    sampler does not take.
    """
    if name == "uniform":
        if options:
            raise ConfigError(
                f"sampler 'uniform' takes no options, got {', '.join(sorted(options))}"
            )
        return UniformSampler(num_robots, rng)
    if name == "balanced":
        unknown = set(options) - set(BalancedSamplerOptions.__dataclass_fields__)
        if unknown:
            raise ConfigError(
                f"sampler 'balanced': unknown option(s) {', '.join(sorted(unknown))}; expected "
                f"{', '.join(BalancedSamplerOptions.__dataclass_fields__)}"
            )
        return BalancedSampler(num_robots, rng, **options)
    raise ConfigError(f"sampler: unknown name {name!r}; expected one of {', '.join(SAMPLER_NAMES)}")
