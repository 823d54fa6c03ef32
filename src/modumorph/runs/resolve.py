"""A training run's settings resolved and checked in one call, before anything is written.

Why one call: a run's configuration comes from five places (the preset, the saved config of a
resumed run, a YAML file, the command line's flags, its dotted overrides) and is refused for
reasons that belong to the run as a whole (a resume that would change what it trains, a
suite the model cannot take, a size this machine cannot hold). :func:`resolve_run` takes all
of it as typed arguments and returns a :class:`ResolvedRun`, so ``modumorph train`` only maps
its flags onto it and runs the result; every refusal is one line, raised before a run
directory or an env worker exists.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from modumorph.errors import ModumorphError
from modumorph.robots.morphology import load_morphology
from modumorph.robots.suites import Suite, held_out_split, resolve_suite
from modumorph.runs.memory import check_memory
from modumorph.runs.run_dir import RunDir
from modumorph.runs.train_config import (
    RESUME_OVERRIDES,
    TrainConfig,
    config_from_saved,
    merge,
    resolve_train_config,
    single_robot_steps,
)
from modumorph.typed_config import load_yaml, parse_overrides, to_dict

DEFAULT_PRESET = "cpu"


@dataclass(frozen=True)
class ResolvedRun:
    """What a training run is, once resolved and checked: its config, the suite it trains on
    and the suite its zero-shot evaluation uses, and where it is written."""

    config: TrainConfig
    suite: Suite | None  # None for a dry run: only the config is resolved
    eval_suite: str | None  # see eval_suite_spec; None: no test split to evaluate on
    resume: Path | None  # the run continued, or None for a new run in ``out``
    out: str | Path | None = None
    force: bool = False  # replace a finished run in ``out``


def resolve_run(
    preset: str | None = None,
    *,
    resume: str | Path | None = None,
    config_file: str | Path | None = None,
    flags: Mapping[str, Any] | None = None,
    overrides: Sequence[str] = (),
    single_robot: str | None = None,
    out: str | Path | None = None,
    force: bool = False,
    dry_run: bool = False,
) -> ResolvedRun:
    """Layer, check and refuse, in this order (later layers win):

    1. the layers: the preset (``cpu`` when None), the saved config of the run in ``resume``
       (which stands for the preset, the file and the flags), ``config_file`` (YAML), the
       flag layer (``flags``: config keys set by dedicated command-line flags) and the dotted
       ``overrides`` (``KEY=VALUE``). ``single_robot`` (``sr-fair`` or ``sr-10m``) puts its
       step budget at the flags' place and trains the MLP unless the flags name a method;
    2. a resume is refused when it is given anything that would change what the run trains
       (only :data:`RESUME_OVERRIDES` may change), and a deterministic run when
       ``torch_threads`` changes (its resume would no longer be bitwise);
    3. ``dry_run`` stops here (``suite`` None); a new run needs ``out``;
    4. the training suite (:func:`open_training_suite`), one robot for ``single_robot``;
    5. the memory the run will hold (:func:`~modumorph.runs.memory.check_memory`);
    6. the suite of the zero-shot evaluation (:func:`eval_suite_spec`).
    """
    flags = dict(flags or {})
    if resume:
        layer = parse_overrides(list(overrides))
        given = {"--config": config_file, "--preset": preset, "--out": out, "--force": force,
                 "--dry-run": dry_run, "--single-robot": single_robot}  # fmt: skip
        _refuse_changes(layer, flags, given)
        _, saved = RunDir.open(resume, with_logger=False)
        _check_deterministic_threads(saved, layer)
        cfg = config_from_saved(merge(to_dict(saved), layer)) if layer else saved
    else:
        file = load_yaml(config_file) if config_file else {}
        layer = parse_overrides(list(overrides))
        cfg = _layered(preset or DEFAULT_PRESET, file, flags, layer, single_robot)
        if dry_run:
            return ResolvedRun(cfg, suite=None, eval_suite=None, resume=None)
        if not out:
            raise ModumorphError("--out RUN_DIR is required (where the run is written)")
    suite = open_training_suite(cfg.robots, cfg.num_tokens)
    if single_robot and len(suite) != 1:
        raise ModumorphError(f"--single-robot needs one robot, the suite has {len(suite)}")
    check_memory(cfg, len(suite))
    return ResolvedRun(cfg, suite, eval_suite_spec(cfg), resume=Path(resume) if resume else None,
                       out=out, force=force)  # fmt: skip


def _layered(
    preset: str, file: dict, flags: dict, overrides: dict, single_robot: str | None
) -> TrainConfig:
    """The preset, the file, the flags and the overrides; a single-robot budget at the
    flags' place, for the task the layers give."""
    layers = [file, flags, overrides]
    cfg = resolve_train_config(preset, *layers)
    if not single_robot:
        return cfg
    flags["total_steps"] = single_robot_steps(single_robot, cfg.task)
    if cfg.method == "modumorph" and "method" not in flags:
        layers.append({"method": "mlp"})
    return resolve_train_config(preset, *layers)


def _refuse_changes(layer: dict, flags: dict, given: dict[str, Any]) -> None:
    """Options that a resume would ignore are refused, not silently dropped: the overrides
    other than :data:`RESUME_OVERRIDES`, the flag layer's keys and the options in ``given``
    (by the flag that sets them) that have a value."""
    changed = sorted(set(layer) - set(RESUME_OVERRIDES)) + sorted(flags)
    options = [flag for flag, value in given.items() if value]
    if options or changed:
        allowed = ", ".join(f"{key}=..." for key in RESUME_OVERRIDES)
        got = ", ".join(options + changed)
        raise ModumorphError(
            f"--resume continues a run with its saved config; only {allowed}, --no-eval and "
            f"--no-progress may be given (got {got})"
        )


def _check_deterministic_threads(saved: TrainConfig, layer: dict) -> None:
    threads = layer.get("torch_threads", saved.torch_threads)
    if saved.deterministic and threads != saved.torch_threads:
        raise ModumorphError(
            f"--resume: torch_threads={threads} would break the bitwise resume of this "
            f"deterministic run (it ran with torch_threads={saved.torch_threads})"
        )


def open_training_suite(spec: str, num_tokens: int) -> Suite:
    """The suite to train on (a suite dir, ``default``, or one robot file), checked up front:
    every robot must fit in the model's ``num_tokens`` limb tokens."""
    path = Path(spec)
    if path.suffix == ".xml":
        if not path.is_file():
            raise ModumorphError(f"{path}: no such robot file")
        if path.parent.name != "xml":
            raise ModumorphError(f"{path}: a single robot must sit in a suite's xml/ folder")
        suite = Suite(root=path.parent.parent, names=(path.stem,))
    else:
        suite = resolve_suite(spec)
    for robot in suite.paths:
        morph = load_morphology(robot, require_metadata=False)
        if morph.num_tokens > num_tokens:
            raise ModumorphError(
                f"{robot}: {morph.num_tokens} limb tokens but the model takes {num_tokens} "
                "(set num_tokens=...)"
            )
    return suite


def eval_suite_spec(cfg: TrainConfig) -> str | None:
    """What a run is evaluated on zero-shot: ``eval_robots``, where ``auto`` is the training
    suite's test split (:func:`held_out_split`); None when there is nothing to evaluate on."""
    if cfg.eval_robots == "auto":
        return held_out_split(cfg.robots)
    return cfg.eval_robots
