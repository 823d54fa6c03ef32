"""``modumorph train``: resolve the config, open the run directory, train, then evaluate.

Train-then-evaluate is composed here, in the command, so that training never imports
evaluation: the trainer returns when the checkpoint is written and this command hands the run
to :func:`modumorph.evaluation.evaluate.evaluate_run`.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import yaml

from modumorph.errors import ModumorphError
from modumorph.robots.suites import resolve_suite
from modumorph.runs.resolve import ResolvedRun, resolve_run
from modumorph.runs.run_dir import RunDir
from modumorph.typed_config import to_dict


def _flag_layer(args) -> dict:
    """The command-line flags as a config layer."""
    layer = {}
    for flag, key in (("task", "task"), ("method", "method"), ("robots", "robots"),
                      ("steps", "total_steps"), ("seed", "seed")):  # fmt: skip
        value = getattr(args, flag)
        if value is not None:
            layer[key] = value
    if args.deterministic:
        layer["deterministic"] = True
    return layer


def run_train(args) -> int:
    """The command. Under ``torchrun`` every rank runs it; rank 0 alone writes and prints."""
    plan = resolve_run(
        args.preset,
        resume=args.resume,
        config_file=args.config,
        flags=_flag_layer(args),
        overrides=args.overrides,
        single_robot=args.single_robot,
        out=args.out,
        force=args.force,
        dry_run=args.dry_run,
    )
    cfg = plan.config
    if args.dry_run:
        if int(os.environ.get("RANK", "0")) == 0:
            print(yaml.safe_dump(to_dict(cfg), sort_keys=False), end="")
        return 0
    from modumorph.training.distributed import init_distributed
    from modumorph.training.placement import check_layout, learner_device
    from modumorph.training.trainer import train

    dist = init_distributed(learner_device(cfg), cfg.dist_timeout_s)
    run = lock = None
    evaluate = False
    try:
        batch = check_layout(cfg, dist.world_size).batch_size * dist.world_size
        run = _open_run(plan, args.no_eval, dist)
        lock = run.hold() if run is not None else None  # until the evaluation is written
        if dist.is_main:
            robots = len(plan.suite)
            ranks = f" on {dist.world_size} ranks ({dist.backend})" if dist.enabled else ""
            print(f"run {run.path}: {cfg.method} on {cfg.task}, {robots} robots from "
                  f"{plan.suite.root}{ranks}, {cfg.total_steps} steps "
                  f"({max(1, cfg.total_steps // batch)} iterations of {batch})")  # fmt: skip
            evaluate = bool(cfg.eval_robots) and not (args.no_eval or run.options.get("no_eval"))
            if evaluate:
                print(f"then zero-shot on {plan.eval_suite}" if plan.eval_suite else
                      f"no test split for the training suite {cfg.robots}: no zero-shot "
                      "evaluation after training (set eval_robots=DIR)")  # fmt: skip
        result = train(cfg, run, plan.suite, resume=plan.resume is not None,
                       progress=not args.no_progress, dist=dist)  # fmt: skip
    except BaseException as exc:
        for handle in (run, lock):
            if handle is not None:
                handle.close()
        if dist.broken:
            _leave_broken_group(exc)
        raise
    finally:
        dist.close()  # a no-op once the group is broken
    try:
        return _finish(plan, run, dist, result, evaluate)
    finally:
        if lock is not None:
            lock.close()


def _finish(plan: ResolvedRun, run: RunDir | None, dist, result, evaluate: bool) -> int:
    """Report the end of training and, when ``evaluate`` (not ``--no-eval``, given now or
    when the run was started), evaluate zero-shot."""
    if result.interrupted:
        if dist.is_main:
            print(f"interrupted at iteration {result.iterations}; checkpoint saved in {run.path} "
                  f"(continue with: modumorph train --resume {run.path})")  # fmt: skip
        if dist.broken:  # a second signal left a collective pending
            _leave_broken_group(KeyboardInterrupt())
        return 130
    if not dist.is_main:
        return 0
    _print_curve(run, result)
    if evaluate:
        _evaluate(plan, run)
    print(f"watch it: modumorph render {run.path} --out {run.path / 'walk.gif'} "
          f"--filmstrip {run.path / 'walk.png'}")  # fmt: skip
    return 0


def _print_curve(run: RunDir, result) -> None:
    """The training return per robot, the curve the paper plots (each robot's mean over its
    last episodes, then the mean over robots), at the start and the end of the run, read back
    from the run's metrics so that a resumed run reports its whole curve. The mean over the
    episodes that end in an iteration would weight the robots that fall (a faller ends many
    short episodes while a walker ends one), so it is only the fallback for a run without the
    per-robot columns."""
    import csv

    path = run.path / "metrics.csv"
    rows = []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (OSError, csv.Error):
        pass

    def column(key: str) -> np.ndarray:
        out = []
        for row in rows:
            try:
                out.append(float(row.get(key) or "nan"))
            except ValueError:
                out.append(float("nan"))
        return np.asarray(out)

    ret = column("robot_return")
    ok = np.isfinite(ret)
    if ok.any():
        ret, length, falls = ret[ok], column("robot_length")[ok], column("robot_fall_fraction")[ok]
        k = max(1, len(ret) // 5)
        print(f"training return per robot (each robot's last episodes, then the mean over "
              f"robots: the paper's curve): {np.mean(ret[:k]):.1f} in the first fifth of "
              f"training, {np.mean(ret[-k:]):.1f} in the last; episodes of {length[-1]:.0f} "
              f"steps at the end, {falls[-1]:.0%} of them ending in a fall")  # fmt: skip
    else:
        curve = [r for r in result.mean_returns if np.isfinite(r)]
        if not curve:
            return
        k = max(1, len(curve) // 5)
        print(f"mean return per episode: first fifth of training {np.mean(curve[:k]):.1f}, "
              f"last fifth {np.mean(curve[-k:]):.1f}")  # fmt: skip
    print(f"curve: {path} (robot_return per iteration); plotted with: modumorph report "
          f"{run.path} --out {run.path / 'report'}")  # fmt: skip


def _leave_broken_group(exc: BaseException) -> None:
    """Report and end the process at once. The trainer has saved the state and closed the
    env workers and the logs; the backend's threads still wait on a collective that will
    not complete and would hold the process at exit, so leave without them."""
    import traceback

    if isinstance(exc, ModumorphError):
        print(f"modumorph: error: {exc}", file=sys.stderr)
        code = 2
    elif isinstance(exc, KeyboardInterrupt):
        print("modumorph: interrupted", file=sys.stderr)
        code = 130
    else:
        traceback.print_exception(exc)
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _open_run(plan: ResolvedRun, no_eval: bool, dist) -> RunDir | None:
    """Rank 0 opens (resume) or creates the run directory; a problem stops every rank."""
    run, problem = None, None
    if dist.is_main:
        try:
            if plan.resume is not None:
                run, _ = RunDir.open(plan.resume)
            else:  # remembered, so that a resumed run does not evaluate either
                options = {"no_eval": True} if no_eval else None
                run = RunDir.create(plan.out, plan.config, force=plan.force, options=options)
        except ModumorphError as exc:
            problem = str(exc)
    problem = dist.broadcast(problem, "the run directory check")
    if problem is not None:
        raise ModumorphError(problem)
    return run


def _evaluate(plan: ResolvedRun, run: RunDir) -> None:
    """Zero-shot on the held-out suite, written like ``modumorph evaluate`` would."""
    from modumorph.evaluation.evaluate import evaluate_run, split_line
    from modumorph.evaluation.loading import load_run_policy
    from modumorph.evaluation.unseen import overlap_warning
    from modumorph.evaluation.zero_shot import make_protocol

    cfg, spec = plan.config, plan.eval_suite
    if spec is None:
        print(f"no zero-shot evaluation: the training suite {cfg.robots} has no test split "
              "(a sibling test/ suite folder); set eval_robots=DIR to evaluate on other "
              "robots")  # fmt: skip
        return
    suite = resolve_suite(spec)
    protocol = make_protocol(cfg.eval_protocol, episodes=cfg.eval_episodes, seed=cfg.seed)
    workers = 0 if cfg.deterministic else cfg.workers
    result = evaluate_run(load_run_policy(run.path), suite, protocol, workers=workers)
    mean = float(np.mean(list(result.robot_means.values())))
    files = f"{len(suite)} held-out {'file' if len(suite) == 1 else 'files'}"
    print(f"zero-shot on {files} ({protocol.describe(cfg.task)}): "
          f"mean return {mean:.1f} (details: {result.path})")  # fmt: skip
    if result.split is not None:
        print(split_line(result.split))
        warning = overlap_warning(result.identity) if result.identity is not None else None
        if warning is not None:
            print(f"modumorph: {warning}", file=sys.stderr, flush=True)
