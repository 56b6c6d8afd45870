"""The process's peak memory, what a run reports in its summary."""
from __future__ import annotations

import resource
import sys

__all__ = ["peak_memory_mb"]


def peak_memory_mb() -> float:
    """The largest resident memory this process has held so far, in MiB (the kernel's high-water
    mark, ``getrusage``'s ``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024
