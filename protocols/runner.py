"""The sweep runner: a protocol -> runs -> the results store.

:func:`expand` turns a protocol into run specs (tasks x methods x seeds); each run's directory is
``OUT/<protocol name>/<run id>`` where the id is the hash of the resolved run spec. :func:`run`
skips runs already ``done``, resumes interrupted ones from their checkpoint, and runs the rest on a
local process pool (one torch thread per worker) or on Ray. A run that raises is recorded in its
directory (``error.json``, with the traceback) and does not stop the sweep; a run that diverges is
a result (``diverged = true`` on its last episode), not an error.

Batching (the default; ``batch=False`` / ``fffb run --no-batch`` turns it off): runs of a method
with a seed-batched implementation (``protocols.methods.batchable``) that share everything but the
seed (``protocols.batched.group_key``) are trained by one worker as one batch
(:func:`protocols.batched.train_group`), each seed still written as its own run. A group is split
into chunks of at most ``group_size`` seeds (default 32), and into at least as many chunks as
there are workers when that many seeds are left, so every worker is busy. Other methods
(baselines) always run one process per run.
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
from dataclasses import dataclass
from multiprocessing.managers import SyncManager
from pathlib import Path
from typing import Any

import numpy as np

from protocols import store
from protocols.spec import Protocol
from protocols.train import RunSpec, train_run

__all__ = ["PlannedRun", "Summary", "expand", "plan_groups", "progress_line", "run", "status"]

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
                    eval=protocol.eval.to_dict() if protocol.eval.episodes else None,
                    checkpoint_every=protocol.checkpoint_every,
                )
                planned.append(PlannedRun(spec, root / spec.run_id, protocol.imports))
    return planned


def _execute(
    spec: RunSpec, run_dir: Path, events: Any = None, imports: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Worker body: train one run; report progress to ``events``; never raise."""
    import torch

    from protocols.spec import import_plugins

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "disable")
    start = time.perf_counter()

    def progress(row: dict[str, Any]) -> None:
        if events is not None:
            events.put(("episode", str(run_dir), row["episode"], row["score"], row.get("w")))

    try:
        (run_dir / store.ERROR).unlink(missing_ok=True)
        import_plugins(imports)
        result = train_run(spec, run_dir, progress=progress)
        return {
            "run_dir": str(run_dir),
            "status": "done",
            "diverged": result.diverged,
            "wall_s": time.perf_counter() - start,
        }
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


def _execute_group(
    specs: list[RunSpec], run_dirs: list[Path], events: Any = None, imports: tuple[str, ...] = ()
) -> list[dict[str, Any]]:
    """Worker body for a batch of runs (one group): train them together; never raise (a failure
    is recorded in every run of the batch that is not done)."""
    import torch

    from protocols.batched import train_group
    from protocols.spec import import_plugins

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "disable")
    start = time.perf_counter()

    def progress(i: int, row: dict[str, Any]) -> None:
        if events is not None:
            events.put(("episode", str(run_dirs[i]), row["episode"], row["score"], row.get("w")))

    try:
        for run_dir in run_dirs:
            (run_dir / store.ERROR).unlink(missing_ok=True)
        import_plugins(imports)
        results = train_group(specs, run_dirs, progress=progress)
        wall = time.perf_counter() - start
        return [{"run_dir": str(r.run_dir), "status": "done", "diverged": r.diverged,
                 "wall_s": wall / len(results)} for r in results]  # fmt: skip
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
    """Work items: batches of runs that can share a batch, else single runs (see module doc)."""
    from protocols import methods
    from protocols.batched import group_key

    size = group_size or GROUP_SIZE
    groups: dict[tuple, list[PlannedRun]] = {}
    items: list[list[PlannedRun]] = []
    for p in todo:
        if batch and methods.batchable(p.spec.method):
            groups.setdefault((group_key(p.spec), p.imports), []).append(p)
        else:
            items.append(_Item([p]))
    batched = sum(len(g) for g in groups.values())
    for group in groups.values():
        # at least ceil(len / size) chunks; with few groups, enough chunks to use every worker
        share = max(1, round(workers * len(group) / max(batched + len(items), 1)))
        chunks = min(len(group), max(math.ceil(len(group) / size), share))
        bounds = np.linspace(0, len(group), chunks + 1).round().astype(int)
        for a, b in itertools.pairwise(bounds.tolist()):
            if b > a:
                chunk = _Item(group[a:b])
                chunk.batched = True
                items.append(chunk)
    return items


class _Progress:
    """One overall bar (runs, ETA) and one bar per active run (episodes)."""

    def __init__(self, todo: list[PlannedRun], skipped: int, enabled: bool):
        from tqdm import tqdm

        self.tqdm = tqdm
        self.enabled = enabled
        self.by_dir = {str(p.run_dir): p for p in todo}
        self.overall = tqdm(
            total=len(todo) + skipped,
            initial=skipped,
            desc="runs",
            unit="run",
            disable=not enabled,
            position=0,
        )
        self.bars: dict[str, Any] = {}

    def episode(self, run_dir: str, episode: int, score: float, w: float | None) -> None:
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
            )
            self.bars[run_dir] = bar
        bar.n = episode + 1
        post = {"score": f"{score:.0f}"}
        if w is not None:
            post["w"] = f"{w:.2f}"
        bar.set_postfix(post, refresh=True)

    def finished(self, run_dir: str) -> None:
        bar = self.bars.pop(run_dir, None)
        if bar is not None:
            bar.close()
        self.overall.update(1)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()


