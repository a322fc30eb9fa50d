"""Every ``dm_control.suite`` task as ``dmc/<domain>-<task>``, through ``shimmy``.

The observation dict is flattened to one Box (Gymnasium's ``FlattenObservation``, keys in the
order of the Dict space) and labelled from its keys: ``position_0``, ``position_1``,
``velocity_0``, ...; a scalar entry keeps its key as its label (``height``).

Labels and episode limits are read from a table (``dmc_table.json`` beside this file) so that
importing the registry does not load 51 MuJoCo models; ``python -m tasks.dmc`` regenerates it and a
test checks it against the live envs.

Success rule (a convention of this suite: dm_control defines none): every suite task pays a reward
in [0, 1] per step for 1000 steps, so a run succeeds when the mean return of its final 30 training
episodes reaches 800, i.e. 80% of the maximum return.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import gymnasium as gym

from tasks.registry import SuccessRule, TaskSpec, register

__all__ = ["make_dmc", "read_labels"]

_TABLE = Path(__file__).with_name("dmc_table.json")
#: fraction of the maximum return (1 per step) that counts as success
SUCCESS_FRACTION = 0.8
#: episode limit for the tasks whose suite time limit is infinite (``lqr``)
DEFAULT_LIMIT = 1000
#: the seed of what a task draws when it is built (see :func:`make_dmc`)
MODEL_SEED = 0


def _gym_id(domain: str, task: str) -> str:
    return f"dm_control/{domain}-{task}-v0"


def make_dmc(domain: str, task: str, max_episode_steps: int = 1000, **kwargs: Any) -> gym.Env:
    """``dm_control.suite`` ``domain``/``task`` through shimmy, observation flattened.

    The task is built with ``task_kwargs={"random": MODEL_SEED}`` unless given: some tasks draw
    their system when built (``lqr``: the joints' stiffness and damping), from a generator that
    is otherwise unseeded, so two envs of one name would be two different systems. Episodes are
    then seeded by ``reset(seed=...)`` as for every task."""
    os.environ.setdefault("MUJOCO_GL", "disable")  # no display here; rendering is not used
    import shimmy  # noqa: F401  (registers dm_control/*)

    registered = gym.spec(_gym_id(domain, task)).kwargs.get("task_kwargs") or {}
    kwargs["task_kwargs"] = {"random": MODEL_SEED, **registered, **kwargs.get("task_kwargs", {})}
    env = gym.make(_gym_id(domain, task), max_episode_steps=max_episode_steps, **kwargs)
    return gym.wrappers.FlattenObservation(env)


def read_labels(space: gym.spaces.Dict) -> tuple[str, ...]:
    """Labels of the flattened observation, in the order ``FlattenObservation`` lays it out: a
    scalar keeps its key, a vector entry is ``key_i``, a matrix entry (e.g. the manipulator's
    ``arm_pos``, 8 x 2) ``key_i_j`` in row-major order."""
    import itertools

    labels: list[str] = []
    for key, sub in space.spaces.items():
        if not sub.shape:
            labels.append(key)
            continue
        for index in itertools.product(*(range(n) for n in sub.shape)):
            labels.append("_".join([key, *map(str, index)]))
    return tuple(labels)


def build_table() -> dict[str, dict[str, Any]]:
    """Read every suite task's labels, action size and step limit from the live envs (slow)."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    import shimmy  # noqa: F401
    from dm_control import suite

    table = {}
    for domain, task in sorted(suite.ALL_TASKS):
        env = gym.make(_gym_id(domain, task))
        limit = env.unwrapped._env._step_limit
        # the LQR tasks have no time limit: cap them at this suite's default length
        limit = int(limit) if math.isfinite(limit) else DEFAULT_LIMIT
        table[f"dmc/{domain}-{task}"] = {
            "domain": domain,
            "task": task,
            "obs_labels": list(read_labels(env.observation_space)),
            "action_size": int(env.action_space.shape[0]),
            "max_episode_steps": limit,
        }
        env.close()
    return table


def _register_all() -> None:
    table = json.loads(_TABLE.read_text())
    for name, row in table.items():
        limit = row["max_episode_steps"]

        def factory(domain: str = row["domain"], task: str = row["task"], **kw: Any) -> gym.Env:
            return make_dmc(domain, task, **kw)

        register(
            TaskSpec(
                name=name,
                description=f"dm_control suite {row['domain']}/{row['task']} (shimmy)",
                factory=factory,
                obs_labels=tuple(row["obs_labels"]),
                action_size=row["action_size"],
                max_episode_steps=limit,
                success=SuccessRule(
                    threshold=SUCCESS_FRACTION * limit,
                    window=30,
                    source=f"{SUCCESS_FRACTION:.0%} of the maximum return",
                ),
                tags=frozenset({"dmc", row["domain"]}),
            )
        )


if __name__ != "__main__":  # run as a script, the package has registered the tasks already
    _register_all()

if __name__ == "__main__":
    _TABLE.write_text(json.dumps(build_table(), indent=1) + "\n")
    print(f"wrote {_TABLE}")
