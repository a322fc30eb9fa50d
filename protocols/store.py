"""The results store: one directory per protocol, one subdirectory per run.

A run directory holds ``spec.json`` (the resolved run spec; the method's full configuration,
defaults included, as ``config``; package versions, Python, platform, git commit and host (and Ray
node) of the session that started it; and one ``resumed`` record of the same fields, with its start
episode, per later session), ``episodes.parquet`` (one row per training episode), ``evals.parquet``
(one row per evaluation episode, when the run evaluates), and finally ``done``: a run without
``done`` is incomplete. A process training a run holds its ``.lock`` (:func:`claim`). Every write
is atomic (a temporary file in the same directory, then ``os.replace``), so an interrupted run
never leaves a half-written file behind. Reports read only this store, through :func:`load`.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import pandas as pd

__all__ = [
    "CHECKPOINT",
    "CHECKPOINTS",
    "DONE",
    "EPISODES",
    "ERROR",
    "EVALS",
    "EVALS_EXTRA",
    "LOCK",
    "POLICY",
    "PROTOCOL",
    "SPEC",
    "Results",
    "RunDirError",
    "atomic_write_bytes",
    "check_run_dir",
    "claim",
    "export_finished",
    "holders",
    "is_done",
    "iter_runs",
    "load",
    "mark_done",
    "prepare_run_dir",
    "provenance",
    "run_id",
    "run_status",
    "write_json",
    "write_parquet",
]

SPEC = "spec.json"
EPISODES = "episodes.parquet"
EVALS = "evals.parquet"
EVALS_EXTRA = "evals-extra.parquet"  # evaluations after training (protocols.evaluate)
DONE = "done"
ERROR = "error.json"  # a run that raised: the error and its traceback (protocols.runner)
POLICY = "policy.pt"  # a finished run's trained policy (protocols.policy)
CHECKPOINT = "checkpoint.pt"  # an unfinished run's agent and rows so far (protocols.run)
#: every checkpoint a run saved, ``episode-NNNN.pt``, kept when asked (``fffb run
#: --keep-checkpoints``; protocols.run.kept_checkpoint), for replaying from any of them
CHECKPOINTS = "checkpoints"
PROTOCOL = "protocol.json"  # a protocol directory's protocol, as run (fffb run)
LOCK = ".lock"  # held (flock) by the process training the run: see claim()

#: the distributions whose versions every spec records
_PACKAGES = (
    "fffb-bench",
    "torch",
    "numpy",
    "gymnasium",
    "pybullet",
    "pybullet-envs-gymnasium",
    "mujoco",
    "dm-control",
    "shimmy",
    "tmomentum",
    "pandas",
)


def _file_mode() -> int:
    """The mode a file created now gets from the user's umask (``mkstemp`` makes 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one, never half."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class RunDirError(ValueError):
    """A directory given for a run holds something else: another run, or files of no run."""


