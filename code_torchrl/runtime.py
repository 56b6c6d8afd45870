"""Process-wide settings of the C library's memory allocator for training, and the process's
peak memory (what a run reports in its summary).

An update of a large swarm allocates and frees tensors of tens of megabytes many times
(a set encoder over a padded ``[32, 101, 8, 11, 32]`` batch is 36 MB per intermediate).
glibc's ``malloc`` serves every block above its mmap threshold (at most 32 MB) with a fresh
``mmap`` and returns it with ``munmap`` when freed, so each such tensor costs a page fault
per 4 KB page when first written: on an 8U4O update about 800 000 faults, half its CPU time
(docs/performance.md, "Memory for the updates"). PyTorch's CPU allocator keeps no cache of
its own; its performance guide points to jemalloc or tcmalloc through ``LD_PRELOAD``. The
two ``mallopt`` calls here get the same effect for this allocation pattern without another
library or a launcher: serve every block from the heap and keep freed memory for the next
allocation, so after the first update the memory is reused instead of faulted in again.
The arithmetic is unchanged (same blocks, same alignment), so results stay bit-identical.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import resource
import sys

__all__ = ["peak_memory_mb", "retain_freed_memory"]

# glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_NEVER = -1  # M_TRIM_THRESHOLD -1: never return the free top of the heap to the system (man 3 mallopt)


def retain_freed_memory() -> bool:
    """Make glibc's ``malloc`` serve large blocks from the heap and keep what is freed (no
    ``mmap``, no trimming) for the rest of the process; returns whether it applied (False
    off Linux or without glibc, where nothing is changed). The price: the process keeps its
    peak memory until it exits."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # glibc only: musl and others have no mallopt with these meanings
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _NEVER))


def peak_memory_mb() -> float:
    """The largest resident memory this process has held so far, in MiB (the kernel's high-water
    mark, ``getrusage``'s ``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024
