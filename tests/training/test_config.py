"""Training configs: the paper's per-task settings, presets, overrides and strict keys."""

from __future__ import annotations

import dataclasses

import pytest

from modumorph.errors import ConfigError
from modumorph.runs.train_config import resolve_train_config
from modumorph.typed_config import parse_overrides

# Paper, appendix table:ES (early-stopping thresholds per method and environment).
ES = {
    "metamorph-star": {"ft": 0.05, "incline": 0.03, "exploration": 0.03, "vt": 0.03, "obstacles": 0.03},
    "fa": {"ft": 0.05, "incline": 0.05, "exploration": 0.03, "vt": 0.03, "obstacles": 0.03},
    "hn": {"ft": 0.05, "incline": 0.05, "exploration": 0.03, "vt": 0.03, "obstacles": 0.03},
    "modumorph": {"ft": 0.05, "incline": 0.05, "exploration": 0.03, "vt": 0.03, "obstacles": 0.03},
}  # fmt: skip


@pytest.mark.parametrize("task", ["ft", "incline", "exploration", "vt", "obstacles"])
def test_paper_preset_matches_the_paper(task):
    for method, table in ES.items():
        cfg = resolve_train_config("paper", {"task": task, "method": method})
        assert cfg.ppo.kl_threshold == table[task]
        assert cfg.total_steps == (200_000_000 if task in ("vt", "obstacles") else 100_000_000)
        assert (cfg.ppo.num_envs, cfg.ppo.rollout_steps) == (32, 2560)
        assert (cfg.ppo.epochs, cfg.ppo.minibatch_size, cfg.ppo.lr) == (8, 5120, 3e-4)
        assert (cfg.policy.height_map is not None) == (task in ("vt", "obstacles"))
    mm = resolve_train_config("paper", {"task": task, "method": "metamorph"})
    assert mm.ppo.kl_threshold == 0.2 and mm.policy.pos_embedding and mm.policy.embed_dropout == 0.1
    assert resolve_train_config("paper", {"task": task}).iterations in (1220, 2441)


def test_overrides_and_strict_keys():
    layer = parse_overrides(["ppo.kl_threshold=0.03", "seed=7", "policy.d_model=64",
                             "policy.fa_context_dims=[64,64,64]"])  # fmt: skip
    cfg = resolve_train_config("cpu", layer)
    assert cfg.ppo.kl_threshold == 0.03 and cfg.seed == 7 and cfg.policy.d_model == 64
    with pytest.raises(ConfigError, match="did you mean 'epochs'"):
        resolve_train_config("cpu", parse_overrides(["ppo.epoch=3"]))
    with pytest.raises(ConfigError, match="did you mean 'total_steps'"):
        resolve_train_config("cpu", {"total_step": 5})
    with pytest.raises(ConfigError, match="expected an integer"):
        resolve_train_config("cpu", parse_overrides(["ppo.epochs=two"]))
    with pytest.raises(ConfigError, match="unknown preset"):
        resolve_train_config("laptop")
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_overrides(["ppo.epochs"])


def test_cpu_preset_uses_bf16_only_where_native():
    from modumorph.runs.train_config import cpu_supports_bf16

    assert resolve_train_config("cpu").bf16 == cpu_supports_bf16()
    assert resolve_train_config("cpu", {"bf16": False}).bf16 is False
    assert resolve_train_config("paper").bf16 is False  # fp32 stays the reference


def test_the_cpu_facts_are_read_from_cpuinfo(monkeypatch, tmp_path):
    """One reader of /proc/cpuinfo serves the bf16 choice and every record's CPU fields."""
    from pathlib import Path

    from modumorph.runs import devices
    from modumorph.runs.train_config import cpu_supports_bf16

    info = tmp_path / "cpuinfo"
    info.write_text(
        "processor\t: 0\nmodel name\t: Example CPU 9000\nflags\t\t: fpu avx2 amx_tile "
        "amx_bf16 sse\n\nprocessor\t: 1\nmodel name\t: Example CPU 9000\nflags\t\t: fpu\n"
    )
    real_read = Path.read_text
    monkeypatch.setattr(
        Path,
        "read_text",
        lambda self, *a, **k: real_read(info if str(self) == "/proc/cpuinfo" else self, *a, **k),
    )
    assert devices.cpu_model() == "Example CPU 9000"
    assert devices.cpu_simd_flags() == ["avx2", "amx_tile"]
    assert cpu_supports_bf16() is True
    info.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f\n")
    assert devices.cpu_simd_flags() == ["avx2", "avx512f"]
    assert cpu_supports_bf16() is False
    assert devices.cpu_model()  # no model name line: the platform's name, never empty