def check_run_dir(run_dir: Path, run_id: str) -> None:
    """Raise :class:`RunDirError`, touching nothing, unless ``run_dir`` is new, empty, or holds
    the run ``run_id`` (its ``spec.json`` has that id): a directory of another run, or one with
    files but no ``spec.json``, is never written into."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        return
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir} is a file, not a run directory")
    spec_path = run_dir / SPEC
    if spec_path.exists():
        try:
            held = json.loads(spec_path.read_text()).get("run_id")
        except (OSError, ValueError) as err:
            raise RunDirError(f"{run_dir} holds an unreadable {SPEC} ({err})") from None
        if held != run_id:
            raise RunDirError(
                f"{run_dir} holds another run (run id {held}, this run's is {run_id}); "
                "nothing was written: give an empty or new directory"
            )
        return
    other = sorted(p.name for p in run_dir.iterdir()
                   if not p.name.endswith(".tmp") and p.name != LOCK)  # fmt: skip
    if other:
        shown = ", ".join(other[:5]) + (", ..." if len(other) > 5 else "")
        raise RunDirError(
            f"{run_dir} is not empty and holds no run ({shown}); nothing was written: "
            "give an empty or new directory"
        )


def prepare_run_dir(run_dir: Path, run_id: str | None = None) -> Path:
    """Create ``run_dir`` and remove the temporary files of writes that a killed process left
    behind (``atomic_write_bytes`` / ``write_parquet`` name them ``.<name>.*.tmp``); one process
    writes a run at a time (the one holding its :func:`claim`), so any such file found at start
    is stale. With ``run_id``, first :func:`check_run_dir`."""
    run_dir = Path(run_dir)
    if run_id is not None:
        check_run_dir(run_dir, run_id)
    run_dir.mkdir(parents=True, exist_ok=True)
    for stale in run_dir.glob(".*.tmp"):
        stale.unlink(missing_ok=True)
    return run_dir


@contextmanager
def claim(run_dirs: Iterable[Path]) -> Iterator[tuple[list[Path], dict[Path, str]]]:
    """Claim runs for this process to train: yields ``(claimed, busy)``, the runs now this
    process's and, for each run another process is training, who holds it (its pid and host, as
    that process wrote them). A claim is an exclusive ``flock`` on the run's ``.lock`` file, held
    until the block ends or the process dies (however it dies: the kernel releases it), so two
    sweeps over one store, or a sweep and ``fffb train``, never train the same run at once; on a
    shared filesystem this holds across machines where it supports ``flock``. Without ``fcntl``
    (not POSIX) every run is claimed unchecked."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield list(run_dirs), {}
        return
    import socket

    claimed: list[Path] = []
    busy: dict[Path, str] = {}
    files = []
    try:
        for run_dir in map(Path, run_dirs):
            run_dir.mkdir(parents=True, exist_ok=True)
            f = open(run_dir / LOCK, "a+")  # held open: the claim lasts as long
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                busy[run_dir] = f.read().strip() or "another process"
                f.close()
                continue
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
            f.flush()
            files.append(f)
            claimed.append(run_dir)
        yield claimed, busy
    finally:
        for f in files:
            f.close()  # releases the lock; the file stays (an unlocked file claims nothing)


