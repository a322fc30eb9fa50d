"""A finished run's trained policy as a file: ``policy.pt`` beside the run's other files.

What acting needs and nothing else: the agent's acting state (``Agent.policy_state``: the
networks' weights and, for the FB/FF method, its ESN reservoirs; no optimizer, trace or target
state), the observation size and action bounds, the method's full configuration and the agent
and config classes that read them, the seed. A few MB (the FB/FF method on cart-pole: ~1 MB).
It is written with ``torch.save`` and read with ``torch.load(weights_only=True)``: tensors,
numbers, strings, lists, tuples and dicts only, so loading runs no code from the file; the
classes it names are imported only from the suite's own packages.

    agent, info = policy.load("results/paper-cartpole/<run_id>")
    agent.reset(); action = agent.act(obs, mode="ff", deterministic=True)
"""

from __future__ import annotations

import importlib
import io
from pathlib import Path
from typing import Any

import numpy as np
import torch

from protocols import store

__all__ = ["FORMAT", "POLICY", "PolicyError", "agent_class", "load", "payload", "peek", "save"]

POLICY = store.POLICY
FORMAT = 1
#: the packages whose classes a policy file may name
_PACKAGES = ("fffb", "baselines")


class PolicyError(ValueError):
    """A policy file that is missing, of another format, or names a class outside the suite."""


def _name(obj: type) -> str:
    return f"{obj.__module__}:{obj.__qualname__}"


def payload(agent_class: type, config, observation_size: int, action_low, action_high,
            seed: int, state: dict[str, Any], **info: Any) -> dict[str, Any]:  # fmt: skip
    """The file's contents; ``info`` (run id, method, task, episodes trained) is kept as is."""
    return {
        "format": FORMAT,
        "agent_class": _name(agent_class),
        "config_class": _name(type(config)),
        "config": config.to_dict(),
        "observation_size": int(observation_size),
        "action_low": torch.as_tensor(np.asarray(action_low)),  # the env's dtype: the actions'
        "action_high": torch.as_tensor(np.asarray(action_high)),
        "seed": int(seed),
        "state": state,
        "info": info,
    }


def save(run_dir: Path, contents: dict[str, Any]) -> Path:
    """Write ``policy.pt`` into ``run_dir`` atomically."""
    buffer = io.BytesIO()
    torch.save(contents, buffer)
    path = Path(run_dir) / POLICY
    store.atomic_write_bytes(path, buffer.getvalue())
    return path


def _import(name: str) -> type:
    module, _, qualname = name.partition(":")
    if module.split(".")[0] not in _PACKAGES or not qualname:
        raise PolicyError(f"a policy file may name classes of {_PACKAGES} only, got {name!r}")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def _file(path: Path) -> Path:
    path = Path(path)
    file = path / POLICY if path.is_dir() else path
    if not file.exists():
        where = f"{path} holds no {POLICY}" if path.is_dir() else f"no such file: {path}"
        raise PolicyError(
            f"{where}: a run keeps its trained policy only once it has finished (runs finished "
            "by an older version of the suite have none)"
        )
    return file


def peek(path: str | Path) -> dict[str, Any]:
    """A policy file's contents (of a file, or of a run directory holding one), checked."""
    file = _file(Path(path))
    contents = torch.load(file, weights_only=True)
    if contents.get("format") != FORMAT:
        raise PolicyError(f"{file}: policy format {contents.get('format')!r}, expected {FORMAT}")
    return contents


def agent_class(contents: dict[str, Any]) -> type:
    """The agent class a policy file names (the suite's own packages only)."""
    return _import(contents["agent_class"])


def load(path: str | Path):
    """The agent of a policy file (or of a run directory holding one), ready to act, and the
    file's contents without the state: ``(agent, info)``."""
    contents = peek(path)
    cls, config_class = agent_class(contents), _import(contents["config_class"])
    config = config_class(**contents["config"])
    agent = cls(contents["observation_size"], contents["action_low"].numpy(),
                contents["action_high"].numpy(), contents["seed"], config)  # fmt: skip
    agent.load_policy_state(contents["state"])
    agent.reset()
    return agent, {k: v for k, v in contents.items() if k != "state"}
