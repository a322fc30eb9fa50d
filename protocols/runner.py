"""The sweep runner: a protocol -> runs -> the results store.

:func:`expand` turns a protocol into run specs (tasks x methods x seeds); each run's directory is
``OUT/<protocol name>/<run id>`` where the id is the hash of the resolved run spec. :func:`run`
skips runs already ``done``, resumes interrupted ones from their checkpoint (the work nearest to
finished first: :func:`resumed_first`), and runs the rest on a local process pool (one torch thread
per worker) or on Ray. A run that raises is recorded in its directory (``error.json``, with the
traceback) and does not stop the sweep; a run that diverges is a result (``diverged = true`` on its
last episode), not an error.

Batching (the default; ``batch=False`` / ``fffb run --no-batch`` turns it off): runs of a method
with a seed-batched implementation (``protocols.methods.batchable``) that share everything but the
seed (``protocols.batched.group_key``) are trained by one worker as one batch
(:func:`protocols.batched.train_group`), each seed still written as its own run. A group is split
into chunks of at most ``group_size`` seeds (default 32), and into at least as many chunks as
there are workers when that many seeds are left, so every worker is busy. Other methods
(baselines) always run one process per run. With ``env_workers`` K >= 1 (``fffb run
--env-workers K``) each group's envs step in K processes of its own (:mod:`protocols.envpool`),
to the same numbers: a sweep of W workers then runs W x (1 + K) processes.
"""

from __future__ import annotations

import itertools
import math
import multiprocessing as mp
import os
import queue as queue_mod
import time
import traceback
from collections.abc import Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Any

import numpy as np

from protocols import store
from protocols.interrupt import stop_on_signals
from protocols.run import KEEP_CHECKPOINTS, RunSpec
from protocols.spec import Protocol
from protocols.train import train_run

__all__ = [
    "PlannedRun",
    "Summary",
    "expand",
    "plan_groups",
    "progress_line",
    "resumed_first",
    "run",
    "status",
    "status_rows",
]

#: the largest batch of seeds one worker trains (memory and the batch's longest run)
GROUP_SIZE = 32


@dataclass(frozen=True)
class PlannedRun:
    spec: RunSpec
    run_dir: Path
    #: plugin modules the worker imports first (the protocol's ``imports``)
    imports: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return f"{self.spec.task} {self.spec.method} seed {self.spec.seed}"


@dataclass
class Summary:
    done: int = 0
    skipped: int = 0
    failed: int = 0
    diverged: int = 0
    wall_s: float = 0.0
    #: the sum of the runs' own wall times (for the sweep overhead)
    run_s: float = 0.0
    #: runs stopped by a signal, each saved at an episode boundary: run dir -> episodes saved
    interrupted: dict[str, int] = field(default_factory=dict)
    #: runs not started because a signal stopped the sweep first
    not_started: int = 0
    #: runs left to the other process training them (``protocols.store.claim``): run dir -> who
    busy: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.failed == 0


def expand(protocol: Protocol, out: Path) -> list[PlannedRun]:
    """Every run of ``protocol``, in a stable order (task, method, seed)."""
    root = Path(out) / protocol.name
    planned = []
    for task in protocol.tasks:
        for method in protocol.methods:
            for seed in protocol.seeds:
                spec = RunSpec(
                    task=task,
                    method=method,
                    seed=seed,
                    episodes=protocol.episodes,
                    overrides=dict(protocol.overrides.get(method, {})),
                    train_failure=protocol.train_failure,
                    max_episode_steps=protocol.max_episode_steps,
                    eval=protocol.eval if protocol.eval.episodes else None,
                    checkpoint_every=protocol.checkpoint_every,
                )
                planned.append(PlannedRun(spec, root / spec.run_id, protocol.imports))
    return planned


def _execute(
    spec: RunSpec,
    run_dir: Path,
    events: Any = None,
    imports: tuple[str, ...] = (),
    stop: Any = None,
) -> dict[str, Any]:
    """Worker body: train one run; report progress to ``events``; never raise. A run another
    process is training is left to it (status ``busy``), one finished since the sweep planned it
    is not trained again (``skipped``)."""
    if stop is not None and stop.is_set():
        return _not_started([run_dir])[0]
    with store.claim([run_dir]) as (claimed, busy):
        if not claimed:
            return _busy(busy)[0]
        if store.is_done(run_dir):
            return _skipped([run_dir])[0]
        return _train_one(spec, run_dir, events, imports, stop)


