"""The seed-batched trainer: the runs of one group (same task, method and schedule; only the seed
differs) trained together by one batched agent (:class:`fffb.agent.BatchedAgent`, e.g.
:class:`fffb.method.BatchedFFFB`).

Each run is still its own run in the results store, with its own seeds, envs, rows and files
exactly as a single run has them (:mod:`protocols.run`). An episode that ends resets that run
alone, while the others go on. A run that reaches a checkpoint writes it (in the single-seed
agent's format, from its row of the batch) and trains on; a run that reaches an evaluation point,
its last episode or diverges leaves the batch (its state is copied back into the group), so the
batch only ever holds seeds that learn; a run that has ended is written as it leaves (unless an
evaluation is due), and once every run is at its point, the due evaluations run batched
(deterministic acting of all their seeds at once, each on its own eval env). Checkpoints
do not wait for the group because a batched step costs a fixed part plus a part per seed: a run
that waited at each checkpoint for the slowest one would make the group take, per checkpoint
interval, as many steps as its longest run there, at the fixed cost each. A group resumes from
the same files as single runs do (each run from its own last checkpoint, wherever the others
are), and an interrupted group resumes to the identical result.

The runs' envs (training and evaluation) step in this process one after another, or, with
``env_workers`` K >= 1, in K worker processes at once (:mod:`protocols.envpool`), to the same
numbers."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from fffb.agent import BatchedAgent
from protocols import envpool, methods
from protocols import run as run_mod
from protocols.envpool import TRAINING, EnvSet
from protocols.run import RunResult, RunSpec, StepMeans

__all__ = ["evaluate_group", "group_key", "train_group"]


def group_key(spec: RunSpec) -> str:
    """Runs with the same key can share a batch: everything that defines a run but the seed."""
    identity = spec.identity()
    del identity["seed"]
    return json.dumps(identity, sort_keys=True, default=str)


def _next_stop(spec: RunSpec, episode: int, stop_after: int | None) -> int:
    """The next episode count after ``episode`` where the run must leave its batch (an
    evaluation, the end, or ``stop_after``). Checkpoints are not among them: a run writes its
    checkpoint and trains on (:func:`_train_phase`)."""
    stops = [spec.episodes]
    if spec.eval is not None and spec.eval.episodes >= 1 and spec.eval.every > 0:
        every = spec.eval.every
        stops.append((episode // every + 1) * every)
    if stop_after is not None:
        stops.append(max(stop_after, episode))
    return min(s for s in stops if s > episode) if any(s > episode for s in stops) else episode


class _Episode:
    """The running sums of one training episode of one run."""

    def __init__(self, sampled: frozenset[str]) -> None:
        self.score, self.steps, self.diverged = 0.0, 0, False
        self.means = StepMeans(sampled)
        self.start = time.perf_counter()


def train_group(
    specs: list[RunSpec],
    run_dirs: list[Path],
    *,
    progress: Callable[[int, dict[str, Any]], None] | None = None,
    stop_after: int | None = None,
    should_stop: Callable[[], bool] | None = None,
    env_workers: int = 0,
) -> list[RunResult]:
    """Train the runs ``specs`` (one group: see :func:`group_key`) together; run i is written to
    ``run_dirs[i]`` as :func:`protocols.train.train_run` would write it. ``progress(i, row)``
    gets every episode row of run i; ``stop_after`` stops every run after that many episodes
    (left without ``done``, as train_run's). The method's kernels (``protocols.methods.kernels``)
    are the same whatever the number of seeds, so that a seed's numbers do not depend on its
    group; ``spec.json`` records which (:func:`protocols.run.computation`). ``should_stop``: as
    train_run's (each run of the group stops at the end of its current episode).
    ``env_workers``: 0 steps the runs' envs in this process, one after another; K >= 1 steps
    them in K worker processes at the same time (:mod:`protocols.envpool`), with the same
    results, so it is no part of a run (as the number of seeds in its group is not)."""
    torch.set_num_threads(1)
    if len({group_key(s) for s in specs}) != 1:
        raise ValueError("train_group needs runs that differ only in their seed")
    spec0 = specs[0]
    if not methods.batchable(spec0.method):
        raise ValueError(f"method {spec0.method!r} has no seed-batched implementation")
    envpool.check_workers(env_workers)
    outs = [run_mod.open_run(d, spec) for d, spec in zip(run_dirs, specs, strict=True)]
    runs = [run_mod.resolve(spec) for spec in specs]
    # every run's checkpoint (or None) before anything is built: a stale run fails fast
    checkpoints = [run_mod.resume_point(out, run) for out, run in zip(outs, runs, strict=True)]
    envs = envpool.open_envs(specs, env_workers)
    try:
        return _train(specs, outs, runs, checkpoints, envs, progress, stop_after, should_stop)
    finally:
        envs.close()  # and the env workers end, whether the group ended, stopped or raised


def _train(specs: list[RunSpec], outs: list[Path], runs, checkpoints, envs: EnvSet, progress,
           stop_after, should_stop) -> list[RunResult]:  # fmt: skip
    """:func:`train_group`'s loop over its runs' envs ``envs``."""
    spec0, n = specs[0], len(specs)
    space = envs.spaces(0)
    core: BatchedAgent = methods.make_batched(
        spec0.method, space.observation_space, space.action_space,
        [run_mod.agent_seed(s.seed) for s in specs], **runs[0].overrides,
    )  # fmt: skip
    modes = methods.modes(spec0.method)
    rows: list[list[dict[str, Any]]] = [[] for _ in specs]
    eval_rows: list[list[dict[str, Any]]] = [[] for _ in specs]
    episode = [0] * n
    for i, (out, checkpoint) in enumerate(zip(outs, checkpoints, strict=True)):
        if checkpoint is not None:
            saved = run_mod.load_checkpoint(checkpoint)
            core.load_seed_state(i, saved.agent)
            rows[i], eval_rows[i], episode[i] = saved.rows, saved.eval_rows, saved.episode
        run_mod.record_session(out, runs[i], episode[i])
    finished = [False] * n  # done (or diverged): written and marked done
    stopped = [False] * n  # reached stop_after: left for a resume
    diverged = [False] * n
    interrupted_at: list[int | None] = [None] * n
    results: list[RunResult | None] = [None] * n

    def finish(i: int) -> None:
        envs.close_run(i)
        policy = None
        if not diverged[i]:
            policy = run_mod.policy_payload(specs[i], episode[i], core.agent_class, core.cfg,
                                            core.policy_state(i), envs.spaces(i))  # fmt: skip
        results[i] = run_mod.finish(outs[i], rows[i], eval_rows[i], policy)
        finished[i] = True

    def checkpoint(i: int, batch: BatchedAgent, pos: int) -> None:
        """Run i (row ``pos`` of the training batch) ended an episode and trains on: its
        checkpoint, when one is due."""
        every = specs[i].checkpoint_every
        if every and episode[i] % every == 0:
            run_mod.save_checkpoint(outs[i], episode[i], batch.seed_state(pos), rows[i],
                                    eval_rows[i])  # fmt: skip

    def ended(i: int) -> bool:
        return diverged[i] or episode[i] >= specs[i].episodes

    def eval_due(i: int) -> bool:
        return (not diverged[i] and specs[i].eval is not None
                and specs[i].eval.due(episode[i], specs[i].episodes))  # fmt: skip

    def left(i: int) -> None:
        """Run i left the training batch (its state is back in ``core``): a run that has ended
        with no evaluation due is written now, not when the last run of its group ends."""
        if ended(i) and not eval_due(i):
            finish(i)

    for i in range(n):
        if stop_after is not None and episode[i] >= stop_after:
            stopped[i] = True
    while True:
        active = [i for i in range(n) if not (finished[i] or stopped[i])]
        if not active:
            break
        stops = {i: _next_stop(specs[i], episode[i], stop_after) for i in active}
        _train_phase(core, active, stops, specs, envs, rows, episode, diverged, progress,
                     should_stop, checkpoint, left)  # fmt: skip
        interrupted = should_stop is not None and should_stop()
        # every active run is now at its stop (or diverged): evaluations, checkpoints, the end
        due = [i for i in active if eval_due(i)]
        if due:
            evaluate_group(core, due, specs, envs, eval_rows, episode, modes)
        for i in active:
            if finished[i]:
                continue
            trained = episode[i]
            if ended(i):
                finish(i)
                continue
            every = specs[i].checkpoint_every
            if (every and trained % every == 0) or interrupted:
                run_mod.save_checkpoint(outs[i], trained, core.seed_state(i), rows[i],
                                        eval_rows[i])  # fmt: skip
            if interrupted:
                stopped[i], interrupted_at[i] = True, trained
            if stop_after is not None and trained >= stop_after:
                stopped[i] = True
    for i in range(n):
        if results[i] is None:  # stopped early
            envs.close_run(i)
            results[i] = RunResult(run_dir=outs[i], episodes=pd.DataFrame(rows[i]),
                                   diverged=False, interrupted_at=interrupted_at[i])  # fmt: skip
    return results  # type: ignore[return-value]


def _train_phase(core, active, stops, specs, envs, rows, episode, diverged, progress,
                 should_stop=None, checkpoint=None, left=None) -> None:  # fmt: skip
    """Step the runs ``active`` (one batch of their seeds) until each reaches ``stops[i]``
    episodes, diverges, or ends an episode after ``should_stop()`` turned True (their envs: the
    group's :class:`protocols.envpool.EnvSet` ``envs``, all stepped in one call per action).
    After every other episode that ends, ``checkpoint(i, batch, pos)`` may save run i (row
    ``pos`` of ``batch``) before it starts its next episode; ``left(i)`` is told of each run
    that leaves, once its state is back in ``core``."""
    batch = core.subset(active)
    members = list(active)  # run index of each batch row
    obs: list[np.ndarray] = []
    eps: list[_Episode] = []

    def start(pos: int) -> None:
        i = members[pos]
        batch.reset(pos)
        obs[pos] = envs.reset(i, TRAINING, run_mod.episode_seed(specs[i].seed, episode[i]))
        eps[pos] = _Episode(batch.sampled_metrics)

    obs = [None] * len(members)  # type: ignore[list-item]
    eps = [None] * len(members)  # type: ignore[list-item]
    for pos in range(len(members)):
        start(pos)
    while members:
        stacked = np.stack(obs)
        actions = batch.act(stacked)
        steps = envs.step([(i, TRAINING, actions[pos]) for pos, i in enumerate(members)])
        next_obs = np.stack([s[0] for s in steps])
        rewards = np.array([float(s[1]) for s in steps])
        terms = np.array([bool(s[2]) for s in steps])
        truncs = np.array([bool(s[3]) for s in steps])
        metrics = batch.observe(stacked, actions, rewards, next_obs, terms, truncs)
        ended = []
        for pos in range(len(members)):
            ep = eps[pos]
            ep.score += float(rewards[pos])
            ep.steps += 1
            if not ep.means.add({k: float(v[pos]) for k, v in metrics.items()}):
                ep.diverged = True
            obs[pos] = next_obs[pos]
            if ep.diverged or terms[pos] or truncs[pos]:
                ended.append(pos)
        if not ended:
            continue
        finite = dict(zip(ended, batch.is_finite(ended), strict=True))
        leave = []
        for pos in ended:
            i, ep = members[pos], eps[pos]
            div = ep.diverged or not bool(finite[pos])
            row = run_mod.episode_row(episode[i], ep.steps, ep.score, ep.means.means(),
                                      time.perf_counter() - ep.start, div)  # fmt: skip
            rows[i].append(row)
            if progress is not None:
                progress(i, row)
            if div:
                diverged[i] = True
                leave.append(pos)
                continue
            episode[i] += 1
            if episode[i] >= stops[i] or (should_stop is not None and should_stop()):
                leave.append(pos)
            else:
                if checkpoint is not None:
                    checkpoint(i, batch, pos)
                start(pos)
        if leave:
            core.assign([members[p] for p in leave], batch, leave)
            if left is not None:
                for p in leave:
                    left(members[p])
            keep = [p for p in range(len(members)) if p not in leave]
            if keep:
                batch.select(keep)
            members = [members[p] for p in keep]
            obs = [obs[p] for p in keep]
            eps = [eps[p] for p in keep]


def evaluate_group(core, due, specs, envs, eval_rows, episode, modes) -> None:
    """The evaluation of the runs ``due`` (``protocols.train.evaluate``), batched: per policy x
    failure x episode k, every run's seed acts deterministically on its own env from
    ``eval_seed(s, k)``. ``envs``: the group's :class:`protocols.envpool.EnvSet`, or per run its
    eval envs by failure name (:func:`protocols.run.make_eval_envs`), stepped in this process."""
    if not isinstance(envs, EnvSet):
        envs = envpool.LocalEnvs(evals=envs)
    batch = core.subset(due)
    schedule = specs[due[0]].eval
    n = len(due)
    for policy in schedule.policies:
        if policy not in modes:
            continue
        for failure in schedule.failures:
            name = failure.name
            for k in range(schedule.episodes):
                batch.reset()
                seeds = [run_mod.eval_seed(specs[i].seed, k) for i in due]
                obs = envs.reset_many([(i, name, s) for i, s in zip(due, seeds, strict=True)])
                score, steps, active = [0.0] * n, [0] * n, [0] * n
                live = np.ones(n, dtype=bool)
                while live.any():
                    actions = batch.act(np.stack(obs), mode=policy, deterministic=True, live=live)
                    playing = np.flatnonzero(live)
                    results = envs.step([(due[pos], name, actions[pos]) for pos in playing])
                    for pos, (o, r, term, trunc, info) in zip(playing, results, strict=True):
                        score[pos] += float(r)
                        steps[pos] += 1
                        active[pos] += bool(info.get("failure", {}).get("active", False))
                        obs[pos] = o
                        if term or trunc:
                            live[pos] = False
                for pos, i in enumerate(due):
                    row = run_mod.eval_row(episode[i], policy, name, seeds[pos], score[pos],
                                           steps[pos], active[pos])  # fmt: skip
                    eval_rows[i].append(row)
    core.assign(due, batch)
