"""The twin's ``/diagnostics`` array, assembled from its parts (ROS-free).

Each status is a rule of :mod:`dea_twin.runtime.diagnostics`; this module puts them
together in the order the node publishes them (integrator or engine, the command
input or each bank actuator, ``joint_commands``, the recorders, the estimator) and
derives the record the sinks get. The node encodes the statuses straight to CDR
(:func:`dea_twin.bag.cdr.encode_diagnostic_array`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

from . import diagnostics as diag
from .shape import SINGLE, Single
from .sinks import DiagnosticsRecord

__all__ = ["PublishRate", "engine_info", "recorder_statuses", "Report", "node_report"]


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
        command_timeout_s=engine.command_timeout_ns * 1e-9, preset=preset or "custom")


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


def node_report(fqn: str, hardware_id: str, *, shape: Single, lifecycle: str,
                config_error: str | None, stats, info: diag.EngineInfo | None,
                publish_rate_hz: float, sink_dropped: int, sink_errors: int,
                totals: Sequence, period: Sequence, voltage_limit_V: float,
                allow_negative: bool, joints: Sequence[diag.Status] = (),
                recorders: Sequence[diag.Status] = (),
                estimator: Callable[[int | None, int], list] | None = None) -> Report:
    """Everything the node publishes on ``/diagnostics`` in one period.

    `stats` and `info` are the engine's (None without one: then the twin reports as a
    single, unconfigured one); `totals` and `period` the command counters per actuator;
    `estimator(now_ns or None, epoch_ns)` gives the observer's statuses.
    """
    if stats is None:
        shape = SINGLE
    integ = diag.integrator_status(
        f"{fqn}: {shape.engine_status}", hardware_id, lifecycle=lifecycle,
        config_error=config_error, stats=stats, info=info, publish_rate_hz=publish_rate_hz,
        sink_dropped=sink_dropped, sink_errors=sink_errors)
    per, cmd = shape.command_statuses(fqn, hardware_id, stats=stats, info=info, totals=totals,
                                      period=period, voltage_limit_V=voltage_limit_V,
                                      allow_negative=allow_negative)
    stamp_ns = stats.stamp_ns if stats is not None else 0
    est = [] if estimator is None else estimator(stamp_ns or None,
                                                 info.epoch_ns if info is not None else 0)
    record = DiagnosticsRecord(stamp_ns, max(integ.level, cmd.level),
                               f"{integ.message}; {cmd.message}",
                               stats.real_time_factor if stats is not None else math.nan,
                               {**integ.as_dict(), **cmd.as_dict()})
    return Report([integ, *per, *joints, *recorders, *est], record)
