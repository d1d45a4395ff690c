"""The twin's ``/diagnostics`` array, assembled from its parts (ROS-free).

Each status is a rule of :mod:`dea_twin.runtime.diagnostics`; this module puts them
together in the order the node publishes them (integrator or engine, the command
input or each bank actuator, ``joint_commands``, the recorders, the estimator) and
derives the record the sinks get. :class:`ReportBuild` also encodes them straight to
CDR (:class:`dea_twin.bag.cdr.DiagnosticArrayEncoder`), a slice of a bank's actuators
at a time: the node builds a slice per tick of a short timer, so the integration
thread, which needs the GIL at every wake-up, never waits behind the whole array (a
bank of 300 took 20-40 ms of it at once, and a 500 Hz bank's states were up to that
late once a second).
"""
from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass
from typing import Callable, Sequence

from ..bag.cdr import DiagnosticArrayEncoder
from . import diagnostics as diag
from .shape import SINGLE, Single
from .sinks import DiagnosticsRecord

__all__ = ["PublishRate", "engine_info", "recorder_statuses", "Report", "ReportBuild",
           "node_report", "SLICE_ACTUATORS"]

#: Bank actuators per slice of a :class:`ReportBuild` (about 0.3 ms of one core each here)
SLICE_ACTUATORS = 8


class PublishRate:
    """States published per second of wall time over each diagnostics period."""

    def __init__(self, now_ns: int) -> None:
        self._last_ns = now_ns
        self._last_published = 0

    def update(self, now_ns: int, published: int | None) -> float:
        """The rate since the last call (`published`: the engine's count; None: no engine, NaN)."""
        period_s = (now_ns - self._last_ns) * 1e-9
        self._last_ns = now_ns
        if published is None:
            return math.nan
        rate = (published - self._last_published) / period_s if period_s > 0 else math.nan
        self._last_published = published
        return rate


def engine_info(engine, *, lockstep: bool, preset: str | None) -> diag.EngineInfo:
    """The settings of a configured :class:`~dea_twin.runtime.engine.Engine` that the
    integrator status reports."""
    return diag.EngineInfo(
        running=engine.running, lockstep=lockstep, backend=engine.integ.backend,
        thread_priority=engine.priority, epoch_ns=engine.epoch_ns, dt_ns=engine.dt_ns,
        publish_stride=engine.stride, gent_margin=engine.gent_margin,
        command_timeout_s=engine.command_timeout_ns * 1e-9, preset=preset or "custom",
        thread_priority_releases=engine.priority_releases)


def recorder_statuses(fqn: str, hardware_id: str, sinks: Sequence) -> list[diag.Status]:
    """``<node>: recorder`` (then ``recorder 1``, ...) of each recording sink."""
    return [diag.recorder_status(f"{fqn}: recorder" + (f" {i}" if i else ""), hardware_id,
                                 getattr(sink, "status", None), sink.diagnostic_values())
            for i, sink in enumerate(sinks)]


@dataclass(frozen=True)
class Report:
    """The statuses to publish, in order, and the record the sinks get of them."""

    statuses: list
    record: DiagnosticsRecord


def _fields(statuses) -> list[tuple]:
    return [(st.level, st.name, st.message, st.hardware_id, st.values) for st in statuses]


