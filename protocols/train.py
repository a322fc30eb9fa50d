"""The single-run trainer: one task, one method, one seed, online learning for N episodes.

What a run is, its seeds, envs, rows and files come from :mod:`protocols.run`; this module is the
loop: :func:`run_episode` (one episode, one online update per step) and :func:`train_run` (the
episodes of a run, its evaluations and checkpoints). A method with a seed-batched implementation
is trained by :func:`protocols.batched.train_group` even alone, so a seed's numbers are the same
alone and in any group.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from protocols import methods, store
from protocols import run as run_mod
from protocols.run import RunResult, RunSpec, StepMeans
from protocols.spec import EvalSpec

__all__ = ["Episode", "evaluate", "is_finite_agent", "run_episode", "train_run"]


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


@dataclass
class Episode:
    score: float
    steps: int
    #: episode means of the agent's metrics (learning episodes only)
    metrics: dict[str, float]
    diverged: bool
    #: steps with a failure active (``info["failure"]["active"]``)
    active_steps: int

    @property
    def failure_fraction(self) -> float:
        """The share of the episode's steps with a failure active."""
        return self.active_steps / self.steps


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
    return Episode(score, steps, means.means(), diverged, active)


def evaluate(agent, envs: dict[str, Any], schedule: EvalSpec, seed: int, episode_trained: int,
             modes: tuple[str, ...]) -> list[dict[str, Any]]:  # fmt: skip
    """Deterministic evaluation of each policy (those of ``schedule.policies`` the method has)
    under each failure, on the paired seeds :func:`protocols.run.eval_seed`; one row per
    episode."""
    rows = []
    for policy in schedule.policies:
        if policy not in modes:
            continue
        for failure in schedule.failures:
            for k in range(schedule.episodes):
                s = run_mod.eval_seed(seed, k)
                ep = run_episode(envs[failure.name], agent, s, learn=False, mode=policy,
                                 deterministic=True)  # fmt: skip
                rows.append(run_mod.eval_row(episode_trained, policy, failure.name, s, ep.score,
                                             ep.steps, ep.active_steps))  # fmt: skip
    return rows


def train_run(
    spec: RunSpec,
    out: Path,
    *,
    progress: Callable[[dict[str, Any]], None] | None = None,
    stop_after: int | None = None,
    should_stop: Callable[[], bool] | None = None,
    env_workers: int = 0,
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
    any sweep, so a seed's numbers are the same alone and batched. ``env_workers`` (K >= 1: its
    envs step in K worker processes, to the same numbers) is passed to it; a method without a
    seed-batched implementation steps its envs in this process whatever it is.
    """
    out = run_mod.open_run(out, spec)
    if store.is_done(out):
        run_mod.check_config(out, run_mod.resolve(spec))
        return run_mod.finished_result(out)
    if methods.batchable(spec.method):
        from protocols.batched import train_group

        each = None if progress is None else (lambda _i, row: progress(row))
        return train_group([spec], [out], progress=each, stop_after=stop_after,
                           should_stop=should_stop, env_workers=env_workers)[0]  # fmt: skip
    torch.set_num_threads(1)
    run = run_mod.resolve(spec)
    checkpoint = run_mod.resume_point(out, run)  # before anything is built: a stale run fails
    env = run_mod.make_env(spec)
    agent = methods.make(spec.method, env.observation_space, env.action_space,
                         seed=run_mod.agent_seed(spec.seed), **run.overrides)  # fmt: skip
    modes = methods.modes(spec.method)
    eval_envs = run_mod.make_eval_envs(spec)
    rows: list[dict[str, Any]] = []
    eval_rows: list[dict[str, Any]] = []
    start_episode = 0
    if checkpoint is not None:
        saved = run_mod.load_checkpoint(checkpoint)
        agent.load_state_dict(saved.agent)
        rows, eval_rows, start_episode = saved.rows, saved.eval_rows, saved.episode
    run_mod.record_session(out, run, start_episode)
    diverged = False
    for episode in range(start_episode, spec.episodes):
        if stop_after is not None and episode >= stop_after:
            run_mod.close_envs(env, eval_envs)
            return RunResult(run_dir=out, episodes=pd.DataFrame(rows), diverged=False)
        start = time.perf_counter()
        ep = run_episode(env, agent, run_mod.episode_seed(spec.seed, episode), learn=True)
        diverged = ep.diverged or not is_finite_agent(agent)
        row = run_mod.episode_row(episode, ep.steps, ep.score, ep.metrics,
                                  time.perf_counter() - start, diverged)  # fmt: skip
        rows.append(row)
        if progress is not None:
            progress(row)
        if diverged:
            break
        trained = episode + 1
        if spec.eval is not None and spec.eval.due(trained, spec.episodes):
            eval_rows += evaluate(agent, eval_envs, spec.eval, spec.seed, trained, modes)
        due = bool(spec.checkpoint_every) and trained % spec.checkpoint_every == 0
        stop = should_stop is not None and should_stop()
        if (due or stop) and trained < spec.episodes:
            run_mod.save_checkpoint(out, trained, agent.state_dict(), rows, eval_rows)
            if stop:
                run_mod.close_envs(env, eval_envs)
                return RunResult(run_dir=out, episodes=pd.DataFrame(rows), diverged=False,
                                 interrupted_at=trained)  # fmt: skip
    run_mod.close_envs(env, eval_envs)
    policy = None
    if not diverged and getattr(agent, "cfg", None) is not None:
        policy = run_mod.policy_payload(spec, len(rows), type(agent), agent.cfg,
                                        agent.policy_state(), env)  # fmt: skip
    return run_mod.finish(out, rows, eval_rows, policy)
