"""The envs of a seed-batched group (:mod:`protocols.batched`): each run's training env and its
evaluation envs, stepped in the learner's process or in worker processes.

* :class:`EnvSet` - what the batched trainer calls: ``reset`` / ``reset_many`` (one env or many,
  from a reset seed), ``step`` (many envs at once), ``spaces``, ``close_run``, ``close``. An env is
  named by its run (the index in the group) and :data:`TRAINING` or an evaluation failure's name.
* :class:`LocalEnvs` - the envs in this process, stepped one after another (the default).
* :class:`EnvPool` - the envs in K worker processes, each holding the envs of some runs (run i in
  worker ``i % K``); a step sends every worker its commands before it waits for any answer, so
  the workers step their envs at the same time.
* :func:`open_envs` - either, by the number of workers (:func:`check_workers`).
* :class:`EnvWorkerError` - an env that raised in a worker (naming its run and env), or a worker
  that died.

Both build the envs with :func:`protocols.run.make_env` / :func:`protocols.run.make_eval_envs` from
the run's spec (a worker builds them itself: only specs, seeds, actions and results cross), and
step them with the same calls in the same order, so a run's numbers are the same either way
(``tests/test_envpool.py``). A worker answers with what ``env.step`` returned, ``info`` whole;
an answer that cannot be pickled is an error naming its run.

The workers are started with multiprocessing's ``spawn`` context, as the runner's own workers
are (:mod:`protocols.runner`). ``fork`` would copy the learner's process as it stands: torch's
thread pools (and a GPU context, if any) and the simulators' state (pybullet's physics clients),
which are not safe to use in a forked child. ``forkserver`` forks from a server process started
once (itself spawned) and saves start time only for the modules preloaded into that server,
which would then have to import torch and the simulators; the saving is a few seconds per group.
``spawn`` starts each worker as a fresh interpreter (with this process's environment variables
and ``sys.path``, none of its state) that imports only what building the envs needs (about as
long as ``import protocols.run``, once per group). A worker first imports the plugin module that
registers a run's task (:func:`protocols.spec.import_plugins`), with the task's own failure
presets; a failure mode or generic preset that another plugin module adds is not seen there
(building the env then fails in the worker, naming the run).

Signals: the workers ignore SIGINT and SIGTERM from their start (a Ctrl-C during the seconds a
worker imports does not kill it either; :func:`_signals_ignored_by_children` says how, and what
a signal in the milliseconds of their start does). A Ctrl-C reaches the whole process group and
a scheduler's SIGTERM may reach every process of a job: the learner's process asks its runs to
stop at the end of their current episode (:mod:`protocols.interrupt`), which needs the envs
alive until then. The workers end when the pool is closed (the group ended, stopped or raised)
or when the learner's process is gone, however it ended (their end of the pipe reads EOF).
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import signal
import sys
import threading
import traceback
import weakref
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from multiprocessing.reduction import ForkingPickler
from typing import Any, NamedTuple

import numpy as np

import tasks
from protocols import run as run_mod
from protocols.run import RunSpec

__all__ = [
    "TRAINING",
    "EnvPool",
    "EnvSet",
    "EnvWorkerError",
    "LocalEnvs",
    "Spaces",
    "check_workers",
    "open_envs",
]

#: the name of a run's training env (its evaluation envs go by their failure's name)
TRAINING = None
#: seconds a closing worker is given to close its envs and exit before it is killed
_CLOSE_TIMEOUT_S = 10.0
_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Spaces(NamedTuple):
    """A run's observation and action spaces (those of its training env)."""

    observation_space: Any
    action_space: Any


class EnvWorkerError(RuntimeError):
    """An env raised in a worker process (the message names its run and env and carries the
    worker's traceback), or a worker died."""


