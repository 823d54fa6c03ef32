"""The one place a rollout sets torch's thread count puts the caller's count back."""

from __future__ import annotations

import pytest
import torch

from modumorph.policies.threads import inference_threads


def test_inference_threads_sets_and_restores_the_count_even_on_error():
    before = torch.get_num_threads()
    with inference_threads(1) as replaced:
        assert torch.get_num_threads() == 1 and replaced == before
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError, match="inside"), inference_threads(1):
        raise RuntimeError("inside")
    assert torch.get_num_threads() == before
