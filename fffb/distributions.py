"""Student-t helpers and the FB/FF composition (eq. 13, 28).

Every distribution of the method is a diagonal Student-t: ``torch.distributions.StudentT`` with
``validate_args=False`` over the last axis, log-densities and entropies summed over that axis.
Sampling never touches the global RNG: :func:`standard_t` draws from a ``torch.Generator``.
"""

from __future__ import annotations

import math

import torch
from torch.distributions import StudentT

from fffb import invariant

__all__ = [
    "entropy",
    "kl_approx",
    "log_prob",
    "mixture_log_prob",
    "mixture_ratio",
    "rsample",
    "standard_t",
    "standard_t_draws",
    "standard_t_from",
    "student_t",
]


class _StudentT(StudentT):
    """``StudentT`` without its internal ``Chi2`` (we sample with :func:`standard_t`), so building
    one costs one broadcast instead of three distribution constructors. ``rsample``/``sample``
    from the global RNG are disabled on purpose."""

    def __init__(self, df: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> None:
        self.df, self.loc, self.scale = torch.broadcast_tensors(df, loc, scale)
        torch.distributions.Distribution.__init__(self, self.df.shape, validate_args=False)

    def rsample(self, sample_shape=torch.Size()):  # noqa: B008
        raise NotImplementedError("use fffb.distributions.rsample(dist, n, generator)")


def student_t(df: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> StudentT:
    """A diagonal Student-t (df broadcast over the last axis), without argument validation."""
    return _StudentT(df, loc, scale)


def standard_t(
    df: torch.Tensor, shape: torch.Size | tuple[int, ...], generator: torch.Generator
) -> torch.Tensor:
    """y ~ t(df) of ``shape``: y = x / sqrt(g / df), x ~ N(0, 1), g ~ Chi2(df) = 2 Gamma(df / 2).

    Reparameterised in df too (``torch._standard_gamma`` has an implicit-reparameterisation
    gradient); ``torch.distributions.StudentT.rsample`` does the same but from the global RNG.
    """
    df = df.expand(shape)
    x = torch.randn(shape, generator=generator, device=generator.device)
    g = 2.0 * torch._standard_gamma(0.5 * df, generator=generator)
    return x * torch.rsqrt(g / df)


def standard_t_draws(
    df: torch.Tensor, shape: torch.Size | tuple[int, ...], generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """The draws of :func:`standard_t` (x ~ N(0, 1), then gamma ~ Gamma(df / 2), from
    ``generator`` in that order), without the transform and without a gradient."""
    with torch.no_grad():
        alpha = 0.5 * df.expand(shape)
        x = torch.randn(shape, generator=generator, device=generator.device)
        return x, torch._standard_gamma(alpha, generator=generator)


class _Gamma(torch.autograd.Function):
    """A Gamma(alpha) draw made beforehand, with its implicit-reparameterisation gradient
    d sample / d alpha given (what ``torch._standard_gamma``'s backward computes from its draw;
    the operator has no compiled form, so :mod:`fffb.compiled` gets it from outside its
    program). The ctx-first form, for eager code (see :mod:`fffb.invariant`)."""

    @staticmethod
    def forward(ctx, alpha: torch.Tensor, sample: torch.Tensor, dsample: torch.Tensor):
        ctx.save_for_backward(dsample)
        return sample.clone()

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (dsample,) = ctx.saved_tensors
        return grad * dsample, None, None


class _GammaC(torch.autograd.Function):
    """:class:`_Gamma` in the ``setup_context`` form, which ``torch.func``'s transforms need
    (``fffb.compiled`` differentiates with ``torch.func.vjp`` inside ``torch.compile``)."""

    @staticmethod
    def forward(alpha: torch.Tensor, sample: torch.Tensor, dsample: torch.Tensor) -> torch.Tensor:
        return sample.clone()

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(inputs[2])

    backward = staticmethod(_Gamma.backward)


def standard_t_from(
    df: torch.Tensor, x: torch.Tensor, gamma: torch.Tensor, dgamma: torch.Tensor | None = None
) -> torch.Tensor:
    """:func:`standard_t` from its draws (:func:`standard_t_draws`; stacked, one seed's draws
    per row), element by element the same arithmetic, so a batch of seeds' draws transformed at
    once gives each seed the values of its own :func:`standard_t`. With ``dgamma`` (d gamma /
    d alpha at alpha = df / 2, ``torch._standard_gamma_grad``) differentiable in df as there."""
    df = df.expand(x.shape)
    if dgamma is not None:
        gamma = (_GammaC if torch.compiler.is_compiling() else _Gamma).apply(
            0.5 * df, gamma, dgamma
        )
    return x * torch.rsqrt(2.0 * gamma / df)


def rsample(dist: StudentT, n: int, generator: torch.Generator) -> torch.Tensor:
    """n reparameterised samples, shape (n, *batch_shape)."""
    y = standard_t(dist.df, (n, *dist.batch_shape), generator)
    return dist.loc + dist.scale * y


def log_prob(dist: StudentT, value: torch.Tensor) -> torch.Tensor:
    """ln p(value), summed over the last (event) axis: ``StudentT.log_prob``'s formula with the
    batch-invariant ln(1 + x) of :mod:`fffb.invariant`."""
    df, scale = dist.df, dist.scale
    y = (value - dist.loc) / scale
    z = (scale.log() + 0.5 * df.log() + 0.5 * math.log(math.pi) + torch.lgamma(0.5 * df)
         - torch.lgamma(0.5 * (df + 1.0)))  # fmt: skip
    return (-0.5 * (df + 1.0) * invariant.log1p(y.square() / df) - z).sum(-1)


def entropy(dist: StudentT) -> torch.Tensor:
    """Differential entropy, summed over the last axis (closed form per dimension)."""
    return dist.entropy().sum(-1)


def kl_approx(p: StudentT, q: StudentT) -> torch.Tensor:
    """Closed-form approximation of KL(p || q) for Student-t (as normal-gamma, arXiv:1611.01437),
    summed over the last axis and clipped at 0. Used only for the trace decay (a divergence
    between the outputs before and after an update), never as a loss."""
    var_ratio = (p.scale / q.scale).square()
    t1 = ((p.loc - q.loc) / q.scale).square()
    ddf = (
        q.df * (p.df.log() - q.df.log())
        - 2.0 * (torch.lgamma(0.5 * p.df) - torch.lgamma(0.5 * q.df))
        + (p.df - q.df) * (torch.digamma(0.5 * p.df) - 1.0)
    )
    kl = 0.5 * (var_ratio + t1 - 1.0 - var_ratio.log() + ddf)
    return kl.sum(-1).clamp_min(0.0)


def mixture_ratio(
    h_fb: torch.Tensor, h_ff: torch.Tensor, d: torch.Tensor, beta_t: float
) -> torch.Tensor:
    """w, eq. 28: exp(-H_FB d beta_T) / (exp(-H_FB d beta_T) + exp(-H_FF d beta_T)).

    Written as sigmoid((H_FF - H_FB) d beta_T), the same value without overflow. d is the L2
    distance of the two locations, so similar policies give w ~ 0.5 whatever their entropies.
    """
    return invariant.sigmoid((h_ff - h_fb) * d * beta_t)


def mixture_log_prob(w: torch.Tensor, logp_fb: torch.Tensor, logp_ff: torch.Tensor) -> torch.Tensor:
    """ln pi = ln(w pi_FB + (1 - w) pi_FF) by log-sum-exp (eq. 13)."""
    stacked = torch.stack([torch.log(w) + logp_fb, invariant.log1p(-w) + logp_ff], dim=0)
    return torch.logsumexp(stacked, dim=0)
