"""Configurations of the baselines: one keyword-only dataclass per family.

The shared defaults are *read from* :class:`fffb.FFFBConfig` (Table 1 and the method's choices),
not restated, so a baseline differs from the method only where its own fields say so:

- :class:`ActorCriticConfig`: the "traditional RL" of section 2.1 (``actor-critic``);
- :class:`TimeAugmentedConfig`: the same plus the normalised elapsed time as an input
  (``time-augmented``); it adds the episode limit T_max;
- :class:`LSTMConfig`: the recurrent actor-critic (``lstm``); it adds the LSTM and its truncated
  backpropagation-through-time window.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from fffb import FFFBConfig
from fffb.config import check_reward_scale, reward_multiplier

__all__ = ["ActorCriticConfig", "LSTMConfig", "TimeAugmentedConfig"]

_M = FFFBConfig()  # the method's defaults: the single place where paper values live


@dataclass(kw_only=True)
class ActorCriticConfig:
    """Online actor-critic (eq. 1-3) with the method's networks, optimiser, traces and target."""

    # --- networks (same sizes as the method's pi_FB and V) -------------------------------
    hidden_sizes: tuple[int, ...] = _M.hidden_sizes
    """Policy and value MLPs: Linear -> LayerNorm -> SiLU x 3 x 100 (the method's)."""
    layer_norm_affine: bool = _M.layer_norm_affine
    """LayerNorm without gain/bias (the method's choice)."""
    dof: float | None = _M.dof
    """Student-t dof of pi(a|s): None = learned (softplus + dof_min), as the method's heads."""
    dof_min: float = _M.dof_min
    """Lower bound of a learned dof."""
    scale_min: float = _M.scale_min
    """scale = softplus(.) + scale_min."""
    action_squash: Literal["sigmoid", "tanh", "clip"] = _M.action_squash
    """Unbounded Student-t draw -> env bounds; the method's default (sigmoid, ``act_sim2env``)."""

    # --- learning signal (eq. 1-3) --------------------------------------------------------
    gamma: float = _M.gamma
    """gamma: discount factor (Table 1)."""
    reward_scale: float | Literal["1-gamma"] = _M.reward_scale
    """Rewards are multiplied by this; the method's default "1-gamma" (V near [0, 1])."""

    # --- optimisation (the method's td-AmsProp, traces, t-soft target) ----------------------
    lr: float = _M.lr
    """alpha: learning rate (Table 1)."""
    optimizer: Literal["fast", "tlaprop"] = _M.optimizer
    """td-AmsProp implementation (fffb.optim.make_optimizer)."""
    betas: tuple[float, float] = _M.betas
    """LaProp's betas."""
    k_dof: float = _M.k_dof
    """t-momentum's dof scale."""
    amsgrad: float = _M.amsgrad
    """d-AmsGrad decay."""
    eps: float = _M.eps
    """LaProp's epsilon."""
    traces: bool = _M.traces
    """Adaptive eligibility traces on grad(V + ln pi) (TD(lambda) actor-critic); False: eq. 2-3
    applied per step."""
    lambda_max1: float = _M.lambda_max1
    """lambda_max^1: fast trace decay (Table 1)."""
    lambda_max2: float = _M.lambda_max2
    """lambda_max^2: slow (replacing) trace decay (Table 1)."""
    kappa: float = _M.kappa
    """kappa: trace decay = exp(-kappa * accumulated divergence) (Table 1)."""
    target_tau: float = _M.target_tau
    """tau of the t-soft target network of V (Table 1)."""
    target_nu: float = _M.target_nu
    """nu of the t-soft update (Table 1); inf = plain soft update."""

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma!r}")
        if not 0.0 < self.target_tau <= 1.0:
            raise ValueError(f"target_tau must be in (0, 1], got {self.target_tau!r}")
        if not self.target_nu > 0.0:
            raise ValueError(f"target_nu must be > 0, got {self.target_nu!r}")
        if self.dof is not None and self.dof <= 0.0:
            raise ValueError(f"dof must be > 0 or None, got {self.dof!r}")
        if self.action_squash not in ("sigmoid", "tanh", "clip"):
            raise ValueError(
                f"action_squash must be one of ('sigmoid', 'tanh', 'clip'), "
                f"got {self.action_squash!r}"
            )
        if self.optimizer not in ("fast", "tlaprop"):
            raise ValueError(f"optimizer must be 'fast' or 'tlaprop', got {self.optimizer!r}")
        check_reward_scale(self.reward_scale)

    @property
    def reward_multiplier(self) -> float:
        """The factor applied to every reward (resolves ``"1-gamma"``)."""
        return reward_multiplier(self.reward_scale, self.gamma)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(kw_only=True)
