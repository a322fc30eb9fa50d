"""Evaluate trained policies (``policy.pt``) under any failures, after training (``fffb eval``).

Each run's policies (composed, fb, ff, those its method has) are evaluated deterministically under
each failure on the same paired reset seeds (by default the run's own evaluation seeds,
:func:`protocols.run.eval_seed`, so ``none`` repeats the protocol's final clean evaluation), so
every policy meets the same failure traces. The rows go to the run's ``evals-extra.parquet``,
never into the protocol's ``evals.parquet``: an evaluation the protocol did not declare stays
apart from the ones it did. Evaluating the same (policy, failure, seed) again replaces its rows.

Failures are named three ways: a preset of the run's task (``delay-3``), a spec as JSON
(``'{"mode": "delay", "steps": 5}'``), or, in a severity sweep, ``MODE:PARAM=V1,V2,...`` with
further fixed parameters as ``:NAME=VALUE`` (values are JSON, else strings):
``delay:steps=0,1,2,3,5,8``, ``packet_loss:p=0,0.1,0.3,0.5``,
``occlusion:p=0,0.2,0.5:dims=["x"]:fill="constant":value=0.5``. A sweep's failures are named
``MODE:PARAM=VALUE`` and carry their ``severity`` (the swept value) and ``sweep`` name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from protocols import failures, store
from protocols import policy as policy_file

__all__ = [
    "EVALS_EXTRA",
    "Failure",
    "evaluate_run",
    "parse_failure",
    "parse_sweep",
    "runs_with_policies",
]

EVALS_EXTRA = store.EVALS_EXTRA
#: the columns that identify an evaluation episode (a repeated one replaces the old rows)
KEY = ("policy", "failure", "eval_seed")


@dataclass(frozen=True)
class Failure:
    """One failure to evaluate under: its name, its spec, and for a sweep's member the sweep's
    name (``MODE:PARAM``) and the swept value."""

    name: str
    spec: Any
    sweep: str = ""
    severity: float = float("nan")


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_failure(text: str) -> Failure:
    """A preset name or a JSON spec (checked against the run's task when evaluated)."""
    text = text.strip()
    if text.startswith(("{", "[")):
        try:
            spec = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"--failure {text!r}: not valid JSON ({err})") from None
        return Failure(name=json.dumps(spec, separators=(",", ":")), spec=spec)
    return Failure(name=text, spec=text)


def parse_sweep(text: str) -> list[Failure]:
    """``MODE:PARAM=V1,V2,...[:NAME=VALUE...]`` -> one failure per value.

    >>> [(f.name, f.severity) for f in parse_sweep("delay:steps=0,1,3")]
    [('delay:steps=0', 0.0), ('delay:steps=1', 1.0), ('delay:steps=3', 3.0)]
    >>> parse_sweep("packet_loss:p=0.1:burst=5")[0].spec
    {'mode': 'packet_loss', 'p': 0.1, 'burst': 5}
    """
    mode, *parts = text.strip().split(":")
    if not parts or "=" not in parts[0] or mode not in failures.MODES:
        raise ValueError(
            f"--sweep {text!r}: expected MODE:PARAM=V1,V2,... with MODE one of "
            f"{', '.join(failures.MODES)} (e.g. delay:steps=0,1,2,3,5,8)"
        )
    param, _, values = parts[0].partition("=")
    fixed = {}
    for part in parts[1:]:
        name, eq, value = part.partition("=")
        if not eq:
            raise ValueError(f"--sweep {text!r}: {part!r} is not NAME=VALUE")
        fixed[name] = _value(value)
    out = []
    for raw in values.split(","):
        value = _value(raw)
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ValueError(f"--sweep {text!r}: the swept value {raw!r} is not a number")
        out.append(Failure(name=f"{mode}:{param}={raw}", spec={"mode": mode, param: value, **fixed},
                           sweep=f"{mode}:{param}", severity=float(value)))  # fmt: skip
    return out


def evaluate_run(run_dir: Path, chosen: list[Failure], policies: list[str], episodes: int,
                 seed: int | None = None) -> pd.DataFrame:  # fmt: skip
    """Evaluate one finished run's policy under ``chosen`` and merge the rows into its
    ``evals-extra.parquet``; returns the new rows."""
    import tasks
    from protocols.run import eval_seed
    from protocols.train import run_episode

    run_dir = Path(run_dir)
    run = json.loads((run_dir / store.SPEC).read_text())["run"]
    task = run["task"]
    agent, info = policy_file.load(run_dir)
    modes = [p for p in policies if p in agent.modes]
    base = int(run["seed"]) if seed is None else seed
    limit = {"max_episode_steps": run["max_episode_steps"]} if run.get("max_episode_steps") else {}
    layers = {f.name: failures.validate(f.spec, task) for f in chosen}  # bad specs fail first
    rows = []
    for failure in chosen:
        env = failures.make(tasks.make(task, **limit), failure.spec, task=task)
        try:
            for mode in modes:
                for k in range(episodes):
                    s = eval_seed(base, k)
                    ep = run_episode(env, agent, s, learn=False, mode=mode, deterministic=True)
                    rows.append({
                        "episode_trained": int(info["info"].get("episodes_trained", -1)),
                        "policy": mode, "failure": failure.name, "eval_seed": s,
                        "score": ep.score, "steps": ep.steps,
                        "failure_fraction": ep.failure_fraction,
                        "failure_spec": json.dumps(layers[failure.name]), "sweep": failure.sweep,
                        "severity": failure.severity, "seed_base": base,
                    })  # fmt: skip
        finally:
            env.close()
    new = pd.DataFrame(rows)
    path = run_dir / EVALS_EXTRA
    if path.exists() and len(new):
        old = pd.read_parquet(path)
        keep = ~old.set_index(list(KEY)).index.isin(new.set_index(list(KEY)).index)
        merged = pd.concat([old[keep], new], ignore_index=True)
    else:
        merged = new if len(new) else (pd.read_parquet(path) if path.exists() else new)
    if len(merged):
        store.write_parquet(path, merged)
    return new


def runs_with_policies(
    target: Path, policies: list[str] | None = None
) -> tuple[list[Path], list[tuple[Path, str]]]:
    """The run directories under ``target`` (a run or a store) that can be evaluated (with one of
    ``policies``, if given), and the others with the reason."""
    target = Path(target)
    runs = [target] if (target / store.SPEC).exists() else list(store.iter_runs(target))
    ready, skipped = [], []
    for run in runs:
        if not store.is_done(run):
            skipped.append((run, "not finished"))
        elif not (run / store.POLICY).exists():
            skipped.append((run, f"no {store.POLICY} (finished by an older version)"))
        elif policies is not None and not set(policies) & set(modes := _modes(run)):
            skipped.append((run, f"its method has none of the policies {', '.join(policies)} "
                                 f"(it has {', '.join(modes)})"))  # fmt: skip
        else:
            ready.append(run)
    return ready, skipped


def _modes(run_dir: Path) -> tuple[str, ...]:
    """The act modes of a run's trained agent, read from its policy file's agent class."""
    contents = policy_file.peek(run_dir)
    return tuple(policy_file.agent_class(contents).modes)
