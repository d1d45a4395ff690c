"""The operating system's name of the calling thread.

Python names its threads for itself only: ``top -H``, ``ps -L``, ``/proc/<pid>/task/*/comm``
and perf show every thread of a node as ``python``. The node's threads (integration, executor,
sinks, bag writer) call :func:`name_this_thread` when they start, so a user can see which of
them takes a core, and a benchmark can count each one's CPU time.
"""
from __future__ import annotations

import ctypes
import sys
import threading

__all__ = ["name_this_thread", "OS_NAME_BYTES"]

#: Linux keeps 15 bytes of a thread's name (and the terminating NUL).
OS_NAME_BYTES = 15
_PR_SET_NAME = 15


def _libc():
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:   # pragma: no cover - no C library to load
        return None


_LIBC = _libc() if sys.platform.startswith("linux") else None


def name_this_thread(name: str | None = None) -> bool:
    """Give the calling thread `name` (default: its ``threading`` name) in the operating
    system, cut to :data:`OS_NAME_BYTES` bytes; True when it took. Elsewhere than on Linux,
    or if the call fails, nothing changes (a name is a convenience, never an error)."""
    if _LIBC is None:
        return False
    raw = (name if name is not None else threading.current_thread().name).encode("utf-8", "replace")
    raw = raw[:OS_NAME_BYTES]
    try:
        return _LIBC.prctl(_PR_SET_NAME, ctypes.c_char_p(raw), 0, 0, 0) == 0
    except (AttributeError, OSError):   # pragma: no cover - a libc without prctl
        return False
