"""The command input: what the twin does with each voltage it receives, and the counts it keeps.

ROS-free. The node decodes a message and hands the values here; a
:class:`CommandInput` judges each one (:func:`~dea_twin.runtime.policy.command_verdict`,
then the engine's answer), submits what passes and counts every verdict per actuator
in :class:`Counters` (run totals and the counts of the current diagnostics period).
"""
from __future__ import annotations

import math
import threading
from typing import Any, Callable, Sequence

from .policy import command_verdict

__all__ = ["Counters", "CommandInput"]


class Counters:
    """Per-actuator counters, run totals beside the counts of the current period (thread-safe).

    Parameters
    ----------
    keys : sequence of str
        The counters, in the order they are reported.
    n : int
        Actuators (1 for the single twin).
    """

    def __init__(self, keys: Sequence[str], n: int = 1) -> None:
        self.keys = tuple(keys)
        self._lock = threading.Lock()
        self.totals = [dict.fromkeys(self.keys, 0) for _ in range(n)]
        self.period = [dict.fromkeys(self.keys, 0) for _ in range(n)]

    def add(self, key: str, i: int = 0, n: int = 1) -> None:
        with self._lock:
            self.totals[i][key] += n
            self.period[i][key] += n

    def reset(self, i: int | None = None) -> None:
        """Clear actuator `i`'s counters (None: every actuator's)."""
        with self._lock:
            for j in range(len(self.totals)) if i is None else (i,):
                self.totals[j] = dict.fromkeys(self.keys, 0)
                self.period[j] = dict.fromkeys(self.keys, 0)

    def take_period(self) -> tuple[list[dict], list[dict]]:
        """(copies of the totals, the period's counts) per actuator; a new period starts."""
        with self._lock:
            period = self.period
            self.period = [dict.fromkeys(self.keys, 0) for _ in period]
            return [dict(c) for c in self.totals], period


class CommandInput:
    """Judges, submits and counts voltage commands for `n` actuators.

    Parameters
    ----------
    keys, n
        As :class:`Counters` (``diagnostics.COUNTERS`` or ``BANK_COUNTERS``).
    limits : callable
        ``limits()`` -> (voltage_limit_V, allow_negative), read at each command.
    engine : callable
        ``engine()`` -> the running engine (with ``running`` and
        ``submit(value_V, recv_mono_ns, i) -> bool``), or None when there is none.
    """

    def __init__(self, keys: Sequence[str], n: int, limits: Callable[[], tuple[float, bool]],
                 engine: Callable[[], Any]) -> None:
        self.counters = Counters(keys, n)
        self.n = n
        self._limits = limits
        self._engine = engine

    def reset(self, i: int | None = None) -> None:
        self.counters.reset(i)

    def judge(self, value_V: float, i: int, recv_mono_ns: int) -> tuple[str, float | None]:
        """Verdict on `value_V` for actuator `i`, the value submitted (or None); counted.

        A value that passes :func:`command_verdict` becomes ``ignored_inactive`` without a
        running engine and ``dropped_overflow`` when the engine's queue refuses it.
        """
        verdict, passed = command_verdict(value_V, *self._limits())
        if passed is not None:
            eng = self._engine()
            if eng is None or not eng.running:
                verdict, passed = "ignored_inactive", None
            elif not eng.submit(passed, recv_mono_ns, i):
                verdict, passed = "dropped_overflow", None
        self.counters.add(verdict, i)
        return verdict, passed

    def one(self, value_V: float | None, i: int, recv_mono_ns: int) -> tuple[str, float | None]:
        """A message with one voltage for actuator `i` (None: it did not decode)."""
        self.counters.add("received", i)
        if value_V is None:
            self.counters.add("undecodable", i)
            return "undecodable", None
        return self.judge(value_V, i, recv_mono_ns)

    def vector(self, values: Sequence[float] | None,
               recv_mono_ns: int) -> tuple[float, str, float | None]:
        """A ``commands`` message: one voltage per actuator in order (None: it did not decode).

        Each entry is judged as on its own topic; a message of the wrong length is refused
        whole (which entry is whose is unknown). Returns (value, verdict, passed) of the
        first entry, what the recorder keeps of the message.
        """
        for i in range(self.n):
            self.counters.add("received", i)
        if values is None:
            for i in range(self.n):
                self.counters.add("undecodable", i)
            return math.nan, "undecodable", None
        if len(values) != self.n:
            for i in range(self.n):
                self.counters.add("rejected_length", i)
            return (float(values[0]) if len(values) else math.nan), "rejected_length", None
        first = (math.nan, "undecodable", None)
        for i, v in enumerate(values):
            verdict, passed = self.judge(float(v), i, recv_mono_ns)
            if i == 0:
                first = (float(v), verdict, passed)
        return first

    def joint_targets(self, targets: Sequence[tuple[int, float]], recv_mono_ns: int) -> None:
        """The known entries of a ``joint_commands`` message, each received and judged."""
        for i, v in targets:
            self.counters.add("received", i)
            self.judge(v, i, recv_mono_ns)
