"""Networks of Fig. 4: MLPs (LayerNorm + SiLU), Student-t heads, deep echo state networks, the
value net V(s), the dynamics f(z, a) and the bundle of all parts (:class:`FFFBNetworks`).

Every random initial value comes from an explicit ``torch.Generator``: modules are built inside
``torch.random.fork_rng`` (so the default initialisation leaves the global RNG untouched) and then
re-initialised from the generator with PyTorch's default Linear scheme.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from fffb import invariant
from fffb.config import FFFBConfig
from fffb.distributions import student_t

__all__ = [
    "MLP",
    "DeepESN",
    "Dynamics",
    "FFFBNetworks",
    "StudentTHead",
    "ValueNet",
    "batched_esn_step",
    "batched_linear",
    "batched_mlp",
    "init_linear_",
]


def init_linear_(module: nn.Module, generator: torch.Generator) -> None:
    """Re-initialise every nn.Linear in ``module`` like PyTorch's default, from ``generator``."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5.0), generator=generator)
            bound = 1.0 / math.sqrt(m.in_features)
            nn.init.uniform_(m.bias, -bound, bound, generator=generator)


class SiLU(nn.Module):
    """x sigmoid(x) (Swish), batch-invariant (:func:`fffb.invariant.silu`)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return invariant.silu(x)


class MLP(nn.Module):
    """in -> [Linear -> LayerNorm -> SiLU] x len(hidden) -> features (section 6.1)."""

    def __init__(self, in_size: int, hidden: Sequence[int], affine: bool = False) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        size = in_size
        for h in hidden:
            layers += [nn.Linear(size, h), nn.LayerNorm(h, elementwise_affine=affine), SiLU()]
            size = h
        self.body = nn.Sequential(*layers)
        self.out_size = size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class StudentTHead(nn.Module):
    """MLP features -> diagonal Student-t (loc, scale = softplus + min, dof learned or fixed).

    One dof per distribution, shared by its dimensions (softplus(.) + dof_min), unless ``dof``
    fixes it.
    """

    def __init__(
        self,
        in_size: int,
        out_size: int,
        hidden: Sequence[int],
        *,
        affine: bool = False,
        dof: float | None = None,
        dof_min: float = 2.0,
        scale_min: float = 1e-6,
    ) -> None:
        super().__init__()
        self.body = MLP(in_size, hidden, affine)
        self.out_size = out_size
        self.learn_dof = dof is None
        self.head = nn.Linear(self.body.out_size, 2 * out_size + (1 if self.learn_dof else 0))
        self.dof_min = dof_min
        self.scale_min = scale_min
        self.register_buffer("fixed_dof", torch.tensor(0.0 if dof is None else float(dof)))

    def forward(self, x: torch.Tensor):
        out = self.head(self.body(x))
        n = self.out_size
        loc = out[..., :n]
        scale = invariant.softplus(out[..., n : 2 * n]) + self.scale_min
        if self.learn_dof:
            df = invariant.softplus(out[..., 2 * n :]) + self.dof_min
        else:
            df = self.fixed_dof.expand((*loc.shape[:-1], 1))
        return student_t(df, loc, scale)


class DeepESN(nn.Module):
    """Deep echo state network (Gallicchio et al. 2018): a stack of fixed leaky tanh reservoirs.

    Layer l: x_l <- (1 - a) x_l + a tanh(W_in_l u_l + W_l x_l + b_l), u_1 = input, u_l = x_{l-1}
    (the new state of the layer below). W_l ~ U(-1, 1) (masked to ``connectivity``) rescaled so its
    spectral radius is exactly ``rho``; W_in_l, b_l ~ U(-input_scaling, input_scaling). Nothing is
    trained: all weights are buffers. Output: all layer states concatenated ("concat") or the last.
    """

    def __init__(
        self,
        in_size: int,
        units: int,
        layers: int,
        *,
        rho: float,
        generator: torch.Generator,
        leak_rate: float = 1.0,
        input_scaling: float = 1.0,
        connectivity: float = 1.0,
        readout: str = "concat",
    ) -> None:
        super().__init__()
        self.units, self.layers, self.leak_rate, self.readout = units, layers, leak_rate, readout
        self.out_size = units * layers if readout == "concat" else units
        for i in range(layers):
            n_in = in_size if i == 0 else units
            w_in = (2.0 * torch.rand(units, n_in, generator=generator) - 1.0) * input_scaling
            bias = (2.0 * torch.rand(units, generator=generator) - 1.0) * input_scaling
            w = 2.0 * torch.rand(units, units, generator=generator) - 1.0
            if connectivity < 1.0:
                w = w * (torch.rand(units, units, generator=generator) < connectivity)
            radius = torch.linalg.eigvals(w.double()).abs().max().item()
            w = (w.double() * (rho / radius)).float()
            # transposed so that a row vector of states multiplies from the left
            self.register_buffer(f"w_in{i}", w_in.t().contiguous())
            self.register_buffer(f"w{i}", w.t().contiguous())
            self.register_buffer(f"b{i}", bias)

    def initial_state(self, batch: int = 1) -> torch.Tensor:
        return torch.zeros(batch, self.units * self.layers)

    def step(self, state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One time step. ``state``: (B, units * layers), ``u``: (B, in_size) -> new state."""
        new = []
        a = self.leak_rate
        for i in range(self.layers):
            x = state[:, i * self.units : (i + 1) * self.units]
            pre = torch.addmm(getattr(self, f"b{i}"), u, getattr(self, f"w_in{i}"))
            pre = pre.addmm_(x, getattr(self, f"w{i}"))
            x = torch.tanh(pre) if a == 1.0 else torch.lerp(x, torch.tanh(pre), a)
            new.append(x)
            u = x
        return torch.cat(new, dim=-1)

    def features(self, state: torch.Tensor) -> torch.Tensor:
        """h: the readout of a state."""
        return state if self.readout == "concat" else state[:, -self.units :]

    def reservoir(self, i: int) -> torch.Tensor:
        """W_i in the column-vector convention (x <- W x), for checks."""
        return getattr(self, f"w{i}").t()


