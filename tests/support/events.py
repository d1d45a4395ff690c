"""Waiting for what other threads deliver: one condition, bounded waits, no sleeps.

Callbacks (a ROS subscription, a sink of the engine) append what they get to lists and
notify; a test waits until a predicate over those lists holds, or fails after a deadline
naming what it waited for.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

__all__ = ["Events"]


class Events:
    """Lists filled by callbacks, and waits on them with deadlines.

    Read or copy the lists under ``with self.cond:``; predicates passed to :meth:`wait`
    are evaluated with the condition held, on every notification and at least every
    :attr:`recheck_s` (for predicates on what does not notify, e.g. a process's exit).
    """

    #: the default deadline of a wait, in seconds
    timeout_s: float = 20.0
    recheck_s: float = 0.5

    def __init__(self) -> None:
        self.cond = threading.Condition()

    def collector(self, lst: list) -> Callable:
        """A callback that appends its argument to `lst` and wakes the waiters."""
        def collect(item) -> None:
            with self.cond:
                lst.append(item)
                self.cond.notify_all()
        return collect

    def describe(self) -> str:
        """What has arrived so far, for the message of a failed wait (override to say more)."""
        return ""

    def wait(self, pred: Callable[[], object], what: str, timeout: float | None = None):
        """Wait until ``pred()`` is true; its value. Fails naming `what` after `timeout` s."""
        timeout = self.timeout_s if timeout is None else timeout
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                got = pred()
                if got:
                    return got
                left = end - time.monotonic()
                if left <= 0:
                    seen = self.describe()
                    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}"
                                         + (f" ({seen})" if seen else ""))
                self.cond.wait(min(left, self.recheck_s))

    def next_in(self, lst: list, pred: Callable = lambda item: True, what: str = "an item",
                timeout: float | None = None):
        """The first item appended to `lst` after this call for which ``pred(item)`` holds."""
        with self.cond:
            n0 = len(lst)
        return self.wait(lambda: next((x for x in lst[n0:] if pred(x)), None), what, timeout)

    def pause(self, seconds: float) -> None:
        """Wait up to `seconds` for any notification (a poll interval that wakes on news)."""
        with self.cond:
            self.cond.wait(seconds)
