"""A training run: what it is, how it is built, and the files it leaves in the results store.

Both trainers (:mod:`protocols.train`, one seed; :mod:`protocols.batched`, a group of seeds)
take everything about a run from here:

* **What a run is.** :class:`RunSpec` (its hash is the run id), with its evaluation schedule as a
  typed :class:`protocols.spec.EvalSpec`; :func:`resolve` computes once what follows from a spec
  and this process (the method's overrides and full configuration, and how its numbers are
  computed).
* **Its seeds.** The run seed is split with ``numpy.random.SeedSequence([seed, stream, ...])``
  into independent streams: the agent's (:func:`agent_seed`), the reset seed of training episode
  ``i`` (:func:`episode_seed`) and of evaluation episode ``k`` (:func:`eval_seed`). A run resumed
  at episode ``i`` meets the same episodes as an uninterrupted one; every policy, method and
  evaluation time of a seed meets the same evaluation episodes.
* **Its envs.** :func:`make_env` (training, with the training failure) and
  :func:`make_eval_envs` (one per evaluation failure).
* **Its rows.** :func:`episode_row` (``episodes.parquet``: ``episode, steps, score``, the episode
  mean of every metric the agent reports (:class:`StepMeans`), ``wall_s``, ``diverged``) and
  :func:`eval_row` (``evals.parquet``).
* **Its directory's lifecycle.** :func:`open_run` (refuse another run's directory), a stored run's
  checks (:func:`check_config`, :func:`resume_point`: a run trained under another configuration
  or computed another way is a :class:`StaleRunError`), :func:`record_session` (``spec.json``),
  :func:`save_checkpoint` / :func:`load_checkpoint`, and :func:`finish` (frames, ``policy.pt``,
  ``done``). A NaN or Inf in a metric or in the agent's parameters ends a run cleanly with
  ``diverged = true`` on that episode: a result, not an error.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

import tasks
from protocols import failures, methods, store
from protocols import policy as policy_file
from protocols.spec import EvalSpec

__all__ = [
    "KEEP_CHECKPOINTS",
    "Checkpoint",
    "Resolved",
    "RunResult",
    "RunSpec",
    "StaleRunError",
    "StepMeans",
    "agent_seed",
    "check_config",
    "close_envs",
    "computation",
    "episode_row",
    "episode_seed",
    "eval_row",
    "eval_seed",
    "finish",
    "finished_result",
    "keep_checkpoints",
    "kept_checkpoint",
    "load_checkpoint",
    "make_env",
    "make_eval_envs",
    "method_overrides",
    "open_run",
    "policy_payload",
    "record_session",
    "resolve",
    "resume_point",
    "save_checkpoint",
    "write_frames",
]


@dataclass(kw_only=True)
class RunSpec:
    """Everything that defines a training run (its hash is the run id)."""

    task: str
    method: str
    seed: int
    episodes: int
    #: config fields of the method, e.g. ``{"beta_a": 0.0}``
    overrides: dict[str, Any] = field(default_factory=dict)
    #: failure during training: a preset name, a spec dict or a list of them
    train_failure: Any = "none"
    #: the task's episode limit, unless given
    max_episode_steps: int | None = None
    #: evaluation schedule (a dict in :meth:`EvalSpec.to_dict`'s form is converted); None: no
    #: evaluation
    eval: EvalSpec | None = None
    #: save the agent every K episodes so an interrupted run resumes (0: never; a stop request
    #: saves too, :mod:`protocols.interrupt`); not part of the run's identity, since it does not
    #: change the result
    checkpoint_every: int = 25

    def __post_init__(self) -> None:
        tasks.get(self.task)  # unknown names fail here, listing the valid ones
        if self.method not in methods.names():
            raise ValueError(f"unknown method {self.method!r}; valid methods: {methods.names()}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"episodes must be a positive integer, got {self.episodes!r}")
        if isinstance(self.eval, Mapping):
            self.eval = EvalSpec.from_dict(self.eval)
        if self.eval is not None and not isinstance(self.eval, EvalSpec):
            raise TypeError(f"eval must be an EvalSpec, a dict or None, got {self.eval!r}")

    def to_dict(self) -> dict[str, Any]:
        """The spec as ``spec.json`` records it (``run``), JSON types only."""
        return {
            "task": self.task,
            "method": self.method,
            "seed": self.seed,
            "episodes": self.episodes,
            "overrides": dict(self.overrides),
            "train_failure": self.train_failure,
            "max_episode_steps": self.max_episode_steps,
            "eval": None if self.eval is None else self.eval.to_dict(),
            "checkpoint_every": self.checkpoint_every,
        }

    def identity(self) -> dict[str, Any]:
        """What the run id hashes: everything that changes the result."""
        out = self.to_dict()
        del out["checkpoint_every"]
        return out

    @property
    def run_id(self) -> str:
        return store.run_id(self.identity())

    @property
    def label(self) -> str:
        return f"{self.task} {self.method} seed {self.seed}"


@dataclass
class RunResult:
    run_dir: Path
    episodes: pd.DataFrame
    diverged: bool
    #: True when the run was found done and nothing was trained
    already_done: bool = False
    #: the episode count at which a stop request ended the run early (checkpoint saved there)
    interrupted_at: int | None = None


def finished_result(run_dir: Path) -> RunResult:
    """The result of a run already ``done`` in ``run_dir``, read from its files."""
    episodes = pd.read_parquet(Path(run_dir) / store.EPISODES)
    diverged = bool(episodes["diverged"].any()) if "diverged" in episodes else False
    return RunResult(run_dir=Path(run_dir), episodes=episodes, diverged=diverged,
                     already_done=True)  # fmt: skip


# -- seeds ---------------------------------------------------------------------------------------


def _derive(seed: int, *key: int) -> int:
    return int(np.random.SeedSequence([seed, *key]).generate_state(1)[0])


def agent_seed(seed: int) -> int:
    """The agent's seed, derived from the run seed (stream 0)."""
    return _derive(seed, 0)


