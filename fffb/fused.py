"""Fused kernels for large seed batches (``BatchedFFFB(fused=True)``).

At N = 30 seeds a flat buffer is [30, 240k] floats (29 MB): the per-step optimizer, trace and
gradient arithmetic is ~35 passes over such buffers, memory-bound, and dominates the step. Here
the same arithmetic is written as two functions compiled by ``torch.compile`` (inductor's C++
backend), each a few passes:

- :func:`gradient`: the eligibility traces and the step's gradient from the two backward passes'
  gradients, in one pass that writes ``e1``, ``e2`` and ``grad`` (fffb.traces, fffb.method);
- :func:`td_amsprop`: the whole td-AmsProp step (fffb.optim): second moment, d-AmsGrad's max,
  t-momentum's per-seed, per-tensor statistics and weights, first moment and parameter update.

The parameter count P and the tensor layout are compiled in (static: vectorised loops); the seed
count N is dynamic, so a batch that shrinks does not recompile. Same math as the eager code in
``fffb.optim`` / ``fffb.traces`` / ``fffb.method``, but the compiler may contract multiply-adds and
reorder rounding (the per-tensor sums in particular), so results differ from the eager path at
float32 rounding (a few ulp per step): it is a speed option, off in the single-seed agent and in
the reproducibility mode (``ATEN_CPU_CAPABILITY=default``), where runs are compared bit for bit.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

__all__ = ["KERNELS", "default_kernels", "gradient", "td_amsprop"]

#: how the seed-batched method can be computed: ``eager`` (ATen operation by operation),
#: ``fused`` (this module's two compiled kernels for the big element-wise passes) and
#: ``compiled`` (:mod:`fffb.compiled`: the whole update as one compiled program)
KERNELS = ("eager", "fused", "compiled")


def default_kernels() -> str:
    """The kernels of batched training in this process: ``FFFB_KERNELS`` (one of
    :data:`KERNELS`; unset: ``fused``), and ``eager`` whatever it says under scalar
    (reproducible) ATen kernels (``ATEN_CPU_CAPABILITY=default``)."""
    value = os.environ.get("FFFB_KERNELS", "fused")
    if value not in KERNELS:
        raise ValueError(f"FFFB_KERNELS={value!r}: valid values are {', '.join(KERNELS)}")
    if torch.backends.cpu.get_cpu_capability().lower() == "default":
        return "eager"
    return value


def _gradient(g, grad, e1, e2, c1, c2, model_weight, neg_coef, trace_model: bool):
    """g = grad(V + ln pi) (- grad L_model, traced model term); traces e1, e2 (fffb.traces);
    grad (holding grad L_model) <- model_weight grad L_model - c e2. Writes e1, e2, grad."""
    if trace_model:
        g = g - grad
    e1.copy_(e1 * c1 + g)
    s = torch.sign(e1)
    e2.copy_(torch.maximum(e2 * c2 * s, e1.abs()) * s)
    grad.copy_(grad * model_weight + e2 * neg_coef)


def _td_amsprop(param, grad, exp_avg_sq, max_exp_avg_sq, exp_avg, w_t, dim, dof, numels,
                beta1: float, beta2: float, amsgrad: float, bc2_sqrt, eps: float, step_size,
                use_max: bool):  # fmt: skip
    """One td-AmsProp step (BatchedTDAmsProp.step's eager code, same order of operations)."""
    exp_avg_sq.copy_(exp_avg_sq * beta2 + grad * grad * (1.0 - beta2))
    if use_max:
        max_exp_avg_sq.copy_(torch.maximum(max_exp_avg_sq * amsgrad, exp_avg_sq))
        second = max_exp_avg_sq
    else:
        second = exp_avg_sq
    gv = grad / (second.sqrt() / bc2_sqrt + eps)
    sq = torch.stack([d.square().sum(dim=1) for d in torch.split(gv - exp_avg, numels, 1)], 1)
    wt = (dim + dof) / (sq + dof)  # t-momentum, per seed and per tensor
    betaw = w_t / (w_t + wt)
    w_t.copy_((w_t + wt) * beta1)
    b = torch.cat([betaw[:, k : k + 1].expand(-1, m) for k, m in enumerate(numels)], dim=1)
    exp_avg.copy_(exp_avg * b + gv * (1.0 - b))
    param.add_(exp_avg * step_size)


_compiled: dict[str, object] = {}


def _get(name: str, fn):
    if name not in _compiled:
        _compiled[name] = torch.compile(fn)
    return _compiled[name]


def _seed_dim_dynamic(*tensors: torch.Tensor) -> None:
    for t in tensors:
        torch._dynamo.maybe_mark_dynamic(t, 0)


#: (kernel, argument position, shape, dtype) -> a two-row scratch tensor for :func:`_two_rows`
_scratch: dict[tuple, torch.Tensor] = {}


def _two_rows(name: str, fn, args: tuple, written: Sequence[int]) -> None:
    """Call ``fn`` on a one-seed batch as on two identical seeds, and copy row 0 of the tensors
    it writes (positions ``written``) back. The compiler specialises a batch of one (another
    kernel, which rounds differently); two rows take the kernel every larger batch takes, so a
    seed alone gets the numbers it gets in any group. The two rows live in scratch tensors kept
    per kernel and argument (a fresh pair of ~1 MB rows per state tensor and step cost ~7 ms of
    a ~75 ms step in allocation); each call copies the seed into both rows."""
    padded = []
    for i, a in enumerate(args):
        if isinstance(a, torch.Tensor) and a.dim() >= 1 and a.shape[0] == 1:
            key = (name, i, tuple(a.shape), a.dtype, a.device)
            buf = _scratch.get(key)
            if buf is None:
                buf = _scratch[key] = torch.empty((2, *a.shape[1:]), dtype=a.dtype, device=a.device)
            a = buf.copy_(a.expand(2, *a.shape[1:]))
        padded.append(a)
    fn(*padded)
    for i in written:
        args[i].copy_(padded[i][:1])


@torch.no_grad()
def gradient(g, grad, e1, e2, c1, c2, model_weight, neg_coef, trace_model: bool) -> None:
    args = (g, grad, e1, e2, c1, c2, model_weight, neg_coef)
    if g.shape[0] == 1:
        _two_rows("gradient", lambda *a: gradient(*a, trace_model), args, written=(1, 2, 3))
        return
    _seed_dim_dynamic(*args)
    _get("gradient", _gradient)(g, grad, e1, e2, c1, c2, model_weight, neg_coef, trace_model)


@torch.no_grad()
def td_amsprop(param, grad, exp_avg_sq, max_exp_avg_sq, exp_avg, w_t, dim, dof,
               numels: Sequence[int], beta1: float, beta2: float, amsgrad: float, bc2_sqrt,
               eps: float, step_size, use_max: bool) -> None:  # fmt: skip
    if param.shape[0] == 1:
        args = (param, grad, exp_avg_sq, max_exp_avg_sq, exp_avg, w_t, bc2_sqrt, step_size)

        def step(p, gr, sq, mx, avg, wt, bc2, size):
            td_amsprop(p, gr, sq, mx, avg, wt, dim, dof, numels, beta1, beta2, amsgrad, bc2, eps,
                       size, use_max)  # fmt: skip

        _two_rows("td_amsprop", step, args, written=(0, 2, 3, 4, 5))
        return
    _seed_dim_dynamic(param, grad, exp_avg_sq, max_exp_avg_sq, exp_avg, w_t, bc2_sqrt, step_size)
    _get("td_amsprop", _td_amsprop)(param, grad, exp_avg_sq, max_exp_avg_sq, exp_avg, w_t, dim,
                                    dof, tuple(numels), beta1, beta2, amsgrad, bc2_sqrt, eps,
                                    step_size, use_max)  # fmt: skip