def _train_one(
    spec: RunSpec, run_dir: Path, events: Any, imports: tuple[str, ...], stop: Any
) -> dict[str, Any]:
    import torch

    from protocols.spec import import_plugins

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "disable")
    start = time.perf_counter()

    def progress(row: dict[str, Any]) -> None:
        if events is not None:
            events.put(_episode_event(run_dir, row))

    try:
        (run_dir / store.ERROR).unlink(missing_ok=True)
        import_plugins(imports)
        result = train_run(spec, run_dir, progress=progress,
                           should_stop=None if stop is None else stop.is_set)  # fmt: skip
        return _outcome(result, time.perf_counter() - start)
    except Exception as err:  # recorded, the sweep goes on
        store.write_json(
            run_dir / store.ERROR,
            {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()},
        )
        return {
            "run_dir": str(run_dir),
            "status": "failed",
            "error": f"{type(err).__name__}: {err}",
            "wall_s": time.perf_counter() - start,
        }


def _not_started(run_dirs: list[Path]) -> list[dict[str, Any]]:
    """The report of runs left out because the sweep was told to stop before they began: the pool
    had already queued them (it hands a worker its next item before the last ends), so they reach
    a worker after the stop and must not start (each would train an episode first)."""
    return [{"run_dir": str(d), "status": "not started", "wall_s": 0.0} for d in run_dirs]


def _ended(result: dict[str, Any]) -> bool:
    """Whether a worker's report is of a run that has ended (done, failed, or found done)."""
    return result["status"] not in ("interrupted", "not started", "busy")


def _busy(busy: dict[Path, str]) -> list[dict[str, Any]]:
    """The report of runs another process holds (:func:`protocols.store.claim`): left to it."""
    return [{"run_dir": str(d), "status": "busy", "holder": who, "wall_s": 0.0}
            for d, who in busy.items()]  # fmt: skip


def _skipped(run_dirs: list[Path]) -> list[dict[str, Any]]:
    """The report of runs another process finished after this sweep planned them."""
    return [{"run_dir": str(d), "status": "skipped", "wall_s": 0.0} for d in run_dirs]


def _outcome(result: Any, wall_s: float) -> dict[str, Any]:
    """A worker's report of one run's RunResult."""
    status = "done" if result.interrupted_at is None else "interrupted"
    return {"run_dir": str(result.run_dir), "status": status, "diverged": result.diverged,
            "episode": result.interrupted_at, "wall_s": wall_s}  # fmt: skip


def _execute_group(
    specs: list[RunSpec],
    run_dirs: list[Path],
    events: Any = None,
    imports: tuple[str, ...] = (),
    stop: Any = None,
    env_workers: int = 0,
) -> list[dict[str, Any]]:
    """Worker body for a batch of runs (one group): train them together; never raise (a failure
    is recorded in every run of the batch that is not done). Runs another process is training are
    left to it and runs finished since the sweep planned them are left out (as in
    :func:`_execute`); the rest train as a smaller batch (a run's numbers do not depend on its
    batch)."""
    if stop is not None and stop.is_set():
        return _not_started(run_dirs)
    with store.claim(run_dirs) as (claimed, busy):
        finished = [d for d in claimed if store.is_done(d)]
        mine = [i for i, d in enumerate(run_dirs) if d in claimed and d not in finished]
        out = _busy(busy) + _skipped(finished)
        if mine:
            out += _train_batch([specs[i] for i in mine], [run_dirs[i] for i in mine], events,
                                imports, stop, env_workers)  # fmt: skip
        return out


