"""The task registry: a name -> a declarative :class:`TaskSpec` with a factory.

Borrowed from dm_control's suite: a task is a small declarative record (a factory and its spec),
variants differ by arguments, registration refuses duplicate names, and subsets are computed from
tags. Every task is also registered with Gymnasium under the ``fffb/`` namespace.

Functions: :func:`register`, :func:`get`, :func:`names`, :func:`make`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = [
    "Labelled",
    "SuccessRule",
    "TaskSpec",
    "UnknownTaskError",
    "get",
    "make",
    "names",
    "register",
]


class UnknownTaskError(KeyError):
    """An unknown task name; the message lists the valid names."""

    def __str__(self) -> str:  # KeyError quotes its message; print it plainly
        return str(self.args[0])


@dataclass(frozen=True, kw_only=True)
class SuccessRule:
    """A training run is a success when the mean score of its final ``window`` episodes reaches
    ``threshold``.

    >>> SuccessRule(threshold=950.0, window=3)([0, 1000, 950, 950])
    True
    >>> SuccessRule(threshold=950.0, window=3)([1000, 1000, 1000, 0])
    False

    ``obvious_failure_below`` adds a second, weaker reading: a run is an *obvious failure* when
    the same final-window mean is below it (the runs between the two are neither).

    >>> rule = SuccessRule(threshold=950.0, window=3, obvious_failure_below=500.0)
    >>> rule.obvious_failure([1000, 1000, 400, 400, 400]), rule.obvious_failure([700, 600, 500])
    (True, False)
    """

    threshold: float
    window: int = 30
    #: where the threshold comes from, for the report
    source: str = ""
    #: the second reading's bound (None: none), and where it comes from
    obvious_failure_below: float | None = None
    obvious_source: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"window must be a positive integer, got {self.window!r}")
        if not math.isfinite(self.threshold):
            raise ValueError(f"threshold must be finite, got {self.threshold!r}")
        bound = self.obvious_failure_below
        if bound is not None and not (math.isfinite(bound) and bound <= self.threshold):
            raise ValueError(
                f"obvious_failure_below must be finite and at most the threshold "
                f"({self.threshold:g}), got {bound!r}"
            )

    def final_score(self, scores: Sequence[float]) -> float:
        """Mean of the final ``window`` scores (fewer if the run is shorter; nan if empty)."""
        tail = np.asarray(scores, dtype=float)[-self.window :]
        return float(tail.mean()) if tail.size else math.nan

    def __call__(self, scores: Sequence[float]) -> bool:
        return bool(self.final_score(scores) >= self.threshold)

    def obvious_failure(self, scores: Sequence[float]) -> bool | None:
        """The second reading: the final-window mean is below ``obvious_failure_below`` (None
        when the rule has no second reading)."""
        if self.obvious_failure_below is None:
            return None
        return bool(self.final_score(scores) < self.obvious_failure_below)

    def describe(self) -> str:
        text = f"mean of last {self.window} >= {self.threshold:g}"
        text = f"{text} ({self.source})" if self.source else text
        if self.obvious_failure_below is not None:
            second = f"obvious failure: that mean < {self.obvious_failure_below:g}"
            text += f"; {second} ({self.obvious_source})" if self.obvious_source else f"; {second}"
        return text

    def replace(self, **changes: Any) -> SuccessRule:
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """What the suite knows about a task, beside the env itself."""

    #: registry name, e.g. ``"cartpole-bullet"``
    name: str
    #: one line for ``fffb tasks``
    description: str
    #: ``factory(**overrides) -> gymnasium.Env`` (the raw env; :func:`make` adds the time limit
    #: and the labels)
    factory: Callable[..., gym.Env] = field(repr=False)
    #: one label per observation dimension, so a failure can target ``["x"]`` by name
    obs_labels: tuple[str, ...]
    action_size: int
    #: episode limit in environment steps
    max_episode_steps: int
    success: SuccessRule
    #: e.g. ``{"paper", "bullet", "quick"}``; subsets are computed from these
    tags: frozenset[str] = frozenset()
    #: named failure presets of this task: a failure spec dict or a list of them (see
    #: ``protocols.failures``); plain data, so tasks never import protocols
    failure_presets: Mapping[str, Any] = field(default_factory=dict)
    #: the Gymnasium id under which the task is registered, ``fffb/<Name>-v0``
    gym_id: str = ""

    @property
    def obs_size(self) -> int:
        return len(self.obs_labels)


_REGISTRY: dict[str, TaskSpec] = {}


def _gym_name(name: str) -> str:
    """``"cartpole-bullet"`` -> ``"CartpoleBullet"``; ``"dmc/cartpole-balance"`` ->
    ``"DmcCartpoleBalance"``."""
    parts = name.replace("/", "-").replace("_", "-").split("-")
    return "".join(p[:1].upper() + p[1:] for p in parts if p)


def register(spec: TaskSpec) -> TaskSpec:
    """Add ``spec`` to the registry and to Gymnasium as ``fffb/<Name>-v0``; duplicates are
    refused."""
    if spec.name in _REGISTRY:
        raise ValueError(f"task {spec.name!r} is already registered")
    if spec.action_size < 1 or spec.max_episode_steps < 1 or not spec.obs_labels:
        raise ValueError(f"task {spec.name!r}: empty observation, action or episode limit")
    if len(set(spec.obs_labels)) != len(spec.obs_labels):
        raise ValueError(f"task {spec.name!r}: observation labels are not unique")
    gym_id = spec.gym_id or f"fffb/{_gym_name(spec.name)}-v0"
    spec = dataclasses.replace(spec, gym_id=gym_id)
    _REGISTRY[spec.name] = spec
    if gym_id not in gym.registry:
        gym.register(id=gym_id, entry_point=_gym_entry_point(spec.name))
    return spec


def _gym_entry_point(name: str) -> Callable[..., gym.Env]:
    def entry_point(**overrides: Any) -> gym.Env:
        return make(name, **overrides)

    return entry_point


def names(tag: str | None = None) -> list[str]:
    """Registered task names (sorted), optionally only those carrying ``tag``."""
    return sorted(n for n, s in _REGISTRY.items() if tag is None or tag in s.tags)


def get(name: str) -> TaskSpec:
    """The spec of task ``name``; an unknown name raises :class:`UnknownTaskError` listing the
    valid ones."""
    try:
        return _REGISTRY[name]
    except KeyError:
        valid = ", ".join(names())
        raise UnknownTaskError(f"unknown task {name!r}; valid tasks: {valid}") from None


class Labelled(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Carries the task's observation labels and spec on the wrapper stack.

    Failure wrappers find the labels with ``env.get_wrapper_attr("obs_labels")``; nothing about
    the env's behaviour changes.
    """

    def __init__(self, env: gym.Env, task: str):
        gym.utils.RecordConstructorArgs.__init__(self, task=task)
        gym.Wrapper.__init__(self, env)
        self.task_spec = get(task)
        self.obs_labels = self.task_spec.obs_labels
        shape = env.observation_space.shape
        if shape != (len(self.obs_labels),):
            raise ValueError(
                f"task {task!r}: observation shape {shape} does not match "
                f"{len(self.obs_labels)} labels"
            )


def make(name: str, **overrides: Any) -> gym.Env:
    """A fresh env of task ``name``, limited to the task's episode length and labelled.

    ``overrides`` go to the task's factory; ``max_episode_steps`` (default: the spec's) is passed
    to every factory, which must apply it.

    >>> env = make("cartpole-bullet")
    >>> env.get_wrapper_attr("obs_labels")
    ('x', 'x_dot', 'cos_theta', 'sin_theta', 'theta_dot')
    """
    spec = get(name)
    overrides.setdefault("max_episode_steps", spec.max_episode_steps)
    return Labelled(spec.factory(**overrides), name)