class EnvSet(ABC):
    """The envs of a group's runs. ``env`` is :data:`TRAINING` (None) or an evaluation failure's
    name; results come back in the order of the commands."""

    @abstractmethod
    def reset_many(self, commands: Sequence[tuple[int, str | None, int]]) -> list[np.ndarray]:
        """Reset env ``env`` of run ``run`` with ``seed``, for each ``(run, env, seed)``; their
        first observations."""

    def reset(self, run: int, env: str | None, seed: int) -> np.ndarray:
        """Reset one env with ``seed``; its first observation."""
        return self.reset_many([(run, env, seed)])[0]

    @abstractmethod
    def step(self, commands: Sequence[tuple[int, str | None, np.ndarray]]) -> list[tuple]:
        """Step env ``env`` of run ``run`` with ``action``, for each ``(run, env, action)``:
        each its ``(obs, reward, terminated, truncated, info)``."""

    @abstractmethod
    def spaces(self, run: int) -> Spaces:
        """Run ``run``'s spaces (what :func:`protocols.run.policy_payload` reads of an env)."""

    @abstractmethod
    def close_run(self, run: int) -> None:
        """Close run ``run``'s envs (it has ended)."""

    @abstractmethod
    def close(self) -> None:
        """Close every env not closed yet (and end the workers); safe to call twice."""

    def __enter__(self) -> EnvSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LocalEnvs(EnvSet):
    """The envs in this process: ``train[i]`` is run i's training env (None where a caller has
    only evaluation envs, e.g. :mod:`protocols.graft`), ``evals[i]`` its evaluation envs by
    failure name (:func:`protocols.run.make_eval_envs`). Stepped one after another, exactly as
    the trainer stepped them before the pool existed."""

    def __init__(self, train: Sequence[Any] = (), evals: Sequence[Mapping[str, Any]] = ()) -> None:
        self.train = list(train) or [None] * len(evals)
        self.evals = list(evals) or [{} for _ in self.train]
        if len(self.train) != len(self.evals):
            raise ValueError(f"{len(self.train)} training envs but {len(self.evals)} eval sets")
        self.closed = [False] * len(self.train)

    @classmethod
    def build(cls, specs: Sequence[RunSpec]) -> LocalEnvs:
        """Every run's training env, then every run's evaluation envs."""
        train = [run_mod.make_env(spec) for spec in specs]
        return cls(train, [run_mod.make_eval_envs(spec) for spec in specs])

    def _env(self, run: int, env: str | None):
        return self.train[run] if env is TRAINING else self.evals[run][env]

    def reset_many(self, commands):
        return [self._env(i, env).reset(seed=seed)[0] for i, env, seed in commands]

    def step(self, commands):
        return [self._env(i, env).step(action) for i, env, action in commands]

    def spaces(self, run: int) -> Spaces:
        env = self.train[run]
        return Spaces(env.observation_space, env.action_space)

    def close_run(self, run: int) -> None:
        if not self.closed[run]:
            self.closed[run] = True
            run_mod.close_envs(self.train[run], self.evals[run])

    def close(self) -> None:
        for run in range(len(self.train)):
            self.close_run(run)


class EnvPool(EnvSet):
    """The envs of ``specs`` (run i: ``specs[i]``) in ``workers`` worker processes (at most one
    per run; run i in worker ``i % K``), built there from the specs. Raises
    :class:`EnvWorkerError` when a worker cannot build its envs, when an env raises, and when a
    worker dies; after an error only :meth:`close` is meant to be called. ``imports``: the plugin
    modules a worker imports first (default: see the module docstring)."""

    def __init__(self, specs: Sequence[RunSpec], workers: int,
                 imports: Sequence[str] | None = None) -> None:  # fmt: skip
        if not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        self.specs = list(specs)
        k = min(workers, len(self.specs))
        self.owner = [i % k for i in range(len(self.specs))]
        plugins = tuple(_plugins(self.specs) if imports is None else imports)
        ctx = mp.get_context("spawn")
        self.procs: list[Any] = []
        self.conns: list[Any] = []
        self.broken = False
        self._spaces: dict[int, Spaces] = {}
        # ends the workers if the pool is dropped unclosed, and at interpreter exit (before
        # multiprocessing joins its children, which would wait on a worker reading its pipe)
        self._finalizer = weakref.finalize(self, _stop_workers, self.procs, self.conns)
        try:
            with _signals_ignored_by_children():  # see the module docstring
                for w in range(k):
                    mine = {i: s for i, s in enumerate(self.specs) if self.owner[i] == w}
                    parent, child = ctx.Pipe()
                    proc = ctx.Process(target=_serve, args=(child, mine, plugins),
                                       name=f"fffb-env-worker-{w}", daemon=False)  # fmt: skip
                    proc.start()
                    child.close()  # the worker holds the only other end: its death reads EOF
                    self.procs.append(proc)
                    self.conns.append(parent)
            for spaces in self._answers(range(k)):
                self._spaces.update(spaces)
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        """The worker processes' ids."""
        return [p.pid for p in self.procs]

    def reset_many(self, commands):
        return self._call("reset", commands)

    def step(self, commands):
        return self._call("step", commands)

    def spaces(self, run: int) -> Spaces:
        return self._spaces[run]

    def close_run(self, run: int) -> None:
        if not self.broken:
            self._call("close", [(run, TRAINING, None)])

    def close(self) -> None:
        self._finalizer()

    def _call(self, op: str, commands) -> list[Any]:
        """Send each worker its share of ``commands`` (all of them before any answer is read),
        then gather the answers in the order of ``commands``."""
        if self.broken or not self._finalizer.alive:
            raise EnvWorkerError("the env pool is closed, or broke on an earlier error")
        shares: dict[int, list[int]] = {}
        for n, (i, _, _) in enumerate(commands):
            shares.setdefault(self.owner[i], []).append(n)
        for w, share in shares.items():
            try:
                self.conns[w].send((op, [commands[n] for n in share]))
            except OSError:
                self.broken = True
                raise self._died(w) from None
        out: list[Any] = [None] * len(commands)
        for share, answer in zip(shares.values(), self._answers(shares), strict=True):
            for n, result in zip(share, answer, strict=True):
                out[n] = result
        return out

    def _answers(self, workers) -> list[Any]:
        """Each worker's answer, every one read before the first error is raised."""
        answers, errors = [], []
        for w in workers:
            try:
                status, value = self.conns[w].recv()
            except (EOFError, OSError):
                self.broken = True
                errors.append(self._died(w))
                continue
            if status == "error":
                errors.append(EnvWorkerError(value))
            answers.append(value)
        if errors:
            self.broken = True
            raise errors[0]
        return answers

    def _died(self, w: int) -> EnvWorkerError:
        proc = self.procs[w]
        proc.join(timeout=1.0)
        runs = ", ".join(s.label for i, s in enumerate(self.specs) if self.owner[i] == w)
        return EnvWorkerError(f"env worker {w} (pid {proc.pid}) ended (exit code "
                              f"{proc.exitcode}) holding the envs of {runs}")  # fmt: skip