def _train_batch(
    specs: list[RunSpec],
    run_dirs: list[Path],
    events: Any,
    imports: tuple[str, ...],
    stop: Any,
    env_workers: int = 0,
) -> list[dict[str, Any]]:
    import torch

    from protocols.batched import train_group
    from protocols.spec import import_plugins

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "disable")
    start = time.perf_counter()

    def progress(i: int, row: dict[str, Any]) -> None:
        if events is not None:
            events.put(_episode_event(run_dirs[i], row))

    try:
        for run_dir in run_dirs:
            (run_dir / store.ERROR).unlink(missing_ok=True)
        import_plugins(imports)
        results = train_group(specs, run_dirs, progress=progress,
                              should_stop=None if stop is None else stop.is_set,
                              env_workers=env_workers)  # fmt: skip
        wall = time.perf_counter() - start
        return [_outcome(r, wall / len(results)) for r in results]
    except Exception as err:  # recorded, the sweep goes on
        out = []
        for run_dir in run_dirs:
            if not store.is_done(run_dir):
                store.write_json(
                    run_dir / store.ERROR,
                    {"error": f"{type(err).__name__}: {err}", "traceback": traceback.format_exc()},
                )
            out.append({"run_dir": str(run_dir), "status": "failed",
                        "error": f"{type(err).__name__}: {err}",
                        "wall_s": (time.perf_counter() - start) / len(run_dirs)})  # fmt: skip
        return out


def plan_groups(
    todo: list[PlannedRun], workers: int, batch: bool = True, group_size: int | None = None
) -> list[list[PlannedRun]]:
    """Work items: batches of runs that can share a batch, else single runs (see module doc), in
    the order of their first run in ``todo`` (the protocol's: methods listed first go first)."""
    from protocols import methods
    from protocols.batched import group_key

    size = group_size or GROUP_SIZE
    groups: dict[tuple, list[PlannedRun]] = {}
    slots: list[tuple | _Item] = []  # a group's key where its first run is, or a single run
    for p in todo:
        if batch and methods.batchable(p.spec.method):
            key = (group_key(p.spec), p.imports)
            if key not in groups:
                slots.append(key)
            groups.setdefault(key, []).append(p)
        else:
            slots.append(_Item([p]))
    batched = sum(len(g) for g in groups.values())
    singles = len(slots) - len(groups)
    items: list[list[PlannedRun]] = []
    for slot in slots:
        if isinstance(slot, _Item):
            items.append(slot)
            continue
        group = groups[slot]
        # at least ceil(len / size) chunks; with few groups, enough chunks to use every worker
        share = max(1, round(workers * len(group) / max(batched + singles, 1)))
        chunks = min(len(group), max(math.ceil(len(group) / size), share))
        bounds = np.linspace(0, len(group), chunks + 1).round().astype(int)
        for a, b in itertools.pairwise(bounds.tolist()):
            if b > a:
                chunk = _Item(group[a:b])
                chunk.batched = True
                items.append(chunk)
    return items