# ---------------------------------------------------------------- seed-batched forward passes
# The batched agent (fffb.method.BatchedFFFB) keeps every parameter with a leading seed
# dimension N (weights [N, out, in]) and runs all seeds' copies of a part with one bmm per layer.
# Inputs are [N, B, features]; LayerNorm normalises over the last dimension only, so seeds never
# mix.


def _small(x: torch.Tensor, out: int) -> bool:
    """Whether x [N, B, in] times an [in, out] matrix per seed is a product of fewer than 400
    multiply-adds, which bmm computes with its own naive loop (see :func:`_baddbmm`)."""
    _, b, i = x.shape
    return i * b * out < 400


def _rows(bias: torch.Tensor) -> torch.Tensor:
    """A bias [N, out] as [N, 1, out] (one [N, B, out] as it is), broadcast over x's rows."""
    return bias.unsqueeze(1) if bias.dim() == 2 else bias


def _baddbmm(bias: torch.Tensor, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """bias [N, out] (or [N, B, out]) + x [N, B, in] @ w [N, in, out], summed exactly as
    ``torch.addmm`` per seed.

    bmm computes products of fewer than 400 multiply-adds with its own naive loop (another
    summation order than addmm's BLAS call); those few small products are done seed by seed
    with addmm, so a batched seed reproduces a single-seed run bit for bit. Larger ones are one
    baddbmm, which calls the same BLAS routine per seed as addmm."""
    if _small(x, w.shape[2]):
        return torch.stack([torch.addmm(bias[k], x[k], w[k]) for k in range(x.shape[0])])
    return torch.baddbmm(_rows(bias), x, w)


class _Linear(torch.autograd.Function):
    """``torch.baddbmm(bias, x, weight^T)`` with the weight's gradient formed in the weight's
    own layout.

    Autograd's formula for baddbmm gives the gradient of ``weight^T`` as x^T @ g, [N, in, out],
    so the weight's gradient is its transposed view, and copying it into the flat gradient
    buffer (fffb.method) is a transposing copy (~0.25 ms per 100 x 100 layer at N = 30). Here it
    is g^T @ x, [N, out, in], contiguous. With mc_samples = 1 every entry is a single product
    (B = 1, or B = 2 with a second row that carries no gradient: the value and policy heads at
    s', detached), so the two are equal bit for bit (tests/test_invariant.py); with two rows that
    both carry gradient (mc_samples >= 2) BLAS may round the two-term sums otherwise than
    autograd's product does. The input's and the bias's gradients are autograd's own
    expressions (g @ weight; g, summed over a broadcast bias's rows by autograd as for
    baddbmm)."""

    @staticmethod
    def forward(ctx, bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        # the ctx-first form: a separate setup_context costs a signature binding per call
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias, x, weight.transpose(1, 2))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        need_bias, need_x, need_w = ctx.needs_input_grad
        grad_x = grad.bmm(weight) if need_x else None
        grad_w = grad.transpose(1, 2).bmm(x) if need_w else None
        return (grad if need_bias else None), grad_x, grad_w


def batched_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """x [N, B, in], weight [N, out, in], bias [N, out] -> [N, B, out] (:func:`_baddbmm`'s
    sums; the weight's gradient in its own layout, :class:`_Linear`)."""
    if _small(x, weight.shape[1]):
        return _baddbmm(bias, x, weight.transpose(1, 2))
    return _Linear.apply(_rows(bias), x, weight)


def batched_mlp(x: torch.Tensor, layers) -> torch.Tensor:
    """[Linear -> LayerNorm -> SiLU] per layer; ``layers``: (weight, bias, ln_gain, ln_bias),
    the LayerNorm terms None without affine."""
    for weight, bias, gain, shift in layers:
        x = F.layer_norm(batched_linear(x, weight, bias), (weight.shape[1],))
        if gain is not None:
            x = torch.addcmul(shift.unsqueeze(1), x, gain.unsqueeze(1))
        x = invariant.silu(x)
    return x


def batched_esn_step(
    state: torch.Tensor, u: torch.Tensor, layers, units: int, leak_rate: float
) -> torch.Tensor:
    """One DeepESN step for all seeds: state [N, B, units * layers], u [N, B, in];
    ``layers``: (w_in [N, in, units], w [N, units, units], b [N, units]) (transposed weights)."""
    new = []
    for i, (w_in, w, b) in enumerate(layers):
        x = state[..., i * units : (i + 1) * units]
        pre = _baddbmm(_baddbmm(b, u, w_in), x, w)
        x = torch.tanh(pre) if leak_rate == 1.0 else torch.lerp(x, torch.tanh(pre), leak_rate)
        new.append(x)
        u = x
    return torch.cat(new, dim=-1)


class ValueNet(nn.Module):
    """V(s): MLP -> scalar."""

    def __init__(self, obs_size: int, cfg: FFFBConfig) -> None:
        super().__init__()
        self.body = MLP(obs_size, cfg.hidden_sizes, cfg.layer_norm_affine)
        self.head = nn.Linear(self.body.out_size, 1)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(s)).squeeze(-1)


