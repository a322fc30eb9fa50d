"""Batch-invariant math: each seed's numbers do not depend on how many seeds share a tensor.

ATen's CPU kernels run a vectorised body and a scalar tail over the elements of a tensor, and some
functions are computed differently in the two (``log1p``, ``softplus`` and ``silu`` here: a SIMD
approximation in the body, libm in the tail). Where a seed's elements fall relative to that split
depends on the batch, so such a function gives a seed different last bits alone, beside two
seeds or beside ten, and the online method amplifies last-bit differences to O(1) within a few
hundred steps. Reductions have the same problem in another form: a one-row reduction of a large
tensor takes ATen's whole-tensor path (another summation order) where more rows take the per-row
path.

This module gives those functions and reductions in forms that round the same for every element
whatever the batch, built only from kernels that compute each element identically in body and
tail (checked on this CPU by ``tests/test_invariant.py``: exp, log, sigmoid, the arithmetic
operators, and their backward passes). Every seed-batched part of the method and the baselines
uses them, so a seed gives the same trajectory alone (``fffb train``), in any group of a sweep, and
beside any other seeds. Matrix products go to torch's BLAS, which must compute a seed's rows as
it does for that seed alone wherever they sit in memory: :mod:`fffb.blas` sees to that.
"""

from __future__ import annotations

import torch

__all__ = ["log1p", "row_reduce", "scalar_pow", "sigmoid", "silu", "softplus"]


# The autograd Functions below use the classic (ctx-first) form: with a separate setup_context,
# Function.apply binds its arguments through inspect.signature on every call (~0.2 ms here, and
# a step makes thousands of calls).


def _log1p_values(x: torch.Tensor) -> torch.Tensor:
    """ln(1 + x) by Goldberg's correction, ln(u) * x / (u - 1) with u = 1 + x rounded: accurate to a
    few ulp for every x > -1 (x itself where u rounds to 1), from log and division only."""
    u = 1.0 + x
    d = u - 1.0
    safe = torch.where(d == 0, 1.0, d)
    out = torch.log(u) * (x / safe)
    return torch.where(d == 0, x, torch.where(torch.isinf(u), u, out))


def _sigmoid_values(x: torch.Tensor) -> torch.Tensor:
    return 1.0 / (1.0 + torch.exp(-x))


class _Log1p(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return _log1p_values(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad / (1.0 + x)


def log1p(x: torch.Tensor) -> torch.Tensor:
    """ln(1 + x), batch-invariant (``torch.log1p`` is not)."""
    return (_Log1pC if torch.compiler.is_compiling() else _Log1p).apply(x)


class _Sigmoid(torch.autograd.Function):
    """1 / (1 + e^-x), and s (1 - s) for its derivative."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        s = _sigmoid_values(x)
        ctx.save_for_backward(s)
        return s

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (s,) = ctx.saved_tensors
        return grad * (s * (1.0 - s))


def sigmoid(x: torch.Tensor) -> torch.Tensor:
    """1 / (1 + e^-x), batch-invariant (``torch.sigmoid`` is not, for negative x)."""
    return (_SigmoidC if torch.compiler.is_compiling() else _Sigmoid).apply(x)


class _Softplus(torch.autograd.Function):
    """ln(1 + e^x), and x above 20 (``torch.nn.functional.softplus``'s threshold)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return torch.where(x > 20.0, x, _log1p_values(torch.exp(torch.clamp(x, max=20.0))))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return torch.where(x > 20.0, grad, grad * _sigmoid_values(x))


def softplus(x: torch.Tensor) -> torch.Tensor:
    """ln(1 + e^x), batch-invariant (``F.softplus`` is not)."""
    return (_SoftplusC if torch.compiler.is_compiling() else _Softplus).apply(x)


def silu(x: torch.Tensor) -> torch.Tensor:
    """x sigmoid(x), batch-invariant (``F.silu`` is not)."""
    return x * sigmoid(x)


# The same three Functions in the setup_context form, which torch.func's transforms need: used
# when torch.compile traces them (fffb.compiled differentiates with torch.func.vjp), where the
# binding cost of that form is paid once, at compile time.
class _Log1pC(torch.autograd.Function):
    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return _log1p_values(x)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[0])

    backward = staticmethod(_Log1p.backward)


class _SigmoidC(torch.autograd.Function):
    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return _sigmoid_values(x)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(output)

    backward = staticmethod(_Sigmoid.backward)


class _SoftplusC(torch.autograd.Function):
    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return torch.where(x > 20.0, x, _log1p_values(torch.exp(torch.clamp(x, max=20.0))))

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[0])

    backward = staticmethod(_Softplus.backward)


def scalar_pow(base: float, exponent: torch.Tensor) -> torch.Tensor:
    """base ** exponent [N] (float64), one Python power per element: ``pow`` of a tensor rounds
    an element differently in the vector body and the scalar tail, and N decides which."""
    return torch.tensor(
        [base ** float(e) for e in exponent.tolist()], dtype=torch.float64, device=exponent.device
    )


def row_reduce(fn, x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` for a per-row reduction ``fn`` of x [N, ...] (rows = seeds): a single row is
    reduced as a row of two identical rows (a stride-0 view, no copy), so it takes the same
    per-row path, and rounds the same, as every row of a larger batch."""
    if x.shape[0] != 1:
        return fn(x)
    return fn(x.expand(2, *x.shape[1:]))[:1]
