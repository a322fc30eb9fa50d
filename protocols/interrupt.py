"""Stopping training cleanly on Ctrl-C (SIGINT) or SIGTERM.

The first signal asks every running run to stop at its next episode boundary: the run runs the
evaluation due there (if any), saves its checkpoint and training rows, and returns; rerunning
the same command resumes it to the result an uninterrupted run would have had. A second signal
aborts at once (KeyboardInterrupt): nothing is lost that the last checkpoint holds.

    with stop_on_signals() as stop:
        train_run(spec, out, should_stop=stop)
    if stop.requested: ...
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["EXIT_INTERRUPTED", "StopRequest", "stop_on_signals"]

#: the exit status of a command stopped by a signal after saving its work (128 + SIGINT)
EXIT_INTERRUPTED = 130


class StopRequest:
    """A flag that training loops poll at episode boundaries (call it: True once requested)."""

    def __init__(self) -> None:
        self.requested = False
        self.signal: int | None = None

    def __call__(self) -> bool:
        return self.requested

    def set(self, signum: int | None = None) -> None:
        self.requested, self.signal = True, signum


@contextmanager
def stop_on_signals(message: str | None = None) -> Iterator[StopRequest]:
    """Within the block, SIGINT and SIGTERM set the returned :class:`StopRequest` (printing
    ``message`` to stderr); a second signal raises KeyboardInterrupt. Outside the main thread
    (where Python cannot handle signals) the request is never set by a signal."""
    stop = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame) -> None:
        if stop.requested:
            raise KeyboardInterrupt
        stop.set(signum)
        if message:
            print(message, file=sys.stderr, flush=True)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
