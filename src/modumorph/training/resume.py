"""Whether a checkpoint may be resumed by this run, checked before any of it is loaded.

A checkpoint is refused, with one line naming what differs, when it is of another method,
task or robot suite, when the run's ``config.yaml`` was edited since it was written (only
where and how fast a run goes may change on resume), when its weights do not fit the model
or when they hold NaN or infinite values.
"""

from __future__ import annotations

from pathlib import Path

import torch

from modumorph.errors import ModumorphError
from modumorph.policies.normalize import with_normalizer
from modumorph.runs.checkpoint import first_non_finite, weights_problem
from modumorph.runs.train_config import RESUME_OVERRIDES, TrainConfig
from modumorph.typed_config import to_dict


def resume_config(cfg: TrainConfig) -> dict:
    """The part of a config that a resumed run must share with its checkpoint: all of it
    except where and how fast it runs (the overrides ``--resume`` accepts)."""
    return {k: v for k, v in to_dict(cfg).items() if k not in RESUME_OVERRIDES}


def config_changes(old: dict, new: dict, where: str = "") -> list[str]:
    """Dotted keys whose values differ, as ``key: old -> new``. Only keys both sides have:
    a setting added (or removed) by a newer version of the code is not an edit."""
    out = []
    for key in sorted(set(old) & set(new)):
        a, b = old[key], new[key]
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_changes(a, b, f"{where}{key}.")
        elif a != b:
            out.append(f"{where}{key}: {a!r} -> {b!r}")
    return out


def checked_model(
    state: dict, cfg: TrainConfig, robots: tuple[str, ...], policy: torch.nn.Module, config: Path
) -> dict:
    """The model weights of checkpoint ``state`` (the normaliser's statistics included),
    after every check; ``config`` is the run's config file, named when it was edited."""
    for key, expected in (("method", cfg.method), ("task", cfg.task)):
        if state.get(key) != expected:
            raise ModumorphError(
                f"checkpoint is for {key} '{state.get(key)}', this run is '{expected}'"
            )
    if list(state.get("robots", [])) != list(robots):
        raise ModumorphError("checkpoint was trained on a different robot suite")
    saved = state.get("config")  # a checkpoint without a 'config' entry skips this check
    if isinstance(saved, dict):
        changed = config_changes(saved, resume_config(cfg))
        if changed:
            more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
            raise ModumorphError(
                f"{config}: changed since the checkpoint was written ({changed[0]}{more}); "
                "restore it to resume, or start a new run with the new settings"
            )
    # A checkpoint with an 'obs_norm' entry keeps the normaliser beside the model: map it.
    model = with_normalizer(state["model"], state.get("obs_norm"), "checkpoint")
    problem = weights_problem(policy.state_dict(), model)
    if problem is not None:
        raise ModumorphError(f"checkpoint does not fit this model ({problem})")
    bad = first_non_finite({"model": model})
    if bad is not None:
        raise ModumorphError(f"checkpoint holds NaN or infinite values ({bad}): the run diverged")
    return model


def load_model(policy: torch.nn.Module, model: dict) -> None:
    """``policy.load_state_dict`` with a misfit as one line."""
    try:
        policy.load_state_dict(model)  # the normaliser's statistics included
    except RuntimeError as exc:
        first = " ".join(str(exc).split())
        raise ModumorphError(f"checkpoint does not fit this model ({first})") from None