class TimeAugmentedConfig(ActorCriticConfig):
    """The actor-critic with t / T_max appended to the state (Musial et al. 2007 style)."""

    max_episode_steps: int | None = None
    """T_max: the task's episode limit (the trainer passes it); required, so that t / T_max
    runs over [0, 1] in every episode."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_episode_steps is None:
            raise ValueError(
                "time-augmented needs max_episode_steps (the task's episode limit, T_max): "
                "build it with protocols.methods.make(..., task=NAME), which passes the task's "
                "limit, or give max_episode_steps=..."
            )
        if not isinstance(self.max_episode_steps, int) or self.max_episode_steps < 1:
            raise ValueError(
                f"max_episode_steps must be a positive integer, got {self.max_episode_steps!r}"
            )


@dataclass(kw_only=True)
class LSTMConfig(ActorCriticConfig):
    """Recurrent actor-critic: an LSTM over (s_t, previous action) feeding the policy and V."""

    lstm_units: int = 100
    """Hidden (and cell) size of the one-layer LSTM (= the method's layer width)."""
    window: int = 16
    """K, the truncated-BPTT window: every update re-runs the LSTM, with gradients, over the last
    K inputs from the (detached) state stored when the oldest of them was acted on."""
    action_input: Literal["squashed", "raw", "none"] = "squashed"
    """Previous action fed to the LSTM: tanh(a/2) of the unbounded draw (as the method's h^a),
    the raw draw, or nothing."""
    shared_lstm: bool = True
    """True: one LSTM trunk for pi and V; False: V has its own LSTM (as sb3-contrib's
    RecurrentPPO default), so value updates do not move the policy's features (on cart-pole
    seed 0 both learned to balance and then collapsed; see baselines/README.md)."""
    skip_obs: bool = True
    """The heads see [s_t, h_t] (True) or h_t only (False)."""
    lstm_lr_scale: float = 0.01
    """The LSTM's learning rate is lr * this (the heads keep lr). The trunk feeds both heads in
    every state and, through the window, at K steps at once; at the full lr its updates ran away
    once the policy had sharpened, and at lr * 0.1 (the default until 2026-12-16) 2 of 3
    cart-pole seeds still collapsed after balancing; at lr * 0.01 all 3 ended balanced at episode
    300 (baselines/README.md). 1.0: one lr for all."""
    forget_bias: float = 1.0
    """Added to the LSTM's forget-gate bias at initialisation (Gers et al. 2000; Jozefowicz et al.
    2015), so memory is kept by default."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lstm_units < 1:
            raise ValueError(f"lstm_units must be >= 1, got {self.lstm_units!r}")
        if not self.lstm_lr_scale > 0:
            raise ValueError(f"lstm_lr_scale must be > 0, got {self.lstm_lr_scale!r}")
        if not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"window must be a positive integer, got {self.window!r}")
        if self.action_input not in ("squashed", "raw", "none"):
            raise ValueError(
                f"action_input must be one of ('squashed', 'raw', 'none'), "
                f"got {self.action_input!r}"
            )
