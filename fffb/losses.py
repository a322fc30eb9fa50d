"""The learning signal and the losses (eq. 1, 2, 20-24, 29, 31, 32) as small pure functions.

Notation: delta is the TD error (eq. 1, no gradient), c(delta) = tau (exp(delta / tau) - 1) the
coefficient of eq. 20/24/31, tau the optimality temperature (eq. 4, not the t-soft rate).
"""

from __future__ import annotations

import math

import torch

from fffb.invariant import scalar_pow

__all__ = [
    "BatchedTemperature",
    "OptimalityTemperature",
    "coefficient",
    "graph_cut",
    "model_loss",
    "total_loss",
    "traj_loss",
    "value_loss",
]


def coefficient(delta: torch.Tensor, tau: float, cap: float = math.inf) -> torch.Tensor:
    """c(delta) = tau (exp(delta / tau) - 1) (eq. 20/24/31): c(0) = 0, c'(0) = 1, c -> -tau as
    delta -> -inf. ``cap`` clips delta / tau from above before the exponential (OPEN point)."""
    x = delta / tau
    if math.isfinite(cap):
        x = x.clamp(max=cap)
    return tau * torch.expm1(x)


def graph_cut(a: torch.Tensor, eta: float) -> torch.Tensor:
    """eq. 29: a <- eta a + (1 - eta) stopgrad(a): the value is a, the gradient is scaled by eta.

    Written stopgrad(a) + eta (a - stopgrad(a)): the same value and gradient, but the value is
    exactly a (the paper's form rounds in float32)."""
    return a.detach() + eta * (a - a.detach())


def model_loss(
    nll_obs: torch.Tensor,
    kl_z: torch.Tensor,
    cross_entropy: torch.Tensor,
    w: torch.Tensor,
    beta_z: float,
    beta_a: float,
) -> torch.Tensor:
    """eq. 23: L_model = -ln p(s'|z') + beta_z KL(q || p) + beta_a w^2 H(pi_FB || pi_FF)."""
    return nll_obs + beta_z * kl_z + beta_a * w.square() * cross_entropy


def traj_loss(coef: torch.Tensor, loss_model: torch.Tensor, log_pi: torch.Tensor) -> torch.Tensor:
    """eq. 24: L_traj = -c(delta) (-L_model + ln pi)."""
    return -coef * (-loss_model + log_pi)


def value_loss(
    coef: torch.Tensor, value: torch.Tensor, delta: torch.Tensor, kind: str = "coefficient"
) -> torch.Tensor:
    """eq. 31: L_value = -c(delta) V(s); ablation "mse" (eq. 2): 0.5 delta^2, i.e. a loss whose
    gradient is -delta grad V(s) (delta = target - V(s) with the target held fixed)."""
    if kind == "mse":
        return 0.5 * (delta.detach() + value.detach() - value).square()
    return -coef * value


def total_loss(
    coef: torch.Tensor,
    tau: float,
    loss_model: torch.Tensor,
    log_pi: torch.Tensor,
    value: torch.Tensor,
    delta: torch.Tensor,
    value_kind: str = "coefficient",
) -> torch.Tensor:
    """eq. 32: L_all = L_traj + L_value + tau L_model.

    The model's total weight is c(delta) + tau = tau exp(delta / tau) > 0; the policy's is c(delta),
    with the sign of delta. (The agent applies the same gradient through eligibility traces; this
    function is the trace-free reference.)
    """
    return (
        traj_loss(coef, loss_model, log_pi)
        + value_loss(coef, value, delta, value_kind)
        + tau * loss_model
    )


class OptimalityTemperature:
    """tau (eq. 4; OPEN): fixed, or adaptive = scale * running RMS of delta (floored at ``floor``).

    The adaptive RMS is an exponential moving average of delta^2 with bias correction, updated
    *after* tau is read for the current step (so the current delta is judged by past ones).
    """

    def __init__(self, mode: str, tau: float, scale: float, decay: float, floor: float) -> None:
        self.mode, self.tau0, self.scale, self.decay, self.floor = mode, tau, scale, decay, floor
        self.mean_sq = 0.0
        self.count = 0

    @property
    def value(self) -> float:
        if self.mode == "fixed" or self.count == 0:
            return self.tau0 if self.mode == "fixed" else max(self.floor, self.tau0)
        rms = math.sqrt(self.mean_sq / (1.0 - self.decay**self.count))
        return max(self.floor, self.scale * rms)

    def update(self, delta: float) -> None:
        if self.mode == "adaptive":
            self.mean_sq = self.decay * self.mean_sq + (1.0 - self.decay) * delta * delta
            self.count += 1

    def state_dict(self) -> dict:
        return {"mean_sq": self.mean_sq, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean_sq, self.count = float(state["mean_sq"]), int(state["count"])


class BatchedTemperature:
    """:class:`OptimalityTemperature` for N seeds at once: running RMS of delta per seed (float64
    [N], as the scalar version's Python floats), never pooled across seeds."""

    def __init__(
        self, n: int, mode: str, tau: float, scale: float, decay: float, floor: float,
        device: torch.device | str = "cpu",
    ) -> None:  # fmt: skip
        self.mode, self.tau0, self.scale, self.decay, self.floor = mode, tau, scale, decay, floor
        self.mean_sq = torch.zeros(n, dtype=torch.float64, device=device)
        self.count = torch.zeros(n, dtype=torch.int64, device=device)

    STATE = ("mean_sq", "count")

    @property
    def value(self) -> torch.Tensor:
        """tau per seed, float64 [N]."""
        n = self.mean_sq.shape[0]
        if self.mode == "fixed":
            return torch.full((n,), float(self.tau0), dtype=torch.float64,
                              device=self.mean_sq.device)  # fmt: skip
        rms = torch.sqrt(self.mean_sq / (1.0 - scalar_pow(self.decay, self.count)))
        tau = (self.scale * rms).clamp_min(self.floor)
        return torch.where(self.count == 0, max(self.floor, self.tau0), tau)

    def update(self, delta: torch.Tensor) -> None:
        if self.mode == "adaptive":
            d = delta.double()
            self.mean_sq.mul_(self.decay).add_((1.0 - self.decay) * d * d)
            self.count += 1

    def state_dict(self) -> dict:
        return {k: getattr(self, k).clone() for k in self.STATE}

    def load_state_dict(self, state: dict) -> None:
        for k in self.STATE:
            getattr(self, k).copy_(state[k])