class _Progress:
    """Progress of a sweep. On a terminal: one overall bar counting the episodes this sweep still
    has to train (so its rate and ETA are the sweep's, whatever the batching) and one bar per
    active run. Elsewhere (a log file, a pipe): a plain line every ``every_s`` seconds and when a
    run finishes."""

    def __init__(self, todo: list[PlannedRun], skipped: int, enabled: bool, *,
                 stream: Any = None, every_s: float = 60.0,
                 tty: bool | None = None) -> None:  # fmt: skip
        import sys

        from tqdm import tqdm

        self.tqdm = tqdm
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty() if tty is None else tty
        self.by_dir = {str(p.run_dir): p for p in todo}
        self.runs_total, self.runs_done = len(todo) + skipped, skipped
        # episodes this sweep trains: a resumed run's earlier ones leave the total at its first
        # report, so rate and ETA count only this session's work
        self.episodes_total = sum(p.spec.episodes for p in todo)
        self.episodes_done = 0
        # online steps: an RL run's episodes grow as it learns (cart-pole: ~20 to 1,000 steps),
        # so an ETA from the episodes so far is too short; the second ETA takes every episode
        # left to its step limit at this sweep's step rate
        self.limits = {str(p.run_dir): _step_limit(p.spec) for p in todo}
        self.steps_done = 0
        self.limit_left = sum(p.spec.episodes * (self.limits[str(p.run_dir)] or 0) for p in todo)
        self.seen: set[str] = set()  # runs that reported an episode in this sweep
        self.start = self.last_line = time.monotonic()
        self.every_s = every_s
        self.overall = tqdm(
            total=self.episodes_total,
            desc=f"sweep ({self.runs_done}/{self.runs_total} runs done)",
            unit="ep",
            disable=not (enabled and self.tty),
            position=0,
            file=self.stream,
        )
        self.bars: dict[str, Any] = {}

    def episode(self, run_dir: str, episode: int, score: float, w: float | None,
                steps: int | None = None) -> None:  # fmt: skip
        limit = self.limits.get(run_dir) or 0
        if run_dir not in self.seen:  # a resumed run's earlier episodes are not this sweep's
            self.seen.add(run_dir)
            self.episodes_total -= episode
            self.limit_left -= episode * limit
            self.overall.total = self.episodes_total
        self.episodes_done += 1
        self.limit_left -= limit
        self.steps_done += steps or 0
        self.overall.update(1)
        if self.tty and self.steps_done:
            self.overall.set_postfix_str(self.eta().partition("; ")[2], refresh=False)
        planned = self.by_dir.get(run_dir)
        if planned is not None and episode + 1 >= planned.spec.episodes:
            # its last episode: a run of a group is written as it ends, while the group's work
            # item (whose end reports every run of it) goes on
            self.finished(run_dir)
        elif self.tty:
            self._bar(run_dir, episode, score, w)
        elif self.enabled and time.monotonic() - self.last_line >= self.every_s:
            self._line()

    def _bar(self, run_dir: str, episode: int, score: float, w: float | None) -> None:
        bar = self.bars.get(run_dir)
        if bar is None:
            planned = self.by_dir[run_dir]
            # The bar starts at the first episode reported, which ended before the bar existed:
            # counting it in the rate would divide it by ~0 s (the first tick showed ~1e5 ep/s).
            # ``initial`` also keeps a resumed run's earlier episodes out of rate and ETA.
            bar = self.tqdm(
                total=planned.spec.episodes,
                initial=episode + 1,
                desc=planned.label,
                unit="ep",
                leave=False,
                disable=not self.enabled,
                position=len(self.bars) + 1,
                file=self.stream,
            )
            self.bars[run_dir] = bar
        bar.n = episode + 1
        post = {"score": f"{score:.0f}"}
        if w is not None:
            post["w"] = f"{w:.2f}"
        bar.set_postfix(post, refresh=True)

    def _line(self) -> None:
        """One plain progress line: runs done, episodes trained of this sweep's, rate, and the
        ETA at the episodes' lengths so far and, where the runs' step limits are known, with
        every episode left at its limit (:meth:`eta`)."""
        self.last_line = time.monotonic()
        running = len(self.seen & self.by_dir.keys())
        print(
            f"[{time.strftime('%H:%M:%S')}] runs {self.runs_done}/{self.runs_total} done, "
            f"{running} running; episodes {self.episodes_done}/{self.episodes_total} of this "
            f"sweep; {self.eta()}",
            file=self.stream,
            flush=True,
        )

    def eta(self) -> str:
        """The rate and the time left: at the episodes' mean length so far and, when steps are
        reported and the step limits known, with every episode left running to its step limit
        at this sweep's step rate (a learning run's episodes grow from a few dozen steps to the
        limit, so the first is far too short for a sweep that has just begun)."""
        elapsed = max(time.monotonic() - self.start, 1e-9)
        rate = self.episodes_done / elapsed
        left = max(self.episodes_total - self.episodes_done, 0)
        text = f"{rate:.2f} ep/s; ETA {_duration(left / rate) if rate > 0 else '?'}"
        step_rate = self.steps_done / elapsed
        if step_rate > 0 and self.limit_left > 0 and all(self.limits.values()):
            upper = _duration(self.limit_left / step_rate)
            text += f" at the episode lengths so far, {upper} if every episode left runs to its "
            text += "step limit"
        return text

    def finished(self, run_dir: str, done: bool = True, left_to_other: bool = False) -> None:
        """Run ``run_dir`` ended (``done``: trained to its last episode); a run already counted
        at its last episode is not counted again when its work item reports it. A run
        ``left_to_other`` (another process trains it) leaves the sweep's totals, so that its
        rate and ETA are of the work this sweep still does."""
        bar = self.bars.pop(run_dir, None)
        if bar is not None:
            bar.close()
        planned = self.by_dir.pop(run_dir, None)
        if planned is None:
            return
        if left_to_other and run_dir not in self.seen:
            self.runs_total -= 1
            self.episodes_total -= planned.spec.episodes
            self.limit_left -= planned.spec.episodes * (self.limits.get(run_dir) or 0)
            self.overall.total = self.episodes_total
        self.runs_done += done
        self.overall.set_description(f"sweep ({self.runs_done}/{self.runs_total} runs done)")
        if self.enabled and not self.tty:
            self._line()

    def reported(self, result: dict[str, Any]) -> None:
        """A worker's report of how one of its runs ended (``_execute``, ``_execute_group``)."""
        self.finished(result["run_dir"], _ended(result), left_to_other=result["status"] == "busy")

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()


