"""Training configuration: PPO hyperparameters, run options and the named size presets.

:func:`resolve_train_config` builds a config from a preset (``paper``, ``reference``, ``cpu``,
``smoke``) and nested layers (later wins); :func:`modumorph.runs.resolve.resolve_run` is where
a run's layers (the file, the flags, the overrides, a resumed run's saved config) are put
together and checked. ``reference`` is ``paper`` with every switch set to the published
code's behaviour. The policy section is built by the policies package from
``method``/``task``/``policy_size`` and then overridden field by field; the KL threshold
defaults to the paper's value for that method and task (``table:ES``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from modumorph.envs.tasks import task_spec
from modumorph.errors import ConfigError
from modumorph.policies.policy_config import HeightMapConfig, PolicyConfig
from modumorph.policies.presets import make_config, resolve_method
from modumorph.typed_config import from_dict, unknown_key_error


def _check_ranges(cfg, prefix: str, rules: tuple) -> None:
    """``(field, low, high, low_included)`` per rule: each value (unless None) must be a
    finite number in the range; high is always included. One line naming the field."""
    for name, low, high, closed in rules:
        value = getattr(cfg, name)
        if value is None:
            continue
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        ok = ok and math.isfinite(value) and (value >= low if closed else value > low)
        ok = ok and (high is None or value <= high)
        if not ok:
            lo = f"{'>=' if closed else '>'} {low}"
            want = f"a number {lo}" + (f" and <= {high}" if high is not None else "")
            raise ConfigError(f"{prefix}{name}: expected {want}, got {value!r}")


def kl_threshold(method: str, task: str | None = None) -> float:
    """The paper's KL early-stopping threshold for ``method`` on ``task`` (table "ES")."""
    return task_spec(task).kl_threshold[resolve_method(method)]


