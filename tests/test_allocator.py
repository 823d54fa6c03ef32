"""keep_freed_memory: a large tensor's memory stays in the process after it is freed (and
is reused by the next one), where by default glibc returns it to the system."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

_SCRIPT = """
import os, sys, torch
from modumorph.allocator import keep_freed_memory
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


_TRIM_SCRIPT = """
import os, sys
import numpy as np
from modumorph.allocator import keep_freed_memory, return_freed_memory
if sys.argv[1] == "keep":
    keep_freed_memory()
PAGE = os.sysconf("SC_PAGE_SIZE")
def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20
# blocks of 100 kB (below glibc's mmap threshold: they live in its heap), touched; every
# other one freed, as a closed env's blocks are freed between the live envs': holes
blocks = [np.ones(100_000 // 8) for _ in range(3000)]
kept = blocks[1::2]
del blocks
holes = rss_mb()
ran = return_freed_memory()
print(ran, holes - rss_mb(), len(kept))
"""


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="malloc_trim is glibc's",
)
def test_freed_heap_pages_go_back_except_where_a_learner_keeps_them():
    def run(mode: str) -> tuple[bool, float]:
        out = subprocess.run([sys.executable, "-c", _TRIM_SCRIPT, mode], capture_output=True,
                             text=True, check=True).stdout.split()  # fmt: skip
        return out[0] == "True", float(out[1])

    ran, returned = run("default")
    assert ran
    assert returned > 100  # of the ~150 MB of holes between live blocks
    ran, returned = run("keep")  # a learner stepping its envs in-process keeps its memory
    assert not ran
    assert abs(returned) < 8


_TRIMMER_SCRIPT = """
import numpy as np
from modumorph.allocator import HeapTrimmer, resident_bytes
trimmer = HeapTrimmer(slack_mb=32)
first = trimmer.after_free()  # sets the level
small = [np.ones(100_000 // 8) for _ in range(100)]  # 10 MB more: within the slack
del small[::2]
within = trimmer.after_free()
blocks = [np.ones(100_000 // 8) for _ in range(3000)]
kept = blocks[1::2]
del blocks
before = resident_bytes()
over = trimmer.after_free()  # due, not yet done
unchanged = abs(before - resident_bytes()) < 8 * 2**20
trimmed = trimmer.trim()
print(first, within, over, unchanged, trimmed, (before - resident_bytes()) / 2**20,
      trimmer.trims, trimmer.after_free(), trimmer.trim())
"""


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="malloc_trim is glibc's",
)
def test_the_heap_trimmer_trims_only_past_its_slack():
    out = subprocess.run([sys.executable, "-c", _TRIMMER_SCRIPT], capture_output=True,
                         text=True, check=True).stdout.split()  # fmt: skip
    first, within, over, unchanged, trimmed, returned, trims, due_again, again = out
    assert (first, within, over, unchanged, trimmed) == ("False", "False", "True", "True", "True")
    assert float(returned) > 100 and trims == "1"
    assert (due_again, again) == ("False", "False")  # the level is where the trim left it
