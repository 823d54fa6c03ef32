"""Trajectories of a trained run for analysis: attention maps, action correlation, synergy.

A figure of a robot is only as honest as the trajectory behind it, so everything here starts
from one function, :func:`record_trajectory`, which replays the trained policy on one robot
exactly as the trainer saw it (frozen observation normaliser, the run's token count, mean or
sampled actions) through the evaluation's one episode loop (:mod:`.episode_loop`) and records
what the analyses need: the applied actuator controls, the attention of the first observation
and, on request, rendered frames. Videos (:mod:`.video`) and the run report (:mod:`.report`)
reuse the same trajectory, so a filmstrip and the correlation matrix next to it come from the
same steps.

Runs are opened with :func:`modumorph.evaluation.loading.load_run_policy` (re-exported here as
``load_run``), so a bad run directory gives the same one-line error everywhere.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from modumorph.errors import ModumorphError

from .loading import LoadedRun, load_run_policy

# -- a run's policy ---------------------------------------------------------------------------
# Runs are loaded by the evaluation package's loader (``load_run_policy``): one place decides
# what a valid run directory is, and every error is its one-line message.
load_run = load_run_policy


def has_attention(run: LoadedRun) -> bool:
    """True for the transformer controllers (the MLP has no attention)."""
    return run.config.policy.architecture == "transformer"


def uses_fixed_attention(run: LoadedRun) -> bool:
    """True for FA and ModuMorph: attention from the morphology context alone."""
    return bool(run.config.policy.fixed_attention)


def training_robot_paths(run: LoadedRun) -> list[Path]:
    """The robot files of the run's training suite, in suite order.

    ``config.yaml`` stores ``robots`` as typed on the command line, so a relative path is tried
    against the working directory, then the run directory's parent, then the run directory.
    """
    from modumorph.robots.suites import is_named_suite, resolve_suite

    spec = str(run.config.robots)
    if is_named_suite(spec):
        return resolve_suite(spec).paths
    raw = Path(spec).expanduser()
    candidates = [raw] if raw.is_absolute() else [raw, run.path.parent / raw, run.path / raw]
    for cand in candidates:
        if cand.suffix == ".xml" and cand.is_file():
            return [cand]
        if (cand / "xml").is_dir():
            return resolve_suite(cand).paths
    raise ModumorphError(
        f"{run.path / 'config.yaml'}: training robots '{spec}' not found from here "
        "(pass the robot files explicitly, e.g. --robots PATH)"
    )


# -- one trajectory ---------------------------------------------------------------------------
@dataclass
class Trajectory:
    """What :func:`record_trajectory` recorded of a policy on one robot.

    ``controls`` are the actuator controls actually applied (clipped to each motor's
    ``ctrlrange``), one row per step, columns in actuator order (``joint_names``).
    ``attention`` is (layers, heads, n, n) over the n real limb tokens at the first
    observation; for fixed attention it is the same at every step.
    """

    robot: str
    method: str
    task: str
    limb_names: list[str]
    joint_names: list[str]
    controls: np.ndarray  # (T, dof)
    rewards: np.ndarray  # (T,)
    episode_returns: list[float]
    attention: np.ndarray | None
    attention_fixed: bool
    frames: list[np.ndarray] = field(default_factory=list)
    frame_steps: list[int] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return len(self.rewards)


def evenly_spaced(steps: int, count: int) -> list[int]:
    """``count`` step indices spread evenly over ``range(steps)``, first and last included."""
    if steps < 1 or count < 1:
        return []
    count = min(count, steps)
    return sorted({int(round(i)) for i in np.linspace(0, steps - 1, count)})


def record_trajectory(
    run: LoadedRun,
    robot: str | Path,
    *,
    task: str | None = None,
    steps: int = 200,
    seed: int = 0,
    deterministic: bool = False,
    render: bool | Iterable[int] = False,
    width: int = 320,
    height: int = 240,
) -> Trajectory:
    """The run's policy for ``steps`` env steps on ``robot``.

    ``render``: False (no frames), True (a frame after every step) or step indices (a frame
    after just those steps, so a filmstrip does not pay for a whole video). Falls do not end
    the episode (as in the paper's videos); an episode that ends by truncation or instability
    is reset and the recording goes on. Actions are sampled with the policy's std from a
    generator seeded by ``seed`` unless ``deterministic`` (the mean).
    """
    from modumorph.envs.unimal_env import EnvConfig, UnimalEnv
    from modumorph.robots.morphology import load_morphology

    from .episode_loop import EpisodeLoop

    if steps < 1:
        raise ModumorphError(f"steps must be at least 1, got {steps}")
    if width < 16 or height < 16:
        raise ModumorphError(f"frame size must be at least 16x16, got {width}x{height}")
    path = Path(robot)
    if not path.is_file():
        raise ModumorphError(f"{path}: no such robot file")
    morph = load_morphology(path, require_metadata=False)
    task_name = task or run.config.task
    if render is True:
        wanted: set[int] = set(range(steps))
    elif render is False:
        wanted = set()
    else:
        wanted = {int(s) for s in render}
    env_cfg = EnvConfig(
        num_tokens=run.config.num_tokens,
        torso_start_pose=run.config.torso_start_pose,  # the context the policy trained with
        terminate_on_fall=False,
        render_width=width,
        render_height=height,
    )
    env = UnimalEnv(morph, task_name, render_mode="rgb_array" if wanted else None, config=env_cfg)
    recorder = _Recorder(env, morph, steps, seed, deterministic, wanted)
    try:
        EpisodeLoop(run.policy, run.policy.obs_norm).run(_BatchOfOne(env), recorder)
    finally:
        env.close()
    return Trajectory(
        robot=morph.name,
        method=run.method,
        task=task_name,
        limb_names=[limb.name for limb in morph.limbs],
        joint_names=[j.name for j in morph.joints],
        controls=recorder.controls,
        rewards=recorder.rewards,
        episode_returns=recorder.returns,
        attention=recorder.attention,
        attention_fixed=uses_fixed_attention(run),
        frames=recorder.frames,
        frame_steps=recorder.frame_steps,
    )


class _BatchOfOne:
    """One env as a batch of one for the episode loop (observations gain a leading axis,
    the action loses it)."""

    def __init__(self, env):
        self.env = env

    def reset(self, seed: int):
        obs, info = self.env.reset(seed=seed)
        return {k: v[None] for k, v in obs.items()}, info

    def step(self, action: np.ndarray):
        obs, reward, terminated, truncated, info = self.env.step(action[0])
        return {k: v[None] for k, v in obs.items()}, reward, terminated, truncated, info


class _Recorder:
    """The episode loop's observer for :func:`record_trajectory`: ``steps`` steps of one
    robot, its controls, rewards, returns, the first observation's attention and the frames
    of the steps ``wanted``; an episode that ends is reset (from ``seed`` + episodes so far)
    and the recording goes on."""

    def __init__(self, env, morph, steps: int, seed: int, deterministic: bool, wanted: set[int]):
        import torch

        self.env, self.steps, self.seed, self.wanted = env, steps, seed, wanted
        self.tokens = morph.num_tokens  # the real limb tokens
        self.gen = None if deterministic else torch.Generator().manual_seed(seed)
        self.ids = torch.zeros(1, dtype=torch.long)  # the single robot
        b = env.obs_builder
        self.ctrl = (b.ctrl_token, b.ctrl_slot)
        self.lo = env.model.actuator_ctrlrange[b.ctrl_ids, 0]
        self.hi = env.model.actuator_ctrlrange[b.ctrl_ids, 1]
        self.controls = np.zeros((steps, morph.dof), dtype=np.float64)
        self.rewards = np.zeros(steps, dtype=np.float64)
        self.returns: list[float] = []
        self.attention: np.ndarray | None = None
        self.frames: list[np.ndarray] = []
        self.frame_steps: list[int] = []
        self.t, self.episode = 0, 0.0
        self._record: list | None = None

    def start(self, env):
        obs, _ = env.reset(seed=self.seed)
        return obs, self.ids

    def noise(self, shape):
        import torch

        return None if self.gen is None else torch.randn(shape, generator=self.gen)

    def record(self):
        self._record = [] if self.t == 0 else None
        return self._record

    def stepped(self, env, action, obs, reward, terminated, truncated, info):
        t = self.t
        if self._record:
            n = self.tokens
            self.attention = np.stack([a[0, :, :n, :n].float().numpy() for a in self._record])
        self.controls[t] = np.clip(action[0][self.ctrl], self.lo, self.hi)
        self.rewards[t] = reward
        self.episode += float(reward)
        if t in self.wanted:
            self.frames.append(_render(self.env))
            self.frame_steps.append(t)
        if terminated or truncated:
            self.returns.append(self.episode)
            self.episode = 0.0
            obs, _ = env.reset(seed=self.seed + len(self.returns))
        self.t += 1
        return None if self.t == self.steps else (obs, self.ids)


def _render(env) -> np.ndarray:
    """One frame; a missing OpenGL platform becomes a one-line error with the fix."""
    import os

    import mujoco

    try:
        return np.array(env.render(), copy=True)
    except (mujoco.FatalError, RuntimeError, ImportError, OSError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        gl = os.environ.get("MUJOCO_GL", "unset")
        raise ModumorphError(
            f"rendering failed with MUJOCO_GL={gl} ({first}); set MUJOCO_GL=egl before "
            "mujoco is imported and install libegl1 libegl-mesa0 libgl1"
        ) from None


# -- attention ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class AttentionMaps:
    """Attention over a robot's real limb tokens: ``weights[layer, head, query, key]``."""

    robot: str
    method: str
    limb_names: list[str]
    weights: np.ndarray  # (L, H, n, n), rows sum to 1
    fixed: bool  # True: morphology-only (FA); False: dynamic, taken at the first observation

    @property
    def layers(self) -> int:
        return int(self.weights.shape[0])

    @property
    def heads(self) -> int:
        return int(self.weights.shape[1])


def attention_maps(trajectory: Trajectory) -> AttentionMaps:
    """The attention recorded by ``trajectory``; an MLP has none (one-line error)."""
    if trajectory.attention is None or trajectory.attention.size == 0:
        raise ModumorphError(f"{trajectory.method}: this controller has no attention to show")
    return AttentionMaps(
        robot=trajectory.robot,
        method=trajectory.method,
        limb_names=list(trajectory.limb_names),
        weights=trajectory.attention,
        fixed=trajectory.attention_fixed,
    )


# -- action correlation -----------------------------------------------------------------------
@dataclass(frozen=True)
class ActionCorrelation:
    """Pearson correlation of a robot's actuator controls over a trajectory (dof x dof)."""

    robot: str
    method: str
    joint_names: list[str]
    matrix: np.ndarray
    steps: int

    @property
    def synergy(self) -> float:
        return synergy(self.matrix)


def correlation_matrix(controls: np.ndarray) -> np.ndarray:
    """Pearson correlation of the columns of ``controls`` (T, dof).

    A joint whose control never changes has no defined correlation; it is given 0 with every
    other joint (and 1 with itself), so the matrix stays symmetric with a unit diagonal.
    """
    x = np.asarray(controls, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ModumorphError(f"action correlation needs at least 2 steps, got shape {x.shape}")
    x = x - x.mean(axis=0)
    norm = np.sqrt((x * x).sum(axis=0))
    live = norm > 1e-12 * max(1.0, float(norm.max(initial=0.0)))
    z = np.where(live, x / np.where(live, norm, 1.0), 0.0)
    corr = np.clip(z.T @ z, -1.0, 1.0)
    corr = 0.5 * (corr + corr.T)
    np.fill_diagonal(corr, 1.0)
    return corr


def action_correlation(trajectory: Trajectory) -> ActionCorrelation:
    return ActionCorrelation(
        robot=trajectory.robot,
        method=trajectory.method,
        joint_names=list(trajectory.joint_names),
        matrix=correlation_matrix(trajectory.controls),
        steps=trajectory.steps,
    )


def synergy(matrix: np.ndarray) -> float:
    """Mean absolute off-diagonal entry of a correlation matrix, in [0, 1] (paper Sec. 5.4).

    NaN for a robot with a single actuated joint (nothing to correlate).
    """
    m = np.asarray(matrix, dtype=np.float64)
    k = m.shape[0]
    if k < 2:
        return float("nan")
    off = np.abs(m[~np.eye(k, dtype=bool)])
    return float(np.clip(off.mean(), 0.0, 1.0))


@dataclass(frozen=True)
class SuiteSynergy:
    """Per-robot synergy and their mean over the robots that have one (dof >= 2)."""

    per_robot: dict[str, float]
    mean: float


def suite_synergy(
    run: LoadedRun,
    robots: Sequence[str | Path],
    *,
    task: str | None = None,
    steps: int = 200,
    seed: int = 0,
    deterministic: bool = False,
) -> SuiteSynergy:
    """The paper's synergy number of a policy over a suite: the mean over robots of each
    robot's mean absolute off-diagonal action correlation over one trajectory."""
    per_robot: dict[str, float] = {}
    for path in robots:
        ro = record_trajectory(
            run, path, task=task, steps=steps, seed=seed, deterministic=deterministic
        )
        per_robot[ro.robot] = synergy(correlation_matrix(ro.controls))
    return SuiteSynergy(per_robot, mean_synergy(per_robot.values()))


def mean_synergy(values: Iterable[float]) -> float:
    vals = [v for v in values if np.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")
