"""The command input: what the twin does with each voltage it receives, and the counts it keeps.

ROS-free. The node decodes a message and hands the values here; a
:class:`CommandInput` judges each one (:func:`~dea_twin.runtime.policy.command_verdict`,
then the engine's answer), submits what passes and counts every verdict per actuator
in :class:`Counters` (run totals and the counts of the current diagnostics period). A bank's
``commands`` message is judged, submitted and counted with array operations
(:func:`~dea_twin.runtime.policy.command_verdicts`, ``Engine.submit_many``): a message for
a thousand actuators costs a few array operations, not thousands of calls.
"""
from __future__ import annotations

import math
import threading
from typing import Any, Callable, Sequence

import numpy as np

from .policy import VERDICTS, command_verdict, command_verdicts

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
        self.n = n
        self._lock = threading.Lock()
        self._totals = [dict.fromkeys(self.keys, 0) for _ in range(n)]
        self._period = [dict.fromkeys(self.keys, 0) for _ in range(n)]
        self._row = {k: r for r, k in enumerate(self.keys)}
        #: the actuators' indices, 0 .. n-1 (every actuator at once)
        self.everyone = np.arange(n)
        # counts per (key, actuator) not folded into the dicts yet: None while there are none
        self._batch: np.ndarray | None = None

    @property
    def totals(self) -> list[dict]:
        """The run totals per actuator."""
        with self._lock:
            self._fold()
            return self._totals

    @property
    def period(self) -> list[dict]:
        """The current period's counts per actuator."""
        with self._lock:
            self._fold()
            return self._period

    def add(self, key: str, i: int = 0, n: int = 1) -> None:
        with self._lock:
            self._totals[i][key] += n
            self._period[i][key] += n

    def _pending(self) -> np.ndarray:
        if self._batch is None:
            self._batch = np.zeros((len(self.keys), self.n), dtype=np.int64)
        return self._batch

    def add_many(self, counted) -> None:
        """``add(key, i)`` for every (key, actuator index array) of `counted` (each index at
        most once per key): added to per-key arrays, folded into the dicts when they are
        read, so a message for 1000 actuators costs a few array adds."""
        with self._lock:
            batch = self._pending()
            for key, idx in counted:
                batch[self._row[key], idx] += 1

    def add_each(self, keys: Sequence[str], codes: np.ndarray, *, also: Sequence[str] = ()) -> None:
        """``add(keys[codes[i]], i)`` and ``add(k, i)`` for each key `k` of `also`, for every
        actuator i at once (`codes`: one index into `keys` per actuator): two array
        operations, whatever the number of actuators and of keys."""
        rows = np.array([self._row[k] * self.n for k in keys], dtype=np.intp)
        with self._lock:
            batch = self._pending()
            np.add.at(batch.reshape(-1), rows[codes] + self.everyone, 1)
            for k in also:
                batch[self._row[k]] += 1

    def _fold(self) -> None:
        """Move the counts of :meth:`add_many` and :meth:`add_each` into the dicts (lock held)."""
        batch, self._batch = self._batch, None
        if batch is None:
            return
        for r in np.flatnonzero(batch.any(axis=1)).tolist():
            key, row = self.keys[r], batch[r]
            nz = np.flatnonzero(row)
            for i, c in zip(nz.tolist(), row[nz].tolist()):
                self._totals[i][key] += c
                self._period[i][key] += c

    def reset(self, i: int | None = None) -> None:
        """Clear actuator `i`'s counters (None: every actuator's)."""
        with self._lock:
            self._fold()
            for j in range(self.n) if i is None else (i,):
                self._totals[j] = dict.fromkeys(self.keys, 0)
                self._period[j] = dict.fromkeys(self.keys, 0)

    def take_period(self) -> tuple[list[dict], list[dict]]:
        """(copies of the totals, the period's counts) per actuator; a new period starts."""
        with self._lock:
            self._fold()
            period = self._period
            self._period = [dict.fromkeys(self.keys, 0) for _ in period]
            return [dict(c) for c in self._totals], period


