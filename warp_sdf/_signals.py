"""SIGTERM handled like Ctrl-C in a job's parent process, so that its worker pool is stopped.

Python's default SIGTERM ends the process at once: no ``finally``, no ``Pool.__exit__``,
so the spawned workers of a datagen or evaluation were left running as orphans (one ran
50 minutes). Inside :func:`sigterm_as_interrupt` a SIGTERM raises KeyboardInterrupt in the
main thread instead: the pool is terminated, finished work is kept, and the CLI reports the
interruption as for Ctrl-C (rerun the same command to resume).
"""

from __future__ import annotations

import contextlib
import signal
import threading

__all__ = ["sigterm_as_interrupt"]


def _raise(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def sigterm_as_interrupt():
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
