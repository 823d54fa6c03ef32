"""Named presets: the paper's methods and tasks, and a small CPU size.

``make_config(method, task)`` gives the configuration the paper (and its published code)
uses for that method on that task; ``make_policy`` builds the actor-critic from it.
Every field can still be overridden by keyword, so the presets are a starting point rather than
a closed list.
"""

from __future__ import annotations

import difflib
from typing import Any

from modumorph.envs.tasks import (
    TASK_NAMES,
    TaskSpec,
    resolve_task,  # noqa: F401 (the package's API re-exports it)
    task_spec,
)
from modumorph.errors import ConfigError

from .policy_config import HeightMapConfig, PolicyConfig, config_field_names

METHODS = ("metamorph", "metamorph-star", "fa", "hn", "modumorph", "mlp")
TASKS = TASK_NAMES  # the task registry is modumorph.envs.tasks
SIZES = ("paper", "small")

_METHOD_ALIASES = {
    "metamorph*": "metamorph-star",
    "metamorph_star": "metamorph-star",
    "metamorphstar": "metamorph-star",
    "fa+hn": "modumorph",
    "fa-hn": "modumorph",
}

_METHOD_FLAGS: dict[str, dict[str, Any]] = {
    # MetaMorph as released: learnt PE (N(0,1)) and embedding dropout 0.1.
    "metamorph": {"pos_embedding": True, "embed_dropout": 0.1},
    # MetaMorph*: the paper's cleaned-up baseline, no PE and no dropout.
    "metamorph-star": {},
    "fa": {"fixed_attention": True},
    "hn": {"hypernet_embed": True, "hypernet_decoder": True},
    "modumorph": {"fixed_attention": True, "hypernet_embed": True, "hypernet_decoder": True},
    "mlp": {"architecture": "mlp"},
}


def _task_fields(spec: TaskSpec) -> dict[str, Any]:
    """The fields a task sets, from its spec: the height-map branch (HEIGHT_MAP_DIM-64-64)
    where the observation has a height map, and the decoder's hidden dims, as the published
    code sets them per task."""
    out: dict[str, Any] = {}
    if spec.height_map:
        out["height_map"] = HeightMapConfig()
    if spec.decoder_dims is not None:
        out["decoder_dims"] = spec.decoder_dims
    return out


_SIZE_FIELDS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Small enough for CPU smoke runs and tests; keeps the task-dependent decoder/height-map dims.
    "small": {
        "d_model": 64,
        "num_layers": 3,
        "num_heads": 2,
        "ff_dim": 256,
        "fa_context_dims": (64, 64, 64),
        "hn_context_dims": (64, 64),
        "mlp_hidden_dims": (64, 64, 64),
    },
}


def _closest(name: str, valid: tuple[str, ...] | list[str], what: str) -> ConfigError:
    match = difflib.get_close_matches(name.strip().lower(), list(valid), n=1, cutoff=0.0)
    hint = f"; did you mean {match[0]!r}?" if match else ""
    return ConfigError(f"unknown {what} {name!r}{hint} (valid: {', '.join(valid)})")


def resolve_method(method: str) -> str:
    """Canonical method name, or :class:`ConfigError` naming the closest valid one."""
    key = str(method).strip().lower()
    key = _METHOD_ALIASES.get(key, key)
    if key not in METHODS:
        raise _closest(str(method), METHODS, "policy method")
    return key


def make_config(
    method: str,
    task: str | None = None,
    *,
    size: str = "paper",
    num_tokens: int = 12,
    **overrides: Any,
) -> PolicyConfig:
    """Configuration of ``method`` on ``task`` at ``size``, then ``overrides`` field by field.

    ``height_map`` may be overridden with ``True`` (default HEIGHT_MAP_DIM-64-64 branch), ``False``/``None``
    (off) or a :class:`HeightMapConfig`. Unknown fields raise :class:`ConfigError`.
    """
    name = resolve_method(method)
    spec = task_spec(task)
    if size not in SIZES:
        raise _closest(str(size), SIZES, "policy size")
    valid = config_field_names()
    for key in overrides:
        if key not in valid:
            raise _closest(key, valid, "policy config field")
    values: dict[str, Any] = {"method": name, "num_tokens": num_tokens}
    for part in (_SIZE_FIELDS[size], _task_fields(spec), _METHOD_FLAGS[name], overrides):
        values.update(part)
    hm = values.get("height_map")
    if hm is True:
        values["height_map"] = HeightMapConfig()
    elif hm is False:
        values["height_map"] = None
    for key in ("decoder_dims", "fa_context_dims", "hn_context_dims", "mlp_hidden_dims"):
        if key in values and isinstance(values[key], list):
            values[key] = tuple(values[key])
    return PolicyConfig(**values)


def make_policy(
    method: str,
    task: str | None = None,
    *,
    size: str = "paper",
    num_tokens: int = 12,
    **overrides: Any,
):
    """Build the :class:`~modumorph.policies.actor_critic.ActorCritic` of a preset."""
    from .actor_critic import ActorCritic

    return ActorCritic(make_config(method, task, size=size, num_tokens=num_tokens, **overrides))
