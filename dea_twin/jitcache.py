"""Whether numba will compile a kernel now or load it from its on-disk cache, and saying so.

The kernels are ``numba.njit(cache=True)`` functions: the first call of a process loads
machine code from the cache (about a second), or, when the cache holds none for this
source and machine (a fresh install, an edited kernel, another CPU), compiles it, which
takes tens of seconds on a small machine. :func:`uncached` answers the question from
numba's own cache index (the same file, source stamp and codegen key that numba checks
before it compiles), so a command can say "compiling" only when it is true.
:class:`CompileNotice` prints that line and, on a terminal, the seconds elapsed.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Callable, Iterable

__all__ = ["uncached", "CompileNotice", "COLD_COMPILE_S"]

#: Cold compiles measured on the project's 2-core machine (numba 0.68; a fresh clone: the first
#: demo 20 s, the first 8-actuator demo 55 s, the observer's filter kernels 6 s more, the fit's
#: sensitivity kernel 18 s; several times that on a loaded machine), per kernel: what
#: CompileNotice quotes as "~N s".
COLD_COMPILE_S = {"twin": 20.0, "bank": 35.0, "observer": 6.0, "sensitivity": 18.0}


def _has_machine_code(dispatcher) -> bool:
    """True when the cache index of `dispatcher` is fresh (this numba, this source file's
    stamp) and holds an overload compiled for this machine's codegen."""
    cache = getattr(dispatcher, "_cache", None)
    index_file = getattr(cache, "_cache_file", None)
    if index_file is None:        # not a caching dispatcher: nothing to load, compiles always
        return False
    try:
        overloads = index_file._load_index()   # {} when missing, stale or of another numba
        magic = dispatcher.targetctx.codegen().magic_tuple()
    except Exception:             # an unreadable index: numba would compile
        return False
    return any(isinstance(key, tuple) and len(key) > 1 and key[1] == magic for key in overloads)


def uncached(dispatchers: Iterable) -> list[str]:
    """Names of the numba `dispatchers` whose first call will compile rather than load
    cached machine code. Plain Python functions (numba missing or disabled) are never
    compiled and are left out."""
    out = []
    for d in dispatchers:
        if getattr(d, "py_func", None) is None:   # not a numba dispatcher
            continue
        if not _has_machine_code(d):
            out.append(d.py_func.__qualname__)
    return out


class CompileNotice:
    """Say that the kernels are being compiled while the `with` block runs, when they are.

    Prints ``PROG: compiling the numba kernels (NAMES), once: ~N s on a 2-core machine;
    later runs load them from the cache`` before the block and ``PROG: compiled in X s``
    after it, when a kernel was compiled (a block that fails before calling one, e.g. on a
    bad configuration, says no more). On a terminal (`stream` is a TTY) a short line in
    between counts the seconds, rewritten in place every second and erased at the end.
    Prints nothing when nothing is to be compiled.
    """

    def __init__(self, prog: str, dispatchers: Iterable, estimate_s: float,
                 print_fn: Callable[..., None] = print, stream=None) -> None:
        self.prog = prog
        dispatchers = list(dispatchers)
        self.names = uncached(dispatchers)
        self._cold = [d for d in dispatchers if getattr(d, "py_func", None) is not None
                      and d.py_func.__qualname__ in self.names]
        self.estimate_s = estimate_s
        self.print_fn = print_fn
        self.stream = sys.stderr if stream is None else stream
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0

    @property
    def compiling(self) -> bool:
        return bool(self.names)

    def _head(self) -> str:
        return (f"{self.prog}: compiling the numba kernels ({', '.join(self.names)}), once: "
                f"~{self.estimate_s:.0f} s on a 2-core machine; later runs load them from "
                "the cache")

    def _tick(self) -> None:
        while not self._done.wait(1.0):
            self.stream.write(f"\r  compiling ... {time.monotonic() - self._t0:3.0f} s\033[K")
            self.stream.flush()

    def __enter__(self) -> "CompileNotice":
        if not self.compiling:
            return self
        self._t0 = time.monotonic()
        self.print_fn(self._head(), flush=True)
        if _isatty(self.stream):
            self._thread = threading.Thread(target=self._tick, name="dea_twin-compile",
                                            daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if not self.compiling:
            return
        self._done.set()
        if self._thread is not None:
            self._thread.join()
            self.stream.write("\r\033[K")   # erase the counter line
            self.stream.flush()
        # a block that failed before the first call (a bad configuration) compiled nothing
        if any(getattr(d, "signatures", True) for d in self._cold):
            self.print_fn(f"{self.prog}: compiled in {time.monotonic() - self._t0:.1f} s",
                          flush=True)


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
