"""Plug the live Rerun views into the node's observer interface (:mod:`dea_twin.runtime.sinks`).

:class:`RerunNodeSink` has the hooks of ``dea_twin.runtime.sinks.Sink`` (it is
duck-typed, so this module imports neither rclpy nor the node package). The
node's dispatcher thread calls the hooks; they only queue into a
:class:`~dea_twin.viz.sink.RerunSink`, whose own worker makes the Rerun calls.

    from dea_twin.viz.node_sink import RerunNodeSink
    dispatcher.add(RerunNodeSink(save_path="run.rrd", serve=True))
"""
from __future__ import annotations

import math

from .sink import RerunSink, SinkOptions

__all__ = ["RerunNodeSink"]


class RerunNodeSink:
    """A node sink that shows the run in Rerun.

    Parameters
    ----------
    options : SinkOptions, optional
        Or the :class:`SinkOptions` fields as keywords (``save_path=…``, ``spawn=True``, …).
    sample_period_s : float
        Samples wanted from the dispatcher, in simulated seconds (default 0.01:
        100 per simulated second); the dispatcher throttles to this.
    root : str, optional
        Entity root (default: the node's namespace from ``RunInfo``, or ``/dea``).
    period_s : float, optional
        Excitation period if known; otherwise cycles are found from the voltage.
    **kwargs
        Passed to :class:`RerunSink` (``rate_hz``, ``trail_s``, ``report``, …).
    """

    wants_cdr = False

    def __init__(self, options: SinkOptions | None = None, *, sample_period_s: float = 0.01,
                 root: str | None = None, period_s: float | None = None, **kwargs) -> None:
        sink_fields = set(SinkOptions.__dataclass_fields__)
        opt_kw = {k: kwargs.pop(k) for k in list(kwargs) if k in sink_fields}
        self.options = options if options is not None else SinkOptions(**opt_kw)
        if not (math.isfinite(sample_period_s) and sample_period_s >= 0):
            raise ValueError(f"`sample_period_s` must be >= 0 and finite, got {sample_period_s!r}")
        self.sample_period_s = float(sample_period_s)
        self._root = root
        self._period_s = period_s
        self._kwargs = kwargs
        self.sink: RerunSink | None = None
        self._epoch_ns = 0
        self._dt_ns = 0
        self._last_t_s = 0.0

    def _ensure(self, namespace: str = "") -> RerunSink:
        if self.sink is None:
            root = self._root or (namespace if namespace.strip("/") else "/dea")
            self.sink = RerunSink(self.options, root=root, period_s=self._period_s, **self._kwargs)
        return self.sink

    # hooks of dea_twin.runtime.sinks.Sink
    def on_start(self, info) -> None:
        self._epoch_ns, self._dt_ns = int(info.epoch_ns), int(info.dt_ns)
        sink = self._ensure(str(getattr(info, "namespace", "") or ""))
        t = getattr(info, "first_step", 0) * self._dt_ns / 1e9
        sink.feed_event(t, f"start: {info.node_name} ({info.mode}, dt {info.dt_ns} ns, "
                           f"preset {info.preset or 'custom'})")

    def on_sample(self, rec) -> None:
        self._last_t_s = rec.t_s
        self._ensure().feed_sample(rec.t_s, rec.u_V, rec.y, rec.dydt, rec.stresses_Pa,
                                   outputs=getattr(rec, "outputs", None) or None)

    def on_diagnostics(self, rec) -> None:
        # shown at the sim time of the latest sample: the report is about "now"
        self._ensure().feed_diagnostics(self._last_t_s, rec.level, rec.message,
                                        real_time_factor=rec.real_time_factor, values=rec.values)

    def on_event(self, rec) -> None:
        t = rec.step * self._dt_ns / 1e9 if self._dt_ns else self._last_t_s
        level = "WARN" if rec.kind == "fault" else "INFO"
        self._ensure().feed_event(t, f"{rec.kind} at step {rec.step}" + (f": {rec.detail}" if rec.detail else ""),
                                  level)

    def on_command(self, rec) -> None: ...
    def on_applied(self, rec) -> None: ...
    def on_published(self, rec) -> None: ...

    def close(self) -> None:
        if self.sink is not None:
            self.sink.close()
