"""Warp initialisation without the start-up noise, unless asked for.

On a machine without an NVIDIA driver, Warp's native library prints "Could not find or
load the NVIDIA CUDA driver" to the process's stderr on every start, and ``warp.init``
prints a banner (version, devices, kernel cache) and a line per module it loads. In a
command-line job those lines say nothing the user needs and land inside tables and
progress bars. :func:`init_warp` sets Warp's log level to warnings and, only where no
CUDA driver can be loaded at all, hides the native stderr of the initialisation itself.

``WARP_SDF_VERBOSE=1`` in the environment (``warp-sdf --verbose`` sets it, and spawned
worker processes inherit it) keeps Warp's own output.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import os
import sys

__all__ = ["env_flag", "verbose", "init_warp"]

VERBOSE_ENV = "WARP_SDF_VERBOSE"


def env_flag(name: str) -> bool:
    """An on/off environment variable: set to anything but "", 0, false or no means on."""
    return os.environ.get(name, "").strip().lower() not in ("", "0", "false", "no")


def verbose() -> bool:
    """Whether Warp's banner and module-load lines should be shown."""
    return env_flag(VERBOSE_ENV)


@functools.lru_cache(maxsize=1)
def _cuda_driver_loadable() -> bool:
    """True if ``libcuda`` loads: then Warp prints no driver warning, and nothing is hidden."""
    if sys.platform.startswith("win"):
        names = ("nvcuda.dll",)
    else:
        names = ("libcuda.so", "libcuda.so.1")
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


@contextlib.contextmanager
def _native_stderr_hidden():
    """Send file descriptor 2 to /dev/null for the duration (native ``fprintf`` included)."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real stderr (embedded interpreter): nothing to hide
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def init_warp():
    """Import and initialise Warp once, quietly unless :func:`verbose`; returns the module."""
    import warp
    from warp._src import context as _context

    if _context.runtime is not None:  # already initialised (by us, newton or the user)
        return warp
    if verbose():
        warp.init()
        return warp
    warp.config.log_level = warp.LOG_WARNING
    if _cuda_driver_loadable():
        warp.init()
    else:
        with _native_stderr_hidden():
            warp.init()
    return warp