def _drain(events: Any, prog: _Progress) -> None:
    while True:
        try:
            kind, *payload = events.get_nowait()
        except (queue_mod.Empty, EOFError, OSError):
            return
        if kind == "episode":
            prog.episode(*payload)


def run(
    planned: Iterable[PlannedRun],
    *,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    batch: bool = True,
    group_size: int | None = None,
) -> Summary:
    """Run every planned run that is not ``done`` yet (batched by group unless ``batch`` is
    False; see the module docstring)."""
    planned = list(planned)
    _refuse_stale(planned)
    todo = [p for p in planned if not store.is_done(p.run_dir)]
    summary = Summary(skipped=len(planned) - len(todo))
    start = time.perf_counter()
    prog = _Progress(todo, summary.skipped, progress)
    try:
        n_workers = workers or os.cpu_count() or 1
        items = plan_groups(todo, n_workers, batch, group_size)
        if backend == "local":
            results = _run_local(items, n_workers, prog)
        elif backend == "ray":
            results = _run_ray(items, address, prog)
        else:
            raise ValueError(f"unknown backend {backend!r}; valid: local, ray")
        for r in results:
            summary.run_s += r["wall_s"]
            if r["status"] == "failed":
                summary.failed += 1
            else:
                summary.done += 1
                summary.diverged += bool(r["diverged"])
    finally:
        prog.close()
    summary.wall_s = time.perf_counter() - start
    return summary


def _refuse_stale(planned: list[PlannedRun]) -> None:
    """Stop before anything runs if a stored run (done or resumable) was trained under another
    method configuration than the one its spec builds now (see ``protocols.train.check_config``)."""
    from protocols.train import StaleRunError, check_config

    stale = []
    for p in planned:
        try:
            check_config(p.run_dir, p.spec)
        except StaleRunError as err:
            stale.append(str(err))
    if stale:
        raise StaleRunError(f"{len(stale)} stored run(s) are stale:\n" + "\n".join(stale))


def _submit(submit, item: list[PlannedRun], events: Any):
    if not _is_group(item):
        p = item[0]
        return submit(_execute, p.spec, p.run_dir, events, p.imports)
    return submit(_execute_group, [p.spec for p in item], [p.run_dir for p in item], events,
                  item[0].imports)  # fmt: skip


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


def _run_local(items: list[list[PlannedRun]], workers: int, prog: _Progress) -> list[dict]:
    if not items:
        return []
    ctx = mp.get_context("spawn")  # no forked torch / pybullet state in the workers
    results = []
    manager = SyncManager(ctx=ctx)  # the event queue's server process: it ends with us too
    manager.start(_die_with_parent, (os.getpid(),))
    with manager:
        events = manager.Queue()
        with ProcessPoolExecutor(
            max_workers=min(workers, len(items)),
            mp_context=ctx,
            initializer=_die_with_parent,
            initargs=(os.getpid(),),
        ) as pool:
            pending = {_submit(pool.submit, item, events) for item in items}
            while pending:
                finished, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(events, prog)
                for fut in finished:
                    out = fut.result()
                    for result in out if isinstance(out, list) else [out]:
                        results.append(result)
                        prog.finished(result["run_dir"])
        _drain(events, prog)
    return results


def _run_ray(items: list[list[PlannedRun]], address: str | None, prog: _Progress) -> list[dict]:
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
            runtime_env={"env_vars": {"MUJOCO_GL": "disable"}},
        )
    try:
        events = Queue()
        single = ray.remote(num_cpus=1)(_execute)
        group = ray.remote(num_cpus=1)(_execute_group)

        def submit(fn, *args):
            return (group if fn is _execute_group else single).remote(*args)

        pending = [_submit(submit, item, events) for item in items]
        results = []
        while pending:
            finished, pending = ray.wait(pending, num_returns=1, timeout=0.2)
            _drain_ray(events, prog)
            for ref in finished:
                out = ray.get(ref)
                for result in out if isinstance(out, list) else [out]:
                    results.append(result)
                    prog.finished(result["run_dir"])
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


def progress_line(run_dir: Path) -> str:
    """One line on how far a run has come, from its store files only: task, method, seed and the
    training episodes saved (written at every checkpoint, so a running run is up to
    ``checkpoint_every`` episodes ahead of it), with the mean score of the last ones saved."""
    import json

    import pandas as pd

    run = json.loads((Path(run_dir) / store.SPEC).read_text()).get("run", {})
    text = f"{run.get('task')} {run.get('method')} seed {run.get('seed')}: "
    file = Path(run_dir) / store.EPISODES
    if not file.exists():
        return text + f"0/{run.get('episodes')} episodes saved"
    scores = pd.read_parquet(file, columns=["score"])["score"]
    window = scores.tail(30)
    return (
        text + f"{len(scores)}/{run.get('episodes')} episodes saved, "
        f"mean score of the last {len(window)}: {window.mean():.1f}"
    )


def status(results_dir: Path) -> dict[str, list[Path]]:
    """Runs below ``results_dir`` grouped as done / incomplete / failed."""
    groups: dict[str, list[Path]] = {"done": [], "incomplete": [], "failed": []}
    for run_dir in store.iter_runs(results_dir):
        groups[store._status(run_dir)].append(run_dir)
    return groups
