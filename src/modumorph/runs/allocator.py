"""The process's C allocator, set for a CPU learner: freed memory stays in the process.

Why: glibc's malloc serves every block above 32 MB (and, until a block that size was freed,
above 128 kB) with a fresh ``mmap`` and unmaps it on ``free``. PyTorch's CPU tensors come
from malloc, so every large activation of a PPO update (the paper size's feed-forward
output is 46,000 x 1,024 floats, 190 MB) is new memory whose pages the kernel faults in and
zeroes one by one at first touch, which costs several times the arithmetic of a ReLU over
it. With ``M_MMAP_MAX`` 0 and a trim threshold
of 2 GB, malloc takes every block from its heap and keeps freed blocks there for the next
minibatch, as PyTorch's GPU caching allocator does for GPU memory.

The cost is memory, which is why only the cpu preset turns it on
(``TrainConfig.keep_freed_memory``; its small tensors cost nothing, about 750 MB peak either
way, and MetaMorph*'s update gains; elsewhere it is opt-in): the
process keeps its peak until it exits, and glibc's heap serves PyTorch's 64-byte-aligned
blocks with slack (a loop of 64 MB tensors settles at about nine blocks' worth). The
paper-size learner benchmark peaked at 13.7 GiB against 8.0 GiB with one method, and with
both methods' models in one process it outgrew a 24 GiB machine.

Only glibc has these settings; elsewhere (macOS, musl) nothing changes.
"""

from __future__ import annotations

import ctypes
import sys

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_MAX = -4
_TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int: the largest, about 2 GB


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory in the process; True if it took effect."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)  # the symbols already loaded: the process's C library
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # not glibc (musl's mallopt does nothing)
        return False
    mallopt = libc.mallopt
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
