"""keep_freed_memory: a large tensor's memory stays in the process after it is freed (and
is reused by the next one), where by default glibc returns it to the system."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

_SCRIPT = """
import os, sys, torch
from modumorph.runs.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
PAGE = os.sysconf("SC_PAGE_SIZE")
def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20
returned = []
for _ in range(24):  # glibc's aligned blocks take a few rounds to reach a steady layout
    x = torch.ones(64 * 2**20 // 4)  # 64 MB, touched
    held = rss_mb()
    del x
    returned.append(held - rss_mb())
settled = rss_mb()
for _ in range(6):  # the same size again and again, as every minibatch does
    x = torch.ones(64 * 2**20 // 4)
    del x
regrown = rss_mb() - settled
print(kept, max(returned), min(returned), regrown)
"""


def _run(mode: str) -> tuple[bool, float, float, float]:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, mode], capture_output=True,
                         text=True, check=True).stdout.split()  # fmt: skip
    return out[0] == "True", float(out[1]), float(out[2]), float(out[3])


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="the allocator setting is glibc's",
)
def test_freed_memory_stays_in_the_process_and_is_reused():
    kept, most_returned, _, regrown = _run("keep")
    assert kept
    assert most_returned < 8  # MB given back when a 64 MB tensor was freed: none
    assert regrown < 8  # once settled, later 64 MB tensors come from the kept memory
    default_kept, _, least_returned, _ = _run("default")
    assert not default_kept
    assert least_returned > 56  # glibc's default unmaps a block that large at once


def test_only_the_cpu_preset_keeps_freed_memory():
    """Small tensors: no memory cost; paper size: +70 % peak memory, so opt-in there."""
    from modumorph.runs.train_config import resolve_train_config

    assert resolve_train_config("cpu", {}).keep_freed_memory
    assert not resolve_train_config("paper", {}).keep_freed_memory
    assert resolve_train_config("paper", {"keep_freed_memory": True}).keep_freed_memory