def _episode_event(run_dir: Path, row: dict[str, Any]) -> tuple:
    """A worker's report of an episode it trained (:meth:`_Progress.episode` takes it)."""
    return ("episode", str(run_dir), row["episode"], row["score"], row.get("w"), row.get("steps"))


def _step_limit(spec: Any) -> int | None:
    """The run's episode step limit (its ``max_episode_steps``, else its task's), None when
    unknown."""
    limit = getattr(spec, "max_episode_steps", None)
    if limit is None:
        from tasks.registry import UnknownTaskError, get

        try:
            limit = get(spec.task).max_episode_steps
        except (AttributeError, UnknownTaskError):  # no task named, or an unregistered one
            return None
    return int(limit) if limit else None


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


def _drain(events: Any, prog: _Progress) -> None:
    while True:
        try:
            kind, *payload = events.get_nowait()
        except (queue_mod.Empty, EOFError, OSError):
            return
        if kind == "episode":
            prog.episode(*payload)


def saved_episodes(run_dir: Path) -> int:
    """Training episodes a run has saved (its last checkpoint's, or its stop's): 0 if none."""
    import pyarrow.parquet as pq

    file = Path(run_dir) / store.EPISODES
    return pq.ParquetFile(file).metadata.num_rows if file.exists() else 0


def resumed_first(items: list[list[PlannedRun]]) -> list[list[PlannedRun]]:
    """``items`` with the work nearest to finished first: by the share of its episodes already
    saved, largest first, the protocol's order among equals. A resumed sweep then finishes what
    an earlier session started (the runs whose results are closest) before starting new runs,
    and an interrupted group does not wait behind groups that have not begun. The order changes
    no run's numbers (a run's result does not depend on when, or beside what, it trains)."""

    def share(item: list[PlannedRun]) -> float:
        total = sum(p.spec.episodes for p in item)
        return sum(min(saved_episodes(p.run_dir), p.spec.episodes) for p in item) / max(total, 1)

    shares = [share(item) for item in items]
    order = sorted(range(len(items)), key=lambda i: -shares[i])  # stable: protocol order on ties
    return [items[i] for i in order]


def run(
    planned: Iterable[PlannedRun],
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    batch: bool = True,
    group_size: int | None = None,
    env_workers: int = 0,
) -> Summary:
    """Run every planned run that is not ``done`` yet (batched by group unless ``batch`` is
    False; see the module docstring). ``env_workers``: each batched group's env processes
    (0: its envs step in its worker's process; :func:`protocols.batched.train_group`)."""
    from protocols.envpool import check_workers

    check_workers(env_workers)  # before anything runs
    planned = list(planned)
    _refuse_stale(planned)
    todo = [p for p in planned if not store.is_done(p.run_dir)]
    summary = Summary(skipped=len(planned) - len(todo))
    start = time.perf_counter()
    prog = _Progress(todo, summary.skipped, progress)
    notice = (
        "stopping: each running run saves at the end of its current episode (Ctrl-C again "
        "aborts at once, losing what its last checkpoint does not hold)"
    )
    try:
        with stop_on_signals(notice) as stop:
            n_workers = workers or os.cpu_count() or 1
            items = resumed_first(plan_groups(todo, n_workers, batch, group_size))
            if backend == "local":
                results = _run_local(items, n_workers, prog, stop, env_workers)
            elif backend == "ray":
                results = _run_ray(items, address, prog, env_workers)
            else:
                raise ValueError(f"unknown backend {backend!r}; valid: local, ray")
        for r in results:
            summary.run_s += r["wall_s"]
            if r["status"] == "failed":
                summary.failed += 1
            elif r["status"] == "interrupted":
                summary.interrupted[r["run_dir"]] = int(r["episode"])
            elif r["status"] == "not started":
                summary.not_started += 1
            elif r["status"] == "busy":
                summary.busy[r["run_dir"]] = r["holder"]
            elif r["status"] == "skipped":
                summary.skipped += 1
            else:
                summary.done += 1
                summary.diverged += bool(r["diverged"])
    finally:
        prog.close()
    summary.wall_s = time.perf_counter() - start
    return summary