def episode_seed(seed: int, episode: int) -> int:
    """The env's reset seed for training episode ``episode`` (stream 1)."""
    return _derive(seed, 1, episode)


def eval_seed(seed: int, k: int) -> int:
    """The reset seed of evaluation episode ``k`` (stream 2): the same for every policy, method
    and evaluation time of run seed ``seed``, so every policy meets the same failure traces."""
    return _derive(seed, 2, k)


# -- what follows from a spec --------------------------------------------------------------------


def method_overrides(spec: RunSpec) -> dict[str, Any]:
    """The run's overrides, plus the episode limit for a method that declares a
    ``max_episode_steps`` config field (e.g. ``time-augmented``'s T_max) and was not given one:
    ``spec.max_episode_steps``, else the task's limit. Not part of the run's identity: it
    follows from the task and the spec."""
    return methods.task_defaults(spec.method, spec.task, spec.overrides, spec.max_episode_steps)


def computation(spec: RunSpec) -> dict[str, Any]:
    """How ``spec``'s numbers are computed in this process, beyond its configuration: the kernels
    of the seed-batched method (``fused``: :mod:`fffb.fused`, ``compiled``:
    :mod:`fffb.compiled`, or ``eager``; the same for a run alone and in a group of any size),
    ATen's CPU capability (SIMD width: AVX2 and AVX-512 round some functions differently),
    MKL's code-path mode (:mod:`fffb.blas`) and the torch version, and for a seed-batched
    method whose learner is on a GPU (:mod:`fffb.device`) that GPU and the CUDA version (a run
    on the CPU records no device). A seed's numbers depend on these and on nothing else of the
    machine or the batch; ``spec.json`` records them per session."""
    from fffb import blas, device

    out = {
        "kernels": methods.kernels(spec.method),
        "cpu_capability": torch.backends.cpu.get_cpu_capability().lower(),
        "blas": blas.mode(),
        "torch": torch.__version__,
    }
    if methods.batchable(spec.method):
        out.update(device.describe(device.default_device()))
    return out