@dataclass(frozen=True)
class PPOConfig:
    """PPO with the published code's hyper-parameters and loss; where we fixed its behaviour (see
    docs/ppo.md), the fix is a switch, on by default."""

    num_envs: int = 32
    rollout_steps: int = 2560  # per env and iteration
    epochs: int = 8
    minibatch_size: int = 5120
    lr: float = 3e-4
    adam_eps: float = 1e-5
    weight_decay: float = 0.0
    lr_schedule: str = "cos"  # cos | lin | constant
    min_lr: float = 0.0  # fraction of lr reached at the end
    warmup_iters: int = 5
    warmup_factor: float = 0.1
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_clip: float | None = 0.2  # the reference reuses clip_eps; None = unclipped
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 0.5
    kl_threshold: float | None = None  # None = the paper's value for method and task
    kl_early_stop: bool = True
    kl_estimator: str = "log_ratio"  # log_ratio (reference: mean(logp_old - logp)) | k3
    bootstrap_truncated: bool = True  # False reproduces the reference's time-out targets
    # With embedding dropout (MetaMorph): True replays each sample's rollout mask in the
    # update (ratio 1 before any step); False draws fresh masks, as the reference did.
    consistent_dropout: bool = True
    # True counts padded tokens' zeros in the per-(slot, feature) observation statistics, as
    # the reference did; False counts real limbs only (policies/normalize.py).
    norm_padded_tokens: bool = False
    obs_clip: float = 10.0
    reward_clip: float = 10.0

    def __post_init__(self):
        if self.lr_schedule not in ("cos", "lin", "constant"):
            raise ConfigError(
                f"ppo.lr_schedule: expected cos, lin or constant, got {self.lr_schedule!r}"
            )
        if self.kl_estimator not in ("log_ratio", "k3"):
            raise ConfigError(
                f"ppo.kl_estimator: expected log_ratio or k3, got {self.kl_estimator!r}"
            )
        for name in ("num_envs", "rollout_steps", "epochs", "minibatch_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"ppo.{name}: must be at least 1")
        # Values that make the update diverge (NaN weights) or crash later, refused up front.
        _check_ranges(self, "ppo.", (
            ("lr", 0, None, False), ("adam_eps", 0, None, False), ("weight_decay", 0, None, True),
            ("min_lr", 0, 1, True), ("warmup_iters", 0, None, True),
            ("warmup_factor", 0, 1, True), ("gamma", 0, 1, False), ("gae_lambda", 0, 1, True),
            ("clip_eps", 0, None, False), ("value_clip", 0, None, False),
            ("value_coef", 0, None, True), ("entropy_coef", 0, None, True),
            ("max_grad_norm", 0, None, False), ("kl_threshold", 0, None, False),
            ("obs_clip", 0, None, False), ("reward_clip", 0, None, False),
        ))  # fmt: skip
        if self.minibatch_size > self.num_envs * self.rollout_steps:
            raise ConfigError(
                f"ppo.minibatch_size={self.minibatch_size} exceeds the batch of "
                f"num_envs x rollout_steps = {self.num_envs * self.rollout_steps}"
            )

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.rollout_steps


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``robots`` is a suite dir or ``default`` (the embedded suite)."""

    task: str = "ft"
    method: str = "modumorph"
    robots: str = "default"
    # Zero-shot evaluation after training: "auto" = the test split that belongs to the training
    # suite (robots.suites.held_out_split), a suite spec, or None for no evaluation.
    eval_robots: str | None = "auto"
    eval_episodes: int = 4
    eval_protocol: str = "paper"  # paper | published (evaluation/zero_shot.py)
    total_steps: int = 100_000_000
    seed: int = 1409
    policy_size: str = "paper"
    num_tokens: int = 12
    workers: int = 2  # env worker processes (per rank in a distributed run)
    sampler: str = "balanced"  # balanced (the reference) | uniform
    checkpoint_every: int = 10  # iterations
    deterministic: bool = False  # single worker, fresh episodes at each checkpoint: exact resume
    bf16: bool = False  # bfloat16 autocast for the update on CPU (fp32 is the reference)
    torch_threads: int = 0  # 0 = torch's default (distributed: the node's cores / local ranks)
    # CPU learner: glibc's malloc keeps freed memory for the next minibatch instead of
    # returning it and faulting it in again (allocator.py). Faster, but the process keeps
    # its peak and glibc's heap adds slack (much more memory at paper size), so only the cpu
    # preset turns it on; elsewhere it is opt-in.
    keep_freed_memory: bool = False
    device: str = "auto"  # learner and inference: auto (this rank's GPU if any), cpu, cuda[:N]
    # The torso's static position features (FA/HN context row, proprioceptive body_pos) at
    # the task's start pose, as the published code (envs/unimal_env.start_pose_morphology).
    torso_start_pose: bool = True
    global_batch: bool = False  # distributed: ppo.num_envs/minibatch_size are split over ranks
    dist_timeout_s: float = 1800.0  # a collective waiting longer fails (a rank died or hung)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def __post_init__(self):
        if self.eval_protocol not in ("paper", "published"):
            raise ConfigError(
                f"eval_protocol: expected paper or published, got {self.eval_protocol!r}"
            )
        if not self.dist_timeout_s > 0:
            raise ConfigError(f"dist_timeout_s: expected seconds > 0, got {self.dist_timeout_s}")
        # Checked here, before any folder is made: a bad value must not cost a run directory
        # (nor a whole training run, for eval_episodes).
        _check_ranges(self, "", (
            ("total_steps", 1, None, True), ("eval_episodes", 1, None, True),
            ("num_tokens", 1, None, True), ("workers", 0, None, True),
            ("checkpoint_every", 1, None, True), ("torch_threads", 0, None, True),
            ("seed", 0, 2**32 - 1, True), ("dist_timeout_s", 0, None, False),
        ))  # fmt: skip
        for name in ("ppo", "policy"):
            value = getattr(self, name)
            if not dataclasses.is_dataclass(value):
                raise ConfigError(f"{name}: expected a mapping of {name} settings, got {value!r}")

    @property
    def iterations(self) -> int:
        """Iterations of one process; see ``Trainer.total_iterations`` for several ranks."""
        return max(1, self.total_steps // self.ppo.batch_size)


# Named presets: partial dicts applied before the YAML file and the overrides.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "policy_size": "paper",
        "total_steps": 100_000_000,
        "workers": 16,
        "eval_episodes": 64,  # the paper's 64 rollouts per robot
    },
    # The paper preset with every switch at the published code's behaviour (README,
    # "Differences from the published code", lists what still differs).
    "reference": {
        "policy_size": "paper",
        "total_steps": 100_000_000,
        "workers": 16,
        "eval_protocol": "published",
        "eval_episodes": 32,
        "torso_start_pose": True,
        "ppo": {
            "bootstrap_truncated": False,
            "consistent_dropout": False,
            "norm_padded_tokens": True,
            "kl_estimator": "log_ratio",
        },
        "sampler": "balanced",
    },
    "cpu": {
        "policy_size": "small",
        "total_steps": 1_000_000,
        "workers": 2,
        "checkpoint_every": 5,
        "eval_episodes": 2,
        # Small tensors: reused memory costs nothing here (peak RSS ~750 MB either way) and
        # MetaMorph*'s update gains (allocator.py; docs/training.md).
        "keep_freed_memory": True,
        "ppo": {"num_envs": 16, "rollout_steps": 256, "epochs": 3, "minibatch_size": 1024},
        "policy": {"num_layers": 2, "ff_dim": 128},
    },
    "smoke": {
        "policy_size": "small",
        "total_steps": 256,
        "workers": 0,
        "torch_threads": 1,
        "checkpoint_every": 1,
        "eval_episodes": 1,
        "ppo": {
            "num_envs": 2,
            "rollout_steps": 64,
            "epochs": 2,
            "minibatch_size": 64,
            "warmup_iters": 0,
        },
        "policy": {"num_layers": 1, "ff_dim": 64},
    },
}
# Presets whose step budget is the paper's per task.
PAPER_BUDGET_PRESETS = ("paper", "reference")
# What may change when a run is resumed: where and how fast it runs, never what it trains.
RESUME_OVERRIDES = ("device", "workers", "torch_threads", "keep_freed_memory", "dist_timeout_s")


def cpu_supports_bf16() -> bool:
    """True when the CPU has native bfloat16 arithmetic (AVX512-BF16 or AMX), on Linux.

    The learning benchmark (docs/learning) shows bf16 autocast learns as well as fp32, and on
    such CPUs the update is faster (docs/training.md links the records). Elsewhere bf16 is
    emulated and slower, so fp32 stays.
    """
    from modumorph.runs.devices import cpu_flag_set

    flags = cpu_flag_set()
    return "avx512_bf16" in flags or "amx_bf16" in flags


def learner_supports_bf16(device: str = "auto") -> bool:
    """Native bfloat16 on the device the update will run on: the CPU's flags for a CPU
    learner; for a GPU learner (the one :func:`~modumorph.runs.devices.pick_device`
    gives this rank), compute capability 8 or more (Ampere and later; older GPUs only
    emulate it, slowly). Asks for the capability only, so no GPU context is created here."""
    import torch

    from modumorph.runs.devices import local_rank_from_env, pick_device

    try:
        learner = pick_device(device, local_rank_from_env())
    except ConfigError:
        return False  # a bad device or LOCAL_RANK is reported where the device is picked
    if learner.type != "cuda":
        return cpu_supports_bf16()
    return torch.cuda.get_device_capability(learner.index)[0] >= 8


def _section(value, name: str) -> dict:
    """A nested section (``ppo``, ``policy``) as a dict; ``ppo=3`` is a one-line error."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{name}: expected a mapping of {name} settings (e.g. {name}.KEY=VALUE), "
                          f"got {value!r}")  # fmt: skip
    return dict(value)


