"""Flat parameter storage and td-AmsProp (LaProp + t-momentum + d-AmsGrad, section 6.1).

:class:`FlatParams` moves a list of parameters into one contiguous buffer (``param.data`` and
``param.grad`` become views of ``flat`` / ``grad``), so per-step arithmetic over all parameters is a
handful of vectorised ops instead of a Python loop per tensor.

:class:`BatchedTDAmsProp` is ``tmomentum.optimizers.TLaProp(..., amsgrad=<float>)`` computed on a
seed-batched flat buffer [N, P]. TLaProp keeps its t-momentum statistics *per parameter tensor*
(the weight W_t, the dof = k_dof * numel, and the sum over the tensor of (g / denom - m)^2); here
they are per seed and per segment (one ``segment_reduce`` over the rows), never across seeds.
Same math, same order of the element-wise operations; results agree with TLaProp on each seed's
slice to float32 rounding (tests/test_optim.py, tests/test_batched.py). :class:`FlatTDAmsProp`
is its N = 1 case on a :class:`FlatParams`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from fffb.invariant import row_reduce, scalar_pow

__all__ = [
    "BatchedTDAmsProp",
    "FlatParams",
    "FlatSlice",
    "FlatTDAmsProp",
    "SegmentLayout",
    "TLaPropAdapter",
    "make_optimizer",
]


class SegmentLayout:
    """Per-tensor segments of a flat ``[N, P]`` buffer (one row per seed): per-seed, per-tensor
    sums (``segment_sum``) and the broadcast of a per-tensor value back onto its elements
    (``expand``). Every statistic is per seed and per tensor, never across seeds."""

    def __init__(self, numels: Sequence[int]) -> None:
        self.numels = [int(n) for n in numels]
        self.numel = sum(self.numels)
        self.offsets = [sum(self.numels[:k]) for k in range(len(self.numels))]

    def segments(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Views [N, numel_k] of each tensor's columns."""
        return [x[:, o : o + n] for o, n in zip(self.offsets, self.numels, strict=True)]

    def segment_sum(self, x: torch.Tensor) -> torch.Tensor:
        """[N, P] -> [N, K]: the sum over each tensor's elements, per row (one reduction per
        tensor; batch-invariant: a row's sums do not depend on N, :func:`fffb.invariant.
        row_reduce`)."""
        return torch.stack(
            [row_reduce(lambda v: v.sum(dim=1), v) for v in torch.split(x, self.numels, dim=1)], 1
        )

    def segment_norm_sq(self, x: torch.Tensor) -> torch.Tensor:
        """[N, P] -> [N, K]: the squared L2 norm of each tensor's elements, per row
        (batch-invariant, as :meth:`segment_sum`)."""
        norms = [row_reduce(lambda v: torch.linalg.vector_norm(v, dim=1), v)
                 for v in torch.split(x, self.numels, dim=1)]  # fmt: skip
        return torch.stack(norms, dim=1).square_()

    def expand(self, v: torch.Tensor) -> torch.Tensor:
        """[N, K] -> [N, P]: each tensor's value repeated over its elements."""
        return torch.cat([v[:, k : k + 1].expand(-1, m) for k, m in enumerate(self.numels)], 1)

    def mul_(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """x [N, P] *= each tensor's value v [N, K], in place: ``x.mul_(self.expand(v))``, the
        same products (one row: one foreach multiply by the K float32 values, no [N, P] copy)."""
        if x.shape[0] == 1 and x.is_contiguous():
            torch._foreach_mul_(list(torch.split(x[0], self.numels)), v[0].tolist())
            return x
        return x.mul_(self.expand(v))


class FlatParams:
    """One contiguous buffer for ``params``; each parameter's data and grad become views of it."""

    def __init__(self, params: Sequence[nn.Parameter]) -> None:
        self.params = list(params)
        self.numels = [p.numel() for p in self.params]
        total = sum(self.numels)
        self.flat = torch.empty(total)
        self.grad = torch.zeros(total)
        offset = 0
        for p, n in zip(self.params, self.numels, strict=True):
            view = self.flat[offset : offset + n].view_as(p)
            view.copy_(p.data)
            p.data = view
            p.grad = self.grad[offset : offset + n].view_as(p)
            offset += n
        self.numel = total
        self.counts = torch.tensor(self.numels)

    def segments(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Views of a flat tensor, one per parameter."""
        return torch.split(x, self.numels)

    def zero_grad(self) -> None:
        self.grad.zero_()

    def check_views(self) -> None:
        """Raise if some code replaced a parameter's .data or .grad (the views would be stale)."""
        data, grad = self.flat.untyped_storage().data_ptr(), self.grad.untyped_storage().data_ptr()
        for p in self.params:
            if (
                p.grad is None
                or p.grad.untyped_storage().data_ptr() != grad
                or p.untyped_storage().data_ptr() != data
            ):
                raise RuntimeError("a parameter's data or grad no longer views the flat buffers")


class FlatSlice:
    """The leading ``count`` parameters of a :class:`FlatParams`, as a FlatParams-like view (a
    t-soft target's source when the value net's parameters lead the buffer)."""

    def __init__(self, flat: FlatParams, count: int) -> None:
        self.numels = flat.numels[:count]
        self.numel = sum(self.numels)
        self.flat = flat.flat[: self.numel]
        self.counts = flat.counts[:count]

    def segments(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torch.split(x, self.numels)


class FlatTDAmsProp:
    """td-AmsProp on a :class:`FlatParams`: the N = 1 case of :class:`BatchedTDAmsProp`."""

    def __init__(
        self,
        flat: FlatParams,
        lr: float = 1e-3,
        k_dof: float = 1.0,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        amsgrad: float = 0.0,
    ) -> None:
        self.flat = flat
        self.batched = BatchedTDAmsProp(
            flat.flat.view(1, -1), flat.grad.view(1, -1), SegmentLayout(flat.numels),
            lr=lr, k_dof=k_dof, betas=betas, eps=eps, amsgrad=amsgrad,
        )  # fmt: skip

    @property
    def step_count(self) -> int:
        return int(self.batched.step_count[0])

    def step(self) -> None:
        self.batched.step()

    def state_dict(self) -> dict:
        b = self.batched
        return {"step": self.step_count, "exp_avg": b.exp_avg[0].clone(),
                "exp_avg_sq": b.exp_avg_sq[0].clone(),
                "max_exp_avg_sq": b.max_exp_avg_sq[0].clone(), "w_t": b.w_t[0].clone()}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        b = self.batched
        b.step_count.fill_(int(state["step"]))
        for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq", "w_t"):
            getattr(b, key)[0].copy_(state[key])


class BatchedTDAmsProp:
    """td-AmsProp (TLaProp's update) on a seed-batched flat buffer ``param`` [N, P] (row = seed).

    Every statistic is per seed: the step count (a seed that waits does not step), the bias
    corrections, and t-momentum's per-tensor W_t, dof and sum of (g / denom - m)^2 (``layout``
    segments, reduced within a row). Row i evolves exactly as TLaProp on seed i's tensors alone
    (tests/test_batched.py). ``FlatTDAmsProp`` is the N = 1 case.
    """

    def __init__(
        self,
        param: torch.Tensor,
        grad: torch.Tensor,
        layout: SegmentLayout,
        lr: float = 1e-3,
        k_dof: float = 1.0,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        amsgrad: float = 0.0,
        fused: bool = False,
    ) -> None:
        if not 0.0 <= amsgrad <= 1.0:
            raise ValueError(f"amsgrad must be in [0, 1], got {amsgrad!r}")
        if not (k_dof > 0.0):
            raise ValueError(f"k_dof must be > 0 (or inf), got {k_dof!r}")
        self.fused = fused  # fffb.fused kernels (same math, float-rounding differences)
        self.param, self.grad, self.layout = param, grad, layout
        self.lr, self.k_dof, self.betas, self.eps = lr, k_dof, betas, eps
        self.amsgrad = float(amsgrad)
        n, p = param.shape
        device = param.device
        self.step_count = torch.zeros(n, dtype=torch.int64, device=device)
        self.exp_avg = torch.zeros(n, p, device=device)
        self.exp_avg_sq = torch.zeros(n, p, device=device)
        self.max_exp_avg_sq = torch.zeros(n, p, device=device)
        beta1 = betas[0]
        self.dim = torch.tensor(layout.numels, dtype=torch.float32, device=device)
        self.dof = k_dof * self.dim
        self.w_t = torch.full((n, len(layout.numels)), beta1 / (1.0 - beta1), device=device)

    STATE = ("step_count", "exp_avg", "exp_avg_sq", "max_exp_avg_sq", "w_t")

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self.betas
        grad = self.grad
        self.step_count += 1
        bias_correction1 = 1.0 - scalar_pow(beta1, self.step_count)  # per seed, float64
        bias_correction2 = 1.0 - scalar_pow(beta2, self.step_count)
        if self.fused and not math.isinf(self.k_dof):
            self._fused_step(bias_correction1, bias_correction2)
            return
        self.exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
        if self.amsgrad:
            self.max_exp_avg_sq.mul_(self.amsgrad)
            torch.maximum(self.max_exp_avg_sq, self.exp_avg_sq, out=self.max_exp_avg_sq)
            second = self.max_exp_avg_sq
        else:
            second = self.exp_avg_sq
        denom = second.sqrt().div_(bias_correction2.sqrt().float()[:, None]).add_(self.eps)
        gv = grad.div(denom)
        if math.isinf(self.k_dof):
            self.exp_avg.mul_(beta1).add_(gv, alpha=1.0 - beta1)
        else:
            sq = self.layout.segment_norm_sq(gv - self.exp_avg)  # [N, K]
            wt = (self.dim + self.dof) / (sq + self.dof)
            betaw = self.w_t / (self.w_t + wt)
            self.w_t.add_(wt).mul_(beta1)
            self.layout.mul_(self.exp_avg, betaw)
            self.exp_avg.add_(self.layout.mul_(gv, 1.0 - betaw))
        step_size = (-self.lr / bias_correction1).float()[:, None]
        self.param.addcmul_(self.exp_avg, step_size)

    def _fused_step(self, bias_correction1: torch.Tensor, bias_correction2: torch.Tensor) -> None:
        from fffb import fused

        beta1, beta2 = self.betas
        fused.td_amsprop(
            self.param, self.grad, self.exp_avg_sq, self.max_exp_avg_sq, self.exp_avg, self.w_t,
            self.dim, self.dof, self.layout.numels, beta1, beta2, self.amsgrad,
            bias_correction2.sqrt().float()[:, None], self.eps,
            (-self.lr / bias_correction1).float()[:, None], bool(self.amsgrad),
        )  # fmt: skip

    def state_dict(self) -> dict:
        return {k: getattr(self, k).clone() for k in self.STATE}

    def load_state_dict(self, state: dict) -> None:
        for key in self.STATE:
            getattr(self, key).copy_(state[key])


class TLaPropAdapter:
    """The reference: tmomentum's TLaProp over the (flat-viewed) parameters."""

    def __init__(self, flat: FlatParams, **kwargs) -> None:
        from tmomentum.optimizers import TLaProp

        self.flat = flat
        self.opt = TLaProp(flat.params, **kwargs)

    def step(self) -> None:
        self.opt.step()

    def state_dict(self) -> dict:
        return self.opt.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.opt.load_state_dict(state)


def make_optimizer(kind: str, flat: FlatParams, **kwargs):
    """ "fast" -> FlatTDAmsProp, "tlaprop" -> tmomentum's TLaProp (same hyperparameters)."""
    if kind == "fast":
        return FlatTDAmsProp(flat, **kwargs)
    if kind == "tlaprop":
        return TLaPropAdapter(flat, **kwargs)
    raise ValueError(f"optimizer must be 'fast' or 'tlaprop', got {kind!r}")