@dataclass(frozen=True)
class Resolved:
    """A run spec with what follows from it in this process, computed once (:func:`resolve`)."""

    spec: RunSpec
    #: the overrides the method is built with (:func:`method_overrides`)
    overrides: dict[str, Any]
    #: the method's full configuration, defaults included, as ``spec.json`` records it (None
    #: for a method registered without a config class)
    config: dict[str, Any] | None
    #: :func:`computation`
    computation: dict[str, Any]


def resolve(spec: RunSpec) -> Resolved:
    """``spec`` resolved: its overrides, configuration and computation."""
    overrides = method_overrides(spec)
    return Resolved(spec, overrides, methods.resolved_config(spec.method, overrides),
                    computation(spec))  # fmt: skip


# -- envs ----------------------------------------------------------------------------------------


def _task_env(spec: RunSpec):
    limit = {} if spec.max_episode_steps is None else {"max_episode_steps": spec.max_episode_steps}
    return tasks.make(spec.task, **limit)


def make_env(spec: RunSpec):
    """The training env: the task (with the spec's episode limit) under the training failure."""
    return failures.make(_task_env(spec), spec.train_failure, task=spec.task)


def make_eval_envs(spec: RunSpec) -> dict[str, Any]:
    """One env per evaluation failure of ``spec``, by failure name (none without a schedule)."""
    entries = spec.eval.failures if spec.eval is not None else ()
    return {f.name: failures.make(_task_env(spec), f.spec, task=spec.task) for f in entries}


def close_envs(env, eval_envs: Mapping[str, Any]) -> None:
    """Close a run's training env (None: a caller with evaluation envs only) and its evaluation
    envs."""
    if env is not None:
        env.close()
    for eval_env in eval_envs.values():
        eval_env.close()


# -- rows ----------------------------------------------------------------------------------------


class StepMeans:
    """The running means over an episode of an agent's step metrics. A metric named in
    ``sampled`` (``Agent.sampled_metrics``) is NaN on the steps it is not measured: its mean is
    over the measured steps (NaN if none), and a NaN there is no divergence."""

    def __init__(self, sampled: frozenset[str] = frozenset()) -> None:
        self.sampled = sampled
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, values: Mapping[str, float]) -> bool:
        """Fold in one step's metrics; False if one of them is not finite (a divergence)."""
        finite = True
        for k, v in values.items():
            if k not in self.sums:
                self.sums[k], self.counts[k] = 0.0, 0
            if k in self.sampled and math.isnan(v):
                continue
            self.sums[k] += v
            self.counts[k] += 1
            finite = finite and math.isfinite(v)
        return finite

    def means(self) -> dict[str, float]:
        return {k: s / self.counts[k] if self.counts[k] else math.nan
                for k, s in self.sums.items()}  # fmt: skip


def episode_row(episode: int, steps: int, score: float, metrics: Mapping[str, float],
                wall_s: float, diverged: bool) -> dict[str, Any]:  # fmt: skip
    """One row of ``episodes.parquet``."""
    return {"episode": episode, "steps": steps, "score": score, **metrics, "wall_s": wall_s,
            "diverged": diverged}  # fmt: skip


def eval_row(episode_trained: int, policy: str, failure: str, seed: int, score: float,
             steps: int, active_steps: int) -> dict[str, Any]:  # fmt: skip
    """One row of ``evals.parquet``: an evaluation episode from reset seed ``seed`` after
    ``episode_trained`` training episodes; ``failure_fraction`` is the share of its steps with the
    failure active (``info["failure"]["active"]``)."""
    return {"episode_trained": episode_trained, "policy": policy, "failure": failure,
            "eval_seed": seed, "score": score, "steps": steps,
            "failure_fraction": active_steps / steps}  # fmt: skip


# -- the run directory ---------------------------------------------------------------------------


class StaleRunError(ValueError):
    """A stored run was trained under another configuration than the one its spec builds now."""


def open_run(out: Path, spec: RunSpec) -> Path:
    """Create (or reopen) ``spec``'s run directory ``out``; another run's is refused untouched
    (:func:`protocols.store.prepare_run_dir`)."""
    return store.prepare_run_dir(Path(out), spec.run_id)