def _refuse_stale(planned: list[PlannedRun]) -> None:
    """Stop before anything runs if a stored run (done or resumable) was trained under another
    method configuration than the one its spec builds now (see ``protocols.run.check_config``)."""
    from protocols.run import StaleRunError, check_config, resolve

    stale = []
    for p in planned:
        try:
            check_config(p.run_dir, resolve(p.spec))
        except StaleRunError as err:
            stale.append(str(err))
    if stale:
        raise StaleRunError(f"{len(stale)} stored run(s) are stale:\n" + "\n".join(stale))


def _submit(submit, item: list[PlannedRun], events: Any, stop: Any = None, env_workers: int = 0):
    if not _is_group(item):
        p = item[0]
        return submit(_execute, p.spec, p.run_dir, events, p.imports, stop)
    return submit(_execute_group, [p.spec for p in item], [p.run_dir for p in item], events,
                  item[0].imports, stop, env_workers)  # fmt: skip


def _is_group(item: list[PlannedRun]) -> bool:
    """A batch (even of one run) goes through the batched trainer; other items are one run."""
    return getattr(item, "batched", False)


class _Item(list):
    """A work item: runs, and whether they go through the batched trainer."""

    batched = False


def _die_with_parent(parent: int) -> None:
    """Make this worker process end when the runner that started it ends, however it ends.

    Without it, a runner killed on its own (``kill PID``, a scheduler's SIGTERM to the main
    process) leaves its workers training as orphans, still writing their runs; a restarted sweep
    would then train the same run twice at once. Linux: the kernel sends SIGKILL on the parent's
    death (``PR_SET_PDEATHSIG``); elsewhere a daemon thread polls the parent pid once a second.
    Killing a worker mid-run loses nothing: store writes are atomic, runs resume from their
    checkpoint."""
    import signal
    import sys
    import threading

    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0) == 0:
            if os.getppid() != parent:  # the runner died before the call
                os._exit(1)
            return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


