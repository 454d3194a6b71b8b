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

__all__ = ["interrupts_deferred", "sigterm_as_interrupt"]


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


@contextlib.contextmanager
def interrupts_deferred():
    """Hold Ctrl-C and SIGTERM back while the block runs (a commit that must not be split).

    One that arrives meanwhile is noted and raised as KeyboardInterrupt as soon as the block
    ends. (Python-level handlers, not a signal mask: the mask is per thread, and Warp's and
    torch's threads would still take the signal.)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def _note(signum, frame):
        caught.append(signum)

    previous = {sig: signal.signal(sig, _note) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if caught:
        handler = previous[caught[0]]
        if callable(handler):
            handler(caught[0], None)  # what the signal would have done: KeyboardInterrupt by default
        elif handler == signal.SIG_DFL:
            if caught[0] == signal.SIGINT:
                raise KeyboardInterrupt
            signal.raise_signal(caught[0])
