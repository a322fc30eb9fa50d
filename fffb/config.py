"""Configuration of the FB/FF method: Table 1 of the paper plus a switch for every open point.

Paper values carry the paper's symbol in the comment. Fields marked ``OPEN`` are choices the paper
leaves unsaid (METHOD.md, "Open"); ``fffb/README.md`` tabulates them with the alternatives.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

__all__ = ["FFFBConfig", "check_reward_scale", "reward_multiplier"]


def check_reward_scale(reward_scale: Any) -> None:
    """``reward_scale`` is a number or ``"1-gamma"``; anything else is a ValueError."""
    if reward_scale != "1-gamma" and not isinstance(reward_scale, int | float):
        raise ValueError(f"reward_scale must be a number or '1-gamma', got {reward_scale!r}")


def reward_multiplier(reward_scale: float | str, gamma: float) -> float:
    """The factor applied to every reward: ``1 - gamma`` for ``"1-gamma"``, else the number."""
    return 1.0 - gamma if reward_scale == "1-gamma" else float(reward_scale)


@dataclass(kw_only=True)
class FFFBConfig:
    """Hyperparameters of :class:`fffb.FFFBAgent` (defaults: Table 1, or a documented choice)."""

    # --- architecture (section 6.1, Fig. 4) -------------------------------------------------
    latent_size: int = 6
    """|Z|: dimension of the latent space z (Table 1)."""
    hidden_sizes: tuple[int, ...] = (100, 100, 100)
    """Every MLP: 3 fully connected layers x 100 units, each Linear -> LayerNorm -> SiLU (Swish)."""
    layer_norm_affine: bool = False
    """OPEN: LayerNorm without learnable gain/bias (as the first author's ``FCNet`` default)."""
    esn_layers: int = 3
    """Deep echo state networks for h^s and h^a: 3 reservoir layers (section 6.1)."""
    esn_units: int = 100
    """... of 100 units each."""
    spectral_radius: float = 0.5
    """rho: spectral radius of every reservoir matrix, set exactly (Table 1)."""
    esn_leak_rate: float = 1.0
    """OPEN: leaky-integrator rate a in x <- (1-a) x + a tanh(...); 1.0 = plain (non-leaky) ESN."""
    esn_input_scaling: float = 1.0
    """OPEN: input (and bias) weights ~ U(-scale, scale), also between reservoir layers."""
    esn_connectivity: float = 1.0
    """OPEN: fraction of non-zero reservoir weights (1.0 = dense, as Gallicchio's deep ESN)."""
    esn_readout: Literal["concat", "last"] = "concat"
    """OPEN: the feature h is the concatenation of all reservoir layers (deep-ESN readout)."""
    action_history_input: Literal["squashed", "raw"] = "squashed"
    """OPEN: h^a is fed tanh(a/2) = the action normalised into [-1, 1] ("squashed") so heavy-tailed
    Student-t draws do not saturate the reservoir; "raw" feeds the unbounded sample a."""

    # --- distributions --------------------------------------------------------------------------
    dof: float | None = None
    """OPEN: Student-t degrees of freedom. None = learned per distribution (one dof shared by the
    dimensions, softplus(.) + dof_min); a float fixes it."""
    dof_min: float = 2.0
    """Lower bound of a learned dof (the first author's Student-t heads use 2)."""
    scale_min: float = 1e-6
    """scale = softplus(.) + scale_min."""
    mc_samples: int = 1
    """OPEN: Monte-Carlo samples for KL(q||p) and H(pi_FB||pi_FF) (eq. 23; "sampling only one")."""

    # --- composition (eq. 13, 28) ---------------------------------------------------------------
    composition: Literal["mixture", "sum"] = "mixture"
    """Ablation ``fffb-sum``: a = a_FB + a_FF instead of the mixture (see FFFBAgent docstring)."""
    beta_T: float = 10.0
    """beta_T: inverse temperature of the mixture ratio w (eq. 28, Table 1)."""
    w_clip: float = 0.0
    """OPEN (study switch): w is clamped to [w_clip, 1 - w_clip]; 0 = eq. 28 as written. Near 0
    the regularizer beta_a w^2 H(FB||FF), the only term that pulls FF toward FB, vanishes, and
    FF dominance becomes absorbing; a floor keeps both components in the mixture."""
    fb_first_episodes: int = 0
    """OPEN (study switch): for the first K training episodes of a run, w is held at 1: the
    composed policy acts with pi_FB, ln pi is pi_FB's, and the regularizer has its full weight
    (w^2 = 1), so FF learns to imitate FB before the mixture ratio decides. The paper's Fig. 5
    has FB dominate first, which independently initialised heads (w ~ 0.2-0.9 at step 0) do
    not guarantee. Held rather than initialising FF to FB's output: it keeps the paper's
    initialisation and acts on the composition only. The reported w is the one used. 0: off."""
    grad_through_w: bool = False
    """OPEN: whether gradients flow through w (paper: heuristic design; default: no)."""
    action_squash: Literal["sigmoid", "tanh", "clip"] = "sigmoid"
    """OPEN: unbounded a -> env bounds. sigmoid: low + (high-low) sigmoid(a) (first author's
    ``act_sim2env``); tanh: mid + half-range tanh(a); clip: clip(a, low, high). Infinite bounds:
    identity."""

    # --- learning signal (eq. 1, 20, 31) ----------------------------------------------------------
    gamma: float = 0.99
    """gamma: discount factor (Table 1)."""
    reward_scale: float | Literal["1-gamma"] = "1-gamma"
    """OPEN: rewards are multiplied by this; "1-gamma" as the first author's ``ac.py``."""
    tau_mode: Literal["fixed", "adaptive"] = "fixed"
    """OPEN: optimality temperature tau. "fixed": tau = ``tau``. "adaptive": tau = tau_scale *
    running RMS of delta (floored at tau_min)."""
    tau: float = 1.0
    """tau for ``tau_mode="fixed"`` (not in Table 1)."""
    tau_scale: float = 1.0
    """adaptive: tau = tau_scale * RMS(delta)."""
    tau_rms_decay: float = 0.99
    """adaptive: EMA decay of delta^2 (bias-corrected)."""
    tau_min: float = 1e-3
    """adaptive: floor of tau."""
    exp_cap: float = 5.0
    """OPEN: delta/tau is clipped to <= exp_cap before exp (exp <= e^5 ~ 148); guards the coef.
    and d-AmsGrad's slowly decaying maximum against one huge value. inf disables."""
    value_loss: Literal["coefficient", "mse"] = "coefficient"
    """eq. 31 (-c(delta) V) or, ablation ``fffb-mse-value``, eq. 2 (0.5 delta^2)."""

    # --- model loss (eq. 21-23, 29) -------------------------------------------------------
    beta_z: float = 1e-2
    """beta_z: weight of KL(q(z|s,h^s) || p(z|h^s)) (Table 1)."""
    beta_a: float = 1e-4
    """beta_a: weight of the regularizer w^2 H(pi_FB||pi_FF) (Table 1; 0 = ``fffb-no-reg``)."""
    regularizer: bool = True
    """False drops the beta_a term entirely (same as beta_a = 0, kept as a readable switch)."""
    eta: float = 1e-4
    """eta: remaining graph of the action in f(z, a) (eq. 29; 1 = ``fffb-full-graph``)."""

    # --- optimisation (section 5.2, 6.1, Table 1) ----------------------------------------------
    lr: float = 3e-4
    """alpha: learning rate (Table 1)."""
    optimizer: Literal["fast", "tlaprop"] = "fast"
    """td-AmsProp: "fast" = fffb.optim.FlatTDAmsProp; "tlaprop" = tmomentum's TLaProp (reference)
    (same math, ~5x slower)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """LaProp's defaults."""
    k_dof: float = 1.0
    """t-momentum's dof scale (TLaProp default)."""
    amsgrad: float = 0.99999
    """OPEN: d-AmsGrad decay of the max of the second moment (first author's ``ac.py`` default)."""
    eps: float = 1e-8
    """LaProp's epsilon."""
    traces: bool = True
    """Adaptive eligibility traces (Kobayashi 2020) on the terms that c(delta) multiplies."""
    lambda_max1: float = 0.5
    """lambda_max^1: fast trace decay (Table 1)."""
    lambda_max2: float = 0.95
    """lambda_max^2: slow (replacing) trace decay (Table 1)."""
    kappa: float = 10.0
    """kappa: decay factor = exp(-kappa * accumulated divergence) (Table 1)."""
    trace_model: bool = True
    """OPEN: the model term -L_model inside L_traj is traced too (it is multiplied by c(delta));
    False traces only V and ln pi, and sends the whole model gradient (c + tau) grad L_model
    directly."""
    target_tau: float = 0.5
    """tau of the t-soft target network of V (Table 1, (tau, nu))."""
    target_nu: float = 4.0
    """nu of the t-soft update (Table 1); inf = plain soft update."""

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if self.latent_size < 1:
            raise ValueError(f"latent_size must be >= 1, got {self.latent_size!r}")
        if not 0.0 < self.esn_leak_rate <= 1.0:
            raise ValueError(f"esn_leak_rate must be in (0, 1], got {self.esn_leak_rate!r}")
        if not 0.0 < self.esn_connectivity <= 1.0:
            raise ValueError(f"esn_connectivity must be in (0, 1], got {self.esn_connectivity!r}")
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {self.eta!r}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma!r}")
        if not 0.0 <= self.w_clip < 0.5:
            raise ValueError(f"w_clip must be in [0, 0.5), got {self.w_clip!r}")
        if not isinstance(self.fb_first_episodes, int) or self.fb_first_episodes < 0:
            raise ValueError(
                f"fb_first_episodes must be a non-negative integer, got {self.fb_first_episodes!r}"
            )
        if self.mc_samples < 1:
            raise ValueError(f"mc_samples must be >= 1, got {self.mc_samples!r}")
        if not 0.0 < self.target_tau <= 1.0:
            raise ValueError(f"target_tau must be in (0, 1], got {self.target_tau!r}")
        if not (self.target_nu > 0.0):
            raise ValueError(f"target_nu must be > 0, got {self.target_nu!r}")
        if self.tau <= 0.0 or self.tau_min <= 0.0:
            raise ValueError(f"tau and tau_min must be > 0, got {self.tau!r}, {self.tau_min!r}")
        if self.dof is not None and self.dof <= 0.0:
            raise ValueError(f"dof must be > 0 or None, got {self.dof!r}")
        choices = {
            "composition": ("mixture", "sum"),
            "tau_mode": ("fixed", "adaptive"),
            "value_loss": ("coefficient", "mse"),
            "optimizer": ("fast", "tlaprop"),
            "action_squash": ("sigmoid", "tanh", "clip"),
            "esn_readout": ("concat", "last"),
            "action_history_input": ("squashed", "raw"),
        }
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise ValueError(f"{name} must be one of {valid}, got {getattr(self, name)!r}")
        check_reward_scale(self.reward_scale)

    @property
    def reward_multiplier(self) -> float:
        """The factor applied to every reward (resolves ``"1-gamma"``)."""
        return reward_multiplier(self.reward_scale, self.gamma)

    @property
    def cap(self) -> float:
        return math.inf if self.exp_cap is None else float(self.exp_cap)

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in dataclasses.fields(cls)]

    def replace(self, **overrides: Any) -> FFFBConfig:
        """A copy with ``overrides``; an unknown field raises ValueError listing the valid ones."""
        unknown = sorted(set(overrides) - set(self.field_names()))
        if unknown:
            raise ValueError(f"unknown FFFBConfig field(s) {unknown}; valid: {self.field_names()}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
