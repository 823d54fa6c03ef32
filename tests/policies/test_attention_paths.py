"""The encoder's two ways to compute softmax attention (PyTorch's fused kernel for the
rollout's few samples on CPU, the explicit form for minibatches) give the same outputs and
gradients to float32 tolerance, padding included."""

from __future__ import annotations

import torch

from modumorph.policies.transformer import FUSED_ATTENTION_MAX_BATCH_CPU, EncoderLayer


def _batch(n: int, s: int = 12, d: int = 32, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(n, s, d, generator=gen)
    lengths = torch.randint(1, s + 1, (n,), generator=gen)
    mask = torch.arange(s)[None, :] < lengths[:, None]
    return x, mask


def test_a_large_batch_explicit_equals_the_fused_attention_of_small_slices():
    torch.manual_seed(0)
    layer = EncoderLayer(d_model=32, num_heads=2, ff_dim=64)
    n = 3 * FUSED_ATTENTION_MAX_BATCH_CPU + 5
    x, mask = _batch(n)
    x_big = x.clone().requires_grad_(True)
    big = layer(x_big, mask)  # one batch above the limit: the explicit form
    grads_big = torch.autograd.grad(
        (big * mask[..., None]).square().sum(), [x_big, *layer.parameters()]
    )

    x_small = x.clone().requires_grad_(True)
    step = FUSED_ATTENTION_MAX_BATCH_CPU
    small = torch.cat([layer(x_small[i : i + step], mask[i : i + step]) for i in range(0, n, step)])
    grads_small = torch.autograd.grad(
        (small * mask[..., None]).square().sum(), [x_small, *layer.parameters()]
    )

    real = mask[..., None].expand_as(big)
    torch.testing.assert_close(big[real], small[real], rtol=1e-5, atol=1e-5)
    for a, b in zip(grads_big, grads_small, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_the_recorded_weights_are_the_attention_the_layer_applies():
    """record= takes the explicit path at any size; its output is the unrecorded one."""
    torch.manual_seed(1)
    layer = EncoderLayer(d_model=32, num_heads=2, ff_dim=64)
    x, mask = _batch(8, seed=1)
    record: list[torch.Tensor] = []
    with torch.no_grad():
        plain = layer(x, mask)
        recorded = layer(x, mask, record=record)
    torch.testing.assert_close(plain, recorded, rtol=1e-5, atol=1e-5)
    (probs,) = record
    assert probs.shape == (8, 2, 12, 12)
    torch.testing.assert_close(probs.sum(-1), torch.ones(8, 2, 12))
    assert bool((probs.masked_select(~mask[:, None, None, :]) == 0).all())