def _recorded_run(run_dir: Path, spec: RunSpec) -> dict[str, Any] | None:
    """``run_dir``'s ``spec.json`` if it holds ``spec``'s run (the same run id), else None."""
    path = Path(run_dir) / store.SPEC
    if not path.exists():
        return None
    recorded = json.loads(path.read_text())
    return recorded if recorded.get("run_id") == spec.run_id else None


def check_config(run_dir: Path, run: Resolved, recorded: dict[str, Any] | None = None) -> None:
    """Raise :class:`StaleRunError` if ``run_dir`` holds ``run``'s run trained (in any of its
    sessions) under a method configuration, or computed in a way (:func:`computation`), other
    than the one this process would use (``recorded``: its ``spec.json``, when the caller has
    read it already).

    The run id hashes the protocol's overrides, not the defaults, so after a default changes
    (e.g. ``lstm_lr_scale``) a store's old run still carries the id the protocol expects: skipped
    as done or resumed from its checkpoint, it would mix two configurations silently. Likewise
    a run computed with other kernels, on a CPU of another SIMD width or with another torch has
    other numbers than this process would give it: resumed, its episodes would mix two
    computations; reused, the store would hold a run that this machine cannot reproduce. Runs
    stored before configurations (or computations) were recorded carry none and are not
    checked for them."""
    spec = run.spec
    previous = recorded if recorded is not None else _recorded_run(run_dir, spec)
    if previous is None:
        return
    sessions = [previous, *previous.get("resumed", [])]
    what = f"{run_dir} ({spec.label})"
    for old in (s.get("config") for s in sessions):
        if run.config is None or old is None or old == run.config:
            continue
        raise StaleRunError(
            f"{what} was trained under another {spec.method} configuration than this code builds "
            f"({_changes(old, run.config)}); its run id covers only the protocol's overrides, so "
            "it would pass for this run. Delete the run directory to train it under the current "
            "configuration, or write to a new store (--out)."
        )
    for old in (s.get("computation") for s in sessions):
        if old is None or old == run.computation:
            continue
        raise StaleRunError(
            f"{what} was computed another way than this process would compute it "
            f"({_changes(old, run.computation)}); its numbers would not be this machine's. Run it "
            "where it was computed (for kernels: FFFB_KERNELS=eager, fused or compiled, or "
            "--kernels; for a GPU: --device), delete the run directory, or write to a new store "
            "(--out)."
        )


def _changes(old: dict[str, Any], now: dict[str, Any]) -> str:
    return ", ".join(
        f"{k}: {old.get(k)!r} then, {now.get(k)!r} now"
        for k in sorted(set(old) | set(now))
        if old.get(k) != now.get(k)
    )


def resume_point(out: Path, run: Resolved) -> Path | None:
    """The checkpoint to resume ``run`` from (None: start afresh); raises
    :class:`StaleRunError` for a run stored under another configuration."""
    checkpoint = Path(out) / store.CHECKPOINT
    recorded = _recorded_run(out, run.spec) if checkpoint.exists() else None
    if recorded is None:
        return None
    check_config(out, run, recorded)
    if "computation" not in recorded:
        raise StaleRunError(
            f"{out} ({run.spec.label}) holds a checkpoint of a run whose spec.json does not "
            "record how it was computed (written before batch-invariant numerics): resumed, its "
            "episodes would mix two computations. Delete the run directory to train it afresh, "
            "or write to a new store (--out)."
        )
    return checkpoint


def record_session(out: Path, run: Resolved, start_episode: int) -> None:
    """Write ``spec.json`` for a run starting at episode 0, or append this session (its
    configuration, commit and versions) to ``resumed`` for a run resumed at ``start_episode``,
    so a report can tell which code trained which episodes."""
    session = {"config": run.config, "computation": run.computation, **store.provenance()}
    path = Path(out) / store.SPEC
    if start_episode == 0:
        store.write_json(path, {"run_id": run.spec.run_id, "run": run.spec.to_dict(), **session})
        return
    spec_file = json.loads(path.read_text())
    spec_file.setdefault("resumed", []).append({"episode": start_episode, **session})
    store.write_json(path, spec_file)


