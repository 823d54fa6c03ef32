"""Paper-size parameter counts against the reference (the published models' counts).

Under HN the reference builds the base embedding Linear(52->128) and the base decoder but never
uses them; we do not build them, so the expected count is the reference count minus exactly
those layers.
"""

from __future__ import annotations

import pytest

from modumorph.policies import make_policy


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def linear(i: int, o: int) -> int:
    return i * o + o


EMBED = linear(52, 128)  # 6,784


def decoder(dims: list[int]) -> int:
    return sum(linear(i, o) for i, o in zip(dims[:-1], dims[1:], strict=True))


# (method, task, reference actor, reference critic, unused actor, unused critic)
CASES = [
    ("metamorph", "ft", 1_657_858, 1_657_729, 0, 0),
    ("metamorph-star", "ft", 1_656_322, 1_656_193, 0, 0),
    ("modumorph", "ft", 2_624_772, 2_608_002, EMBED + decoder([128, 2]), EMBED + decoder([128, 1])),
    ("metamorph", "vt", 1_764_546, 1_764_481, 0, 0),
    (
        "modumorph",
        "vt",
        4_308_356,
        4_299_906,
        EMBED + decoder([192, 64, 2]),
        EMBED + decoder([192, 64, 1]),
    ),
    (
        "modumorph",
        "obstacles",
        4_849_156,
        4_840_706,
        EMBED + decoder([192, 64, 64, 2]),
        EMBED + decoder([192, 64, 64, 1]),
    ),
]


@pytest.mark.parametrize(("method", "task", "ref_a", "ref_c", "unused_a", "unused_c"), CASES)
def test_counts_match_reference(method, task, ref_a, ref_c, unused_a, unused_c):
    policy = make_policy(method, task)
    got_a, got_c = n_params(policy.actor), n_params(policy.critic)
    print(
        f"{method:15s} {task:10s} actor {got_a:>10,} critic {got_c:>10,} "
        f"total {got_a + got_c:>10,} (reference {ref_a + ref_c:,})"
    )
    why = (
        "expected = reference - unused base embedding/decoder that the reference builds under HN"
        if unused_a
        else "expected = reference"
    )
    assert got_a == ref_a - unused_a, f"actor: {why}"
    assert got_c == ref_c - unused_c, f"critic: {why}"
    assert got_a + got_c == ref_a + ref_c - unused_a - unused_c
    assert n_params(policy) == got_a + got_c  # log-std is not trainable by default


def test_fa_and_hn_are_the_sum_of_their_parts():
    star = make_policy("metamorph-star")
    fa_context = linear(35, 128) + 2 * linear(128, 128)
    norm_context = 5 * 256  # one LayerNorm per layer (reference: +256 per layer)
    assert n_params(make_policy("fa")) == n_params(star) + 2 * (fa_context + norm_context)
    hn_context = linear(35, 128) + linear(128, 128)
    hn_embed = linear(128, 52 * 128) + linear(128, 128)
    hn_actor = hn_context + hn_embed + linear(128, 128 * 2) + linear(128, 2)
    hn_critic = hn_context + hn_embed + linear(128, 128) + linear(128, 1)
    base = 5 * 329_856  # one reference transformer layer is 329,856 parameters
    hn = make_policy("hn")
    assert n_params(hn.actor) == base + hn_actor
    assert n_params(hn.critic) == base + hn_critic


def test_mlp_follows_the_paper_three_hidden_layers():
    """Paper: 3 hidden layers of 256. The published MLP has the same layers: an input layer
    Linear(624, 256) and 2 x Linear(256, 256), so 592,420 parameters, and the docs say so."""
    from pathlib import Path

    mlp = make_policy("mlp")
    body = linear(12 * 52, 256) + 2 * linear(256, 256)
    assert n_params(mlp.actor) == body + linear(256, 24)
    assert n_params(mlp.critic) == body + linear(256, 12)
    assert n_params(mlp) == 592_420
    docs = (Path(__file__).resolve().parents[2] / "docs" / "policies.md").read_text()
    assert "| mlp | ft | 297,752 | 294,668 | 592,420 | 592,420 | 0 |" in docs


def test_the_cpu_presets_sizes_are_the_ones_the_docs_state():
    """The cpu preset's small policy (2 layers, FF 128): ModuMorph 622,211 parameters,
    MetaMorph* 140,867 (the study's table and docs/policies.md say so)."""
    from pathlib import Path

    counts = {m: n_params(make_policy(m, size="small", num_layers=2, ff_dim=128))
              for m in ("modumorph", "metamorph-star")}  # fmt: skip
    assert counts == {"modumorph": 622_211, "metamorph-star": 140_867}
    text = (Path(__file__).resolve().parents[2] / "docs" / "policies.md").read_text()
    assert "622,211 parameters for ModuMorph" in text and "140,867 for MetaMorph" in text
