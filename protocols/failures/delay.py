"""Sensing delay.

* ``Delay`` - the agent sees the reading measured ``k`` steps ago (fixed or random per reading)
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

from protocols.failures._base import FailureWrapper, ObsArray, _is_int, env_labels, resolve_dims

__all__ = ["Delay"]


def _check_steps(steps: Any) -> int | list[int]:
    if _is_int(steps):
        if steps < 0:
            raise ValueError(f"steps (delay) must be an integer >= 0, got {steps!r}")
        return int(steps)
    if isinstance(steps, (list, tuple)) and len(steps) == 2 and all(map(_is_int, steps)):
        k_min, k_max = steps
        if k_min < 0 or k_max < k_min:
            raise ValueError(
                f"steps (delay range) must be (k_min, k_max) with 0 <= k_min <= k_max, "
                f"got {steps!r}"
            )
        return [int(k_min), int(k_max)]
    raise TypeError(
        f"steps (delay) must be an integer >= 0 or a pair (k_min, k_max) of integers, got {steps!r}"
    )


class Delay(FailureWrapper, gym.utils.RecordConstructorArgs):
    """Delivers at step t the reading measured at step t - k.

    ``steps=k`` (an integer >= 0): a fixed delay; before any such reading exists (t < k) the
    reset reading is delivered. ``steps=0`` is the identity.

    ``steps=(k_min, k_max)``: each reading draws its own delay, uniform on the integers
    k_min..k_max (one draw per step from the wrapper's generator), and arrives that many steps
    after it was measured; the agent receives the newest reading that has arrived, and a reading
    that arrives after a newer one is dropped (it never replaces it). The reset reading is
    delivered at once, so the age of what the agent sees is never above k_max.

    ``dims`` (task labels or indices; default: every dimension): only those dimensions are
    delayed, the others are delivered as measured, so sensors of different latencies compose:
    a camera 3 steps late over joint encoders on time is ``Delay(env, 3, dims=["x", "y"])``, and
    two delays of other dims stack as two layers.

    ``info["failure"]``: ``active`` when the delivered (delayed) dimensions are older than the
    current reading, ``age`` = steps since the oldest delivered dimension was measured.

    Example:
        >>> from protocols.failures.testing import CounterEnv
        >>> env = Delay(CounterEnv(), steps=2)
        >>> obs, info = env.reset(seed=123)
        >>> obs, info["failure"]
        (array([0., 0., 0.]), {'mode': 'delay', 'active': False, 'age': 0})
        >>> [int(env.step(np.zeros(1))[0][0]) for _ in range(4)]
        [0, 0, 1, 2]

        A random delay: the delivered step never goes back, never lags more than 3.

        >>> env = Delay(CounterEnv(), steps=(1, 3))
        >>> _ = env.reset(seed=123)
        >>> [int(env.step(np.zeros(1))[0][0]) for _ in range(8)]
        [0, 1, 1, 2, 3, 3, 6, 6]

        One dimension late (CounterEnv's dims are labelled a, b, c), the others on time:

        >>> env = Delay(CounterEnv(), steps=2, dims=["b"])
        >>> _ = env.reset(seed=123)
        >>> [env.step(np.zeros(1))[0].tolist() for _ in range(3)]
        [[1.0, 0.0, 100.0], [2.0, 0.0, 200.0], [3.0, 10.0, 300.0]]
    """

    mode = "delay"

    def __init__(
        self, env: gym.Env, steps: int | tuple[int, int], dims: list[str | int] | None = None
    ):
        """Args:
        env: the env to wrap (1-D Box observations)
        steps: a fixed delay k >= 0, or a range (k_min, k_max) of integer delays
        dims: the delayed dimensions, labels or indices (default: all)
        """
        params = self.normalize(steps=steps, dims=dims)
        steps = params["steps"]
        gym.utils.RecordConstructorArgs.__init__(self, **params)
        FailureWrapper.__init__(self, env)
        params = self.check_against(params, env_labels(env), self._size)
        dims = params.get("dims")
        self.dims = None if dims is None else np.asarray(dims, dtype=np.intp)
        if isinstance(steps, list) and steps[0] == steps[1]:
            steps = steps[0]
        self.steps = steps
        self._random = isinstance(steps, list)
        k_max = steps[1] if self._random else steps
        # fixed: (step, obs, in_age) of the last k+1 readings; random: pending arrivals
        self._buffer: deque = deque(maxlen=None if self._random else k_max + 1)
        self._delivered: tuple[int, ObsArray, int] = (0, np.zeros(0), 0)

    @staticmethod
    def normalize(*, steps: Any, dims: Any = None) -> dict[str, Any]:
        """The parameters checked and JSON-ready (a range becomes a list; ``dims`` only when
        given, so a whole-reading delay keeps its spec ``{"mode": "delay", "steps": k}``)."""
        params: dict[str, Any] = {"steps": _check_steps(steps)}
        if dims is not None:
            params["dims"] = resolve_dims(dims, None, None)
        return params

    @staticmethod
    def check_against(
        params: dict[str, Any], labels: tuple[str, ...] | None, size: int | None
    ) -> dict[str, Any]:
        """Resolve the labels of ``dims`` to indices."""
        if params.get("dims") is None:
            return params
        return dict(params, dims=resolve_dims(params["dims"], labels, size))

    def _deliver(self, obs: ObsArray, in_age: int) -> tuple[ObsArray, bool, int]:
        """The delivered observation: the delayed reading in ``dims`` (all by default), the
        current one elsewhere."""
        s, o, a = self._delivered
        t = self._t
        if self.dims is None:
            return np.array(o, copy=True), s < t, t - s + a
        out = np.array(obs, copy=True)
        out[self.dims] = o[self.dims]
        return out, s < t, max(t - s + a, in_age)

    def begin(self, obs: ObsArray, true_obs: ObsArray, in_age: int) -> tuple[ObsArray, bool, int]:
        self._buffer.clear()
        self._delivered = (0, obs, in_age)
        if not self._random:
            self._buffer.append(self._delivered)
        return np.array(obs, copy=True), False, in_age

    def advance(self, obs: ObsArray, true_obs: ObsArray, in_age: int) -> tuple[ObsArray, bool, int]:
        t = self._t
        if self._random:
            k_min, k_max = self.steps
            arrival = t + int(self.failure_rng.integers(k_min, k_max + 1))
            self._buffer.append((arrival, t, obs, in_age))
            newest = self._delivered
            for arrival_i, s, o, a in self._buffer:
                if arrival_i <= t and s > newest[0]:
                    newest = (s, o, a)
            self._delivered = newest
            # drop what has arrived or is older than what was delivered: it can never be shown
            kept = [r for r in self._buffer if r[0] > t and r[1] > newest[0]]
            self._buffer.clear()
            self._buffer.extend(kept)
        else:
            self._buffer.append((t, obs, in_age))
            self._delivered = self._buffer[0]
        return self._deliver(obs, in_age)
