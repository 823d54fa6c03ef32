"""Distributed training: 2 ranks on CPU with gloo, on this machine, with tiny sizes.

Each test launches real processes (``torchrun``, or two ranks started by hand where the test
is about what a rank does on its own when another one fails) running ``modumorph train``
through ``dist_driver.py``, which only adds hooks that write per-rank state or inject faults.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist

from modumorph.commands import main
from modumorph.policies.actor_critic import ActorCritic
from modumorph.robots.generate import generate_suite
from modumorph.runs.train_config import resolve_train_config
from modumorph.training.distributed import DistContext, rank_seed
from modumorph.training.ppo import PPO
from modumorph.training.shards import ShardSampler, shard_robots
from modumorph.training.trainer import Trainer
from modumorph.training.update import ppo_update

pytestmark = pytest.mark.skipif(not dist.is_gloo_available(), reason="torch built without gloo")

DRIVER = Path(__file__).with_name("dist_driver.py")
TINY = ["train", "--preset", "smoke", "--no-progress", "--no-eval", "--method", "modumorph"]


@pytest.fixture(scope="module")
def suite(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dist_suite")
    generate_suite(root, count=5, seed=11)
    return root


def _env() -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(DRIVER.parent), env.get("PYTHONPATH", "")])
    return env


def _torchrun(mode: str, out: Path, args: list[str], timeout: float = 180):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
           "2", str(DRIVER), mode, str(out), *args]  # fmt: skip
    return subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=timeout)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _by_hand(mode: str, out: Path, args: list[str]) -> list[subprocess.Popen]:
    """Two ranks without torchrun's supervisor, so nothing but the rank itself reacts."""
    port, procs = _free_port(), []
    for rank in range(2):
        env = _env() | {"RANK": str(rank), "WORLD_SIZE": "2", "LOCAL_RANK": str(rank),
                        "LOCAL_WORLD_SIZE": "2", "MASTER_ADDR": "127.0.0.1",
                        "MASTER_PORT": str(port)}  # fmt: skip
        procs.append(subprocess.Popen([sys.executable, str(DRIVER), mode, str(out), *args],
                                      env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))  # fmt: skip
    return procs


def _wait_for_iterations(run: Path, rank0: subprocess.Popen, n: int) -> None:
    """Until rank 0 has logged ``n`` iterations (it must not exit meanwhile)."""
    deadline = time.monotonic() + 90
    metrics = run / "metrics.csv"
    while not metrics.is_file() or len(metrics.read_text().splitlines()) < 1 + n:
        assert time.monotonic() < deadline and rank0.poll() is None
        time.sleep(0.2)


def _load(path: Path) -> dict:
    return torch.load(path, weights_only=True)


# -- pieces -----------------------------------------------------------------------------------


def test_shards_are_disjoint_complete_and_balanced():
    costs = [20 + d for d in (4, 12, 6, 9, 10, 3, 8, 12, 5, 7, 11)]
    for k in (1, 2, 3, 4):
        shards = shard_robots(costs, k)
        flat = sorted(i for s in shards for i in s)
        assert flat == list(range(len(costs)))
        sizes = [len(s) for s in shards]
        assert max(sizes) - min(sizes) <= 1
        # Every rank steps as many envs: its speed is set by its robots' mean cost.
        means = [np.mean([costs[i] for i in s]) for s in shards]
        assert max(means) - min(means) <= 0.5 * (max(costs) - min(costs))
    with pytest.raises(Exception, match="cannot be split over 4 ranks"):
        shard_robots([1.0, 2.0, 3.0], 4)


