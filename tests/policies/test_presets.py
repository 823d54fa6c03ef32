"""Preset names, the paper's KL thresholds and config validation."""

from __future__ import annotations

import dataclasses

import pytest

from modumorph.errors import ConfigError
from modumorph.policies import (
    METHODS,
    TASKS,
    HeightMapConfig,
    make_config,
    make_policy,
)
from modumorph.runs.train_config import kl_threshold, resolve_train_config


@pytest.mark.parametrize(
    ("bad", "closest"),
    [
        ("modumorf", "modumorph"),
        ("metamorph-str", "metamorph-star"),
        ("hnn", "hn"),
        ("MLPP", "mlp"),
    ],
)
def test_unknown_method_names_the_closest(bad, closest):
    with pytest.raises(ConfigError, match=f"did you mean '{closest}'"):
        make_policy(bad, size="small")


def test_unknown_task_size_and_field():
    with pytest.raises(ConfigError, match="did you mean 'obstacles'"):
        make_config("fa", "obstacels")
    with pytest.raises(ConfigError, match="did you mean 'small'"):
        make_config("fa", size="smal")
    with pytest.raises(ConfigError, match="did you mean 'd_model'"):
        make_config("fa", d_modle=64)


def test_aliases():
    assert make_config("FA+HN").method == "modumorph"
    assert make_config("metamorph*").method == "metamorph-star"
    assert make_config("hn", "csr").height_map == HeightMapConfig()


# Paper table "ES" (Appendix B); MetaMorph keeps the reference default 0.2.
PAPER_KL = {
    "metamorph-star": (0.05, 0.03, 0.03, 0.03, 0.03),
    "fa": (0.05, 0.05, 0.03, 0.03, 0.03),
    "hn": (0.05, 0.05, 0.03, 0.03, 0.03),
    "modumorph": (0.05, 0.05, 0.03, 0.03, 0.03),
    "metamorph": (0.2,) * 5,
}


@pytest.mark.parametrize("method", sorted(PAPER_KL))
def test_kl_thresholds_match_the_paper(method):
    for task, want in zip(TASKS, PAPER_KL[method], strict=True):
        assert kl_threshold(method, task) == want
        cfg = resolve_train_config("paper", {"method": method, "task": task})
        assert cfg.ppo.kl_threshold == want


def test_method_flags_and_task_sizes():
    mm = make_config("metamorph")
    assert mm.pos_embedding and mm.embed_dropout == 0.1 and kl_threshold("metamorph") == 0.2
    star = make_config("metamorph-star")
    assert not star.pos_embedding and star.embed_dropout == 0.0
    assert not (star.fixed_attention or star.hypernet)
    assert make_config("fa").fixed_attention and not make_config("fa").hypernet
    hn = make_config("hn")
    assert hn.hypernet_embed and hn.hypernet_decoder and not hn.fixed_attention
    mod = make_config("modumorph")
    assert mod.fixed_attention and mod.hypernet and not mod.pos_embedding
    assert mod.fa_context_dims == (128, 128, 128) and mod.hn_context_dims == (128, 128)
    assert (mod.d_model, mod.num_layers, mod.num_heads, mod.ff_dim) == (128, 5, 2, 1024)
    assert make_config("mlp").mlp_hidden_dims == (256, 256, 256)
    assert make_config("fa", "ft").height_map is None
    assert make_config("fa", "vt").decoder_dims == (64,)
    assert make_config("fa", "obstacles").decoder_dims == (64, 64)
    assert make_config("fa", "obstacles").height_map.hidden_dims == (64, 64)
    small = make_config("modumorph", "vt", size="small")
    assert (small.d_model, small.num_layers, small.ff_dim) == (64, 3, 256)
    assert small.decoder_dims == (64,)


def test_pe_and_dropout_are_independent_switches():
    pe_only = make_policy("metamorph-star", size="small", pos_embedding=True)
    assert pe_only.actor.pos is not None and pe_only.actor.dropout is None
    drop_only = make_policy("metamorph-star", size="small", embed_dropout=0.1)
    assert drop_only.actor.pos is None and drop_only.actor.dropout.p == 0.1


def test_configs_are_frozen_and_validated():
    cfg = make_config("modumorph")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.d_model = 3
    with pytest.raises(ConfigError, match="divisible"):
        make_config("fa", d_model=65, fa_context_dims=(65,))
    with pytest.raises(ConfigError, match="fa_context_dims"):
        make_config("fa", size="small", fa_context_dims=(128,))
    with pytest.raises(ConfigError, match="pick one"):
        make_config("hn", node_wise_embed=True, num_robots=3)
    with pytest.raises(ConfigError, match="num_robots"):
        make_config("metamorph-star", node_wise_decoder=True)
    with pytest.raises(ConfigError, match="MLP"):
        make_config("mlp", fixed_attention=True)


def test_every_method_builds_at_small_size():
    for method in METHODS:
        for task in ("ft", "obstacles"):
            make_policy(method, task, size="small")
