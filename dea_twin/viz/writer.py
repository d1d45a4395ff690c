"""Turn samples, frames, cycle starts and diagnostics into Rerun log calls.

One :class:`ViewWriter` is shared by the live sink (one small batch per worker
tick) and by ``dea-twin view`` (the whole bag at once); both call the same
methods, so the two produce the same entities. Time series and 2-D frames go
out in columns (``send_columns``), one call per entity per batch.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import rerun as rr

from .axes import AxisBox, fit_box
from .cycles import Boundary, Frame
from ..runtime.layout import output_topics
from .blueprint import LEVEL_NAMES, SERIES_STYLE, STRESS_NAMES, TIMELINE, VIEW_AXES, EntityPaths

__all__ = ["ViewWriter", "Diagnostic", "TEXT_LEVEL"]

#: DiagnosticStatus level -> Rerun TextLog level.
TEXT_LEVEL = {0: "INFO", 1: "WARN", 2: "ERROR", 3: "WARN"}

_TRAIL_COLOR = (40, 120, 220)
_STATE_COLOR = (230, 60, 30)
_CURRENT_COLOR = (230, 120, 30)
_PREVIOUS_COLOR = (150, 150, 150)
_STROBE_COLOR = (40, 170, 90)
_AXIS_COLOR = (128, 128, 128)
_GRID_COLOR = (128, 128, 128, 70)
_LABEL_COLOR = (20, 20, 20)


@dataclass
class Diagnostic:
    """One diagnostics report.

    Attributes
    ----------
    t_s : float
        Simulated time it refers to (s).
    level : int
        0 OK, 1 WARN, 2 ERROR, 3 STALE (diagnostic_msgs/DiagnosticStatus).
    message : str
    real_time_factor : float or None
    values : dict of str to str
        Extra key/value pairs, shown in the text log.
    """

    t_s: float
    level: int
    message: str = ""
    real_time_factor: float | None = None
    values: Mapping[str, str] = field(default_factory=dict)


def _time(t_s) -> list:
    # integer nanoseconds at the edge: the timeline holds round(t_s·1e9) exactly
    t_ns = np.round(np.asarray(t_s, dtype=float) * 1e9).astype("timedelta64[ns]")
    return [rr.TimeColumn(TIMELINE, duration=t_ns)]


class ViewWriter:
    """Writes the twin's entities (see :mod:`dea_twin.viz.blueprint`) to one recording stream.

    Parameters
    ----------
    rec : rerun.RecordingStream
    paths : EntityPaths
    max_strobe : int
        Most stroboscopic points shown (the oldest go first).
    cooperative : bool
        Release the GIL briefly after every Rerun call (the live sink sets it, so that
        a real-time thread waiting for the GIL gets it within one call, not one batch).
    """

    def __init__(self, rec: rr.RecordingStream, paths: EntityPaths, *, max_strobe: int = 1000,
                 cooperative: bool = False) -> None:
        self.rec = rec
        self.cooperative = bool(cooperative)
        self.paths = paths
        self.max_strobe = int(max_strobe)
        self._strobe: list[tuple[float, float]] = []
        self._boxes: dict[str, AxisBox] = {}
        self._fixed: set[str] = set()
        self._stress_styled = False
        self._styled: set[str] = set()   # output-channel entities given their style

    def _send(self, path: str, *, indexes, columns) -> None:
        self.rec.send_columns(path, indexes=indexes, columns=columns)
        if self.cooperative:
            time.sleep(0)  # let a waiting (real-time) thread take the GIL

    def reset_cycles(self) -> None:
        """Forget the stroboscopic points (after a reset of the twin or a new period)."""
        self._strobe.clear()

    # -- static styling -----------------------------------------------------------------
    def log_styles(self) -> None:
        """Series names/colours, point radii and strip colours (static, once)."""
        p, rec = self.paths, self.rec
        for key, path in (("voltage", p.voltage), ("stretch", p.stretch),
                          ("stretch_rate", p.stretch_rate), ("xi1", p.xi(1)), ("xi2", p.xi(2)),
                          ("xi3", p.xi(3)), ("level", p.level),
                          ("real_time_factor", p.real_time_factor)):
            name, color = SERIES_STYLE[key]
            rec.log(path, rr.SeriesLines(names=name, colors=[color]), static=True)
        small, big = rr.Radius.ui_points(1.5), rr.Radius.ui_points(5.0)
        rec.log(p.phase_trail, rr.LineStrips2D.from_fields(radii=small, colors=[_TRAIL_COLOR]), static=True)
        rec.log(p.phase_state, rr.Points2D.from_fields(radii=big, colors=[_STATE_COLOR]), static=True)
        rec.log(p.hysteresis_current, rr.LineStrips2D.from_fields(radii=small, colors=[_CURRENT_COLOR]),
                static=True)
        rec.log(p.hysteresis_previous, rr.LineStrips2D.from_fields(radii=small, colors=[_PREVIOUS_COLOR]),
                static=True)
        rec.log(p.hysteresis_state, rr.Points2D.from_fields(radii=big, colors=[_STATE_COLOR]), static=True)
        rec.log(p.poincare_points, rr.Points2D.from_fields(radii=rr.Radius.ui_points(4.0),
                                                           colors=[_STROBE_COLOR]), static=True)

    def _style_stresses(self) -> None:
        if not self._stress_styled:
            for name in STRESS_NAMES:
                label, color = SERIES_STYLE[name]
                self.rec.log(self.paths.stress_of(name), rr.SeriesLines(names=label, colors=[color]),
                             static=True)
            self._stress_styled = True

    # -- time series ----------------------------------------------------------------------
    def log_series(self, t_s, u_V, y, stresses=None, outputs=None) -> None:
        """Log U, λ, dλ/dt, ξ1..ξ3 (and the stresses, and the output channels) at `t_s`.

        One column per entity.

        Parameters
        ----------
        t_s, u_V : array_like, shape (n,)
        y : array_like, shape (n, 5)
            States [λ, dλ/dt, ξ1, ξ2, ξ3].
        stresses : array_like, shape (n, 4), optional
            [electrostatic, branch 1, branch 2, branch 3] (Pa); rows with NaN are left out.
        outputs : array_like, shape (n, k), optional
            Values of the channels of the output topics
            (:func:`dea_twin.runtime.layout.output_topics`, in order), each logged as
            ``ROOT/<channel.rerun_path>`` (``ROOT/series/<name>``); NaN entries are left out.
        """
        t = np.asarray(t_s, dtype=float)
        if t.size == 0:
            return
        y = np.asarray(y, dtype=float).reshape(t.size, 5)
        p, send, idx = self.paths, self._send, _time(t)
        send(p.voltage, indexes=idx, columns=rr.Scalars.columns(scalars=np.asarray(u_V, dtype=float)))
        send(p.stretch, indexes=idx, columns=rr.Scalars.columns(scalars=y[:, 0]))
        send(p.stretch_rate, indexes=idx, columns=rr.Scalars.columns(scalars=y[:, 1]))
        for i in (1, 2, 3):
            send(p.xi(i), indexes=idx, columns=rr.Scalars.columns(scalars=y[:, 1 + i]))
        if stresses is not None:
            s = np.asarray(stresses, dtype=float).reshape(t.size, 4)
            keep = np.isfinite(s).all(axis=1)
            if keep.any():
                self._style_stresses()
                idx_s = _time(t[keep])
                for j, name in enumerate(STRESS_NAMES):
                    send(p.stress_of(name), indexes=idx_s, columns=rr.Scalars.columns(scalars=s[keep, j]))
        if outputs is not None:
            chans = [c for cs in output_topics().values() for c in cs]
            o = np.asarray(outputs, dtype=float).reshape(t.size, len(chans))
            for j, c in enumerate(chans):
                keep = np.isfinite(o[:, j])
                if c.rerun_path is None or not keep.any():
                    continue
                path = f"{p.root}/{c.rerun_path}"
                if path not in self._styled:
                    self.rec.log(path, rr.SeriesLines(names=c.label, colors=[c.color]), static=True)
                    self._styled.add(path)
                send(path, indexes=_time(t[keep]), columns=rr.Scalars.columns(scalars=o[keep, j]))

    # -- 2-D views: boxes, axes and their transforms ----------------------------------------
    def _view_entities(self, key: str) -> tuple[str, ...]:
        p = self.paths
        return {"phase": (p.phase_trail, p.phase_state),
                "hysteresis": (p.hysteresis_current, p.hysteresis_previous, p.hysteresis_state),
                "poincare": (p.poincare_points,)}[key] + (p.axes(key),)

    def set_boxes(self, extents: Mapping[str, tuple]) -> None:
        """Fix the data box of views for the whole recording (``view`` knows all the data).

        Parameters
        ----------
        extents : mapping of view key to ((x_lo, y_lo), (x_hi, y_hi))
            Keys ``phase``, ``hysteresis``, ``poincare``; the boxes are padded and put on
            tick values, and logged once, as static data.
        """
        for key, (lo, hi) in extents.items():
            box = fit_box(lo, hi, min_span=VIEW_AXES[key][2], pad=VIEW_AXES[key][3])
            self._boxes[key] = box
            self._fixed.add(key)
            self._log_box(key, box, None)

    def _update_box(self, key: str, pts: Sequence[np.ndarray]) -> AxisBox | None:
        """A new box for view `key` when the points leave it or fill under a quarter of it."""
        if key in self._fixed:
            return None
        arrs = [a.reshape(-1, 2) for a in (np.asarray(p, dtype=float) for p in pts) if a.size]
        arrs = [a[np.isfinite(a).all(axis=1)] for a in arrs]
        arrs = [a for a in arrs if a.size]
        if not arrs:
            return None
        lo = np.min([a.min(axis=0) for a in arrs], axis=0)
        hi = np.max([a.max(axis=0) for a in arrs], axis=0)
        box = self._boxes.get(key)
        if box is not None and box.contains(lo, hi) and not box.too_big_for(lo, hi):
            return None
        span = hi - lo
        if box is not None:  # growing or shrinking live: leave room so it does not jump often
            lo, hi = lo - 0.15 * span, hi + 0.15 * span
        new = fit_box(lo, hi, min_span=VIEW_AXES[key][2], pad=VIEW_AXES[key][3])
        if new == box:
            return None
        self._boxes[key] = new
        return new

    def _log_box(self, key: str, box: AxisBox, t_s: float | None) -> None:
        """The transform of the view's entities, the frame, ticks, grid and labels, at `t_s`
        (static when None)."""
        rec, axes = self.rec, self.paths.axes(key)
        scale, translation = box.transform()
        x_title, y_title = VIEW_AXES[key][:2]
        pos, text = box.labels(x_title, y_title)
        static = t_s is None
        if not static:
            rec.set_time(TIMELINE, duration=np.timedelta64(int(round(t_s * 1e9)), "ns"))
        try:
            for path in self._view_entities(key):
                rec.log(path, rr.Transform3D(scale=scale, translation=translation), static=static)
            rec.log(axes, rr.LineStrips2D(box.lines(), colors=[_AXIS_COLOR],
                                          radii=rr.Radius.ui_points(1.0), draw_order=5.0),
                    static=static)
            rec.log(f"{axes}/grid", rr.LineStrips2D(box.grid(), colors=[_GRID_COLOR],
                                                    radii=rr.Radius.ui_points(0.5), draw_order=1.0),
                    static=static)
            rec.log(f"{axes}/labels", rr.Points2D(pos, labels=text, colors=[_LABEL_COLOR],
                                                  radii=rr.Radius.ui_points(0.1), show_labels=True),
                    static=static)
        finally:
            if not static:
                rec.reset_time()
        if self.cooperative:
            time.sleep(0)

    def _boxes_over(self, key: str, frames, pick) -> None:
        if key in self._fixed:
            return
        for f in frames:
            box = self._update_box(key, pick(f))
            if box is not None:
                self._log_box(key, box, f.t_s)

    def log_frames(self, frames: Sequence[Frame]) -> None:
        """Log the phase trail and point, the current (U, λ) loop and point, per frame."""
        frames = [f for f in frames if f is not None]
        if not frames:
            return
        p, send = self.paths, self._send
        t = [f.t_s for f in frames]
        idx = _time(t)
        send(p.phase_trail, indexes=idx, columns=rr.LineStrips2D.columns(strips=[f.trail for f in frames]))
        send(p.phase_state, indexes=idx,
             columns=rr.Points2D.columns(positions=np.array([f.state for f in frames])))
        send(p.hysteresis_current, indexes=idx,
             columns=rr.LineStrips2D.columns(strips=[f.current for f in frames]))
        send(p.hysteresis_state, indexes=idx,
             columns=rr.Points2D.columns(positions=np.array([f.hysteresis_state for f in frames])))
        self._boxes_over("phase", frames, lambda f: (f.trail, f.state))
        self._boxes_over("hysteresis", frames, lambda f: (f.current, f.previous, f.hysteresis_state))

    def log_boundaries(self, bounds: Sequence[Boundary]) -> None:
        """Log the closed (U, λ) loop at each cycle start, and the stroboscopic points so far."""
        if not bounds:
            return
        p, send = self.paths, self._send
        loops = [b for b in bounds if b.previous.shape[0] >= 2 and not b.late]
        if loops:
            send(p.hysteresis_previous, indexes=_time([b.t_s for b in loops]),
                 columns=rr.LineStrips2D.columns(strips=[b.previous for b in loops]))
        ts, sets = [], []
        for b in bounds:
            if not b.periodic:
                continue
            self._strobe.append((float(b.point[2]), float(b.point[3])))
            del self._strobe[:-self.max_strobe]
            ts.append(b.t_s)
            sets.append(np.array(self._strobe))
        if ts:
            send(p.poincare_points, indexes=_time(ts),
                 columns=rr.Points2D.columns(positions=np.concatenate(sets)).partition(
                     [len(s) for s in sets]))
            if "poincare" not in self._fixed:
                for t, pts in zip(ts, sets):
                    box = self._update_box("poincare", [pts])
                    if box is not None:
                        self._log_box("poincare", box, t)

    # -- diagnostics ----------------------------------------------------------------------
    def log_diagnostics(self, diags: Sequence[Diagnostic]) -> None:
        """Level and real-time factor as scalars, the message as a text log entry."""
        if not diags:
            return
        p, send = self.paths, self._send
        send(p.level, indexes=_time([d.t_s for d in diags]),
             columns=rr.Scalars.columns(scalars=np.array([float(d.level) for d in diags])))
        with_rtf = [d for d in diags if d.real_time_factor is not None
                    and math.isfinite(d.real_time_factor)]
        if with_rtf:
            send(p.real_time_factor, indexes=_time([d.t_s for d in with_rtf]),
                 columns=rr.Scalars.columns(scalars=np.array([d.real_time_factor for d in with_rtf])))
        texts = []
        for d in diags:
            extra = ", ".join(f"{k}={v}" for k, v in d.values.items())
            texts.append(f"[{LEVEL_NAMES.get(d.level, str(d.level))}] {d.message}"
                         + (f" ({extra})" if extra else ""))
        send(p.diagnostics_log, indexes=_time([d.t_s for d in diags]),
             columns=rr.TextLog.columns(text=texts,
                                        level=[TEXT_LEVEL.get(d.level, "WARN") for d in diags]))

    def log_events(self, events: Sequence[tuple[float, str, str]]) -> None:
        """(t_s, text, Rerun level) lines for the diagnostics text log."""
        if not events:
            return
        self._send(self.paths.diagnostics_log, indexes=_time([e[0] for e in events]),
                   columns=rr.TextLog.columns(text=[e[1] for e in events],
                                              level=[e[2] for e in events]))