def test_shard_sampler_draws_only_its_robots_from_the_global_probabilities():
    from modumorph.envs.sampling import BalancedSampler

    base = BalancedSampler(6, warmup_iters=0, init_episodes=1)
    sampler = ShardSampler(base, [[1, 4, 5]], DistContext(), rng=0)
    sampler.update(np.array([0, 0, 2]), np.array([100.0, 100.0, 1000.0]))  # local ids
    sampler.end_iteration()
    assert base.episode_counts.tolist() == [0, 2, 0, 0, 0, 1]  # mapped to suite ids
    p = base.probabilities()[[1, 4, 5]]
    draws = np.bincount(sampler.sample(20000), minlength=3) / 20000
    np.testing.assert_allclose(draws, p / p.sum(), atol=0.01)
    assert sampler.num_robots == 3 and sampler.sample(50).max() < 3
    two = ShardSampler(base, [[0, 2, 3], [1, 4, 5]], DistContext(rank=1, world_size=2), rng=0)
    eff = two.probabilities()  # what both ranks draw together: half the steps per shard
    np.testing.assert_allclose(eff[[1, 4, 5]], 0.5 * p / p.sum())
    assert abs(eff.sum() - 1) < 1e-12


def test_rank_seeds_differ_and_are_stable():
    seeds = {rank_seed(1409, r, it) for r in range(4) for it in range(3)}
    assert len(seeds) == 12 and rank_seed(1409, 1, 2) == rank_seed(1409, 1, 2)


def test_each_rank_gets_its_own_gpu_or_a_clear_error(monkeypatch):
    """The rank -> GPU rule, on a pretend 8-GPU node (the mapping is plain logic)."""
    from modumorph.errors import ConfigError
    from modumorph.runs.devices import pick_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 8)
    assert pick_device("cuda", 3, world_size=16, local_world_size=8) == torch.device("cuda", 3)
    assert pick_device("auto", 5, world_size=8, local_world_size=8) == torch.device("cuda", 5)
    assert pick_device("cuda:2", 0) == torch.device("cuda", 2)  # one process: any GPU
    assert pick_device("cpu", 3, world_size=4, local_world_size=4) == torch.device("cpu")
    with pytest.raises(ConfigError, match="would put every rank on one GPU"):
        pick_device("cuda:1", 0, world_size=4, local_world_size=4)
    with pytest.raises(ConfigError, match="16 ranks on this node but 8 GPUs"):
        pick_device("cuda", 9, world_size=16, local_world_size=16)
    with pytest.raises(ConfigError, match="cuda:9 requested but there are 8 GPUs"):
        pick_device("cuda:9", 0)
    with pytest.raises(ConfigError, match="expected auto, cpu, cuda"):
        pick_device("tpu", 0)
    # Ranks per node unknown (srun without --ntasks-per-node): left to NCCL to refuse.
    assert pick_device("cuda", 9, world_size=16, local_world_size=None) == torch.device("cuda", 1)
    # One visible GPU per process (SLURM's per-task binding): every rank takes its cuda:0.
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert pick_device("cuda", 3, world_size=4, local_world_size=4) == torch.device("cuda", 0)


def test_backend_errors_become_one_line_errors_that_name_the_cause():
    from modumorph.errors import ModumorphError
    from modumorph.training.distributed import RankLostError

    ctx = DistContext(rank=1, world_size=2, backend="nccl")

    def refuse():
        raise dist.DistBackendError(
            "NCCL error in: ProcessGroupNCCL.cpp:1970, invalid usage (run with NCCL_DEBUG=WARN"
            " for details), NCCL version 2.21.5\nncclInvalidUsage: This usually reflects "
            "invalid usage of NCCL library.\nLast error:\nDuplicate GPU detected : rank 1 "
            "and rank 0 both on CUDA device 1a000"
        )

    with pytest.raises(ModumorphError, match="one GPU per rank") as info:
        ctx.run_collective("the parameter broadcast", refuse)
    assert not isinstance(info.value, RankLostError) and "invalid usage" in str(info.value)
    assert "Last error: Duplicate GPU detected : rank 1 and rank 0" in str(info.value)
    assert ctx.broken  # close() will not wait on the failed collective
    # Once collectives have worked, the same words mean a fault or a lost peer mid-run.
    running = DistContext(rank=1, world_size=2, backend="nccl", ready=True)
    with pytest.raises(RankLostError, match="lost the group"):
        running.run_collective("the gradient all-reduce", refuse)

    def drop():
        raise RuntimeError("[../gloo/transport/tcp/pair.cc:534] Connection closed by peer")

    with pytest.raises(RankLostError, match="lost the group during the KL.*closed by peer"):
        ctx.run_collective("the KL early-stopping decision", drop)
    assert ctx.broken  # close() will not wait for the lost peer

    def bug():
        raise RuntimeError("mat1 and mat2 shapes cannot be multiplied")

    with pytest.raises(RuntimeError, match="shapes cannot be multiplied"):
        DistContext(world_size=2).run_collective("x", bug)  # not a lost rank: the real error