class Dynamics(nn.Module):
    """f(z, a) -> z' (deterministic)."""

    def __init__(self, latent: int, act_size: int, cfg: FFFBConfig) -> None:
        super().__init__()
        self.body = MLP(latent + act_size, cfg.hidden_sizes, cfg.layer_norm_affine)
        self.head = nn.Linear(self.body.out_size, latent)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.head(self.body(torch.cat([z, a], dim=-1)))


class FFFBNetworks(nn.Module):
    """All parts of Fig. 4. ``value`` comes first so its parameters lead the flat buffer."""

    def __init__(self, obs_size: int, act_size: int, cfg: FFFBConfig, gen: torch.Generator):
        super().__init__()
        esn = dict(
            rho=cfg.spectral_radius, generator=gen, leak_rate=cfg.esn_leak_rate,
            input_scaling=cfg.esn_input_scaling, connectivity=cfg.esn_connectivity,
            readout=cfg.esn_readout,
        )  # fmt: skip
        self.esn_s = DeepESN(obs_size, cfg.esn_units, cfg.esn_layers, **esn)  # h^s
        self.esn_a = DeepESN(act_size, cfg.esn_units, cfg.esn_layers, **esn)  # h^a
        hs, ha, z = self.esn_s.out_size, self.esn_a.out_size, cfg.latent_size
        head = dict(
            hidden=cfg.hidden_sizes, affine=cfg.layer_norm_affine, dof=cfg.dof,
            dof_min=cfg.dof_min, scale_min=cfg.scale_min,
        )  # fmt: skip
        self.value = ValueNet(obs_size, cfg)  # V(s)
        self.fb = StudentTHead(obs_size, act_size, **head)  # pi_FB(a|s)
        self.ff = StudentTHead(ha, act_size, **head)  # pi_FF(a|h^a)
        self.encoder = StudentTHead(obs_size + hs, z, **head)  # q(z|s,h^s)
        self.prior = StudentTHead(hs, z, **head)  # p(z|h^s)
        self.dynamics = Dynamics(z, act_size, cfg)  # f(z,a)
        self.decoder = StudentTHead(z, obs_size, **head)  # p(s'|z')
        init_linear_(self, gen)
