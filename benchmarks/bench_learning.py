"""Learning benchmark: does the CPU preset learn ft, for MetaMorph* and ModuMorph, vs random?

Usage (from the repository root)::

    python benchmarks/bench_learning.py [--out DIR] [--steps 491520] [--seed 1409]
        [--robots 10] [--methods metamorph-star modumorph] [--no-bf16] [--quick] [--record]
    python benchmarks/bench_learning.py --replot      # redo CSV/PNG/summary from saved runs
    python benchmarks/bench_learning.py --combine DIR [DIR ...] --out DIR  # seeds side by side

What it does, all on the SAME robots (the first ``--robots`` robots, in sorted name order, of
the embedded default train suite, i.e. ``default`` = 100 generated robots, seed 1409), the
same task (ft), the same seed and the same step budget:

1. **Random policy.** Uniform random actions in [-1, 1] in the training env exactly as the
   trainer builds it (the same ``MultiRobotVectorEnv``: 16 envs, the balanced robot sampler,
   2 workers, the same seed, episodes end on falls and after 1000 steps), for
   ``--random-iters`` rollouts of ``num_envs x rollout_steps`` steps. Its "mean return" per
   rollout is computed as the trainer's ``mean_return`` (mean return of the episodes that
   finished during that rollout); the random level is the mean over all finished episodes
   (at least 50), with the std of the episode returns.
2. **Training.** ``--preset cpu`` of each method in fp32 (``bf16=false`` set explicitly,
   since the preset turns bf16 on by itself where the CPU has it natively) and, unless
   ``--no-bf16``, ``modumorph`` with ``bf16=true``, through ``Trainer`` directly with
   ``total_steps=--steps`` (the cosine learning-rate schedule follows that budget), no
   zero-shot evaluation. Each run directory (config, metrics, checkpoint) goes under
   ``--runs-dir`` (a temp folder by default), never into the repository.
3. **Results** in ``--out``: ``curves.csv`` (one row per iteration and run, the random rollouts
   as run ``random``), ``curves.png`` (mean return vs env steps, random level as a horizontal
   line; speed split per run) and ``summary.json``; a table is printed. ``--record`` appends
   each run's final return and its ratio to the random level to
   ``benchmarks/results/learning_vs_random.jsonl`` (``--combine``: the seeds' table to
   ``learning_over_seeds.jsonl``).

The final return of a run is the mean of ``mean_return`` over its last 10% of iterations; its
ratio to the random mean is printed, and so is the difference in units of the random episode
returns' std and in units of the std of the random per-iteration means (the statistic the
curve plots); these are the meaningful figures when the random mean is <= 0. The bar is
``final >= 3 x random mean`` (and random mean > 0). bf16 "learns as well as fp32" when the
final returns differ by no more than the larger iteration-to-iteration std of the two final
windows (one seed each: this is a noise level, not a significance test).

The speed split adds up the trainer's per-iteration ``time_sim`` (waiting for the env workers),
``time_inference`` (policy forward, observation normalisation, buffer writes) and
``time_update`` (PPO update); "other" is the rest of the iteration's wall time (GAE, logging).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import add_record_flag, record

DEFAULT_STEPS = 491_520  # 120 iterations of the cpu preset's 16 x 256 = 4096 samples
RUN_COLUMNS = (
    "run",
    "iteration",
    "env_steps",
    "mean_return",
    "mean_length",
    "episodes",
    "steps_per_s",
    "time_sim",
    "time_inference",
    "time_update",
)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(Path(tempfile.gettempdir()) / "modumorph-bench-learning-out"),
                   help="results folder (curves.csv, curves.png, summary.json)")  # fmt: skip
    p.add_argument("--runs-dir", default=str(Path(tempfile.gettempdir()) / "modumorph-bench-learning"),
                   help="where the training run directories go")  # fmt: skip
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="env steps per method")
    p.add_argument("--seed", type=int, default=1409)
    p.add_argument("--robots", type=int, default=10, help="first N robots of the default suite")
    p.add_argument("--methods", nargs="+", default=["metamorph-star", "modumorph"])
    p.add_argument("--no-bf16", action="store_true", help="skip the modumorph bf16 run")
    p.add_argument("--random-iters", type=int, default=50, help="random-policy rollouts")
    p.add_argument("--quick", action="store_true",
                   help="tiny budget to check the script (smoke-sized rollouts)")  # fmt: skip
    p.add_argument("--replot", action="store_true",
                   help="no training: rebuild the results from --runs-dir")  # fmt: skip
    p.add_argument("--combine", nargs="+", metavar="DIR",
                   help="no training: one table over several seeds' results folders "
                        "(their summary.json), written to --out/seeds.json")  # fmt: skip
    add_record_flag(p)
    return p.parse_args(argv)


# -- configuration ---------------------------------------------------------------------------


def bench_suite(count: int):
    from modumorph.robots.suites import Suite, default_suite

    full = default_suite("train")
    if count > len(full):
        raise SystemExit(f"--robots {count}: the default suite has {len(full)} robots")
    return Suite(root=full.root, names=full.names[:count])


def run_specs(args) -> list[tuple[str, dict]]:
    """(run name, override layer) for every training run, in order."""
    # bf16 pinned on every run: the cpu preset picks bf16 itself on CPUs with native bf16.
    specs = [(m, {"method": m, "bf16": False}) for m in args.methods]
    if not args.no_bf16 and "modumorph" in args.methods:
        specs.append(("modumorph-bf16", {"method": "modumorph", "bf16": True}))
    return specs


def base_layer(args) -> dict:
    layer = {"task": "ft", "total_steps": args.steps, "seed": args.seed, "eval_robots": None}
    if args.quick:  # the check-the-script budget: smoke-sized rollouts, cpu-sized model
        layer["ppo"] = {"num_envs": 4, "rollout_steps": 64, "minibatch_size": 128,
                        "warmup_iters": 0}  # fmt: skip
    return layer


def make_config(args, layer: dict):
    from modumorph.runs.train_config import resolve_train_config

    return resolve_train_config("cpu", base_layer(args), layer)


# -- random policy ---------------------------------------------------------------------------


def random_policy(cfg, suite, iterations: int, min_episodes: int = 50) -> dict:
    """Uniform random actions in the trainer's own vector env; trainer-style per-rollout means."""
    from modumorph.envs.factory import suite_env_factory
    from modumorph.envs.unimal_env import EnvConfig
    from modumorph.envs.vector import MultiRobotVectorEnv

    ppo = cfg.ppo
    make_env, num_robots = suite_env_factory(suite, cfg.task, EnvConfig(num_tokens=cfg.num_tokens))
    envs = MultiRobotVectorEnv(make_env, num_robots, ppo.num_envs, cfg.sampler,
                               num_workers=cfg.workers, seed=cfg.seed)  # fmt: skip
    rng = np.random.default_rng(cfg.seed)
    episodes: list[float] = []
    lengths: list[int] = []
    rows = []
    t0 = time.perf_counter()
    try:
        envs.reset(seed=cfg.seed)
        it = 0
        while it < iterations or len(episodes) < min_episodes:
            n_before = len(episodes)
            for _ in range(ppo.rollout_steps):
                action = rng.uniform(-1.0, 1.0, (ppo.num_envs, cfg.num_tokens, 2))
                _, _, _, _, infos = envs.step(action.astype(np.float32))
                if "_episode" in infos:
                    for i in np.flatnonzero(infos["_episode"]):
                        episodes.append(float(infos["episode"]["r"][i]))
                        lengths.append(int(infos["episode"]["l"][i]))
            envs.end_iteration()
            it += 1
            recent = episodes[n_before:]
            rows.append({
                "run": "random",
                "iteration": it,
                "env_steps": it * ppo.batch_size,
                "mean_return": float(np.mean(recent)) if recent else float("nan"),
                "mean_length": float(np.mean(lengths[n_before:])) if recent else float("nan"),
                "episodes": len(recent),
            })  # fmt: skip
    finally:
        envs.close()
    per_iter = np.array([r["mean_return"] for r in rows], dtype=float)
    return {
        "rows": rows,
        "episodes": len(episodes),
        "iterations": len(rows),
        "mean": float(np.mean(episodes)),
        "std": float(np.std(episodes)),
        "median": float(np.median(episodes)),
        "mean_of_iteration_means": float(np.nanmean(per_iter)),
        "std_of_iteration_means": float(np.nanstd(per_iter)),
        "mean_episode_length": float(np.mean(lengths)),
        "wall_s": time.perf_counter() - t0,
    }


