"""fffb.heap: with its settings, a step's worth of large buffers freed and allocated again
takes no new pages from the kernel (without them, glibc hands them back and faults them in again:
what made the compiled program's steps slow)."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from fffb import heap

pytestmark = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's malloc"
)

# ten buffers of 20 MB, allocated, written and freed five times; prints the page faults of the
# last four rounds (the first grows the heap)
_ROUNDS = """
import resource, sys, torch
from fffb import heap
if sys.argv[1] == "keep":
    assert heap.keep_freed_memory()
faults = []
for _ in range(5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    buffers = [torch.empty(5_000_000).fill_(1.0) for _ in range(10)]
    del buffers
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(sum(faults[1:]))
"""


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _ROUNDS, mode], capture_output=True, text=True,
                         check=True)  # fmt: skip
    return int(out.stdout.split()[-1])


def test_freed_buffers_are_reused_without_new_pages():
    """Measured here: glibc's defaults 53k-146k page faults over the four rounds (each round
    10 x 4,883 pages), kept 0-19,532 (up to one buffer's pages per round fell outside the kept
    heap: 19,532 once, in a full test run on a 2-core AMD EPYC)."""
    buffer = 20_000_000 // 4096
    assert _faults("plain") > 5 * buffer
    assert _faults("keep") < 5 * buffer


def test_the_compiled_program_keeps_freed_memory(monkeypatch):
    """Making the program (not compiling it: that happens at its first call) applies
    fffb.heap's settings."""
    import numpy as np

    from fffb import compiled
    from fffb.method import BatchedFFFB

    calls = []
    monkeypatch.setattr(heap, "keep_freed_memory", lambda: calls.append(1))
    monkeypatch.setattr(compiled, "_PROGRAMS", {})
    core = BatchedFFFB(5, np.array([-1.0]), np.array([1.0]), [0, 1], compiled=True)
    compiled._program(core)
    assert calls == [1]
