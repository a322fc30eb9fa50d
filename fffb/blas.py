"""torch's CPU BLAS (MKL) in its conditional numerical reproducibility mode.

MKL may sum a matrix product in an order that depends on where its operands start in memory (it
peels loops to an alignment): on an AVX2 AMD EPYC a batch-1 product of 100 inputs rounds
differently when the weights start at an offset that is not a multiple of 16 bytes. A seed's
rows of the seed-batched buffers start at other offsets alone and in a group, so there a seed's
numbers would depend on its group (:mod:`fffb.invariant`). In MKL's CNR mode (``MKL_CBWR``)
results do not depend on the operands' alignment; ``AUTO`` keeps the CPU's own code path.

The mode can only be chosen before MKL's first call in a process, so :func:`enable` runs when
``fffb`` is imported, and puts ``MKL_CBWR=AUTO`` in the environment, where the worker processes
that a sweep starts read it. A process that used MKL before importing ``fffb`` keeps MKL's
default; :func:`mode` says which mode a process has, and every run records it
(``protocols.run.computation``), so runs of the two modes are never mixed.
"""

from __future__ import annotations

import ctypes
import functools
import os
import warnings
from pathlib import Path

import torch

__all__ = ["enable", "mode"]

#: MKL_CBWR_BRANCH: ask mkl_cbwr_get for the code-path mode
_BRANCH = 1
#: mkl_service.h's code-path modes, by the names ``MKL_CBWR`` takes
_MODES = {1: "off", 2: "auto", 3: "compatible", 4: "sse2", 6: "ssse3", 7: "sse4_1",
          8: "sse4_2", 9: "avx", 10: "avx2", 12: "avx512"}  # fmt: skip
_AUTO = 2


@functools.cache
def _service():
    """(mkl_cbwr_get, mkl_cbwr_set) from torch's CPU library, or None where torch has no MKL."""
    if not torch.backends.mkl.is_available():
        return None
    try:
        lib = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
        get, set_ = lib.mkl_serv_cbwr_get, lib.mkl_serv_cbwr_set
    except (OSError, AttributeError):
        return None
    get.argtypes, get.restype = [ctypes.c_int], ctypes.c_int
    set_.argtypes, set_.restype = [ctypes.c_int], ctypes.c_int
    return get, set_


def mode() -> str:
    """This process's MKL code-path mode: ``auto`` (CNR, the CPU's own path), ``off`` (MKL's
    default: alignment-dependent), another ``MKL_CBWR`` name, or ``none`` (no MKL)."""
    service = _service()
    if service is None:
        return "none"
    value = service[0](_BRANCH)
    return _MODES.get(value, str(value))


def enable() -> None:
    """Put MKL in CNR ``AUTO`` mode unless ``MKL_CBWR`` chose a mode (warns when MKL was used
    before, so that the mode can no longer change)."""
    os.environ.setdefault("MKL_CBWR", "AUTO")
    service = _service()
    if service is None or service[0](_BRANCH) != 1:
        return
    if service[1](_AUTO) != 0:
        warnings.warn(
            "MKL was used before fffb was imported, so its reproducible mode (MKL_CBWR=AUTO) "
            "could not be set: on some CPUs a seed's numbers then depend on its group. Import "
            "fffb first, or set MKL_CBWR=AUTO in the environment.",
            RuntimeWarning,
            stacklevel=2,
        )
