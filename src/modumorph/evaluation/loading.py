"""A trained run as an evaluator needs it: the policy with its weights and frozen normaliser.

Everything that can be wrong with a run directory (no config, no checkpoint, a corrupt or
foreign checkpoint, weights that do not fit the saved config, weights or statistics that are
not finite) is found here, before any env is built, and reported as one line naming the file.
A shipped controller, ``pretrained:NAME`` (:mod:`modumorph.runs.pretrained`), loads the same
way from its folder inside the package.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from modumorph.errors import ModumorphError
from modumorph.policies.actor_critic import ActorCritic
from modumorph.policies.normalize import ObsNormalizer, with_normalizer
from modumorph.runs.run_dir import CHECKPOINT, CONFIG, RunDir
from modumorph.runs.train_config import TrainConfig


@dataclass
class LoadedRun:
    """A run ready to evaluate; ``policy`` is in eval mode, its ``obs_norm`` frozen."""

    path: Path
    config: TrainConfig
    policy: ActorCritic
    task: str
    method: str
    robots: tuple[str, ...]  # the training suite's robot names, sorted
    iteration: int
    env_steps: int
    pretrained: str | None = None  # "pretrained:NAME" for a shipped controller (read-only path)
    # Where evaluations go: RUN_DIR/evaluation by default; a read-only shipped controller
    # gets the folder the user named instead (set by the command).
    evaluation_root: Path | None = None

    @property
    def evaluations(self) -> Path:
        """The folder that holds this run's evaluation folders."""
        return self.evaluation_root or self.path / "evaluation"

    @property
    def label(self) -> str:
        """How commands name the run: ``pretrained:NAME`` or the run directory."""
        return self.pretrained or str(self.path)

    @property
    def obs_norm(self) -> ObsNormalizer:
        """The policy's observation normaliser."""
        return self.policy.obs_norm

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def checkpoint(self) -> dict[str, int]:
        """What identifies the weights an evaluation used."""
        return {"iteration": self.iteration, "env_steps": self.env_steps}


def load_run_policy(run_dir: str | Path) -> LoadedRun:
    """Open ``run_dir`` (or ``pretrained:NAME``) and rebuild its policy from ``config.yaml``
    and ``checkpoint.pt``."""
    from modumorph.runs.pretrained import is_pretrained, resolve_pretrained

    pretrained = str(run_dir) if is_pretrained(run_dir) else None
    if pretrained is not None:
        run_dir = resolve_pretrained(pretrained)
    run, cfg = RunDir.open(run_dir, with_logger=False)
    ckpt_path = run.path / CHECKPOINT
    if not ckpt_path.is_file():
        raise ModumorphError(f"{run.path}: no checkpoint ({CHECKPOINT}); train the run first")
    from modumorph.runs.checkpoint import first_non_finite, load_checkpoint

    state = load_checkpoint(ckpt_path)
    if not isinstance(state.get("model"), dict):
        raise ModumorphError(f"{ckpt_path}: not a training checkpoint (no 'model' entry)")
    # A checkpoint with an 'obs_norm' entry keeps the normaliser's statistics beside the model.
    model = with_normalizer(state["model"], state.get("obs_norm"), str(ckpt_path))
    if "obs_norm.mean" not in model:
        raise ModumorphError(f"{ckpt_path}: not a training checkpoint (no 'obs_norm' entry)")
    # A diverged run's weights act NaN, which an env would not catch on every path:
    # refuse them rather than print returns that look real.
    bad = first_non_finite(model)
    if bad is not None:
        raise ModumorphError(
            f"{ckpt_path}: model entry {bad} holds NaN or infinite values (the training "
            "diverged); evaluate an earlier checkpoint or retrain with other settings"
        )
    for key, expected in (("method", cfg.method), ("task", cfg.task)):
        if key in state and state[key] != expected:
            raise ModumorphError(
                f"{ckpt_path}: checkpoint is for {key} '{state[key]}' but {run.path / CONFIG} "
                f"says '{expected}'"
            )
    obs_norm = ObsNormalizer(cfg.num_tokens, cfg.policy.obs_dim, clip=cfg.ppo.obs_clip)
    shape = tuple(model["obs_norm.mean"].shape)
    if shape != tuple(obs_norm.mean.shape):
        raise ModumorphError(
            f"{ckpt_path}: observation statistics of shape {shape} do not match the config's "
            f"{tuple(obs_norm.mean.shape)} (num_tokens x obs_dim)"
        )
    policy = ActorCritic(cfg.policy, obs_norm)
    _load_weights(policy, model, ckpt_path, run.path / CONFIG)
    policy.eval()
    obs_norm.frozen = True
    return LoadedRun(
        path=run.path,
        config=cfg,
        policy=policy,
        task=cfg.task,
        method=cfg.method,
        robots=tuple(state.get("robots", ())),
        iteration=int(state.get("iteration", 0)),
        env_steps=int(state.get("env_steps", 0)),
        pretrained=pretrained,
    )


def _load_weights(policy: ActorCritic, weights, ckpt_path: Path, cfg_path: Path) -> None:
    """Strict load with a one-line message naming the first mismatching parameter."""
    from modumorph.runs.checkpoint import weights_problem

    problem = weights_problem(policy.state_dict(), weights)
    if problem is None:
        try:
            policy.load_state_dict(weights)
        except RuntimeError as exc:  # e.g. dtype trouble; keep the first informative line
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            problem = lines[-1] if lines else type(exc).__name__
    if problem is not None:
        raise ModumorphError(
            f"{ckpt_path}: weights do not match the model of {cfg_path} ({problem})"
        )
