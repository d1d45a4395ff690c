"""Ctrl-C / SIGTERM as a :class:`threading.Event`, set without a deadlock.

A Python signal handler runs in the main thread between two bytecodes, which may
be while that thread holds the event's own lock: ``Event.wait`` holds it for a few
calls on its way in and out. A handler that calls ``Event.set()`` then waits for a
lock its own thread holds, and the process never stops (seen about once in a
thousand SIGINTs to ``dea-twin drive``, whose main thread waits on the event 500
times a second). Here the handler only writes a byte to a pipe, which takes no
Python lock, and a watcher thread sets the event.

The main thread must wait for the event in bounded pieces (:meth:`SignalStop.wait`):
a signal that the kernel delivers to another thread only flags the main thread,
and a main thread blocked in an unbounded ``Event.wait()`` never looks at the flag,
so its handler never runs (seen once in CI: a node that ignored SIGINT for 30 s).
"""
from __future__ import annotations

import os
import signal
import threading

from .osthread import name_this_thread

__all__ = ["SignalStop"]


class SignalStop:
    """Install handlers for `signals` that set :attr:`event`; :meth:`restore` undoes it.

    Must be created in the main thread (Python's rule for signal handlers). Usable
    as a context manager.
    """

    def __init__(self, signals=(signal.SIGINT, signal.SIGTERM)) -> None:
        self.event = threading.Event()
        self.signum: int | None = None   # the signal that set the event (the last one)
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)
        self._watcher = threading.Thread(target=self._watch, name="dea_twin-signals", daemon=True)
        self._watcher.start()
        self._old: dict = {}
        try:
            for s in signals:
                self._old[s] = signal.signal(s, self._on_signal)
        except BaseException:
            self.restore()
            raise

    def _on_signal(self, signum, frame) -> None:
        self.signum = signum   # a plain attribute store: takes no lock
        try:
            os.write(self._w, b"\0")
        except OSError:   # the pipe is full (already signalled) or closed (restored)
            pass

    def _watch(self) -> None:
        name_this_thread()
        while True:
            try:
                data = os.read(self._r, 64)
            except OSError:
                return
            if not data:   # the write end closed: restore()
                return
            self.event.set()

    def wait(self, poll_s: float = 0.2) -> None:
        """Block until the event is set, waking every `poll_s` so that the main thread
        runs a pending signal handler even when the signal reached another thread."""
        while not self.event.wait(poll_s):
            pass

    def restore(self) -> None:
        """Give the previous handlers back and end the watcher (idempotent)."""
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}
        if self._w >= 0:
            os.close(self._w)
            self._w = -1
            self._watcher.join(2.0)
            os.close(self._r)

    def __enter__(self) -> "SignalStop":
        return self

    def __exit__(self, *exc) -> None:
        self.restore()
