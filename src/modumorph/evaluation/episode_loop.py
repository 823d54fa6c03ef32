"""The one episode loop of evaluation: zero-shot returns, analysis recordings and videos.

Why one loop: a figure or a video is only as honest as the episodes behind it, so every
place that plays a frozen policy in an env (both zero-shot engines, :mod:`.zero_shot_engines`;
the attention maps, action correlations and frames of :mod:`.analysis` and :mod:`.video`)
steps the env the same way. The loop turns the env's observations into the policy's input
(the frozen observation normaliser), acts through the acting call training uses
(``ActorCritic.act`` through the per-slot cache ``RolloutStepper``, which implements the same
``act``), steps the env, and runs all of it under one inference thread
(:func:`~modumorph.policies.threads.inference_threads`; no other evaluation module sets
torch's thread count).

What differs between the uses comes in as an :class:`Observer`: how episodes start, the
action noise of each step, whether the step's attention is recorded, and what is kept of each
step (returns, actuator controls, frames) and when to stop.

The action is the policy's mean (``act(..., deterministic=True)``) plus
``exp(log_std) * noise`` on the real action slots, the sum ``ActorCritic.act`` forms when it
samples: here the noise comes from the observer, so that each episode keeps its own seeded
draws whichever env slot it runs in.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch

from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.inputs import torch_observation
from modumorph.policies.normalize import ObsNormalizer
from modumorph.policies.stepper import RolloutStepper
from modumorph.policies.threads import inference_threads

Step = tuple[dict[str, np.ndarray], Any]
"""A batched observation and the robot ids of its rows: what the policy acts on next."""


class Observer(Protocol):
    """What one use of the loop decides, called by :meth:`EpisodeLoop.run` in this order."""

    def start(self, env) -> Step:
        """Reset ``env``: the first observations."""
        ...

    def noise(self, shape: tuple[int, ...]) -> torch.Tensor | None:
        """This step's action noise, ``shape`` (N, S, 2); None: act with the mean."""
        ...

    def record(self) -> list[torch.Tensor] | None:
        """A list that collects this step's attention weights, or None."""
        ...

    def stepped(self, env, action: np.ndarray, obs, reward, terminated, truncated, info):
        """After ``env.step(action)``: note what the use keeps, reset episodes as it needs;
        the :data:`Step` to act on next, or None when the loop is done."""
        ...


class EpisodeLoop:
    """A frozen policy acting in envs: one per evaluation, analysis or video.

    ``policy`` is an ``ActorCritic`` (acting through one ``RolloutStepper`` kept for every
    run of the loop) or any object with its ``act``, ``log_std`` and ``eval`` (an exported
    or scripted policy, acting directly)."""

    def __init__(self, policy, obs_norm: ObsNormalizer):
        self.policy, self.obs_norm = policy, obs_norm
        policy.eval()
        self.actor = RolloutStepper(policy) if isinstance(policy, ActorCritic) else policy

    def run(self, env, observer: Observer) -> None:
        """Step ``env`` until ``observer`` is done."""
        with inference_threads(1):  # tiny batches: one thread, the cores to the simulators
            with torch.inference_mode():
                std = torch.exp(self.policy.log_std.float())  # the policy is frozen
            step = observer.start(env)
            while step is not None:
                obs, robot_ids = step
                action = self._act(obs, robot_ids, std, observer).numpy()
                step = observer.stepped(env, action, *env.step(action))

    def _act(self, obs, robot_ids, std: torch.Tensor, observer: Observer) -> torch.Tensor:
        tobs = torch_observation(obs, self.obs_norm)
        with torch.inference_mode():
            ids = torch.as_tensor(robot_ids)
            mean, _, _ = self.actor.act(
                tobs, ids, True, with_value=False, record=observer.record()
            )  # the mean, zeroed on the padded action slots
            noise = observer.noise(tuple(mean.shape))
            if noise is None:
                return mean
            return torch.where(tobs["action_mask"] != 0, mean + std * noise, mean)
