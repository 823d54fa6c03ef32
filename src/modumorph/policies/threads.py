"""The thread count of the policy's inference in a rollout, set in one place.

Rollout batches are tiny (at most a few envs x tokens rows): one intra-op thread is faster
than several, whose hand-off dominates small matrices, and leaves the other cores to the
simulators. Both loops that act, training's collector and evaluation's episode loop (which
zero-shot evaluation, analysis and rendering step through), run their inference under
:func:`inference_threads`, which puts the caller's count back.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def inference_threads(threads: int = 1) -> Iterator[int]:
    """Run the block with ``threads`` torch intra-op threads; yields the count it replaced."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield before
    finally:
        torch.set_num_threads(before)
