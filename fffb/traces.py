"""Adaptive eligibility traces (Kobayashi 2020) and the t-soft target update (Kobayashi & Ilboudo
2021), both on flat buffers.

How the traces combine with c(delta) (METHOD.md calls it open; derivation)
-----------------------------------------------------------------------------
Rewrite eq. 32 by collecting what the coefficient multiplies (eq. 24, 31):

    L_all = c(delta_t) * [ -(V(s_t) + ln pi_t - L_model,t) ] + tau * L_model,t

so grad L_all = -c(delta_t) g_t + tau grad L_model,t with g_t = grad (V + ln pi - L_model)_t.
The first part has the shape of the actor-critic update -delta_t grad(V + ln pi) (eq. 2-3, with
the coefficient in place of delta). TD(lambda)'s backward view credits the current TD error to past
gradients through a trace e_t = gamma lambda e_{t-1} + g_t and steps along -delta_t e_t; we keep
that view and replace delta_t by c(delta_t) -- the coefficient is what plays the role of the TD
error in this method (c ~ delta for |delta| << tau, so it reduces to TD(lambda) there). The
tau L_model term is an ordinary per-step likelihood loss, not credited by a TD error, so it is
not traced:

    grad_t = -c(delta_t) e2_t + tau grad L_model,t            (the value net uses delta for "mse")

The adaptive, multiple time-scale traces of Kobayashi (2020), as in the first author's ``ac.py``:

    D     <- D + div_t ;  decay = exp(-kappa D) ;  D <- D decay
    e1    <- gamma lambda1 decay e1 + g_t                      (fast, accumulating)
    e2    <- gamma lambda2 decay e2 ;  e2[i] <- e1[i] where (e1 - e2)[i] sign(e1[i]) >= 0

div_t measures how much the last update changed the outputs at the current state (here
w KL(pi_FB || pi_FB_old) + (1 - w) KL(pi_FF || pi_FF_old) + 0.5 (V - V_old)^2: the first two bound
the KL of the two mixtures with weight w by convexity). Traces are zeroed at episode start, and
right after a reset e2 = g_t, so the first step is exactly the trace-free gradient.
"""

from __future__ import annotations

import math

import torch

__all__ = ["AdaptiveTraces", "BatchedTSoft", "BatchedTraces", "TSoftTarget"]


class BatchedTraces:
    """e1 / e2 over seed-batched flat gradients [N, P]; the divergence accumulator D is per seed
    (float64, as the scalar version's Python float). See the module docstring."""

    def __init__(
        self, n: int, numel: int, gamma: float, lambda1: float, lambda2: float, kappa: float,
        device: torch.device | str = "cpu",
    ) -> None:  # fmt: skip
        self.gamma, self.lambda1, self.lambda2, self.kappa = gamma, lambda1, lambda2, kappa
        self.e1 = torch.zeros(n, numel, device=device)
        self.e2 = torch.zeros(n, numel, device=device)
        self.divergence = torch.zeros(n, dtype=torch.float64, device=device)

    STATE = ("e1", "e2", "divergence")

    def reset(self, index: torch.Tensor | slice = slice(None)) -> None:
        self.e1[index] = 0.0
        self.e2[index] = 0.0
        self.divergence[index] = 0.0

    def decay(self, div: torch.Tensor) -> torch.Tensor:
        """Accumulate per-seed divergences [N] and return the decay factors exp(-kappa D) [N]."""
        self.divergence += div.detach().double().clamp_min(0.0)  # a statistic: never a graph
        factor = torch.exp(-self.kappa * self.divergence)
        self.divergence *= factor
        return factor

    @torch.no_grad()
    def update(self, g: torch.Tensor, decay: torch.Tensor) -> torch.Tensor:
        """Fold in g_t [N, P] with per-seed decays [N]; return e2 (the trace to multiply by c)."""
        self.e1.mul_((self.gamma * self.lambda1 * decay).float()[:, None]).add_(g)
        self.e2.mul_((self.gamma * self.lambda2 * decay).float()[:, None])
        # replace where e1 reaches beyond e2 in e1's direction: with s = sign(e1),
        # e2 <- s max(s e2, |e1|) (equals torch.where((e1 - e2) s >= 0, e1, e2), ~3x faster)
        s = torch.sign(self.e1)
        torch.maximum(self.e2.mul_(s), self.e1.abs(), out=self.e2)
        self.e2.mul_(s)
        return self.e2

    def state_dict(self) -> dict:
        return {k: getattr(self, k).detach().clone() for k in self.STATE}

    def load_state_dict(self, state: dict) -> None:
        for k in self.STATE:  # detached: a saved graph must not join this state
            getattr(self, k).copy_(state[k].detach())