class CommandInput:
    """Judges, submits and counts voltage commands for `n` actuators.

    Parameters
    ----------
    keys, n
        As :class:`Counters` (``diagnostics.COUNTERS`` or ``BANK_COUNTERS``).
    limits : callable
        ``limits()`` -> (voltage_limit_V, allow_negative), read at each command.
    engine : callable
        ``engine()`` -> the running engine (with ``running``,
        ``submit(value_V, recv_mono_ns, i) -> bool`` and
        ``submit_many(values_V, recv_mono_ns, actuators) -> bool``), or None when there is none.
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

    def _submit_together(self, values, recv_mono_ns: int, actuators) -> str | None:
        """Submit passed `values` for `actuators` in one batch; None, or the verdict that
        replaces theirs: ``ignored_inactive`` without a running engine, ``dropped_overflow``
        when its queue refuses them."""
        eng = self._engine()
        if eng is None or not eng.running:
            return "ignored_inactive"
        if not eng.submit_many(values, recv_mono_ns, actuators):
            return "dropped_overflow"
        return None

    def one(self, value_V: float | None, i: int, recv_mono_ns: int) -> tuple[str, float | None]:
        """A message with one voltage for actuator `i` (None: it did not decode)."""
        self.counters.add("received", i)
        if value_V is None:
            self.counters.add("undecodable", i)
            return "undecodable", None
        return self.judge(value_V, i, recv_mono_ns)

    def verdicts(self, values: np.ndarray,
                 recv_mono_ns: int) -> tuple[list[str], np.ndarray, np.ndarray]:
        """:meth:`judge` of value j for actuator j, for every entry of `values` at once, the
        passed values submitted together (not counted): (verdict names, the index into them
        of each actuator's verdict, passed values (NaN where none))."""
        codes, passed = command_verdicts(values, *self._limits())
        names = list(VERDICTS)
        ok = np.flatnonzero(codes <= 1)    # accepted or clamped: passed on
        if ok.size:
            late = self._submit_together(passed[ok], recv_mono_ns, ok)
            if late is not None:
                codes[ok] = len(names)
                names.append(late)
                passed[ok] = np.nan
        return names, codes, passed

    def vector(self, values: Sequence[float] | None,
               recv_mono_ns: int) -> tuple[float, str, float | None]:
        """A ``commands`` message: one voltage per actuator in order (None: it did not decode).

        Each entry is judged as on its own topic (:meth:`verdicts`); a message of the wrong
        length is refused whole (which entry is whose is unknown). Returns (value, verdict,
        passed) of the first entry, what the recorder keeps of the message.
        """
        everyone = self.counters.everyone
        if values is None:
            self.counters.add_many([("received", everyone), ("undecodable", everyone)])
            return math.nan, "undecodable", None
        values = np.asarray(values, dtype=np.float64)
        if len(values) != self.n:
            self.counters.add_many([("received", everyone), ("rejected_length", everyone)])
            return (float(values[0]) if len(values) else math.nan), "rejected_length", None
        if not self.n:
            return math.nan, "undecodable", None
        names, codes, passed = self.verdicts(values, recv_mono_ns)
        self.counters.add_each(names, codes, also=("received",))
        return (float(values[0]), names[codes[0]],
                None if math.isnan(passed[0]) else float(passed[0]))

    def joint_targets(self, targets: Sequence[tuple[int, float]], recv_mono_ns: int) -> None:
        """The known entries of a ``joint_commands`` message, each received and judged as
        :meth:`judge` does, the passed ones submitted together: one message, one step (an
        engine in a process of its own gets them in one piece)."""
        limits = self._limits()
        judged = [(i, *command_verdict(v, *limits)) for i, v in targets]
        ok = [(i, p) for i, _, p in judged if p is not None]
        late = (self._submit_together([p for _, p in ok], recv_mono_ns, [i for i, _ in ok])
                if ok else None)
        for i, verdict, passed in judged:
            self.counters.add("received", i)
            self.counters.add(late if passed is not None and late else verdict, i)
