"""fffb.blas: MKL runs in its reproducible (CNR) mode, in which a product does not depend on
where its operands start in memory (the batch invariance of fffb.invariant needs that on CPUs
where MKL's default does depend on it), and every run records the mode."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from fffb import blas

pytestmark = pytest.mark.skipif(blas.mode() == "none", reason="this torch has no MKL")


def test_importing_fffb_puts_mkl_in_its_reproducible_mode():
    assert blas.mode() == "auto"


@pytest.mark.parametrize(("inputs", "outputs"), [(100, 100), (5, 100), (305, 100), (100, 13)])
def test_a_product_does_not_depend_on_where_its_weights_start(inputs, outputs):
    gen = torch.Generator().manual_seed(inputs)
    weight = torch.randn(outputs, inputs, generator=gen)
    x, bias = torch.randn(1, 1, inputs, generator=gen), torch.randn(1, 1, outputs, generator=gen)
    results = []
    for offset in range(16):  # 0-60 bytes past a 64-byte boundary
        buffer = torch.zeros(offset + weight.numel())
        w = buffer[offset:].view(1, outputs, inputs)
        w.copy_(weight)
        results.append(torch.baddbmm(bias, x, w.transpose(1, 2)))
    assert all(torch.equal(r, results[0]) for r in results)


def test_mkl_used_before_fffb_keeps_its_default_and_says_so():
    code = (
        "import os, warnings; os.environ.pop('MKL_CBWR', None)\n"
        "import torch; torch.randn(2, 50) @ torch.randn(50, 50)\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    import fffb.blas as b, fffb\n"
        "print(b.mode(), any('MKL_CBWR=AUTO' in str(w.message) for w in caught))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MKL_CBWR"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         check=True).stdout.split()  # fmt: skip
    assert out == ["off", "True"]


def test_a_run_records_the_mode():
    from protocols import run as run_mod

    spec = run_mod.RunSpec(task="cartpole-bullet", method="fffb", seed=0, episodes=1)
    assert run_mod.computation(spec)["blas"] == "auto"