class AdaptiveTraces:
    """e1 / e2 over a flat gradient of ``numel`` elements: the N = 1 case of
    :class:`BatchedTraces` (1-D tensors, Python float divergence and decay)."""

    def __init__(self, numel: int, gamma: float, lambda1: float, lambda2: float, kappa: float):
        self.batched = BatchedTraces(1, numel, gamma, lambda1, lambda2, kappa)
        self.e1, self.e2 = self.batched.e1[0], self.batched.e2[0]

    @property
    def divergence(self) -> float:
        return float(self.batched.divergence[0])

    def reset(self) -> None:
        self.batched.reset()

    def decay(self, div: float) -> float:
        return float(self.batched.decay(torch.tensor([float(div)], dtype=torch.float64))[0])

    def update(self, g: torch.Tensor, decay: float) -> torch.Tensor:
        decay_t = torch.tensor([float(decay)], dtype=torch.float64)
        return self.batched.update(g.reshape(1, -1), decay_t)[0]

    def state_dict(self) -> dict:
        return {"e1": self.e1.clone(), "e2": self.e2.clone(), "divergence": self.divergence}

    def load_state_dict(self, state: dict) -> None:
        self.e1.copy_(state["e1"])
        self.e2.copy_(state["e2"])
        self.batched.divergence.fill_(float(state["divergence"]))


class BatchedTSoft:
    """t-soft update of target rows ``target`` [N, Pv] toward ``source`` [N, Pv] (see
    :class:`TSoftTarget`); the per-tensor statistics are per seed (``layout`` segments)."""

    def __init__(self, source, target, layout, tau: float, nu: float, eps: float = 1e-8) -> None:
        from fffb.optim import SegmentLayout

        self.source, self.target = source, target
        self.layout: SegmentLayout = layout
        self.tau, self.nu, self.eps = tau, nu, eps
        n = source.shape[0]
        device = source.device
        self.weight_sum = torch.full((n, len(layout.numels)), (1.0 - tau) / tau, device=device)
        self.sigma2 = torch.full((n, layout.numel), eps, device=device)
        self.counts = torch.tensor(layout.numels, dtype=torch.float32, device=device)

    STATE = ("weight_sum", "sigma2")

    @torch.no_grad()
    def update(self) -> None:
        theta, theta_bar = self.source, self.target
        diff = theta - theta_bar
        if math.isinf(self.nu):
            theta_bar.add_(diff, alpha=self.tau)
            return
        delta_sq = diff * diff
        ratio = delta_sq / (self.sigma2 + self.eps)
        mean_ratio = self.layout.segment_sum(ratio) / self.counts
        w = (self.nu + 1.0) / (self.nu + mean_ratio)
        rate = w / (self.weight_sum + w)
        theta_bar.add_(self.layout.mul_(diff, rate))
        self.layout.mul_(delta_sq, w)
        self.sigma2.mul_(1.0 - self.tau).add_(delta_sq, alpha=self.tau)
        self.weight_sum.add_(w).mul_(1.0 - self.tau)

    def state_dict(self) -> dict:
        return {k: getattr(self, k).detach().clone() for k in self.STATE}

    def load_state_dict(self, state: dict) -> None:
        for k in self.STATE:  # detached: a saved graph must not join this state
            getattr(self, k).copy_(state[k].detach())


class TSoftTarget:
    """t-soft update of a target copy (Kobayashi & Ilboudo 2021), per parameter tensor.

    The soft update theta_bar <- (1 - tau) theta_bar + tau theta is an exponential moving average,
    the maximum-likelihood mean of a normal model; t-soft takes the Student-t model instead. Per
    tensor k with D_k elements, Delta = (theta - theta_bar)^2 and a running scale sigma^2 (per
    element):

        w_k     = (nu + 1) / (nu + mean_k(Delta / sigma^2))     Student-t weight of this update
        tau_k   = w_k / (W_k + w_k)                             W_0 = (1 - tau) / tau
        theta_bar <- theta_bar + tau_k (theta - theta_bar)
        sigma^2  <- (1 - tau) sigma^2 + tau w_k Delta          (EM step of the t scale)
        W_k      <- (1 - tau) (W_k + w_k)

    With nu -> inf, w = 1 and W stays (1 - tau) / tau, so tau_k = tau: the plain soft update. The
    per-tensor statistic mirrors t-momentum (tmomentum) and is an interpretation (OPEN in detail).
    """

    def __init__(self, source, target, tau: float, nu: float, eps: float = 1e-8) -> None:
        from fffb.optim import SegmentLayout

        self.source, self.target = source, target  # FlatParams (N = 1 of BatchedTSoft)
        self.batched = BatchedTSoft(
            source.flat.view(1, -1), target.flat.view(1, -1), SegmentLayout(source.numels),
            tau, nu, eps,
        )  # fmt: skip

    def update(self) -> None:
        self.batched.update()

    def state_dict(self) -> dict:
        return {"weight_sum": self.batched.weight_sum[0].clone(),
                "sigma2": self.batched.sigma2[0].clone()}  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.batched.weight_sum[0].copy_(state["weight_sum"])
        self.batched.sigma2[0].copy_(state["sigma2"])