def merge(base: dict, extra: dict) -> dict:
    """Deep merge of nested dicts (extra wins)."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def resolve_train_config(preset: str = "paper", *layers: dict) -> TrainConfig:
    """Build a ``TrainConfig`` from a preset name and nested override dicts (in order)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}'; expected one of {', '.join(PRESETS)}")
    raw: dict = dict(PRESETS[preset])
    for layer in layers:
        raw = merge(raw, layer)
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    for key in raw:
        if key not in names:
            raise unknown_key_error(key, names)
    given = {k for layer in layers for k in layer}  # top-level keys set by a layer
    if preset == "cpu" and "bf16" not in given:
        # The CPU preset uses bf16 where the learner's device has it natively.
        device = "cpu" if raw.get("deterministic") else str(raw.get("device", "auto"))
        raw["bf16"] = learner_supports_bf16(device)  # deterministic runs learn on the CPU
    policy_overrides = _section(raw.pop("policy", {}), "policy")
    ppo_raw = _section(raw.pop("ppo", {}), "ppo")
    top = from_dict(TrainConfig, raw)
    method = resolve_method(top.method)
    spec = task_spec(top.task)  # the task resolved once: its name, budget and KL table
    task = spec.name
    if preset in PAPER_BUDGET_PRESETS and "total_steps" not in given:
        top = dataclasses.replace(top, total_steps=spec.paper_steps)
    policy = make_config(
        method, task, size=top.policy_size, num_tokens=top.num_tokens, **policy_overrides
    )
    ppo = from_dict(PPOConfig, ppo_raw, where="ppo")
    if ppo.kl_threshold is None:
        ppo = dataclasses.replace(ppo, kl_threshold=spec.kl_threshold[method])
    if top.sampler not in ("balanced", "uniform"):
        raise ConfigError(f"sampler: expected balanced or uniform, got {top.sampler!r}")
    return dataclasses.replace(top, method=method, task=task, ppo=ppo, policy=policy)