def test_a_collective_that_never_completes_times_out_or_yields_to_a_signal():
    class Never:
        def is_completed(self):
            return False

    from modumorph.training.distributed import RankLostError

    ctx = DistContext(rank=0, world_size=2, timeout_s=0.3)
    start = time.monotonic()
    with pytest.raises(RankLostError, match="no answer within dist_timeout_s=0.3 s"):
        ctx.wait_for("the advantage statistics", Never())
    assert 0.3 <= time.monotonic() - start < 2
    stop = {"now": False}
    ctx = DistContext(rank=0, world_size=2, timeout_s=60, signal_grace_s=0.2,
                      interrupted=lambda: stop["now"])  # fmt: skip
    stop["now"] = True
    start = time.monotonic()
    with pytest.raises(RankLostError, match="asked to stop and still waiting after 0.2 s"):
        ctx.wait_for("the episode statistics gather", Never())
    assert time.monotonic() - start < 2 and ctx.broken

    class Interrupting(Never):  # a second Ctrl-C lands while waiting
        def is_completed(self):
            raise KeyboardInterrupt

    ctx = DistContext(rank=0, world_size=2)
    with pytest.raises(KeyboardInterrupt):
        ctx.wait_for("x", Interrupting())
    assert ctx.broken  # the work is still pending: no polite teardown

    class Done:
        def is_completed(self):
            return True

        def wait(self):
            return True

    ctx = DistContext(rank=0, world_size=2)
    ctx.wait_for("x", Done())
    assert ctx.ready and not ctx.broken


# -- launched runs ----------------------------------------------------------------------------


def test_two_ranks_stay_identical_and_shard_without_overlap(suite, tmp_path):
    run = tmp_path / "run"
    proc = _torchrun("dump", tmp_path, [*TINY, "--robots", str(suite), "--out", str(run),
                                        "total_steps=768", "dist_timeout_s=60"])  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0, r1 = _load(tmp_path / "rank0.pt"), _load(tmp_path / "rank1.pt")
    assert r0["iteration"] == r1["iteration"] == 3  # 768 / (2 ranks x 2 envs x 64 steps)
    for key in r0["params"]:
        assert torch.equal(r0["params"][key], r1["params"][key]), key
    for group in ("obs_norm", "reward"):
        for key in r0[group]:
            assert torch.equal(r0[group][key], r1[group][key]), (group, key)
    assert r0["obs_norm"]["count"].max() > 1  # the statistics did move
    assert torch.equal(r0["probabilities"], r1["probabilities"])
    assert not set(r0["shard"]) & set(r1["shard"])
    assert sorted(r0["shard"] + r1["shard"]) == sorted(
        p.stem for p in (suite / "xml").glob("*.xml")
    )
    # Only rank 0 writes the run: one metrics row per iteration, with the global step count.
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and rows[-1].split(",")[1] == "768"
    assert "on 2 ranks (gloo)" in proc.stdout
    # The first rows of the untrained policy differ from the trained one: it learned.
    initial = ActorCritic(resolve_train_config("smoke", {"method": "modumorph"}).policy)
    assert any(not torch.equal(v, initial.state_dict()[k]) for k, v in r0["params"].items())


