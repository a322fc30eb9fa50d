"""The method registry: a name -> a factory of :class:`fffb.Agent`, with its act modes.

Registered here: ``fffb`` (the paper's method) and its ablations ``fffb-no-reg`` (beta_a = 0),
``fffb-sum`` (composed action a_FB + a_FF), ``fffb-full-graph`` (eta = 1) and ``fffb-mse-value``
(eq. 2 value loss), and the baselines of the ``baselines`` package (``actor-critic``,
``time-augmented``, ``lstm``). A plugin (a protocol's ``imports``) adds its own methods with
:func:`register` or :func:`register_variant`.

>>> import numpy as np
>>> from gymnasium.spaces import Box
>>> agent = make("fffb", Box(-1.0, 1.0, (5,)), Box(-1.0, 1.0, (1,)), seed=0, beta_T=5.0)
>>> modes("fffb")
('composed', 'fb', 'ff', 'composed-held', 'composed-mode')
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines import (
    ActorCriticAgent,
    ActorCriticConfig,
    LSTMAgent,
    LSTMConfig,
    TimeAugmentedAgent,
    TimeAugmentedConfig,
)
from fffb import Agent, FFFBAgent, FFFBConfig
from fffb.fused import KERNELS
from fffb.method import BatchedFFFB

__all__ = [
    "MethodSpec",
    "batchable",
    "check_overrides",
    "config_fields",
    "describe",
    "kernels",
    "make",
    "make_batched",
    "modes",
    "names",
    "register",
    "register_variant",
    "task_defaults",
]

Factory = Callable[..., Agent]
"""factory(observation_size, action_low, action_high, seed, **overrides) -> Agent"""


@dataclass(frozen=True)
class MethodSpec:
    name: str
    factory: Factory
    modes: tuple[str, ...]
    description: str
    config_fields: tuple[str, ...] | None  # valid override names; None = the factory checks
    defaults: Mapping[str, Any]  # overrides applied before the user's (the ablation's change)
    config_class: type | None = None  # the dataclass the factory builds (see resolved_config)
    #: the seed-batched implementation (``fffb.agent.BatchedAgent``), built as
    #: ``batched(observation_size, action_low, action_high, seeds, config, fused=..., compiled=...,
    #: device=...)`` from a ``config_class`` instance; None: one seed per process
    batched: Callable[..., Any] | None = None
    #: the kernels it can be computed with (``fffb.fused.KERNELS``' names)
    batched_kernels: tuple[str, ...] = ()


_REGISTRY: dict[str, MethodSpec] = {}


def register(
    name: str,
    factory: Factory,
    *,
    modes: Iterable[str],
    description: str,
    config_fields: Iterable[str] | None = None,
    defaults: Mapping[str, Any] | None = None,
    config_class: type | None = None,
    batched: Callable[..., Any] | None = None,
    batched_kernels: Iterable[str] = (),
) -> MethodSpec:
    """Add a method. ``modes`` must include "composed"; a duplicate name is an error.
    ``config_class``: the dataclass the factory builds from ``defaults`` and the overrides (its
    fields are then the valid overrides unless ``config_fields`` says otherwise); with it, every
    run records its method's full configuration, defaults included (:func:`resolved_config`).
    ``batched`` (with ``config_class``): a seed-batched implementation whose row i computes what
    ``factory`` builds for seed i, bit for bit (:class:`MethodSpec`), computed with one of
    ``batched_kernels``; the trainers then run every seed of the method through it, alone too."""
    if name in _REGISTRY:
        raise ValueError(f"method {name!r} is already registered")
    modes = tuple(modes)
    if "composed" not in modes:
        raise ValueError(f"modes must include 'composed', got {modes!r}")
    if config_fields is None and config_class is not None:
        config_fields = [f.name for f in dataclasses.fields(config_class)]
    fields = None if config_fields is None else tuple(config_fields)
    batched_kernels = tuple(batched_kernels)
    if batched is not None and (config_class is None or not batched_kernels):
        raise ValueError("a seed-batched implementation needs config_class and batched_kernels")
    spec = MethodSpec(name, factory, modes, description, fields, dict(defaults or {}),
                      config_class, batched, batched_kernels)  # fmt: skip
    if fields is not None:
        _check_fields(spec, spec.defaults)
    _REGISTRY[name] = spec
    return spec


def _spec(name: str) -> MethodSpec:
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; valid methods: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


def _check_fields(spec: MethodSpec, overrides: Mapping[str, Any]) -> None:
    if spec.config_fields is None:
        return
    unknown = sorted(set(overrides) - set(spec.config_fields))
    if unknown:
        raise ValueError(
            f"unknown config field(s) {unknown} for method {spec.name!r}; "
            f"valid fields: {list(spec.config_fields)}"
        )
    if spec.config_class is not None:
        hints = typing.get_type_hints(spec.config_class)
        for key, value in overrides.items():
            if key in hints and not _fits(value, hints[key]):
                raise ValueError(
                    f"config field {key!r} of method {spec.name!r} takes {_describe(hints[key])}, "
                    f"got {value!r}"
                )


def _fits(value: Any, hint: Any) -> bool:
    """Does ``value`` (as parsed from JSON or TOML) fit the type annotation ``hint``?"""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin is typing.Literal:
        return value in args
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin in (tuple, list) or hint in (tuple, list):
        if not isinstance(value, list | tuple):
            return False
        if origin is tuple and args and args[-1] is not Ellipsis:
            return len(value) == len(args) and all(
                _fits(v, a) for v, a in zip(value, args, strict=True)
            )
        return all(_fits(v, args[0]) for v in value) if args else True
    return True  # an annotation this check does not know: the config class validates it


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if hint is type(None):
        return "null (None)"
    if origin is tuple:
        plural = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}
        inner = plural.get(args[0], "values") if args else "values"
        if not args or args[-1] is Ellipsis:
            return f"a list of {inner}"
        return f"a list of {len(args)} values"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(hint, getattr(hint, "__name__", str(hint)))


def names() -> list[str]:
    """Registered method names, sorted."""
    return sorted(_REGISTRY)


def modes(name: str) -> tuple[str, ...]:
    """The act modes of ``name`` ("composed" first)."""
    return _spec(name).modes


def config_fields(name: str) -> tuple[str, ...] | None:
    """The config fields ``name`` accepts (None: its factory checks them)."""
    return _spec(name).config_fields


def describe(name: str) -> str:
    """One-line description of ``name`` (and the config change an ablation makes)."""
    spec = _spec(name)
    if spec.defaults:
        changes = ", ".join(f"{k}={v!r}" for k, v in spec.defaults.items())
        return f"{spec.description} ({changes})"
    return spec.description


def check_overrides(name: str, overrides: Mapping[str, Any]) -> None:
    """Raise ValueError if ``name`` is unknown or an override is not one of its config fields."""
    spec = _spec(name)
    _check_fields(spec, overrides)
    if spec.config_class is not None:  # also check the values (the config class validates them)
        spec.config_class(**{**spec.defaults, **overrides})


def resolved_config(name: str, overrides: Mapping[str, Any]) -> dict[str, Any] | None:
    """The full configuration ``make(name, ..., **overrides)`` builds, defaults included, as a
    JSON-able dict; None for a method registered without a ``config_class``.

    A run's id hashes only the overrides its protocol gives, so a changed default would
    otherwise go unnoticed by a store that already holds the run (see ``protocols.train``)."""
    spec = _spec(name)
    if spec.config_class is None:
        return None
    _check_fields(spec, overrides)
    config = spec.config_class(**{**spec.defaults, **overrides})
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def task_defaults(
    name: str, task: str, overrides: Mapping[str, Any], max_episode_steps: int | None = None
) -> dict[str, Any]:
    """``overrides`` plus what method ``name`` takes from its task and was not given: the
    episode limit of a method with a ``max_episode_steps`` field (``max_episode_steps``, else
    the task's)."""
    out = dict(overrides)
    if "max_episode_steps" in (_spec(name).config_fields or ()):
        import tasks

        out.setdefault("max_episode_steps", max_episode_steps or tasks.get(task).max_episode_steps)
    return out


def make(
    name: str,
    observation_space: Any,
    action_space: Any,
    seed: int = 0,
    *,
    task: str | None = None,
    **overrides,
) -> Agent:
    """Build ``name`` for gymnasium-style Box spaces (anything with shape, low, high).

    ``task`` (a registered task's name) supplies what a method takes from its task: the episode
    limit of a method with a ``max_episode_steps`` field (``time-augmented``'s T_max), unless
    given in ``overrides``; so every method is built the same way for a task:
    ``make(name, env.observation_space, env.action_space, seed, task="cartpole-bullet")``."""
    spec = _spec(name)
    if task is not None:
        overrides = task_defaults(name, task, overrides)
    _check_fields(spec, overrides)
    if not hasattr(action_space, "low") or not hasattr(action_space, "high"):
        raise ValueError(f"method {name!r} needs a Box action space, got {action_space!r}")
    if len(observation_space.shape) != 1 or len(action_space.shape) != 1:
        raise ValueError(
            f"method {name!r} needs 1-D Box spaces, got observation shape "
            f"{observation_space.shape} and action shape {action_space.shape}"
        )
    obs_size = int(np.prod(observation_space.shape))
    low, high = np.asarray(action_space.low), np.asarray(action_space.high)
    return spec.factory(obs_size, low, high, seed, **{**spec.defaults, **overrides})


def _fffb_factory(observation_size, action_low, action_high, seed, **overrides) -> Agent:
    return FFFBAgent(observation_size, action_low, action_high, seed, FFFBConfig(**overrides))


def batchable(name: str) -> bool:
    """True for methods with a seed-batched implementation (the FB/FF method, its ablations and
    the baselines, with the default optimizer); a plugin's method registered without one runs
    one seed per process."""
    return _spec(name).batched is not None


def kernels(name: str) -> str:
    """The kernels a run of ``name`` is computed with: for a batchable method
    :func:`fffb.fused.default_kernels` (``FFFB_KERNELS``, by default ``fused``), ``fused`` where
    that asks for ``compiled`` and the method has no compiled program; ``eager`` for the others;
    the same for a seed alone and in a group of any size."""
    from fffb import fused

    spec = _spec(name)
    if spec.batched is None:
        return "eager"
    choice = fused.default_kernels()
    if choice not in spec.batched_kernels:
        choice = "fused" if choice == "compiled" and "fused" in spec.batched_kernels else "eager"
    return choice


def make_batched(name: str, observation_space: Any, action_space: Any, seeds,
                 fused: bool | None = None, compiled: bool | None = None, device=None,
                 **overrides):  # fmt: skip
    """The seed-batched implementation (:class:`fffb.method.BatchedFFFB`,
    :class:`baselines.actor_critic.BatchedActorCritic`, :class:`baselines.lstm.BatchedLSTM`) of
    ``seeds`` for a batchable method
    (row i behaves as ``make(name, ..., seed=seeds[i], **overrides)``); ``fused``
    (fffb.fused) and ``compiled`` (fffb.compiled), None: :func:`kernels`'s choice; ``device``,
    None: :func:`fffb.device.default_device`)."""
    from fffb.device import default_device

    spec = _spec(name)
    if not batchable(name):
        raise ValueError(f"method {name!r} has no seed-batched implementation")
    _check_fields(spec, overrides)
    low, high = np.asarray(action_space.low), np.asarray(action_space.high)
    obs_size = int(np.prod(observation_space.shape))
    config = spec.config_class(**{**spec.defaults, **overrides})
    choice = kernels(name)
    if compiled is None:
        compiled = choice == "compiled"
    if fused is None:
        fused = choice in ("fused", "compiled")
    if device is None:
        device = default_device()
    return spec.batched(obs_size, low, high, list(seeds), config, fused=fused, compiled=compiled,
                        device=device)  # fmt: skip


def register_variant(name: str, description: str, **fields: Any) -> MethodSpec:
    """Register the FB/FF method with config ``fields`` changed as method ``name`` (an ablation,
    a study's variant): seed-batched like the method, listed by ``fffb methods``."""
    return register(name, _fffb_factory, modes=FFFBAgent.modes, description=description,
                    config_class=FFFBConfig, defaults=fields, batched=BatchedFFFB,
                    batched_kernels=KERNELS)  # fmt: skip


for _name, _description, _defaults in (
    ("fffb", "FB/FF policies, mixture composition (Kobayashi & Yoshizawa)", {}),
    ("fffb-no-reg", "ablation: no FB/FF regularizer", {"beta_a": 0.0}),
    ("fffb-sum", "ablation: composed action a_FB + a_FF (FEL-style)", {"composition": "sum"}),
    ("fffb-full-graph", "ablation: full graph through the action in f(z, a)", {"eta": 1.0}),
    ("fffb-mse-value", "ablation: value loss 0.5 delta^2 (eq. 2)", {"value_loss": "mse"}),
):
    register_variant(_name, _description, **_defaults)


def _baseline_factory(agent_class: type, config_class: type) -> Factory:
    def factory(observation_size, action_low, action_high, seed, **overrides) -> Agent:
        return agent_class(observation_size, action_low, action_high, seed,
                           config_class(**overrides))  # fmt: skip

    factory.__name__ = f"make_{agent_class.__name__}"
    return factory


def _batched(learner: type) -> Callable[..., Any]:
    """The registry's builder of a batched baseline ``learner`` (no compiled program)."""

    def build(observation_size, action_low, action_high, seeds, config, *, fused: bool,
              compiled: bool, device):  # fmt: skip
        if compiled:
            raise ValueError(
                "the baselines have no compiled program (fffb.compiled is the FB/FF method's): "
                "use the eager or fused kernels"
            )
        return learner(observation_size, action_low, action_high, seeds, config, fused=fused,
                       device=device)  # fmt: skip

    build.__name__ = f"make_{learner.__name__}"
    return build


for _name, _agent, _config, _description in (
    ("actor-critic", ActorCriticAgent, ActorCriticConfig,
     "baseline: online actor-critic, Student-t pi(a|s) and V(s) (section 2.1, eq. 1-3)"),
    ("time-augmented", TimeAugmentedAgent, TimeAugmentedConfig,
     "baseline: actor-critic with the elapsed time t / T_max in the state (Musial et al.)"),
    ("lstm", LSTMAgent, LSTMConfig,
     "baseline: recurrent actor-critic, LSTM over (s, previous a), truncated BPTT"),
):  # fmt: skip
    register(_name, _baseline_factory(_agent, _config), modes=_agent.modes,
             description=_description, config_class=_config,
             batched=_batched(_agent.batched_class),
             batched_kernels=("eager", "fused"))  # fmt: skip