def _worker_init(parent: int) -> None:
    """A worker (or the event queue's server): it ends with the runner (:func:`_die_with_parent`)
    and leaves SIGINT / SIGTERM to the runner, which asks it to stop at an episode boundary: a
    Ctrl-C reaches the whole process group, and would otherwise kill it mid-step."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _die_with_parent(parent)


def _run_local(
    items: list[list[PlannedRun]],
    workers: int,
    prog: _Progress,
    stop: Any = None,
    env_workers: int = 0,
) -> list[dict]:
    """Run ``items`` on a local process pool. Once ``stop()`` is True, the workers are told to
    stop at their runs' next episode boundary and items not started yet are left out (reported
    with status ``not started``)."""
    if not items:
        return []
    ctx = mp.get_context("spawn")  # no forked torch / pybullet state in the workers
    results = []
    manager = SyncManager(ctx=ctx)  # the event queue's server process: it ends with us too
    manager.start(_worker_init, (os.getpid(),))
    with manager:
        events, stop_event = manager.Queue(), manager.Event()
        with ProcessPoolExecutor(
            max_workers=min(workers, len(items)),
            mp_context=ctx,
            initializer=_worker_init,
            initargs=(os.getpid(),),
        ) as pool:
            futures = {_submit(pool.submit, item, events, stop_event, env_workers): item
                       for item in items}  # fmt: skip
            pending = set(futures)
            while pending:
                finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(events, prog)
                if stop is not None and stop() and not stop_event.is_set():
                    stop_event.set()
                    for fut in list(pending):
                        if fut.cancel():
                            pending.discard(fut)
                            results += _not_started([p.run_dir for p in futures[fut]])
                for fut in finished:
                    if fut.cancelled():
                        continue
                    out = fut.result()
                    for result in out if isinstance(out, list) else [out]:
                        results.append(result)
                        prog.reported(result)
        _drain(events, prog)
    return results


def _run_ray(
    items: list[list[PlannedRun]], address: str | None, prog: _Progress, env_workers: int = 0
) -> list[dict]:
    try:
        import ray
        from ray.util.queue import Queue
    except ImportError:
        raise RuntimeError(
            "the Ray backend needs ray: pip install -c constraints.txt -e '.[ray]'"
        ) from None
    if not items:
        return []
    started = not ray.is_initialized()
    if started:
        ray.init(
            address=address,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={
                "env_vars": {
                    "MUJOCO_GL": "disable",
                    **{
                        k: os.environ[k]
                        for k in ("FFFB_KERNELS", "FFFB_DEVICE", KEEP_CHECKPOINTS)
                        if k in os.environ
                    },
                }
            },
        )
    try:
        # the progress queue is an actor: pinned to the driver's node, so that a worker node that
        # dies takes only its own runs (Ray retries them elsewhere, resuming from their
        # checkpoints in the shared store), never the sweep's progress
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
        events = Queue(actor_options={"scheduling_strategy": here})
        single = ray.remote(num_cpus=1)(_execute)
        group = ray.remote(num_cpus=1 + env_workers)(_execute_group)  # its env processes too

        def submit(fn, *args):
            return (group if fn is _execute_group else single).remote(*args)

        pending = [_submit(submit, item, events, None, env_workers) for item in items]
        results = []
        while pending:
            finished, pending = ray.wait(pending, num_returns=1, timeout=0.2)
            _drain_ray(events, prog)
            for ref in finished:
                out = ray.get(ref)
                for result in out if isinstance(out, list) else [out]:
                    results.append(result)
                    prog.reported(result)
        _drain_ray(events, prog)
        return results
    finally:
        if started:
            ray.shutdown()


def _drain_ray(events: Any, prog: _Progress) -> None:
    while not events.empty():
        kind, *payload = events.get()
        if kind == "episode":
            prog.episode(*payload)


def status_rows(results_dir: Path) -> list[dict[str, Any]]:
    """One row per run below ``results_dir``, from its store files only: status (done, failed,
    running: incomplete and being trained by a process on this machine, ``holder`` says which;
    else incomplete), task, method, seed, episodes saved of the run's total, and the mean score
    of the last ones saved (the task's success window: the final score of a finished run)."""
    import tasks

    rows = []
    run_dirs = list(store.iter_runs(results_dir))
    running = store.holders(run_dirs)
    for run_dir in run_dirs:
        run, scores = _saved(run_dir)
        try:
            window = tasks.get(run.get("task")).success.window
        except KeyError:
            window = 30
        status = store.run_status(run_dir)
        rows.append({
            "status": "running" if status == "incomplete" and run_dir in running else status,
            "holder": running.get(run_dir), "task": run.get("task"),
            "method": run.get("method"), "seed": run.get("seed"),
            "episodes": f"{0 if scores is None else len(scores)}/{run.get('episodes')}",
            "score": None if scores is None or not len(scores) else
            float(scores.tail(window).mean()),
            "window": window, "path": run_dir,
        })  # fmt: skip
    return rows


def _saved(run_dir: Path) -> tuple[dict[str, Any], Any]:
    """A run's spec (``spec.json``'s ``run``) and its saved training scores (None: no file)."""
    import json

    import pandas as pd

    run = json.loads((Path(run_dir) / store.SPEC).read_text()).get("run", {})
    file = Path(run_dir) / store.EPISODES
    return run, pd.read_parquet(file, columns=["score"])["score"] if file.exists() else None


def progress_line(run_dir: Path) -> str:
    """One line on how far a run has come, from its store files only: task, method, seed and the
    training episodes saved (written at every checkpoint, so a running run is up to
    ``checkpoint_every`` episodes ahead of it), with the mean score of the last ones saved."""
    run, scores = _saved(run_dir)
    text = f"{run.get('task')} {run.get('method')} seed {run.get('seed')}: "
    if scores is None:
        return text + f"0/{run.get('episodes')} episodes saved"
    window = scores.tail(30)
    return (
        text + f"{len(scores)}/{run.get('episodes')} episodes saved, "
        f"mean score of the last {len(window)}: {window.mean():.1f}"
    )


def status(results_dir: Path) -> dict[str, list[Path]]:
    """Runs below ``results_dir`` grouped as done / incomplete / failed."""
    groups: dict[str, list[Path]] = {"done": [], "incomplete": [], "failed": []}
    for run_dir in store.iter_runs(results_dir):
        groups[store.run_status(run_dir)].append(run_dir)
    return groups
