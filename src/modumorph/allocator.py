"""The process's C allocator: a CPU learner keeps freed memory, an env worker gives it back.

**The learner keeps it.** glibc's malloc serves every block above 32 MB (and, until a block
that size was freed, above 128 kB) with a fresh ``mmap`` and unmaps it on ``free``. PyTorch's
CPU tensors come from malloc, so every large activation of a PPO update (the paper size's
feed-forward output is 46,000 x 1,024 floats, 190 MB) is new memory whose pages the kernel
faults in and zeroes one by one at first touch, which costs several times the arithmetic of a
ReLU over it. With ``M_MMAP_MAX`` 0 and a trim threshold of 2 GB, malloc takes every block
from its heap and keeps freed blocks there for the next minibatch, as PyTorch's GPU caching
allocator does for GPU memory.

The cost is memory, which is why only the cpu preset turns it on
(``TrainConfig.keep_freed_memory``; its small tensors cost nothing, about 750 MB peak either
way, and MetaMorph*'s update gains; elsewhere it is opt-in): the
process keeps its peak until it exits, and glibc's heap serves PyTorch's 64-byte-aligned
blocks with slack (a loop of 64 MB tensors settles at about nine blocks' worth). The
paper-size learner benchmark peaked at 13.7 GiB against 8.0 GiB with one method, and with
both methods' models in one process it outgrew a 24 GiB machine.

**An env worker gives it back.** A worker compiles a robot's model when a robot runs in two
of its slots at once and closes the extra copy afterwards (``envs/vector_worker``'s bounded
pool), about 1,800 times an hour on the cpu preset's 100 training robots. Each compile and
its data arena are blocks of up to ~13 MB that glibc places in its heap; freed, they leave
holes that the next compile does not always fit, and the heap's touched pages grow by such a
block every few hundred compiles: a quiet hour's soak showed a worker at 221 MB for 20
minutes and then climbing to 325-350 MB (``benchmarks/results/soak.jsonl``). ``malloc_trim``
hands the free pages inside the heap back to the system. A trim is not free (the next
compile faults its scratch memory in again; run in line, 56 trims cost 11.5 % of
``benchmarks/bench_env_churn.py``'s compile-bound loop), so :class:`HeapTrimmer` trims only
once the resident memory has grown by its slack since the last trim, and a worker does it
while it waits for the learner's update: a worker then holds what its live envs use plus at
most the slack.

Only glibc has these settings; elsewhere (macOS, musl) nothing changes.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_MAX = -4
_TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int: the largest, about 2 GB
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


_keeping = False  # keep_freed_memory() took effect in this process


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    """The process's C library when it is glibc (Linux), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)  # the symbols already loaded: the process's C library
    except OSError:
        return None
    if not hasattr(libc, "gnu_get_libc_version"):  # not glibc (musl's mallopt does nothing)
        return None
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    libc.mallopt.restype = ctypes.c_int
    libc.malloc_trim.argtypes = [ctypes.c_size_t]
    libc.malloc_trim.restype = ctypes.c_int
    return libc


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory in the process; True if it took effect."""
    global _keeping
    libc = _glibc()
    if libc is None:
        return False
    _keeping = (
        libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
    )
    return _keeping


def return_freed_memory() -> bool:
    """Hand the free pages of glibc's heap back to the system (``malloc_trim(0)``); True if
    it ran. Not in a process that keeps freed memory on purpose (a learner stepping its envs
    in-process): there the next minibatch would fault every page in again."""
    libc = _glibc()
    if libc is None or _keeping:
        return False
    libc.malloc_trim(0)
    return True


def resident_bytes() -> int | None:
    """This process's resident memory (``/proc/self/statm``; None where there is none)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return None


# A worker's memory may stand this much above what its live envs use before it trims: above
# a compile's scratch memory (tens of MB), so that a trim is not undone by the next compile.
SLACK_MB = 64.0


class HeapTrimmer:
    """Hands freed heap pages back once they add up: :meth:`after_free` marks a trim due
    when the resident memory stands ``slack_mb`` above where the last trim left it (the first
    call sets that level); :meth:`trim` does it. An env worker trims while it waits for the
    learner's update, so the trim costs the rollout nothing."""

    def __init__(self, slack_mb: float | None = None):
        self.slack = int((SLACK_MB if slack_mb is None else slack_mb) * 2**20)
        self.floor: int | None = None
        self.due = False
        self.trims = 0

    def after_free(self) -> bool:
        """Whether a trim is due (and marks it)."""
        if _glibc() is None or _keeping:
            return False
        now = resident_bytes()
        if now is None:
            return False
        if self.floor is None or now < self.floor:
            self.floor = now
        elif now > self.floor + self.slack:
            self.due = True
        return self.due

    def trim(self) -> bool:
        """Trim if one is due; True if it trimmed."""
        if not self.due:
            return False
        self.due = False
        return_freed_memory()
        self.trims += 1
        self.floor = resident_bytes()
        return True