# Single-robot budgets of the paper. SR-fair is the per-robot share of the task's multi-robot
# budget: its paper_steps over the paper's 100 training robots, so 1M steps for ft, incline
# and exploration and 2M for vt and obstacles (trained for 200M). SR-10M is 10M steps in every
# task, trained until convergence.
PAPER_TRAIN_ROBOTS = 100
SR_10M_STEPS = 10_000_000


def single_robot_steps(budget: str, task: str) -> int:
    """Step budget of ``--single-robot sr-fair`` or ``sr-10m`` on ``task``."""
    if budget == "sr-fair":
        return task_spec(task).paper_steps // PAPER_TRAIN_ROBOTS
    if budget == "sr-10m":
        return SR_10M_STEPS
    raise ConfigError(f"--single-robot: expected sr-fair or sr-10m, got {budget!r}")


def config_from_saved(data: dict) -> TrainConfig:
    """Rebuild the exact config saved in a run directory's ``config.yaml``."""
    data = dict(data)
    # Runs saved before the switch existed put the torso at the file's pose in every task.
    data.setdefault("torso_start_pose", False)
    policy = _section(data.pop("policy", {}), "policy")
    ppo = _section(data.pop("ppo", {}), "ppo")
    top = from_dict(TrainConfig, data)
    # Runs saved before the KL table moved beside PPOConfig carry a copy in the policy section;
    # the run used its ppo.kl_threshold, which is saved too.
    policy.pop("kl_threshold", None)
    hm = policy.get("height_map")
    pol = from_dict(PolicyConfig, {k: v for k, v in policy.items() if k != "height_map"})
    if hm is not None:
        pol = dataclasses.replace(pol, height_map=from_dict(HeightMapConfig, hm))
    else:
        pol = dataclasses.replace(pol, height_map=None)
    return dataclasses.replace(top, ppo=from_dict(PPOConfig, ppo, where="ppo"), policy=pol)
