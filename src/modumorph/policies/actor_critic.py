"""Actor-critic: two separate networks (no shared weights) and a fixed-std Gaussian.

Observations are the dict of ``docs/contracts.md`` with a leading batch axis, as torch tensors:
``proprioceptive`` (B, S, 52), ``context`` (B, S, 35), ``limb_mask`` (B, S) and ``action_mask``
(B, S, 2) as *presence* masks (1 = real; int8, bool or float), ``height_map`` (B, 1410) for vt
and obstacles. ``robot_ids`` (B,) (the env's ``info['robot_id']``) lets per-robot work be shared
by every sample of a robot and reused across rollout steps; without it robots are told apart by
their context rows.

Log-probabilities and entropies are summed over the real action slots only; the value is the
mean of the critic's per-limb outputs over real limbs (the published code's value head: one
value per limb token, averaged).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from modumorph.errors import ModumorphError

from .controller import TokenController
from .grouping import RobotGroups
from .inputs import PolicyInput
from .mlp import MLPController
from .normalize import ObsNormalizer
from .policy_config import PolicyConfig

Obs = dict[str, Tensor]
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class ActorCritic(nn.Module):
    """``act`` for rollouts and evaluation, ``evaluate_actions`` for the PPO update,
    ``value`` for the bootstrap values."""

    def __init__(self, cfg: PolicyConfig, obs_norm: ObsNormalizer | None = None):
        """``obs_norm``: the observation normaliser (default: fresh statistics, clip 10); its
        statistics are buffers of this module's state dict (``obs_norm.*``)."""
        super().__init__()
        self.cfg = cfg
        net = TokenController if cfg.architecture == "transformer" else MLPController
        self.actor = net(cfg, cfg.slots_per_token)
        self.critic = net(cfg, 1)
        log_std = torch.full((cfg.num_tokens, cfg.slots_per_token), math.log(cfg.action_std))
        self.log_std = nn.Parameter(log_std, requires_grad=cfg.learn_std)
        if obs_norm is None:
            obs_norm = ObsNormalizer(cfg.num_tokens, cfg.obs_dim)
        self.obs_norm = obs_norm

    # -- inputs ---------------------------------------------------------------------------------
    def check(self, obs: Obs) -> tuple[Tensor, Tensor, Tensor, Tensor | None, Tensor | None]:
        """Checked, converted parts of ``obs``: proprio (float), limb and action masks (bool),
        height map (float, when the config has an encoder for it) and context (float, when
        some per-robot part reads it). The "every sample has a real limb" check is left to
        the caller (a rollout checks only the samples whose robot changed)."""
        cfg = self.cfg
        for key in ("proprioceptive", "limb_mask", "action_mask"):
            if key not in obs:
                raise ModumorphError(f"observation: missing key {key!r}")
        proprio = obs["proprioceptive"]
        if proprio.dim() != 3 or proprio.shape[1:] != (cfg.num_tokens, cfg.obs_dim):
            raise ModumorphError(
                f"observation 'proprioceptive': expected (B, {cfg.num_tokens}, "
                f"{cfg.obs_dim}), got {tuple(proprio.shape)}"
            )
        b = proprio.shape[0]
        limb_mask = obs["limb_mask"] != 0
        action_mask = obs["action_mask"] != 0
        if limb_mask.shape != (b, cfg.num_tokens):
            raise ModumorphError(
                f"observation 'limb_mask': expected ({b}, {cfg.num_tokens}), "
                f"got {tuple(limb_mask.shape)}"
            )
        if action_mask.shape != (b, cfg.num_tokens, cfg.slots_per_token):
            raise ModumorphError(
                f"observation 'action_mask': expected ({b}, {cfg.num_tokens}, "
                f"{cfg.slots_per_token}), got {tuple(action_mask.shape)}"
            )
        height_map = None
        if cfg.height_map is not None:
            if "height_map" not in obs:
                raise ModumorphError(
                    f"observation: {cfg.method} with a height-map encoder "
                    "needs obs['height_map'] (B, 1410)"
                )
            height_map = obs["height_map"].float()
        context = None
        if cfg.architecture == "transformer" and cfg.per_robot and cfg.needs_context:
            if "context" not in obs:
                raise ModumorphError(f"observation: {cfg.method} needs obs['context']")
            context = obs["context"].float()
            if context.shape != (b, cfg.num_tokens, cfg.context_dim):
                raise ModumorphError(
                    f"observation 'context': expected ({b}, "
                    f"{cfg.num_tokens}, {cfg.context_dim}), got "
                    f"{tuple(context.shape)}"
                )
        return proprio.float(), limb_mask, action_mask, height_map, context

    def robot_ids_of(self, robot_ids: Tensor | None, proprio: Tensor) -> Tensor | None:
        """``robot_ids`` as a (B,) long tensor on the observations' device (None stays None)."""
        if robot_ids is None:
            return None
        b = proprio.shape[0]
        return torch.as_tensor(robot_ids, device=proprio.device).long().reshape(b)

    def prepare(self, obs: Obs, robot_ids: Tensor | None = None) -> PolicyInput:
        """Check shapes, convert masks to bool and group the batch by robot (deduplicated
        unless ``cfg.per_robot_cache`` is off: then every sample is its own robot, the
        per-sample computation of the published code)."""
        cfg = self.cfg
        proprio, limb_mask, action_mask, height_map, context = self.check(obs)
        if not bool(limb_mask.any(1).all()):
            raise ModumorphError("observation 'limb_mask': every sample needs a real limb")
        groups = None
        if cfg.architecture == "transformer" and cfg.per_robot:
            robot_ids = self.robot_ids_of(robot_ids, proprio)
            if robot_ids is None and context is None:
                raise ModumorphError(f"{cfg.method}: node-wise parameters need robot_ids")
            groups = RobotGroups.build(limb_mask, context, robot_ids, cfg.per_robot_cache)
        return PolicyInput(proprio, limb_mask, action_mask, height_map, groups)

    def _modulation(self, inp: PolicyInput, network: int):
        """Network ``network``'s (0 actor, 1 critic) stored modulation, if the input has one."""
        return None if inp.modulation is None else inp.modulation[network]

    def _input(self, obs: Obs | PolicyInput, robot_ids, dropout_seeds) -> PolicyInput:
        """``obs`` checked and grouped (a :class:`PolicyInput` is taken as prepared, as
        ``RolloutStepper`` prepares it), with this call's dropout seeds."""
        inp = obs if isinstance(obs, PolicyInput) else self.prepare(obs, robot_ids)
        inp.dropout_seeds = dropout_seeds
        return inp

    # -- network outputs ------------------------------------------------------------------------
    def action_mean(self, inp: PolicyInput, record: list[Tensor] | None = None) -> Tensor:
        """Actor means (B, S, 2), fp32; ``record`` collects the attention weights."""
        return self.actor(inp, self._modulation(inp, 0), record).float()

    def _value(self, inp: PolicyInput) -> Tensor:
        """Mean over real limbs of the critic's per-limb values, (B,)."""
        v = self.critic(inp, self._modulation(inp, 1))[..., 0].float()
        m = inp.limb_mask.float()
        return (v * m).sum(1) / m.sum(1)

    def log_prob(self, mean: Tensor, actions: Tensor, action_mask: Tensor) -> Tensor:
        """Gaussian log-density summed over real action slots, (B,)."""
        log_std = self.log_std.float()
        z = (actions.float() - mean) * torch.exp(-log_std)
        lp = -0.5 * z * z - log_std - _LOG_SQRT_2PI
        return torch.where(action_mask, lp, torch.zeros_like(lp)).sum((1, 2))

    def entropy(self, action_mask: Tensor) -> Tensor:
        """Entropy summed over real action slots, (B,)."""
        ent = (0.5 + _LOG_SQRT_2PI + self.log_std.float()).expand(action_mask.shape)
        return torch.where(action_mask, ent, torch.zeros_like(ent)).sum((1, 2))

    def _draw(self, mean: Tensor, deterministic: bool, generator) -> Tensor:
        """The action around ``mean``. Without ``generator`` the noise comes from torch's
        global stream, and only when sampling (training). With one, the noise is drawn from
        it in both modes, so that a seeded evaluation consumes its stream the same way
        whether it samples or not."""
        if generator is not None:
            noise = torch.randn(mean.shape, generator=generator, device=generator.device)
            noise = noise.to(mean.device)
            return mean if deterministic else mean + torch.exp(self.log_std.float()) * noise
        if deterministic:
            return mean
        return mean + torch.exp(self.log_std.float()) * torch.randn_like(mean)

    # -- public API -----------------------------------------------------------------------------
    def act(
        self,
        obs: Obs | PolicyInput,
        robot_ids: Tensor | None = None,
        deterministic: bool = False,
        dropout_seeds: Tensor | None = None,
        generator: torch.Generator | None = None,
        *,
        with_value: bool = True,
        record: list[Tensor] | None = None,
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """The one acting call: a sampled action (or the mean, ``deterministic``) (B, S, 2)
        with masked slots zeroed, its log-probability (B,) and the value (B,), None without
        ``with_value`` (the actor alone: the trainer's rollout, which takes the values
        afterwards in one batch, and the evaluators).

        ``obs`` is the observation dict or an input prepared by :meth:`prepare` (or by
        ``RolloutStepper``). ``dropout_seeds`` (B,): see :mod:`.seeded_dropout` (train mode
        with embedding dropout only). ``generator``: see :meth:`_draw`. ``record`` collects
        the actor's attention weights (see :meth:`action_mean`)."""
        inp = self._input(obs, robot_ids, dropout_seeds)
        mean = self.action_mean(inp, record)
        action = self._draw(mean, deterministic, generator)
        action = torch.where(inp.action_mask, action, torch.zeros_like(action))
        log_prob = self.log_prob(mean, action, inp.action_mask)
        return action, log_prob, self._value(inp) if with_value else None

    def evaluate_actions(
        self,
        obs: Obs,
        actions: Tensor,
        robot_ids: Tensor | None = None,
        dropout_seeds: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The update's call: log-probability (B,), entropy (B,) and value (B,) of stored
        ``actions`` (B, S, 2)."""
        inp = self._input(obs, robot_ids, dropout_seeds)
        mean = self.action_mean(inp)
        return (
            self.log_prob(mean, actions, inp.action_mask),
            self.entropy(inp.action_mask),
            self._value(inp),
        )

    def value(
        self,
        obs: Obs | PolicyInput,
        robot_ids: Tensor | None = None,
        dropout_seeds: Tensor | None = None,
    ) -> Tensor:
        """The critic alone (to bootstrap returns), (B,); ``obs`` as in :meth:`act`."""
        return self._value(self._input(obs, robot_ids, dropout_seeds))


def trainable_parameters(cfg: PolicyConfig) -> int:
    """How many trainable parameters the policy ``cfg`` describes (its size, as tables and
    cards report it; the observation normalizer's statistics are not parameters)."""
    return sum(p.numel() for p in ActorCritic(cfg).parameters() if p.requires_grad)