@dataclass
class Checkpoint:
    """What a checkpoint holds: the episodes trained, the agent's state and the rows so far."""

    episode: int
    agent: dict[str, Any]
    rows: list[dict[str, Any]]
    eval_rows: list[dict[str, Any]]


#: set (to 1) by ``fffb run / train --keep-checkpoints``, here and in the workers: every
#: checkpoint is also kept as ``checkpoints/episode-NNNN.pt`` (:func:`kept_checkpoint`)
KEEP_CHECKPOINTS = "FFFB_KEEP_CHECKPOINTS"


def keep_checkpoints() -> bool:
    """Whether this process keeps every checkpoint (:data:`KEEP_CHECKPOINTS`)."""
    return os.environ.get(KEEP_CHECKPOINTS, "") not in ("", "0")


def kept_checkpoint(run_dir: Path, episode: int) -> Path:
    """Where a run kept its checkpoint after ``episode`` trained episodes (with
    ``--keep-checkpoints``; a finished run keeps them too). They are a run's history, not its
    result: ``fffb export`` leaves them out."""
    return Path(run_dir) / store.CHECKPOINTS / f"episode-{int(episode):04d}.pt"


def save_checkpoint(out: Path, trained: int, agent_state: dict[str, Any], rows, eval_rows) -> None:
    """Save ``checkpoint.pt`` (an agent's ``state_dict``, the same format for both trainers) and
    the frames so far, so a report of a running store sees them; with :func:`keep_checkpoints`,
    a copy at :func:`kept_checkpoint` too (~6 MB per checkpoint of an fffb run on cart-pole),
    from which ``protocols.replay`` / ``protocols.probe`` / ``protocols.graft`` start."""
    buffer = io.BytesIO()
    torch.save({"episode": trained, "agent": agent_state, "rows": rows, "eval_rows": eval_rows},
               buffer)  # fmt: skip
    store.atomic_write_bytes(Path(out) / store.CHECKPOINT, buffer.getvalue())
    if keep_checkpoints():
        kept = kept_checkpoint(out, trained)
        kept.parent.mkdir(exist_ok=True)
        store.atomic_write_bytes(kept, buffer.getvalue())
    write_frames(out, rows, eval_rows)


def load_checkpoint(path: Path) -> Checkpoint:
    state = torch.load(path, weights_only=True)
    return Checkpoint(int(state["episode"]), state["agent"], list(state["rows"]),
                      list(state["eval_rows"]))  # fmt: skip


def write_frames(out: Path, rows, eval_rows) -> None:
    store.write_parquet(Path(out) / store.EPISODES, pd.DataFrame(rows))
    if eval_rows:
        store.write_parquet(Path(out) / store.EVALS, pd.DataFrame(eval_rows))


def policy_payload(spec: RunSpec, trained: int, agent_class: type, config, state,
                   env) -> dict[str, Any] | None:  # fmt: skip
    """A finished run's ``policy.pt`` contents (:mod:`protocols.policy`); None for an agent
    without a policy state."""
    if state is None:
        return None
    return policy_file.payload(
        agent_class, config, int(np.prod(env.observation_space.shape)), env.action_space.low,
        env.action_space.high, agent_seed(spec.seed), state, run_id=spec.run_id,
        method=spec.method, task=spec.task, episodes_trained=int(trained),
    )  # fmt: skip


def finish(out: Path, rows, eval_rows, policy: dict[str, Any] | None = None) -> RunResult:
    """End a run: its frames, its policy (``policy.pt``, unless None), no checkpoint, ``done``."""
    out = Path(out)
    write_frames(out, rows, eval_rows)
    if policy is not None:
        policy_file.save(out, policy)
    (out / store.CHECKPOINT).unlink(missing_ok=True)
    store.mark_done(out)
    episodes = pd.DataFrame(rows)
    diverged = bool(episodes["diverged"].any()) if "diverged" in episodes else False
    return RunResult(run_dir=out, episodes=episodes, diverged=diverged)
