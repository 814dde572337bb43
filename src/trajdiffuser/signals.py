"""Graceful stops for long runs: SIGTERM (what `kill` and cluster schedulers send) and SIGINT
(Ctrl-C, `kill -INT`) raise KeyboardInterrupt, so generation and training commit their work
before they exit."""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager


def _interrupt(signum, frame):
    raise KeyboardInterrupt


@contextmanager
def stop_signals_as_interrupt():
    """Within the block, SIGTERM and SIGINT raise KeyboardInterrupt (main thread only;
    elsewhere a no-op). SIGINT is set too because a process started in the background by a
    non-interactive shell inherits it ignored (POSIX), and Python then leaves it ignored: such
    a run would not stop on `kill -INT`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
