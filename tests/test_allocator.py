"""keep_freed_memory: large temporaries reuse freed memory instead of being faulted in anew."""

import subprocess
import sys

import pytest

from drp_models.runtime.allocator import keep_freed_memory

CHILD = """
import resource, sys, torch
from drp_models.runtime.allocator import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
x = torch.ones(16 * 2**20)  # 64 MiB: above the largest threshold glibc adapts to (32 MiB)
for _ in range(3):
    (x * 2).sum()  # warm-up
counts = []
for _ in range(20):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    (x * 2).sum()  # a 64 MiB temporary each time
    counts.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(applied, sorted(counts)[len(counts) // 2])
"""


def _faults(mode: str) -> tuple[str, int]:
    """(what keep_freed_memory returned, the median page faults of one 64 MiB temporary)."""
    out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt (Linux)")
def test_keep_freed_memory_stops_large_temporaries_from_faulting_pages_in_anew():
    applied, kept = _faults("keep")
    _, default = _faults("default")
    assert applied == "True"
    # by default each temporary is a fresh mapping (16,384 pages); kept, freed memory is
    # reused. The median over 20 temporaries: the kernel may still reclaim kept pages now and
    # then (here up to 5 of 20 temporaries faulted in again), which a total would count.
    assert default > 8000
    assert kept < 1000
    assert keep_freed_memory() is True  # applies (and repeats) in this process too
