"""What a study run was trained on: the machine, the precision and the model's size, recorded
beside its results so that every number in a table says where it came from."""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Any


def parameter_count(config_yaml: Path) -> int:
    """Trainable parameters of the policy a run's ``config.yaml`` describes."""
    import yaml

    from modumorph.policies.actor_critic import trainable_parameters
    from modumorph.runs.train_config import config_from_saved

    return trainable_parameters(config_from_saved(yaml.safe_load(config_yaml.read_text())).policy)


def machine_info(config_yaml: Path) -> dict[str, Any]:
    import mujoco
    import torch
    import yaml

    from modumorph.runs.devices import cpu_model, cpu_simd_flags

    saved = yaml.safe_load(config_yaml.read_text())
    return {
        "parameters": parameter_count(config_yaml),
        "precision": "bf16" if saved.get("bf16") else "fp32",
        "cpu_model": cpu_model(),
        "cpu_flags": cpu_simd_flags(),
        "torch": torch.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
    }