def test_two_nodes_of_two_ranks_form_one_group_with_the_multi_node_command(suite, tmp_path):
    """The multi-node command of the docs (c10d rendezvous), as two "nodes" on this machine:
    global ranks 0-3, local ranks 0-1 on each node, one model, shards over all four ranks."""
    run, port = tmp_path / "run", _free_port()
    args = [*TINY, "--robots", str(suite), "--out", str(run), "total_steps=1024",
            "dist_timeout_s=60"]  # fmt: skip
    agents = []
    for node in range(2):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2",
               "--nproc-per-node", "2", "--node-rank", str(node), "--rdzv-backend", "c10d",
               "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "modumorph-test",
               str(DRIVER), "dump", str(tmp_path), *args]  # fmt: skip
        agents.append(subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True))  # fmt: skip
    try:
        outs = [a.communicate(timeout=240) for a in agents]
    finally:
        for a in agents:
            a.kill()
    assert [a.returncode for a in agents] == [0, 0], "\n".join(o[1][-2000:] for o in outs)
    ranks = [_load(tmp_path / f"rank{r}.pt") for r in range(4)]
    layouts = sorted(tuple(r["layout"][:4]) for r in ranks)
    assert layouts == [(0, 4, 0, 2), (1, 4, 1, 2), (2, 4, 0, 2), (3, 4, 1, 2)]
    assert all(r["layout"][4] == max(1, len(os.sched_getaffinity(0)) // 2) for r in ranks)
    assert [r["iteration"] for r in ranks] == [2] * 4  # 1024 / (4 ranks x 2 envs x 64 steps)
    for other in ranks[1:]:
        for key in ranks[0]["params"]:
            assert torch.equal(ranks[0]["params"][key], other["params"][key]), key
        for key in ranks[0]["obs_norm"]:
            assert torch.equal(ranks[0]["obs_norm"][key], other["obs_norm"][key]), key
    shards = [r["shard"] for r in ranks]
    assert all(shards) and sorted(sum(shards, [])) == sorted(
        p.stem for p in (suite / "xml").glob("*.xml")
    )  # disjoint (the sorted union has no repeats) and complete
    rows = (run / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 and rows[-1].split(",")[1] == "1024"
    assert sum("on 4 ranks (gloo)" in o[0] for o in outs) == 1  # rank 0 alone reports


def test_two_ranks_match_one_rank_with_twice_the_batch_on_the_first_update(suite, tmp_path):
    args = [*TINY, "--robots", str(suite), "--out", str(tmp_path / "run"), "total_steps=256",
            "ppo.minibatch_size=128", "ppo.epochs=2", "dist_timeout_s=60"]  # fmt: skip
    proc = _torchrun("first", tmp_path, args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    parts = [_load(tmp_path / f"batch{r}.pt") for r in range(2)]
    for key in parts[0]["before"]:
        assert torch.equal(parts[0]["before"][key], parts[1]["before"][key])  # same start
    keys = parts[0]["batch"].keys()
    full = {k: torch.cat([p["batch"][k] for p in parts]) for k in keys}
    batch = {k: v for k, v in full.items() if not k.startswith("obs.")}
    batch["obs"] = {k[4:]: v for k, v in full.items() if k.startswith("obs.")}
    double = {"num_envs": 4, "minibatch_size": 256, "epochs": 2}  # one rank, twice the batch
    cfg = resolve_train_config("smoke", {"method": "modumorph", "ppo": double})
    PPO.normalise_advantages(type("One", (), {"dist": DistContext()})(), batch)
    policy = ActorCritic(cfg.policy)
    missing, _ = policy.load_state_dict(parts[0]["before"], strict=False)
    assert all(k.startswith("obs_norm.") for k in missing)  # the statistics are not weights
    opt = torch.optim.Adam(policy.parameters(), lr=parts[0]["lr"], eps=cfg.ppo.adam_eps)
    stats = ppo_update(policy, opt, batch, cfg.ppo, torch.Generator().manual_seed(0))
    assert stats.minibatches >= 1
    after = _load(tmp_path / "after0.pt")["after"]
    moved = 0.0
    for key, value in policy.state_dict().items():
        if key.startswith("obs_norm."):
            continue
        torch.testing.assert_close(after[key], value, rtol=1e-4, atol=1e-6)
        moved = max(moved, float((value - parts[0]["before"][key]).abs().max()))
    assert moved > 1e-4  # the update did change the parameters


def test_a_dead_rank_stops_the_other_with_a_clear_error_and_a_resumable_checkpoint(suite, tmp_path):
    run = tmp_path / "run"
    args = [*TINY, "--robots", str(suite), "--out", str(run), "total_steps=1536",
            "checkpoint_every=100", "dist_timeout_s=60"]  # fmt: skip
    procs = _by_hand("die:2", tmp_path, args)
    start = time.monotonic()
    out0, err0 = procs[0].communicate(timeout=120)
    procs[1].communicate(timeout=30)
    assert time.monotonic() - start < 90
    assert procs[1].returncode == 17
    assert procs[0].returncode == 2, err0[-2000:]
    assert "lost the group" in err0 and "Traceback" not in err0
    assert "the state after iteration 2 is saved" in err0
    # The checkpoint resumes on a different number of ranks: one.
    assert main(["train", "--resume", str(run), "--no-progress", "--no-eval"]) == 0
    rows = (run / "metrics.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == list(range(1, 11))
    assert rows[-1].split(",")[1] == "1536"  # 2 x 256 on two ranks, then 8 x 128 on one


def test_a_stalled_rank_times_out_instead_of_hanging(suite, tmp_path):
    args = [*TINY, "--robots", str(suite), "--out", str(tmp_path / "run"), "total_steps=1024",
            "dist_timeout_s=8"]  # fmt: skip
    procs = _by_hand("stall:1", tmp_path, args)
    try:
        start = time.monotonic()
        _, err0 = procs[0].communicate(timeout=90)
        assert procs[0].returncode == 2, err0[-2000:]
        assert "lost the group" in err0 and "Traceback" not in err0
        assert time.monotonic() - start < 60
    finally:
        for p in procs:
            p.kill()
            p.communicate()


def test_a_signal_while_waiting_on_a_stalled_rank_saves_within_the_grace_period(suite, tmp_path):
    """torchrun's SIGTERM after a peer died (or a pre-emption) reaches a rank that waits in a
    collective: it gives up after the grace period and saves, long before the timeout."""
    import signal

    run = tmp_path / "run"
    args = [*TINY, "--robots", str(suite), "--out", str(run), "total_steps=100000",
            "checkpoint_every=1000", "dist_timeout_s=600"]  # fmt: skip
    procs = _by_hand("stall:2", tmp_path, args)
    try:
        _wait_for_iterations(run, procs[0], 2)
        time.sleep(1.0)  # rank 0 is now waiting for rank 1, which never comes
        assert not (run / "checkpoint.pt").exists()  # checkpoint_every=1000: none yet
        procs[0].send_signal(signal.SIGTERM)
        start = time.monotonic()
        while not (run / "checkpoint.pt").exists():  # saved at once, not after the grace
            assert time.monotonic() - start < 8 and procs[0].poll() is None
            time.sleep(0.05)
        _, err0 = procs[0].communicate(timeout=60)
        assert time.monotonic() - start < 30  # grace 10 s, not dist_timeout_s=600
    finally:
        for p in procs:
            p.kill()
            p.communicate()
    assert procs[0].returncode == 2, err0[-2000:]
    assert "asked to stop and still waiting" in err0 and "Traceback" not in err0
    assert "the state after iteration 2 is saved" in err0
    assert torch.load(run / "checkpoint.pt", weights_only=True)["iteration"] == 2


def test_a_one_rank_checkpoint_resumes_on_two_ranks(suite, tmp_path, monkeypatch):
    from modumorph.robots.suites import open_suite
    from modumorph.runs.run_dir import RunDir
    from modumorph.training import ppo as ppo_mod

    cfg = resolve_train_config("smoke", {"robots": str(suite), "total_steps": 1024,
                                         "eval_robots": None, "checkpoint_every": 100})  # fmt: skip
    real_update, calls = ppo_mod.ppo_update, {"n": 0}

    def interrupting_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # Ctrl-C in the third iteration
            raise KeyboardInterrupt
        return real_update(*args, **kwargs)

    monkeypatch.setattr(ppo_mod, "ppo_update", interrupting_update)
    run = tmp_path / "run"
    result = Trainer(cfg, open_suite(suite), RunDir.create(run, cfg), False).train()
    assert result.interrupted and result.iterations == 2  # 2 x 128 steps done, 768 left
    proc = _torchrun("dump", tmp_path, ["train", "--resume", str(run), "--no-progress",
                                        "--no-eval"])  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0, r1 = _load(tmp_path / "rank0.pt"), _load(tmp_path / "rank1.pt")
    assert r0["iteration"] == r1["iteration"] == 2 + 3  # 768 left / (2 ranks x 128)
    for key in r0["params"]:
        assert torch.equal(r0["params"][key], r1["params"][key]), key
    rows = (run / "metrics.csv").read_text().splitlines()
    assert [int(r.split(",")[1]) for r in rows[1:]] == [128, 256, 512, 768, 1024]


def test_a_signal_to_one_rank_stops_all_ranks_at_the_same_iteration(suite, tmp_path):
    import signal

    run = tmp_path / "run"
    args = [*TINY, "--robots", str(suite), "--out", str(run), "total_steps=100000",
            "checkpoint_every=1000", "dist_timeout_s=60"]  # fmt: skip
    procs = _by_hand("dump", tmp_path, args)
    try:
        _wait_for_iterations(run, procs[0], 2)
        procs[1].send_signal(signal.SIGTERM)  # as SLURM or a user would, to one rank only
        outs = [p.communicate(timeout=60) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [130, 130], outs[0][1][-2000:]
    r0, r1 = _load(tmp_path / "rank0.pt"), _load(tmp_path / "rank1.pt")
    assert r0["iteration"] == r1["iteration"] >= 2
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["iteration"] == r0["iteration"]  # rank 0 saved the iteration all stopped at
    assert "interrupted at iteration" in outs[0][0]


def test_layout_and_device_errors_are_one_line_config_errors(suite, tmp_path, capsys):
    from modumorph.errors import ConfigError
    from modumorph.training.placement import check_layout, learner_device

    cfg = resolve_train_config("smoke", {"global_batch": True, "ppo": {"num_envs": 3}})
    with pytest.raises(ConfigError, match="num_envs=3 is not divisible by the 2 ranks"):
        check_layout(cfg, 2)
    assert check_layout(cfg, 1).num_envs == 3  # one rank: the sizes as configured
    even = resolve_train_config("smoke", {"global_batch": True, "ppo": {"num_envs": 4}})
    assert (check_layout(even, 2).num_envs, check_layout(even, 2).minibatch_size) == (2, 32)
    with pytest.raises(ConfigError, match="single-process runs only"):
        check_layout(resolve_train_config("smoke", {"deterministic": True}), 2)
    assert learner_device(resolve_train_config("smoke", {"deterministic": True})) == "cpu"
    with pytest.raises(ConfigError, match="needs device=cpu"):
        learner_device(resolve_train_config("smoke", {"deterministic": True, "device": "cuda"}))
    if not torch.cuda.is_available():
        args = [*TINY, "--robots", str(suite), "--out", str(tmp_path / "r"), "device=cuda"]
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "CUDA is not available" in err and "Traceback" not in err
        assert not (tmp_path / "r").exists()  # nothing written before the check
    assert main([*TINY, "--robots", str(suite), "--out", str(tmp_path / "t"),
                 "dist_timeout_s=0"]) == 2  # fmt: skip
    assert "dist_timeout_s: expected seconds > 0" in capsys.readouterr().err
