"""glibc's malloc told to keep freed memory for reuse (for :mod:`fffb.compiled`'s program).

The compiled update allocates its intermediate buffers afresh at every call, many of them of
[N, P] floats (P ~ 240k per seed: 14 MB each at N = 15, 29 MB at N = 30), and frees them at its
end. glibc serves a large allocation with fresh pages from the kernel (a mapping of its own above
its mmap threshold, at most 32 MB, or by growing its heap) and hands freed memory back (the
mapping, or what lies free at the heap's top beyond its trim threshold), so each step took a
page fault and the zeroing of every 4 KiB page of such buffers again: 41% of a compiled step at
N = 15 was spent in the kernel doing that (``perf``). :func:`keep_freed_memory` (``mallopt``,
once per process) serves every allocation from the heap and keeps its free memory there, so a
step reuses the memory the last one freed; the process keeps its peak use. A fixed mmap
threshold (at most 32 MB) is not enough: with two training runs beside, a compiled step took
311, 241 and 145 ms at N = 30 (glibc's defaults, the threshold at 32 MB, no mappings) and 507,
477 and 344 ms at N = 40.

It changes where memory comes from, not what is computed. The eager and fused paths allocate
little per step (their state and gradient buffers persist), so they do not call it. Elsewhere
than glibc (macOS, musl) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import platform

__all__ = ["TRIM_THRESHOLD", "keep_freed_memory"]

#: mallopt's parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
#: free memory at the heap's top kept before any is handed back to the kernel
TRIM_THRESHOLD = 1 << 30


@functools.cache
def keep_freed_memory() -> bool:
    """Serve every allocation of this process from glibc's heap (no mapping of its own, however
    large: ``M_MMAP_MAX`` 0) and keep up to :data:`TRIM_THRESHOLD` of free memory at its top;
    set once. False where the C library is not glibc or refuses them."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) & bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