def test_bf16_follows_the_learner_device(monkeypatch):
    """On a GPU the preset asks the GPU (native bf16 from compute capability 8, Ampere), not
    the host CPU; a GPU where bf16 autocast cannot run is refused before training instead of
    failing inside the first update."""
    import torch

    from modumorph.runs.train_config import cpu_supports_bf16, learner_supports_bf16
    from modumorph.training.placement import check_bf16

    assert learner_supports_bf16("cpu") == cpu_supports_bf16()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    capability = {0: (7, 0), 1: (9, 0)}  # a V100 (bf16 only emulated) and an H100
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda i=None: capability[i])
    assert resolve_train_config("cpu").bf16 is False  # auto: the learner goes to cuda:0
    assert resolve_train_config("cpu", {"device": "cuda:1"}).bf16 is True
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert resolve_train_config("cpu").bf16 is True  # this rank's GPU is the H100
    assert resolve_train_config("cpu", {"device": "cpu"}).bf16 == cpu_supports_bf16()
    assert resolve_train_config("cpu", {"deterministic": True}).bf16 == cpu_supports_bf16()
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Tesla P4")
    gpu = torch.device("cuda", 0)
    with pytest.raises(ConfigError, match="Tesla P4 has no bfloat16; set bf16=false"):
        check_bf16(resolve_train_config("cpu", {"bf16": True}), gpu)
    check_bf16(resolve_train_config("cpu", {"bf16": False}), gpu)
    check_bf16(resolve_train_config("cpu", {"bf16": True}), torch.device("cpu"))


def test_paper_preset_evaluates_with_the_papers_64_rollouts():
    cfg = resolve_train_config("paper")
    assert cfg.eval_episodes == 64 and cfg.eval_protocol == "paper"
    assert cfg.eval_robots == "auto"  # the training suite's own test split


@pytest.mark.parametrize("task", ["ft", "incline", "exploration", "vt", "obstacles"])
def test_reference_preset_turns_every_switch_to_the_published_behaviour(task):
    """One preset for "closest to the paper": the paper's sizes and budgets, and every
    difference that has a switch set to what the published code did."""
    for method in ("metamorph", "modumorph"):
        ref = resolve_train_config("reference", {"task": task, "method": method})
        paper = resolve_train_config("paper", {"task": task, "method": method})
        assert ref.ppo.bootstrap_truncated is False  # time-outs: target V(s_t)
        assert ref.ppo.consistent_dropout is False  # fresh dropout masks in the update
        assert ref.ppo.norm_padded_tokens is True  # padded zeros in the statistics
        assert ref.ppo.kl_estimator == "log_ratio" and ref.sampler == "balanced"
        assert ref.torso_start_pose is True
        assert (ref.eval_protocol, ref.eval_episodes) == ("published", 32)
        # everything else is the paper preset
        assert ref.total_steps == paper.total_steps and ref.policy == paper.policy
        assert ref.ppo.kl_threshold == paper.ppo.kl_threshold
        assert dataclasses.replace(ref.ppo, bootstrap_truncated=True, consistent_dropout=True,
                                   norm_padded_tokens=False) == paper.ppo  # fmt: skip
    # the fixes stay the default everywhere else
    for preset in ("paper", "cpu", "smoke"):
        cfg = resolve_train_config(preset, {"task": task})
        assert cfg.ppo.bootstrap_truncated and cfg.ppo.consistent_dropout
        assert not cfg.ppo.norm_padded_tokens and cfg.torso_start_pose


def test_eval_protocol_is_checked():
    assert resolve_train_config("smoke", {"eval_protocol": "published"}).eval_protocol == (
        "published"
    )
    with pytest.raises(ConfigError, match="eval_protocol: expected paper or published"):
        resolve_train_config("smoke", {"eval_protocol": "papr"})


def test_readme_lists_every_switch_of_the_reference_preset():
    """docs/differences.md names the preset and each switch back to the published
    behaviour, with the value the reference preset gives it."""
    from pathlib import Path

    section = (Path(__file__).resolve().parents[2] / "docs" / "differences.md").read_text()
    ref = resolve_train_config("reference")
    switches = {
        "ppo.bootstrap_truncated=false": not ref.ppo.bootstrap_truncated,
        "ppo.consistent_dropout=false": not ref.ppo.consistent_dropout,
        "ppo.norm_padded_tokens=true": ref.ppo.norm_padded_tokens,
        "eval_protocol=published eval_episodes=32": (ref.eval_protocol, ref.eval_episodes)
        == ("published", 32),
        "torso_start_pose=false": ref.torso_start_pose,  # published by default, switch away
        "--terminate-on-fall": True,
        "--preset reference": True,
    }
    for switch, matches_the_preset in switches.items():
        assert switch in section and matches_the_preset, switch


def test_exponents_without_a_dot_are_numbers_and_ranges_are_checked(tmp_path):
    """PyYAML reads ``1e-5`` as a string; a number field takes it as the number it is.
    Values that can only crash or diverge later are refused here, naming the field."""
    from modumorph.typed_config import load_yaml

    (tmp_path / "c.yaml").write_text("ppo:\n  lr: 3e-4\n  adam_eps: 1e-8\ntotal_steps: 2e5\n")
    cfg = resolve_train_config(
        "smoke", load_yaml(tmp_path / "c.yaml"), parse_overrides(["seed=1e3"])
    )
    assert (cfg.ppo.lr, cfg.ppo.adam_eps, cfg.total_steps, cfg.seed) == (3e-4, 1e-8, 200000, 1000)
    for layer, field in (({"ppo": {"gamma": 1.5}}, "ppo.gamma"), ({"ppo": {"lr": 0}}, "ppo.lr"),
                         ({"ppo": {"warmup_factor": 2}}, "ppo.warmup_factor"),
                         ({"total_steps": 0}, "total_steps"), ({"ppo": 3}, "ppo")):  # fmt: skip
        with pytest.raises(ConfigError, match=f"^{field}: expected"):
            resolve_train_config("smoke", layer)
    with pytest.raises(ConfigError, match="method: expected a string"):
        resolve_train_config("smoke", {"method": 1e3})