def check_workers(workers: Any) -> int:
    """``workers`` if it is a valid number of env workers (0: the envs in this process), else a
    ValueError that says which are."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(
            f"env_workers must be a non-negative integer (0: the envs step in the learner's "
            f"process; K >= 1: in K worker processes), got {workers!r}"
        )
    return workers


def open_envs(specs: Sequence[RunSpec], workers: int = 0) -> EnvSet:
    """The envs of ``specs``: in this process (``workers`` 0: :class:`LocalEnvs`), else in that
    many worker processes (:class:`EnvPool`)."""
    return LocalEnvs.build(specs) if check_workers(workers) == 0 else EnvPool(specs, workers)


# -- the parent's side ---------------------------------------------------------------------------


def _plugins(specs: Sequence[RunSpec]) -> list[str]:
    """What a worker imports before it builds the envs (:func:`protocols.spec.import_plugins`
    items): the module that defines each run's task factory, unless it is a built-in task's (by
    its file for a ``.py`` plugin, else by its name)."""
    out = []
    for spec in specs:
        factory = tasks.get(spec.task).factory
        name = getattr(factory, "__module__", None) or getattr(
            getattr(factory, "func", None), "__module__", None
        )  # a function or class, or a functools.partial of one
        module = sys.modules.get(name or "")
        if module is None or name == "__main__" or name.split(".")[0] == "tasks":
            continue
        path = getattr(module, "__file__", None)
        item = path if name.startswith("fffb_plugin_") and path else name  # import_plugins' name
        if item not in out:
            out.append(item)
    return out


@contextmanager
def _signals_ignored_by_children():
    """While the workers start (``Process.start``: a few ms each), SIGINT and SIGTERM ignored:
    a started process keeps an ignored signal ignored across its exec, so a worker ignores them
    from its first instruction, through the seconds of its imports. One that reaches this process
    in those milliseconds is lost (a second Ctrl-C then stops; blocking it in this thread would
    not hold it, since another thread, torch's, takes it). Handlers are set by the main thread
    only; elsewhere (e.g. a runner's worker, which ignores both already, as its env workers then
    do) nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    try:
        for s in _SIGNALS:
            if signal.getsignal(s) is not None:  # None: a handler not set from Python, kept
                previous[s] = signal.signal(s, signal.SIG_IGN)
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _stop_workers(procs: list[Any], conns: list[Any]) -> None:
    """Ask every worker to exit, close the pipes, and kill a worker that has not exited in time
    (they ignore SIGTERM)."""
    for conn in conns:
        try:
            conn.send(("exit", []))
        except (OSError, ValueError):
            pass
        conn.close()
    for proc in procs:
        proc.join(timeout=_CLOSE_TIMEOUT_S)
        if proc.is_alive():
            proc.kill()
            proc.join()


# -- the worker's side ---------------------------------------------------------------------------


def _env_name(env: str | None) -> str:
    return "its training env" if env is TRAINING else f"its eval env {env!r}"


def _where(spec: RunSpec, what: str) -> str:
    return f"{spec.label} (run {spec.run_id}), {what}"


def _serve(conn, specs: dict[int, RunSpec], plugins: tuple[str, ...]) -> None:
    """A worker: build the envs of ``specs`` (run index -> spec), answer with their spaces, then
    serve commands until told to exit or until the learner's end of the pipe closes."""
    for s in _SIGNALS:
        signal.signal(s, signal.SIG_IGN)  # ignored since its start (_signals_ignored_by_children)
    envs: dict[tuple[int, str | None], Any] = {}
    try:
        _answer(conn, lambda: _build(specs, plugins, envs), specs)
        while True:
            try:
                op, commands = conn.recv()
            except (EOFError, OSError):
                return
            if op == "exit":
                return
            _answer(conn, lambda op=op, commands=commands: _run(op, commands, envs), specs,
                    commands)  # fmt: skip
    finally:
        for env in envs.values():
            try:
                env.close()
            except Exception:  # the worker is ending: its envs go with it
                pass


class _Failed(Exception):
    """Run ``run``'s env ``what`` raised while the worker served a command."""

    def __init__(self, run: int, what: str) -> None:
        super().__init__(run, what)
        self.run, self.what = run, what


def _build(specs: dict[int, RunSpec], plugins: tuple[str, ...], envs: dict) -> dict[int, Spaces]:
    from protocols.spec import import_plugins

    import_plugins(plugins)
    spaces = {}
    for i, spec in specs.items():
        what = "building its training env"
        try:
            envs[(i, TRAINING)] = train = run_mod.make_env(spec)
            spaces[i] = Spaces(train.observation_space, train.action_space)
            what = "building its eval envs"
            envs.update({(i, name): e for name, e in run_mod.make_eval_envs(spec).items()})
        except Exception as err:
            raise _Failed(i, what) from err
    return spaces


def _run(op: str, commands, envs: dict) -> list[Any]:
    out = []
    for i, env, arg in commands:
        try:
            if op == "reset":
                out.append(envs[(i, env)].reset(seed=arg)[0])
            elif op == "step":
                out.append(tuple(envs[(i, env)].step(arg)))
            elif op == "close":
                for key in [k for k in envs if k[0] == i]:
                    envs.pop(key).close()
                out.append(None)
            else:
                raise ValueError(f"unknown env worker command {op!r}")
        except Exception as err:
            raise _Failed(i, f"{op} of {_env_name(env)}") from err
    return out


def _answer(conn, work, specs: dict[int, RunSpec], commands=()) -> None:
    """Send ``work()``'s result, or an error that names the run and env that raised; an answer
    that cannot be pickled is such an error too."""
    try:
        reply = ("ok", work())
    except _Failed as failed:
        err = failed.__cause__
        where = _where(specs[failed.run], failed.what) if failed.run in specs else failed.what
        tb = "".join(traceback.format_exception(err))
        reply = ("error", f"{where}: {type(err).__name__}: {err}\nworker traceback:\n{tb}")
    except Exception as err:  # e.g. a plugin that does not import
        tb = "".join(traceback.format_exception(err))
        runs = ", ".join(s.label for s in specs.values())
        reply = ("error", f"the env worker of {runs}: {type(err).__name__}: {err}\n{tb}")
    try:
        data = ForkingPickler.dumps(reply)
    except Exception as err:  # not picklable: say whose result it was
        culprit = "a result"
        for (i, env, _), result in zip(commands, reply[1], strict=False):
            try:
                pickle.dumps(result)
            except Exception:
                culprit = f"the result of {_where(specs[i], _env_name(env))}"
                break
        data = ForkingPickler.dumps(("error", f"{culprit} cannot be sent to the learner's process "
                                    f"(env workers pickle what env.step returns, info included): "
                                    f"{type(err).__name__}: {err}"))  # fmt: skip
    try:
        conn.send_bytes(data)
    except OSError:  # the learner's process is gone
        raise SystemExit(0) from None
