"""The Agent interface that the method, its ablations and every baseline implement (DESIGN.md).

An agent is built from plain sizes and bounds (``observation_size``, ``action_low``,
``action_high``, ``seed``, a config); ``protocols.methods`` adapts gymnasium spaces to that, so
nothing in ``fffb`` imports gymnasium.

Call order in an episode::

    agent.reset(seed)
    a = agent.act(obs)                       # advances h^s (with obs) and h^a (with a)
    next_obs, r, term, trunc, _ = env.step(a)
    metrics = agent.observe(obs, a, r, next_obs, term, trunc)   # learns; does not advance h
    obs = next_obs
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, Protocol, Self

import numpy as np

__all__ = ["Agent", "BatchedAgent", "action_bounds", "squash_action"]


def action_bounds(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.dtype]:
    """``(low, high)`` as flat float64 arrays and the env's action dtype; bounds of different
    shapes or with ``low > high`` are a ValueError."""
    lo = np.asarray(low, dtype=np.float64).reshape(-1)
    hi = np.asarray(high, dtype=np.float64).reshape(-1)
    if lo.shape != hi.shape or np.any(lo > hi):
        raise ValueError(f"bad action bounds: low={low!r}, high={high!r}")
    return lo, hi, np.asarray(low).dtype


def squash_action(
    a: np.ndarray, low: np.ndarray, high: np.ndarray, kind: str, dtype: np.dtype
) -> np.ndarray:
    """Unbounded actions ``a`` (``[..., act_size]``) -> env bounds [low, high] (float64 arrays of
    shape ``[act_size]``).

    ``kind``: "sigmoid" low + (high - low) sigmoid(a); "tanh" mid + half-range tanh(a); "clip"
    clip(a, low, high). Dimensions with an infinite bound pass through (identity). The result is
    clipped to the bounds (float rounding) and cast to ``dtype`` (float32 for a non-float dtype).
    """
    x = np.asarray(a, dtype=np.float64)
    fin = np.isfinite(low) & np.isfinite(high)
    out = x.copy()
    if kind == "sigmoid":
        out[..., fin] = low[fin] + (high[fin] - low[fin]) / (1.0 + np.exp(-x[..., fin]))
    elif kind == "tanh":
        mid, half = 0.5 * (high[fin] + low[fin]), 0.5 * (high[fin] - low[fin])
        out[..., fin] = mid + half * np.tanh(x[..., fin])
    elif kind != "clip":
        raise ValueError(f"kind must be 'sigmoid', 'tanh' or 'clip', got {kind!r}")
    out = np.clip(out, low, high)  # clip mode, and float rounding at the bounds
    return out.astype(dtype if np.dtype(dtype).kind == "f" else np.float32)


class Agent(abc.ABC):
    """Abstract online agent.

    ``modes`` lists the act modes the agent supports; ``"composed"`` is the policy that acts
    during training. ``act(obs, mode, deterministic)`` returns an env-space action (an array of
    the action space's shape within its bounds); ``deterministic=True`` uses the location of the
    distribution. ``observe`` performs one online update from one transition and returns flat float
    metrics; a metric named in ``sampled_metrics`` is measured on some steps only and NaN on the
    others (the trainers average the steps it was measured on). ``state_dict``/``load_state_dict``
    checkpoint everything needed to continue identically (networks, optimiser, traces, recurrent
    state, random generators).
    """

    modes: ClassVar[tuple[str, ...]] = ("composed",)
    sampled_metrics: ClassVar[frozenset[str]] = frozenset()

    def policy_state(self) -> dict[str, Any] | None:
        """What acting needs (weights, fixed reservoirs; no optimizer or trace state), as a dict
        of tensors: a finished run keeps it as its ``policy.pt``. None (the default): the agent
        does not support it, and its runs keep no policy."""
        return None

    def load_policy_state(self, state: dict[str, Any]) -> None:
        """Put a :meth:`policy_state` into this agent (built with the same configuration)."""
        raise NotImplementedError(f"{type(self).__name__} keeps no policy state")

    @abc.abstractmethod
    def reset(self, seed: int | None = None) -> None:
        """Episode start: clear the recurrent state and the eligibility traces."""

    @abc.abstractmethod
    def act(
        self, obs: np.ndarray, mode: str = "composed", deterministic: bool = False
    ) -> np.ndarray:
        """An env-space action for ``obs``; advances the recurrent features."""

    @abc.abstractmethod
    def observe(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> dict[str, float]:
        """One online update from (obs, action, reward, next_obs); returns float metrics."""

    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue identically."""

    @abc.abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""

    def check_mode(self, mode: str) -> None:
        """Raise ValueError naming the valid modes if ``mode`` is not supported."""
        if mode not in self.modes:
            raise ValueError(
                f"{type(self).__name__} does not support mode {mode!r}; valid modes: {self.modes}"
            )


class BatchedAgent(Protocol):
    """N independent seeds of one method trained at once (row i behaves as the single-seed
    agent ``agent_class`` built with seed ``seeds[i]``): what the seed-batched trainer
    (``protocols.batched``) needs. :class:`fffb.method.BatchedFFFB` implements it.

    Arrays are per row: ``act`` takes observations ``[n, obs]`` and returns actions
    ``[n, act]``; ``observe`` takes the transition's arrays and returns each metric as an array
    ``[n]``; ``live`` (a bool mask) leaves the other rows untouched (no draw, no change).
    Seeds move between batches without losing anything: :meth:`subset` copies some rows into a
    new batch, :meth:`assign` writes a batch's rows back, :meth:`select` drops the others."""

    #: the single-seed agent a row behaves as (its ``state_dict`` is :meth:`seed_state`'s)
    agent_class: type[Agent]
    sampled_metrics: ClassVar[frozenset[str]]
    cfg: Any
    n: int

    def reset(self, index: Any = None, seed: int | None = None) -> None:
        """Episode start of rows ``index`` (default all)."""

    def act(self, obs: np.ndarray, mode: str = "composed", deterministic: bool = False,
            live: np.ndarray | None = None) -> np.ndarray: ...  # fmt: skip

    def observe(self, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
                next_obs: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
                live: np.ndarray | None = None) -> dict[str, np.ndarray]: ...  # fmt: skip

    def is_finite(self, rows: Any = None) -> np.ndarray:
        """Per row: False when any floating state tensor of it holds NaN or Inf."""

    def subset(self, index: Any) -> Self: ...

    def assign(self, index: Any, other: Self, rows: Any = None) -> None: ...

    def select(self, index: Any) -> None: ...

    def seed_state(self, i: int) -> dict[str, Any]:
        """Row i's state: an ``agent_class`` state_dict (checkpoints are per run)."""

    def load_seed_state(self, i: int, state: dict[str, Any]) -> None: ...

    def policy_state(self, i: int) -> dict[str, Any] | None:
        """Row i's acting state (``Agent.policy_state``)."""