# -- training --------------------------------------------------------------------------------


def train_one(name: str, cfg, suite, runs_dir: Path) -> dict:
    from modumorph.runs.run_dir import RunDir
    from modumorph.training.trainer import Trainer

    run = RunDir.create(runs_dir / name, cfg, force=True)
    print(f"[{name}] {cfg.method} bf16={cfg.bf16}: {cfg.iterations} iterations of "
          f"{cfg.ppo.batch_size} samples -> {run.path}", flush=True)  # fmt: skip
    t0 = time.perf_counter()
    trainer = Trainer(cfg, suite, run, progress=sys.stderr.isatty())
    result = trainer.train()
    wall = time.perf_counter() - t0
    (run.path / "bench_wall.json").write_text(json.dumps({"wall_s": wall}))
    if result.interrupted:
        raise SystemExit(f"[{name}] interrupted")
    print(f"[{name}] done in {wall:.0f} s", flush=True)
    return load_run(name, run.path)


def load_run(name: str, path: Path) -> dict:
    with open(path / "metrics.csv", newline="") as fh:
        raw = list(csv.DictReader(fh))
    if not raw:
        raise SystemExit(f"{path}: no iterations logged")
    rows = []
    for r in raw:
        row = {"run": name}
        for key in RUN_COLUMNS[1:]:
            if r.get(key) in (None, ""):  # e.g. mean_length, logged by newer trainers only
                row[key] = float("nan")
            elif key in ("iteration", "env_steps", "episodes"):
                row[key] = int(r[key])
            else:
                row[key] = float(r[key])
        rows.append(row)
    wall_file = path / "bench_wall.json"
    wall = json.loads(wall_file.read_text())["wall_s"] if wall_file.is_file() else None
    return {"name": name, "path": str(path), "rows": rows, "run_wall_s": wall}