class ReportBuild:
    """:func:`node_report` built and encoded a slice of actuators at a time.

    Everything is read at construction, as :func:`node_report` reads it (the engine's
    statistics, the counters, the other statuses): the slices only format what was read,
    so the array is the same whatever the slicing, byte for byte. Each :meth:`step` builds
    and encodes the statuses of the next `slice_size` actuators (the single twin has one
    slice); :meth:`finish` builds what is left and returns the :class:`Report`, and
    :meth:`encode` the CDR of it.
    """

    def __init__(self, fqn: str, hardware_id: str, *, shape: Single, lifecycle: str,
                 config_error: str | None, stats, info: diag.EngineInfo | None,
                 publish_rate_hz: float, sink_dropped: int, sink_errors: int,
                 totals: Sequence, period: Sequence, voltage_limit_V: float,
                 allow_negative: bool, joints: Sequence[diag.Status] = (),
                 recorders: Sequence[diag.Status] = (),
                 estimator: Callable[[int | None, int], list] | None = None,
                 slice_size: int = SLICE_ACTUATORS) -> None:
        if stats is None:
            shape = SINGLE
        self._shape = shape
        self._stats = stats
        self.integ = diag.integrator_status(
            f"{fqn}: {shape.engine_status}", hardware_id, lifecycle=lifecycle,
            config_error=config_error, stats=stats, info=info, publish_rate_hz=publish_rate_hz,
            sink_dropped=sink_dropped, sink_errors=sink_errors)
        self._slice = functools.partial(
            shape.command_status_slice, fqn, hardware_id, stats=stats, info=info, totals=totals,
            period=period, voltage_limit_V=voltage_limit_V, allow_negative=allow_negative)
        self.stamp_ns = stats.stamp_ns if stats is not None else 0
        est = [] if estimator is None else estimator(self.stamp_ns or None,
                                                     info.epoch_ns if info is not None else 0)
        self._tail = [*joints, *recorders, *est]
        step = max(1, int(slice_size))
        self._ranges = collections.deque((lo, min(lo + step, shape.n))
                                         for lo in range(0, shape.n, step))
        self._per: list[diag.Status] = []
        self._enc = DiagnosticArrayEncoder(1 + shape.n + len(self._tail))
        self._enc.add(_fields([self.integ]))
        self._report: Report | None = None

    @property
    def slices_left(self) -> int:
        """The slices :meth:`step` has still to build."""
        return len(self._ranges)

    @property
    def done(self) -> bool:
        """Every actuator's status is built."""
        return not self._ranges

    def step(self) -> bool:
        """Build and encode the next slice; True when every slice is built."""
        if self._ranges:
            lo, hi = self._ranges.popleft()
            per = self._slice(lo, hi)
            self._per.extend(per)
            self._enc.add(_fields(per))
        return self.done

    def finish(self) -> Report:
        """The statuses in order and the record the sinks get (the slices left are built now)."""
        if self._report is None:
            while not self.step():
                pass
            self._enc.add(_fields(self._tail))
            integ, cmd, stats = self.integ, diag.worst(self._per), self._stats
            record = DiagnosticsRecord(self.stamp_ns, max(integ.level, cmd.level),
                                       f"{integ.message}; {cmd.message}",
                                       stats.real_time_factor if stats is not None else math.nan,
                                       {**integ.as_dict(), **cmd.as_dict()})
            self._report = Report([integ, *self._per, *self._tail], record)
        return self._report

    def encode(self, stamp_ns: int, frame_id: str = "") -> bytes:
        """CDR of the finished array (:meth:`finish`), stamped `stamp_ns`."""
        self.finish()
        return self._enc.finish(stamp_ns, frame_id)


def node_report(fqn: str, hardware_id: str, *, shape: Single, lifecycle: str,
                config_error: str | None, stats, info: diag.EngineInfo | None,
                publish_rate_hz: float, sink_dropped: int, sink_errors: int,
                totals: Sequence, period: Sequence, voltage_limit_V: float,
                allow_negative: bool, joints: Sequence[diag.Status] = (),
                recorders: Sequence[diag.Status] = (),
                estimator: Callable[[int | None, int], list] | None = None) -> Report:
    """Everything the node publishes on ``/diagnostics`` in one period, at once
    (:class:`ReportBuild`).

    `stats` and `info` are the engine's (None without one: then the twin reports as a
    single, unconfigured one); `totals` and `period` the command counters per actuator;
    `estimator(now_ns or None, epoch_ns)` gives the observer's statuses.
    """
    return ReportBuild(fqn, hardware_id, shape=shape, lifecycle=lifecycle,
                       config_error=config_error, stats=stats, info=info,
                       publish_rate_hz=publish_rate_hz, sink_dropped=sink_dropped,
                       sink_errors=sink_errors, totals=totals, period=period,
                       voltage_limit_V=voltage_limit_V, allow_negative=allow_negative,
                       joints=joints, recorders=recorders, estimator=estimator).finish()
