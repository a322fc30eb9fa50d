"""The single-run trainer: one task, one method, one seed, online learning for N episodes.

A run is written in the results-store format (``protocols.store``): ``spec.json`` first,
``episodes.parquet`` (one row per training episode: ``episode, steps, score``, the episode mean of
every metric the agent reports (``w, d, H_fb, H_ff, delta``, each loss term, ...), ``wall_s``,
``diverged``), then ``done``. A NaN or Inf in a metric (losses included) or in the agent's
parameters stops the run cleanly with ``diverged = true`` on that episode.

Randomness: the run seed is split with ``numpy.random.SeedSequence(seed).spawn`` into independent
streams for the agent and the environment; episode ``i`` resets the env (and its failure wrappers,
which salt the seed with their own key) with a seed derived from ``(seed, i)``, so a run resumed
at episode ``i`` meets the same episodes as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

import tasks
from protocols import failures, methods, store
from protocols import policy as policy_file

__all__ = [
    "RunResult",
    "RunSpec",
    "StaleRunError",
    "agent_seed",
    "check_config",
    "computation",
    "episode_seed",
    "eval_seed",
    "evaluate",
    "finished_result",
    "is_finite_agent",
    "method_overrides",
    "run_episode",
    "train_run",
]

CHECKPOINT = "checkpoint.pt"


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
    #: evaluation schedule: ``{"every", "episodes", "policies", "failures": [{"name", "spec"}]}``
    #: (``protocols.spec.EvalSpec.to_dict``); None: no evaluation
    eval: dict[str, Any] | None = None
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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def identity(self) -> dict[str, Any]:
        """What the run id hashes: everything that changes the result."""
        out = self.to_dict()
        del out["checkpoint_every"]
        return out

    @property
    def run_id(self) -> str:
        return store.run_id(self.identity())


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


def is_finite_agent(agent: Any) -> bool:
    """False when any floating tensor in the agent's state is NaN or Inf."""

    def finite(obj: Any) -> bool:
        if isinstance(obj, torch.Tensor):
            return not obj.is_floating_point() or bool(torch.isfinite(obj).all())
        if isinstance(obj, Mapping):
            return all(finite(v) for v in obj.values())
        if isinstance(obj, list | tuple):
            return all(finite(v) for v in obj)
        return True

    return finite(agent.state_dict())


def method_overrides(spec: RunSpec) -> dict[str, Any]:
    """The run's overrides, plus the episode limit for a method that declares a
    ``max_episode_steps`` config field (e.g. ``time-augmented``'s T_max) and was not given one:
    ``spec.max_episode_steps``, else the task's limit. Not part of the run's identity: it
    follows from the task and the spec."""
    return methods.task_defaults(spec.method, spec.task, spec.overrides, spec.max_episode_steps)


def run_config(spec: RunSpec) -> dict[str, Any] | None:
    """The method's full configuration for ``spec``, defaults included (None for a method
    registered without a config class), as ``spec.json`` records it."""
    return methods.resolved_config(spec.method, method_overrides(spec))


class StaleRunError(ValueError):
    """A stored run was trained under another configuration than the one its spec builds now."""


def _recorded_run(run_dir: Path, spec: RunSpec) -> dict[str, Any] | None:
    """``run_dir``'s ``spec.json`` if it holds ``spec``'s run (the same run id), else None."""
    path = Path(run_dir) / store.SPEC
    if not path.exists():
        return None
    recorded = json.loads(path.read_text())
    return recorded if recorded.get("run_id") == spec.run_id else None


def computation(spec: RunSpec) -> dict[str, Any]:
    """How ``spec``'s numbers are computed in this process, beyond its configuration: the kernels
    of the seed-batched method (``fused``: :mod:`fffb.fused`, or ``eager``; the same for a run
    alone and in a group of any size), ATen's CPU capability (SIMD width: AVX2 and AVX-512
    round some functions differently) and the torch version. A seed's numbers depend on these
    and on nothing else of the machine or the batch; ``spec.json`` records them per session."""
    from fffb import fused

    batchable = methods.batchable(spec.method)
    return {
        "kernels": "fused" if batchable and fused.enabled_by_default() else "eager",
        "cpu_capability": torch.backends.cpu.get_cpu_capability().lower(),
        "torch": torch.__version__,
    }


