"""The C allocator's handling of freed memory, for training processes on CPU.

glibc serves large blocks (above a threshold that adapts up to 32 MiB) with fresh ``mmap``
calls and hands freed memory at the top of its heap back to the system. A CPU update allocates
and frees many large temporaries (activations, gradients, casts), so every one of them is
page-faulted in again on each update: thousands of page faults a step, a measurable part of
the step's time (docs/speed.md has the counts).
:func:`keep_freed_memory` tells the allocator to keep freed memory for reuse instead; the
process's resident memory then stays at its peak.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

import torch

# mallopt(3) parameters
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4

_applied = False


def keep_freed_memory(device: torch.device | str = "cpu") -> bool:
    """For a run on ``device``: on CPU, keep freed memory in this process for later
    allocations: no ``mmap`` for large blocks, no trimming of the heap (glibc's ``mallopt``; the
    same as ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=-1``). Process-wide and not undone.
    Returns whether it applies: False for another device (its tensors do not live in this heap)
    and on other C libraries (macOS, musl), where nothing is changed."""
    global _applied
    if torch.device(device).type != "cpu":
        return False
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # -1 disables trimming (mallopt(3)); mallopt returns 1 on success
    _applied = mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, -1) == 1
    return _applied