def run_summary(run: dict, random: dict, batch: int) -> dict:
    rows = run["rows"]
    returns = np.array([r["mean_return"] for r in rows], dtype=float)
    k = max(1, math.ceil(len(rows) / 10))
    final = returns[-k:]
    final_mean = float(np.nanmean(final))
    iter_wall = sum(batch / r["steps_per_s"] for r in rows)
    split = {key: sum(r[f"time_{key}"] for r in rows) for key in ("sim", "inference", "update")}
    split["other"] = iter_wall - sum(split.values())
    rmean, rstd = random["mean"], random["std"]
    return {
        "iterations": len(rows),
        "env_steps": rows[-1]["env_steps"],
        "final_window_iterations": k,
        "final_return": final_mean,
        "final_return_iteration_std": float(np.nanstd(final)),
        "final_mean_length": float(np.nanmean([r["mean_length"] for r in rows[-k:]])),
        "mean_return_all_iterations": float(np.nanmean(returns)),
        "ratio_to_random": final_mean / rmean if rmean > 0 else None,
        "random_stds_above_random": (final_mean - rmean) / rstd if rstd > 0 else None,
        "random_iteration_stds_above_random": (
            (final_mean - rmean) / random["std_of_iteration_means"]
            if random["std_of_iteration_means"] > 0
            else None
        ),
        "beats_3x_random": bool(rmean > 0 and final_mean >= 3 * rmean),
        "iteration_wall_s": iter_wall,
        "run_wall_s": run["run_wall_s"],
        "steps_per_s": rows[-1]["env_steps"] / iter_wall,
        "time_s": split,
        "fraction": {key: value / iter_wall for key, value in split.items()},
        # Medians over iterations: robust to other jobs competing for the CPU in a few of them.
        "median_steps_per_s": float(np.median([r["steps_per_s"] for r in rows])),
        "median_fraction": _median_fractions(rows, batch),
    }


