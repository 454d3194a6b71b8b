"""The project's exception types.

Every error that a user can cause with ordinary input (a missing or malformed file, a
bad argument, a dataset that is not what the command needs) is a :class:`WarpSdfError`,
so the command line can print it as one line, without a traceback, and exit with a
status that says what kind of failure it was:

* :class:`UsageError`: the input was wrong (exit status 2, like a bad flag);
* any other :class:`WarpSdfError`: the job itself failed (exit status 1).

Library callers can catch :class:`WarpSdfError`; ``UsageError`` is also a ``ValueError``
so code that already catches ``ValueError`` for bad arguments keeps working.
"""

from __future__ import annotations

__all__ = ["WarpSdfError", "UsageError"]


class WarpSdfError(Exception):
    """Base of the project's own errors: the message says what went wrong and what to do."""


class UsageError(WarpSdfError, ValueError):
    """The input was wrong: a file, an argument or a scene that the command cannot use."""
