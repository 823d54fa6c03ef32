"""The benchmark against the published model code: its input errors, and (when a checkout of
the published repository is given in ``MODUMORPH_REFERENCE_DIR``) that the two models compute
the same function with the same trainable parameters, which is what makes its ratios fair."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from tests.conftest import benchmark_module

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def bench():
    with benchmark_module("bench_reference_model") as module:
        yield module


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_missing_reference_dir_is_one_line_error(bench, tmp_path, capsys):
    assert bench.main(["--reference-dir", str(tmp_path / "nope")]) == 2
    line = _error_line(capsys)
    assert "--reference-dir" in line and "not a directory" in line


def test_reference_dir_without_model_code_is_named(bench, tmp_path, capsys):
    assert bench.main(["--reference-dir", str(tmp_path)]) == 2
    assert "metamorph/algos/ppo/model.py" in _error_line(capsys)


def test_bad_robot_metadata_names_the_file(bench, tmp_path):
    from _reference_harness import token_counts

    from modumorph.errors import ModumorphError

    (tmp_path / "metadata").mkdir()
    bad = tmp_path / "metadata" / "r.json"
    bad.write_text('{"dof": 3}')
    with pytest.raises(ModumorphError, match="r.json"):
        token_counts(tmp_path)
    bad.write_text('{"num_limbs": 12}')
    with pytest.raises(ModumorphError, match="outside"):
        token_counts(tmp_path)
    bad.write_text('{"num_limbs": 8}')
    assert token_counts(tmp_path) == [9]


def test_parameter_names_map_to_ours(bench):
    from _reference_harness import our_name

    assert our_name("mu_net.transformer_encoder.layers.3.self_attn.in_proj_weight") == (
        "actor.encoder.layers.3.in_proj_weight"
    )
    assert our_name("v_net.context_encoder_attention.3.bias") == "critic.fa_context.net.4.bias"
    assert our_name("mu_net.context_encoder_HN.1.weight") == "actor.hypernet.context.net.2.weight"
    assert our_name("mu_net.hnet_decoder_bias.0.weight") == "actor.hypernet.decoder_bias.0.weight"
    assert our_name("mu_net.something_else.weight") is None


@pytest.mark.skipif(
    not os.environ.get("MODUMORPH_REFERENCE_DIR"),
    reason="set MODUMORPH_REFERENCE_DIR to a checkout of the published ModuMorph repository",
)
@pytest.mark.parametrize("method", ["metamorph-star", "modumorph"])
def test_same_function_and_parameters_as_published(bench, method):
    from _reference_harness import load_reference

    torch.set_num_threads(1)
    ref = load_reference(os.environ["MODUMORPH_REFERENCE_DIR"])
    st = bench._setup(ref, method, 16, seed=0, step=False, check_bf16=False)
    assert st["check"]["fp32_close"]
    assert st["check"]["fp32_max_abs_diff_log_prob"] < 1e-4
    losses = {name: side.run(bf16=False) for name, side in st["sides"].items()}
    torch.testing.assert_close(losses["ours"], losses["published"], rtol=1e-5, atol=1e-6)
    (pub_total, pub_used), (our_total, our_used) = (
        st["sides"]["published"].counts(),
        st["sides"]["ours"].counts(),
    )
    assert pub_used == our_total == our_used
    assert (pub_total > pub_used) == (method == "modumorph")
    # Only the embedding and decoder the hypernetworks replace are unused.
    unused = st["unused_published"]
    assert all(".limb_embed." in n or ".decoder." in n for n in unused)
    assert bool(unused) == (method == "modumorph")