def _median_fractions(rows: list[dict], batch: int) -> dict:
    med = {
        k: float(np.median([r[f"time_{k}"] for r in rows])) for k in ("sim", "inference", "update")
    }
    wall = float(np.median([batch / r["steps_per_s"] for r in rows]))
    out = {k: v / wall for k, v in med.items()}
    out["other"] = max(0.0, 1.0 - sum(out.values()))
    return out


# -- output ----------------------------------------------------------------------------------


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=RUN_COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row.get(k, "")) for k in RUN_COLUMNS})


def _fmt(value):
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


def _smooth(y: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or len(y) < w:
        return y
    kernel = np.ones(w) / w
    pad = np.concatenate([np.full(w - 1, y[0]), y])
    return np.convolve(pad, kernel, mode="valid")


def plot(path: Path, runs: list[dict], summaries: dict, random: dict, meta: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"metamorph-star": "tab:blue", "modumorph": "tab:orange",
              "modumorph-bf16": "tab:green"}  # fmt: skip
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [2.2, 1]})
    n_iter = max(len(r["rows"]) for r in runs)
    w = max(1, n_iter // 20)
    for run in runs:
        x = np.array([r["env_steps"] for r in run["rows"]], dtype=float)
        y = np.array([r["mean_return"] for r in run["rows"]], dtype=float)
        c = colors.get(run["name"])
        s = summaries[run["name"]]
        ax.plot(x, y, color=c, alpha=0.25, linewidth=0.8)
        ax.plot(x, _smooth(y, w), color=c, linewidth=2,
                label=f"{run['name']} (final {s['final_return']:.2f})")  # fmt: skip
    xmax = max(r["rows"][-1]["env_steps"] for r in runs)
    band = random["std_of_iteration_means"]
    ax.axhline(random["mean"], color="black", linestyle="--", linewidth=1.5,
               label=f"random policy {random['mean']:.2f} (band: ± {band:.2f}, std of its "
                     "per-iteration means)")  # fmt: skip
    ax.axhspan(random["mean"] - band, random["mean"] + band, color="gray", alpha=0.2)
    if random["mean"] > 0:
        ax.axhline(3 * random["mean"], color="gray", linestyle=":", linewidth=1.2,
                   label="3 x random (acceptance bar)")  # fmt: skip
    ax.set_xlim(0, xmax)
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean episode return (episodes finished per iteration)")
    ax.set_title(f"ft, cpu preset, {meta['num_robots']} robots, seed {meta['seed']} "
                 f"(thick: moving average over {w} iterations)", fontsize=10)  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=9)

    parts = (("sim", "tab:gray"), ("inference", "tab:purple"), ("update", "tab:red"),
             ("other", "tab:olive"))  # fmt: skip
    names = [r["name"] for r in runs]
    left = np.zeros(len(names))
    for key, c in parts:
        vals = np.array([summaries[n]["median_fraction"][key] for n in names])
        bx.barh(names, vals, left=left, color=c, label=key)
        for i, v in enumerate(vals):
            if v > 0.06:
                bx.text(left[i] + v / 2, i, f"{v:.0%}", ha="center", va="center", fontsize=8,
                        color="white")  # fmt: skip
        left += vals
    for i, n in enumerate(names):
        bx.text(1.01, i, f"{summaries[n]['median_steps_per_s']:.0f}/s", va="center", fontsize=8)
    bx.set_xlim(0, 1.15)
    bx.set_xlabel("fraction of the wall time of the median iteration")
    bx.set_title("speed split, median iteration (steps/s at right)", fontsize=10)
    bx.invert_yaxis()
    bx.legend(loc="lower center", bbox_to_anchor=(0.5, -0.2), ncol=4, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def print_table(summaries: dict, random: dict) -> None:
    print(f"\nrandom policy: mean {random['mean']:.3f}, episode std {random['std']:.3f}, std of "
          f"per-iteration means {random['std_of_iteration_means']:.3f}; {random['episodes']} "
          f"episodes, mean length {random['mean_episode_length']:.0f} steps")  # fmt: skip
    head = (f"{'run':<16}{'iters':>6}{'final':>9}{'±it.std':>9}{'length':>8}{'x random':>10}"
            f"{'+ep.std':>9}{'+it.std':>9}{'3x bar':>8}")  # fmt: skip
    print(head)
    print("-" * len(head))

    def num(value, spec):
        return "n/a" if value is None else format(value, spec)

    for name, s in summaries.items():
        print(f"{name:<16}{s['iterations']:>6}{s['final_return']:>9.3f}"
              f"{s['final_return_iteration_std']:>9.3f}{s['final_mean_length']:>8.0f}"
              f"{num(s['ratio_to_random'], '.1f'):>10}"
              f"{num(s['random_stds_above_random'], '.2f'):>9}"
              f"{num(s['random_iteration_stds_above_random'], '.1f'):>9}"
              f"{'yes' if s['beats_3x_random'] else 'NO':>8}")  # fmt: skip
    print("final: mean of mean_return over the last 10% of iterations (±it.std: its std over "
          "those iterations; length: mean episode length there); +ep.std / +it.std: final - "
          "random mean in units of the random episode-return std / of the std of the random "
          "per-iteration means")  # fmt: skip

    head = (f"\n{'speed':<16}{'wall s':>8}{'steps/s':>9}{'sim':>6}{'infer':>7}{'update':>8}"
            f"{'other':>7}   |{'med. st/s':>10}{'sim':>6}{'infer':>7}{'update':>8}{'other':>7}")  # fmt: skip
    print(head)
    print("-" * (len(head) - 1))
    for name, s in summaries.items():
        f, m = s["fraction"], s["median_fraction"]
        print(f"{name:<16}{s['iteration_wall_s']:>8.0f}{s['steps_per_s']:>9.0f}"
              f"{f['sim']:>6.0%}{f['inference']:>7.0%}{f['update']:>8.0%}{f['other']:>7.0%}   |"
              f"{s['median_steps_per_s']:>10.0f}{m['sim']:>6.0%}{m['inference']:>7.0%}"
              f"{m['update']:>8.0%}{m['other']:>7.0%}")  # fmt: skip
    print("left: totals over the run (sum of iteration wall times, fractions of it); right: the "
          "median iteration (robust to other jobs sharing the CPU)")  # fmt: skip


def bf16_verdict(summaries: dict) -> dict | None:
    if "modumorph" not in summaries or "modumorph-bf16" not in summaries:
        return None
    a, b = summaries["modumorph"], summaries["modumorph-bf16"]
    diff = b["final_return"] - a["final_return"]
    noise = max(a["final_return_iteration_std"], b["final_return_iteration_std"])
    return {
        "final_fp32": a["final_return"],
        "final_bf16": b["final_return"],
        "difference": diff,
        "noise_level": noise,
        "same_within_noise": bool(abs(diff) <= noise),
        "mean_over_all_iterations_fp32": a["mean_return_all_iterations"],
        "mean_over_all_iterations_bf16": b["mean_return_all_iterations"],
        "update_time_ratio_bf16_over_fp32": b["time_s"]["update"] / a["time_s"]["update"],
        "steps_per_s_ratio_bf16_over_fp32": b["steps_per_s"] / a["steps_per_s"],
        "rule": "same_within_noise: |final bf16 - final fp32| <= the larger std of mean_return "
        "over the final 10% of iterations (one seed per run)",
    }


def combine(dirs: list[str], out: Path, args=None) -> dict:
    """Final returns of several seeds' runs side by side, with Welch's t-test of each method
    against the first (``--methods`` order), and the random level of each seed.

    Why: one seed of this benchmark is one sample; its run-to-run spread, which decides
    whether two methods (or two commits) differ, is only seen across seeds."""
    from modumorph.evaluation.stats import mean_std, welch

    seeds: dict[int, dict] = {}
    for d in dirs:
        path = Path(d) / "summary.json"
        if not path.is_file():
            raise SystemExit(f"bench_learning: no summary.json in {d} (run the benchmark there)")
        summary = json.loads(path.read_text())
        seed = summary["meta"]["seed"]
        if seed in seeds:
            raise SystemExit(f"bench_learning: seed {seed} appears twice ({d})")
        seeds[seed] = summary
    seeds = dict(sorted(seeds.items()))  # one order for every column and list below
    names = list(dict.fromkeys(n for s in seeds.values() for n in s["runs"]))
    random = [s["random"]["mean"] for s in seeds.values()]
    table: dict = {"seeds": list(seeds), "random": {"per_seed": random}, "runs": {}}
    table["random"]["mean"], table["random"]["std"] = mean_std(random, ddof=1)
    finals = {}
    for name in names:
        per_seed = {seed: s["runs"][name]["final_return"]
                    for seed, s in seeds.items() if name in s["runs"]}  # fmt: skip
        finals[name] = list(per_seed.values())
        ratios = [s["runs"][name]["ratio_to_random"] for s in seeds.values() if name in s["runs"]]
        mean, std = mean_std(finals[name], ddof=1)
        table["runs"][name] = {"final_per_seed": per_seed, "mean": mean, "std": std,
                               "x_random_per_seed": ratios}  # fmt: skip
    for name in names[1:]:
        test = welch(finals[name], finals[names[0]])
        table["runs"][name][f"welch_vs_{names[0]}"] = {"t": test.t, "p": test.p}
    print(f"{'run':<16}" + "".join(f"{'seed ' + str(k):>11}" for k in seeds)
          + f"{'mean':>9}{'std':>7}{'Welch p':>9}")  # fmt: skip
    print(f"{'random policy':<16}" + "".join(f"{v:>11.2f}" for v in random)
          + f"{table['random']['mean']:>9.2f}{table['random']['std']:>7.2f}")  # fmt: skip
    for name in names:
        r = table["runs"][name]
        p = r.get(f"welch_vs_{names[0]}", {}).get("p")
        cells = "".join(f"{r['final_per_seed'].get(k, float('nan')):>11.2f}" for k in seeds)
        print(f"{name:<16}{cells}{r['mean']:>9.2f}{r['std']:>7.2f}"
              f"{'' if p is None else f'{p:>9.3f}'}")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "seeds.json").write_text(json.dumps(table, indent=1) + "\n")
    print(f"wrote {out / 'seeds.json'}")
    if len(names) > 1:
        last, first = table["runs"][names[-1]], table["runs"][names[0]]
        record(args, "learning_over_seeds", table, ratio=last["mean"] / first["mean"],
               precision=None, baseline=f"{names[0]} over the same seeds (final return, "
               f"{names[-1]} / {names[0]})")  # fmt: skip
    return table


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.combine:
        combine(args.combine, Path(args.out), args)
        return 0
    os.environ.setdefault("MPLBACKEND", "Agg")
    out, runs_dir = Path(args.out), Path(args.runs_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs_dir.mkdir(parents=True, exist_ok=True)
    suite = bench_suite(args.robots)
    specs = run_specs(args)
    base_cfg = make_config(args, {"method": specs[0][1]["method"]})
    batch = base_cfg.ppo.batch_size
    t_start = time.perf_counter()

    random_file = runs_dir / "random.json"
    if args.replot:
        random = json.loads(random_file.read_text())
    else:
        print(f"robots: first {len(suite)} of {suite.root}: {', '.join(suite.names)}", flush=True)
        random = random_policy(base_cfg, suite, args.random_iters)
        random_file.write_text(json.dumps(random))
        print(f"[random] {random['episodes']} episodes in {random['iterations']} rollouts: "
              f"mean {random['mean']:.3f} ± {random['std']:.3f}", flush=True)  # fmt: skip

    runs = []
    for name, layer in specs:
        if args.replot:
            runs.append(load_run(name, runs_dir / name))
        else:
            runs.append(train_one(name, make_config(args, layer), suite, runs_dir))

    summaries = {run["name"]: run_summary(run, random, batch) for run in runs}
    verdict = bf16_verdict(summaries)
    meta = {
        "command": " ".join(
            ["python", "benchmarks/bench_learning.py"]
            + [a for a in (sys.argv[1:] if argv is None else argv) if a != "--replot"]
        ),
        "task": "ft",
        "preset": "cpu",
        "overrides": base_layer(args),
        "seed": args.seed,
        "num_robots": len(suite),
        "suite": str(suite.root),
        "robots": list(suite.names),
        "batch_size": batch,
        "iterations": base_cfg.iterations,
        "cpu_count": os.cpu_count(),
    }
    if args.replot:  # the runs' own wall times (setup and training), saved with them
        walls = [run["run_wall_s"] for run in runs]
        meta["replotted_from"] = str(runs_dir)
        if all(w is not None for w in walls):
            meta["benchmark_wall_s"] = random["wall_s"] + sum(walls)
    else:
        meta["benchmark_wall_s"] = time.perf_counter() - t_start
    summary = {
        "meta": meta,
        "random": {k: v for k, v in random.items() if k != "rows"},
        "runs": summaries,
        "bf16": verdict,
        "acceptance_3x_random": {
            "random_mean_positive": random["mean"] > 0,
            "met": all(summaries[m]["beats_3x_random"] for m in args.methods if m in summaries),
        },
    }
    write_csv(out / "curves.csv", random["rows"] + [r for run in runs for r in run["rows"]])
    plot(out / "curves.png", runs, summaries, random, meta)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print_table(summaries, random)
    if random["mean"] <= 0:
        print("note: the random mean return is <= 0, so the x-random ratio is undefined; "
              "see the +ep.std / +it.std columns")  # fmt: skip
    print(f"3x-random bar met by {', '.join(args.methods)}: "
          f"{'yes' if summary['acceptance_3x_random']['met'] else 'NO'}")  # fmt: skip
    if verdict:
        print(f"bf16 vs fp32 (modumorph): final {verdict['final_bf16']:.3f} vs "
              f"{verdict['final_fp32']:.3f} (noise level {verdict['noise_level']:.3f}): "
              f"{'same within noise' if verdict['same_within_noise'] else 'DIFFERENT'}; "
              f"update time x{verdict['update_time_ratio_bf16_over_fp32']:.2f}")  # fmt: skip
    print(f"wrote {out / 'curves.csv'}, {out / 'curves.png'}, {out / 'summary.json'}")
    for name, run in summaries.items():
        numbers = {"run": name, "seed": args.seed, "steps": args.steps, "robots": len(suite),
                   "random_mean": random["mean"], **run}  # fmt: skip
        record(args, "learning_vs_random", numbers, ratio=run["ratio_to_random"],
               precision="bf16" if "bf16" in name else "fp32",
               baseline="a random policy in the same vector env and robots, same run "
               "(final return / random mean)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