def holders(run_dirs: Iterable[Path]) -> dict[Path, str]:
    """The runs of ``run_dirs`` that a process on this machine is training now (holds their
    :func:`claim`), each with who holds it; read from ``/proc/locks`` (Linux), so it takes no lock
    and never gets in a claim's way. Runs trained on other machines of a shared filesystem, and
    every run where ``/proc/locks`` is missing, are not found."""
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return {}
    held = set()
    for line in lines:
        parts = line.split()
        if len(parts) >= 6 and parts[1] == "FLOCK":  # a waiter's line has "->" there
            major, minor, inode = parts[5].split(":")
            held.add((int(major, 16), int(minor, 16), int(inode)))
    out = {}
    for run_dir in map(Path, run_dirs):
        try:
            st = (run_dir / LOCK).stat()
        except OSError:
            continue
        if (os.major(st.st_dev), os.minor(st.st_dev), st.st_ino) in held:
            out[run_dir] = (run_dir / LOCK).read_text().strip() or "another process"
    return out


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(
        path, (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode()
    )


def write_parquet(path: Path, frame: pd.DataFrame) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        frame.to_parquet(tmp, index=False)
        os.chmod(tmp, _file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def mark_done(run_dir: Path) -> None:
    atomic_write_bytes(Path(run_dir) / DONE, b"")


def is_done(run_dir: Path) -> bool:
    return (Path(run_dir) / DONE).exists()


def run_id(spec: dict[str, Any]) -> str:
    """A short stable id: the hash of the resolved run spec (canonical JSON)."""
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"],
        cwd=Path(__file__).resolve().parent,
        capture_output=True,
        text=True,
        timeout=5,
    ).stdout.strip()
    return out.stdout.strip() + ("-dirty" if dirty else "")


def provenance() -> dict[str, Any]:
    """Package versions, Python, platform and git commit, recorded in every ``spec.json``."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "versions": versions,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "git_commit": _git_commit(),
        **_where(),
    }


def _where() -> dict[str, str]:
    """The machine that computes this session (``host``) and, in a Ray worker, its Ray node
    (``ray_node``): on a cluster a run resumed elsewhere after a node died says so."""
    import sys

    out = {"host": platform.node()}
    ray = sys.modules.get("ray")  # never imported for it: only a Ray worker has it loaded
    if ray is not None and ray.is_initialized():
        out["ray_node"] = ray.get_runtime_context().get_node_id()
    return out


def export_finished(source: Path, dest: Path, *, policies: bool = False) -> list[Path]:
    """Copy the finished (``done``) runs of a protocol's store ``source`` to ``dest``, with their
    ``spec.json``, ``episodes.parquet``, ``evals.parquet``, ``evals-extra.parquet`` (``fffb
    eval``) and ``done`` (no checkpoint, no
    temporary file), and the store's ``protocol.json``: results to commit, from which reports
    rebuild, and which a later sweep into ``dest`` skips as done. ``policies``: their
    ``policy.pt`` too (~1 MB a run). Returns the runs copied."""
    import shutil

    source, dest = Path(source), Path(dest)
    copied = []
    for run_dir in iter_runs(source):
        if not is_done(run_dir):
            continue
        target = dest / run_dir.relative_to(source)
        target.mkdir(parents=True, exist_ok=True)
        for name in (SPEC, EPISODES, EVALS, EVALS_EXTRA, DONE, *([POLICY] if policies else [])):
            if (run_dir / name).exists():
                shutil.copy2(run_dir / name, target / name)
        copied.append(target)
    if (source / PROTOCOL).exists():
        dest.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source / PROTOCOL, dest / PROTOCOL)
    return copied


def iter_runs(results_dir: Path) -> Iterator[Path]:
    """Every run directory (one holding ``spec.json``) below ``results_dir``, sorted."""
    yield from sorted(p.parent for p in Path(results_dir).glob(f"**/{SPEC}"))


@dataclass
class Results:
    """A results store as tidy frames.

    ``runs``: one row per run (``run_id``, ``path``, ``status`` in done / incomplete / failed, and
    the flat run spec: ``task``, ``method``, ``seed``, ...); ``episodes``, ``evals`` and
    ``evals_extra`` (``fffb eval``'s): the rows of every run's parquet files with ``run_id`` and
    the run's spec columns joined on.
    """

    runs: pd.DataFrame
    episodes: pd.DataFrame
    evals: pd.DataFrame
    evals_extra: pd.DataFrame = field(default_factory=pd.DataFrame)


def run_status(run_dir: Path) -> str:
    """``done``, ``failed`` (an ``error.json``) or ``incomplete``."""
    if is_done(run_dir):
        return "done"
    if (run_dir / ERROR).exists():
        return "failed"
    return "incomplete"


def load(results_dir: Path, *, include_incomplete: bool = True) -> Results:
    """Load a results store (a protocol's directory, or a parent of several) as tidy frames."""
    rows, episodes, evals, extra = [], [], [], []
    for run_dir in iter_runs(results_dir):
        spec = json.loads((run_dir / SPEC).read_text())
        run = spec.get("run", spec)
        status = run_status(run_dir)
        if status != "done" and not include_incomplete:
            continue
        flat = {k: v for k, v in run.items() if not isinstance(v, dict | list)}
        rid = spec.get("run_id", run_dir.name)
        rows.append({"run_id": rid, "path": str(run_dir), "status": status, **flat})
        keys = {
            "run_id": rid,
            "task": run.get("task"),
            "method": run.get("method"),
            "seed": run.get("seed"),
        }
        for name, out in ((EPISODES, episodes), (EVALS, evals), (EVALS_EXTRA, extra)):
            file = run_dir / name
            if file.exists():
                frame = pd.read_parquet(file)
                out.append(frame.assign(**keys))
    return Results(
        runs=pd.DataFrame(rows),
        episodes=pd.concat(episodes, ignore_index=True) if episodes else pd.DataFrame(),
        evals=pd.concat(evals, ignore_index=True) if evals else pd.DataFrame(),
        evals_extra=pd.concat(extra, ignore_index=True) if extra else pd.DataFrame(),
    )