def check_config(run_dir: Path, spec: RunSpec, recorded: dict[str, Any] | None = None) -> None:
    """Raise :class:`StaleRunError` if ``run_dir`` holds ``spec``'s run trained (in any of its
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
    previous = recorded if recorded is not None else _recorded_run(run_dir, spec)
    if previous is None:
        return
    sessions = [previous, *previous.get("resumed", [])]
    what = f"{run_dir} ({spec.task} {spec.method} seed {spec.seed})"
    now = run_config(spec)
    for old in (s.get("config") for s in sessions):
        if now is None or old is None or old == now:
            continue
        raise StaleRunError(
            f"{what} was trained under another {spec.method} configuration than this code builds "
            f"({_changes(old, now)}); its run id covers only the protocol's overrides, so it "
            "would pass for this run. Delete the run directory to train it under the current "
            "configuration, or write to a new store (--out)."
        )
    how = computation(spec)
    for old in (s.get("computation") for s in sessions):
        if old is None or old == how:
            continue
        raise StaleRunError(
            f"{what} was computed another way than this process would compute it "
            f"({_changes(old, how)}); its numbers would not be this machine's. Run it where it "
            "was computed (for kernels: FFFB_FUSED=0 selects eager, unset selects fused), "
            "delete the run directory, or write to a new store (--out)."
        )


def _changes(old: dict[str, Any], now: dict[str, Any]) -> str:
    return ", ".join(
        f"{k}: {old.get(k)!r} then, {now.get(k)!r} now"
        for k in sorted(set(old) | set(now))
        if old.get(k) != now.get(k)
    )


def resume_point(out: Path, spec: RunSpec) -> Path | None:
    """The checkpoint to resume ``spec``'s run from (None: start afresh); raises
    :class:`StaleRunError` for a run stored under another configuration."""
    checkpoint = Path(out) / CHECKPOINT
    recorded = _recorded_run(out, spec) if checkpoint.exists() else None
    if recorded is None:
        return None
    check_config(out, spec, recorded)
    if "computation" not in recorded:
        raise StaleRunError(
            f"{out} ({spec.task} {spec.method} seed {spec.seed}) holds a checkpoint of a run whose "
            "spec.json does not record how it was computed (written before batch-invariant "
            "numerics): resumed, its episodes would mix two computations. Delete the run "
            "directory to train it afresh, or write to a new store (--out)."
        )
    return checkpoint


def record_session(out: Path, spec: RunSpec, start_episode: int) -> None:
    """Write ``spec.json`` for a run starting at episode 0, or append this session (its
    configuration, commit and versions) to ``resumed`` for a run resumed at ``start_episode``,
    so a report can tell which code trained which episodes."""
    session = {"config": run_config(spec), "computation": computation(spec), **store.provenance()}
    path = Path(out) / store.SPEC
    if start_episode == 0:
        store.write_json(path, {"run_id": spec.run_id, "run": spec.to_dict(), **session})
        return
    spec_file = json.loads(path.read_text())
    spec_file.setdefault("resumed", []).append({"episode": start_episode, **session})
    store.write_json(path, spec_file)


def make_env(spec: RunSpec):
    overrides = {}
    if spec.max_episode_steps is not None:
        overrides["max_episode_steps"] = spec.max_episode_steps
    env = tasks.make(spec.task, **overrides)
    return failures.make(env, spec.train_failure, task=spec.task)


@dataclass
class Episode:
    score: float
    steps: int
    #: episode means of the agent's metrics (learning episodes only)
    metrics: dict[str, float]
    diverged: bool
    #: share of steps with a failure active (``info["failure"]["active"]``)
    failure_fraction: float


def run_episode(
    env, agent, seed: int, *, learn: bool, mode: str = "composed", deterministic: bool = False
) -> Episode:
    """One episode from ``env.reset(seed=seed)``; with ``learn`` the agent observes every
    transition (one online update per step)."""
    agent.reset()
    obs, _ = env.reset(seed=seed)
    score, steps, active, diverged = 0.0, 0, 0, False
    means = StepMeans(getattr(agent, "sampled_metrics", frozenset()))
    done = False
    while not done:
        action = agent.act(obs, mode=mode, deterministic=deterministic)
        next_obs, reward, terminated, truncated, info = env.step(action)
        score += float(reward)
        steps += 1
        active += bool(info.get("failure", {}).get("active", False))
        if learn:
            metrics = agent.observe(obs, action, float(reward), next_obs, terminated, truncated)
            if not means.add(metrics):
                diverged = True
                break
        obs = next_obs
        done = terminated or truncated
    return Episode(score, steps, means.means(), diverged, active / steps)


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


def evaluate(
    agent,
    envs: dict[str, Any],
    schedule: dict[str, Any],
    seed: int,
    episode_trained: int,
    modes: tuple[str, ...],
) -> list[dict[str, Any]]:
    """Deterministic evaluation of each policy (those of ``schedule["policies"]`` the method
    has) under each failure, on the paired seeds :func:`eval_seed`; one row per episode."""
    rows = []
    for policy in schedule["policies"]:
        if policy not in modes:
            continue
        for failure in schedule["failures"]:
            for k in range(schedule["episodes"]):
                s = eval_seed(seed, k)
                ep = run_episode(
                    envs[failure["name"]], agent, s, learn=False, mode=policy, deterministic=True
                )
                rows.append(
                    {
                        "episode_trained": episode_trained,
                        "policy": policy,
                        "failure": failure["name"],
                        "eval_seed": s,
                        "score": ep.score,
                        "steps": ep.steps,
                        "failure_fraction": ep.failure_fraction,
                    }
                )
    return rows


def _eval_due(schedule: dict[str, Any] | None, trained: int, total: int) -> bool:
    if not schedule or schedule["episodes"] < 1:
        return False
    every = schedule["every"]
    return trained == total or (every > 0 and trained % every == 0)


def keep_policy(out: Path, spec: RunSpec, trained: int, agent_class: type, config, state,
                env) -> None:  # fmt: skip
    """Write a finished run's ``policy.pt`` (:mod:`protocols.policy`); nothing for an agent
    without a policy state."""
    if state is None:
        return
    policy_file.save(out, policy_file.payload(
        agent_class, config, int(np.prod(env.observation_space.shape)), env.action_space.low,
        env.action_space.high, agent_seed(spec.seed), state, run_id=spec.run_id,
        method=spec.method, task=spec.task, episodes_trained=int(trained),
    ))  # fmt: skip


def _save_checkpoint(out: Path, trained: int, agent, rows, eval_rows) -> None:
    import io

    buffer = io.BytesIO()
    torch.save(
        {"episode": trained, "agent": agent.state_dict(), "rows": rows, "eval_rows": eval_rows},
        buffer,
    )
    store.atomic_write_bytes(out / CHECKPOINT, buffer.getvalue())
    _write_frames(out, rows, eval_rows)


def _write_frames(out: Path, rows, eval_rows) -> None:
    store.write_parquet(out / store.EPISODES, pd.DataFrame(rows))
    if eval_rows:
        store.write_parquet(out / store.EVALS, pd.DataFrame(eval_rows))


def train_run(
    spec: RunSpec,
    out: Path,
    *,
    progress: Callable[[dict[str, Any]], None] | None = None,
    stop_after: int | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> RunResult:
    """Train ``spec`` online and write it to ``out`` (the run directory).

    With ``spec.checkpoint_every`` > 0 the agent is saved every K episodes, and a run directory
    holding a checkpoint of the same spec resumes from it: the result is the same as an
    uninterrupted run's (wall times aside). ``stop_after`` ends the process-free part early
    (tests use it to simulate an interruption); the run is then left without ``done``.
    ``should_stop`` (:mod:`protocols.interrupt`) is polled at every episode boundary: once it
    returns True the run saves a checkpoint there (after the evaluation due there, if any) and
    returns with ``interrupted_at`` set, whatever ``checkpoint_every`` is.

    A method with a seed-batched implementation (the method and its ablations) is trained as a
    group of one seed by :func:`protocols.batched.train_group`: the same code and kernels as in
    any sweep, so a seed's numbers are the same alone and batched.
    """
    from protocols import methods as registry

    out = Path(out)
    store.prepare_run_dir(out, spec.run_id)  # another run's directory is refused, untouched
    if store.is_done(out):
        check_config(out, spec)
        return finished_result(out)
    if registry.batchable(spec.method):
        from protocols.batched import train_group

        each = None if progress is None else (lambda _i, row: progress(row))
        return train_group([spec], [out], progress=each, stop_after=stop_after,
                           should_stop=should_stop)[0]  # fmt: skip
    torch.set_num_threads(1)
    checkpoint = resume_point(out, spec)  # before anything is built: a stale run fails fast
    env = make_env(spec)
    agent = methods.make(
        spec.method,
        env.observation_space,
        env.action_space,
        seed=agent_seed(spec.seed),
        **method_overrides(spec),
    )
    modes = registry.modes(spec.method)
    eval_envs = {}
    if spec.eval:
        for failure in spec.eval["failures"]:
            eval_env = tasks.make(
                spec.task,
                **({"max_episode_steps": spec.max_episode_steps} if spec.max_episode_steps else {}),
            )
            eval_envs[failure["name"]] = failures.make(eval_env, failure["spec"], task=spec.task)
    rows: list[dict[str, Any]] = []
    eval_rows: list[dict[str, Any]] = []
    start_episode = 0
    if checkpoint is not None:
        state = torch.load(checkpoint, weights_only=True)
        agent.load_state_dict(state["agent"])
        rows, eval_rows = list(state["rows"]), list(state["eval_rows"])
        start_episode = int(state["episode"])
    record_session(out, spec, start_episode)
    diverged = False
    for episode in range(start_episode, spec.episodes):
        if stop_after is not None and episode >= stop_after:
            env.close()
            return RunResult(run_dir=out, episodes=pd.DataFrame(rows), diverged=False)
        start = time.perf_counter()
        ep = run_episode(env, agent, episode_seed(spec.seed, episode), learn=True)
        diverged = ep.diverged or not is_finite_agent(agent)
        row = {
            "episode": episode,
            "steps": ep.steps,
            "score": ep.score,
            **ep.metrics,
            "wall_s": time.perf_counter() - start,
            "diverged": diverged,
        }
        rows.append(row)
        if progress is not None:
            progress(row)
        if diverged:
            break
        trained = episode + 1
        if _eval_due(spec.eval, trained, spec.episodes):
            eval_rows += evaluate(agent, eval_envs, spec.eval, spec.seed, trained, modes)
        due = bool(spec.checkpoint_every) and trained % spec.checkpoint_every == 0
        stop = should_stop is not None and should_stop()
        if (due or stop) and trained < spec.episodes:
            _save_checkpoint(out, trained, agent, rows, eval_rows)
            if stop:
                env.close()
                for eval_env in eval_envs.values():
                    eval_env.close()
                return RunResult(run_dir=out, episodes=pd.DataFrame(rows), diverged=False,
                                 interrupted_at=trained)  # fmt: skip
    env.close()
    for eval_env in eval_envs.values():
        eval_env.close()
    _write_frames(out, rows, eval_rows)
    if not diverged and getattr(agent, "cfg", None) is not None:
        keep_policy(out, spec, len(rows), type(agent), agent.cfg, agent.policy_state(), env)
    (out / CHECKPOINT).unlink(missing_ok=True)
    store.mark_done(out)
    return RunResult(run_dir=out, episodes=pd.DataFrame(rows), diverged=diverged)
