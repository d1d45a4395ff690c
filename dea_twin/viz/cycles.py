"""Excitation cycles: the period of the drive, cycle starts, stroboscopic points, view windows.

numpy only (no rerun, no rclpy), so that the live sink and ``dea-twin view`` build
their 2-D views from the same code and the logic can be tested on its own.

A *cycle start* (boundary) is either a point of the grid ``t_ref_s + k·period_s``
(when the period is known: given, or detected from a whole recording by
:func:`detect_period`), or an upward crossing of the voltage's mid level found
online by :class:`PeriodDetector`. At each boundary the state is interpolated
linearly between the two samples around it; that (λ, dλ/dt) is the stroboscopic
(Poincaré) point, and it closes the previous cycle's (U, λ) loop and opens the
current one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["PeriodEstimate", "detect_period", "PeriodDetector", "Boundary", "Frame",
           "ViewState", "decimate"]

#: Cycle-to-cycle spread (relative) up to which a drive counts as periodic.
PERIOD_REL_TOL = 0.02
#: Schmitt-trigger half band, as a fraction of the voltage swing.
HYSTERESIS_FRACTION = 0.1


@dataclass(frozen=True)
class PeriodEstimate:
    """A periodic drive: cycle starts at ``t_ref_s + k·period_s``.

    Attributes
    ----------
    period_s : float
        Excitation period (s).
    t_ref_s : float
        One cycle start (s): the first upward crossing of the mid level moved back by
        whole periods to the start of the drive, or 0 when given.
    n_cycles : int
        Full cycles seen when detected (0 when the period was given).
    t_start_s, t_end_s : float
        The span of the periodic drive (detected: from the first to the last change of
        the input, within the crossings that agree). There are no cycle starts outside
        it (5 % of a period of slack): one stroboscopic point at the start of the drive
        and one at the end of each completed period; after the drive the last full
        (U, λ) loop stays on show.
    """

    period_s: float
    t_ref_s: float = 0.0
    n_cycles: int = 0
    t_start_s: float = -math.inf
    t_end_s: float = math.inf

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise ValueError(f"`period_s` must be positive and finite, got {self.period_s!r}")
        if not math.isfinite(self.t_ref_s):
            raise ValueError(f"`t_ref_s` must be finite, got {self.t_ref_s!r}")
        if math.isnan(self.t_start_s) or math.isnan(self.t_end_s) or self.t_end_s < self.t_start_s:
            raise ValueError(f"the drive span [{self.t_start_s!r}, {self.t_end_s!r}] is not an interval")

    def boundaries(self, t0_s: float, t1_s: float) -> np.ndarray:
        """Cycle starts in ``[t0_s, t1_s]`` (a start within 1e-9 periods of `t0_s` counts)."""
        T = self.period_s
        k0 = math.ceil((t0_s - self.t_ref_s) / T - 1e-9)
        k1 = math.floor((t1_s - self.t_ref_s) / T + 1e-9)
        return self.t_ref_s + np.arange(k0, k1 + 1) * T

    def in_drive(self, t_s: float) -> bool:
        """Whether a cycle start at `t_s` lies in the drive's span (5 % of a period of slack)."""
        slack = 0.05 * self.period_s
        return self.t_start_s - slack <= t_s <= self.t_end_s + slack


def _mid_crossings(t: np.ndarray, u: np.ndarray, mid: float, half_band: float) -> np.ndarray:
    """Times of upward crossings of `mid` confirmed by a Schmitt trigger of ±`half_band`."""
    state = np.zeros(u.size, dtype=np.int8)
    state[u < mid - half_band] = -1
    state[u > mid + half_band] = 1
    nz = np.flatnonzero(state)
    if nz.size < 2:
        return np.empty(0)
    s = state[nz]
    ups = nz[1:][(s[:-1] == -1) & (s[1:] == 1)]  # first index above the band after being below
    lows = nz[:-1][(s[:-1] == -1) & (s[1:] == 1)]  # last index below the band before that
    out = np.empty(ups.size)
    for j, (lo, hi) in enumerate(zip(lows, ups)):
        seg = u[lo:hi + 1]
        # the last upward step over `mid` inside the band excursion
        i = lo + int(np.flatnonzero((seg[:-1] <= mid) & (seg[1:] > mid))[-1])
        du = u[i + 1] - u[i]
        out[j] = t[i] + (t[i + 1] - t[i]) * ((mid - u[i]) / du)
    return out


def _agreeing(groups: list[np.ndarray], tol) -> list[np.ndarray] | None:
    """The crossing lists with at most one edge crossing dropped at each end, so that all
    intervals agree with their median within `tol(median)`; None if they cannot."""
    for trim in range(3):  # 0: as is; 1: drop outlying edge intervals; 2: again
        d = [np.diff(c) for c in groups]
        all_d = np.concatenate(d) if d else np.empty(0)
        if all_d.size == 0:
            return None
        med = float(np.median(all_d))
        if med <= 0:
            return None
        bad = [np.abs(x - med) > tol(med) for x in d]
        if not any(b.any() for b in bad):
            return groups
        if trim == 2:
            return None
        new = []
        for c, b in zip(groups, bad):
            lo, hi = 0, c.size
            if b.size and b[0]:
                lo = 1
            if b.size > 1 and b[-1]:
                hi = c.size - 1
            new.append(c[lo:hi])
        groups = new
    return None


def detect_period(t_s, u_V, *, rel_tol: float = PERIOD_REL_TOL,
                  min_swing_V: float = 1.0) -> PeriodEstimate | None:
    """Detect the excitation period of a recorded voltage.

    The upward and the downward crossings of the mid level ((max + min)/2, with a
    Schmitt band of 10 % of the swing) are found; the intervals between crossings of
    the same direction must agree to `rel_tol` (plus two sample spacings), and there
    must be at least two of them (about two cycles). One crossing at each end of each
    direction may be left out if it does not agree (the start or stop of the drive).
    Constant, step and chirp drives give ``None``.

    The input may be sampled (states at their held voltage) or given as the change
    points of a zero-order hold (the applied input: each value holds from its time
    on): both are interpolated linearly between samples.

    Parameters
    ----------
    t_s, u_V : array_like, shape (n,)
        Sample times (s, increasing) and voltages (V).
    rel_tol : float
        Allowed relative spread of the intervals.
    min_swing_V : float
        Smallest max − min that counts as a drive.

    Returns
    -------
    PeriodEstimate or None
        With ``t_ref_s`` the first upward crossing moved back by whole periods towards
        the first change of the voltage, and ``t_start_s``/``t_end_s`` the span of the
        periodic drive: from the first change of the voltage (or one period before the
        first agreeing crossing, whichever is later) to its last change (or one period
        after the last agreeing crossing, whichever is earlier).
    """
    t = np.asarray(t_s, dtype=float)
    u = np.asarray(u_V, dtype=float)
    if t.shape != u.shape or t.ndim != 1:
        raise ValueError(f"`t_s` and `u_V` must be 1-D of the same length, got {t.shape} and {u.shape}")
    ok = np.isfinite(t) & np.isfinite(u)
    t, u = t[ok], u[ok]
    if t.size < 4:
        return None
    lo, hi = float(u.min()), float(u.max())
    if hi - lo < min_swing_V:
        return None
    mid, band = 0.5 * (lo + hi), HYSTERESIS_FRACTION * (hi - lo)
    ups = _mid_crossings(t, u, mid, band)
    downs = _mid_crossings(t, -u, -mid, band)
    spacing = float(np.median(np.diff(t)))
    groups = _agreeing([ups, downs], lambda med: rel_tol * med + 2 * spacing)
    if groups is None:
        return None
    n_int = sum(max(c.size - 1, 0) for c in groups)
    if n_int < 2:
        return None
    period = (sum(float(c[-1] - c[0]) for c in groups if c.size > 1)
              / sum(c.size - 1 for c in groups if c.size > 1))
    kept = np.concatenate(groups)
    changed = np.flatnonzero(np.diff(u) != 0)
    first_change = float(t[changed[0] + 1]) if changed.size else float(t[0])
    last_change = float(t[changed[-1] + 1]) if changed.size else float(t[-1])
    t_start = max(first_change if changed.size else -math.inf, float(kept.min()) - period)
    t_end = min(last_change, float(kept.max()) + period)
    t_ref = float(groups[0][0]) if groups[0].size else float(groups[1][0])
    slack = rel_tol * period + 2 * spacing
    t_ref -= period * math.floor((t_ref - t_start + slack) / period)
    return PeriodEstimate(period, t_ref, int(n_int), t_start, max(t_end, t_start))


class PeriodDetector:
    """Online version of :func:`detect_period`: feed samples, get upward mid-level crossings.

    The mid level and the band follow the running min and max of the voltage. Both
    the upward and the downward crossings are timed; :attr:`period_s` is set once
    the latest intervals between crossings of the same direction (the last two
    upward and the last downward, at least two of them: about 1.5 cycles) agree to
    `rel_tol`, and cleared when a new interval does not.
    """

    def __init__(self, *, rel_tol: float = PERIOD_REL_TOL, min_swing_V: float = 1.0) -> None:
        self.rel_tol = float(rel_tol)
        self.min_swing_V = float(min_swing_V)
        self.lo = math.inf
        self.hi = -math.inf
        self._state = 0  # -1 below the band, +1 above, 0 not known yet
        self._prev: tuple[float, float] | None = None
        self._cand_up: float | None = None  # last upward crossing of mid, not yet confirmed
        self._cand_down: float | None = None
        self.crossings: list[float] = []  # the latest upward crossings
        self.down_crossings: list[float] = []
        self.period_s: float | None = None

    def update(self, t_s, u_V) -> list[tuple[float, bool]]:
        """Feed samples in time order.

        Returns
        -------
        list of (float, bool)
            Each upward crossing these samples confirmed: its time (s), and whether the
            drive counted as periodic with it.
        """
        found = []
        for t, u in zip(np.asarray(t_s, float).tolist(), np.asarray(u_V, float).tolist()):
            if not (math.isfinite(t) and math.isfinite(u)):
                continue
            if u < self.lo:
                self.lo = u
            if u > self.hi:
                self.hi = u
            swing = self.hi - self.lo
            prev, self._prev = self._prev, (t, u)
            if swing < self.min_swing_V:
                continue
            mid = 0.5 * (self.lo + self.hi)
            band = HYSTERESIS_FRACTION * swing
            if prev is not None and prev[1] <= mid < u:
                self._cand_up = prev[0] + (t - prev[0]) * (mid - prev[1]) / (u - prev[1])
            elif prev is not None and prev[1] >= mid > u:
                self._cand_down = prev[0] + (t - prev[0]) * (prev[1] - mid) / (prev[1] - u)
            if u < mid - band:
                if self._state == 1 and self._cand_down is not None:
                    self._note(self.down_crossings, self._cand_down)
                self._state = -1
            elif u > mid + band:
                if self._state == -1 and self._cand_up is not None:
                    self._note(self.crossings, self._cand_up)
                    found.append((self._cand_up, self.period_s is not None))
                self._state = 1
        return found

    def _note(self, which: list[float], tc: float) -> None:
        which.append(tc)
        del which[:-3]
        up, down = self.crossings, self.down_crossings
        d = [up[i] - up[i - 1] for i in (-1, -2) if len(up) >= 1 - i]
        if len(down) >= 2:
            d.append(down[-1] - down[-2])
        self.period_s = None
        if len(d) >= 2:
            med = float(np.median(d))
            if med > 0 and all(abs(x - med) <= self.rel_tol * med for x in d):
                self.period_s = float(np.mean(d))


def decimate(points: np.ndarray, max_points: int) -> np.ndarray:
    """At most `max_points` rows of `points`, evenly spaced, first and last kept."""
    n = points.shape[0]
    if n <= max_points:
        return points
    idx = (np.arange(max_points, dtype=np.int64) * (n - 1)) // (max_points - 1)  # strictly increasing
    return points[idx]


@dataclass
class Boundary:
    """A cycle start and what it closes.

    Attributes
    ----------
    t_s : float
        Time of the cycle start (s).
    index : int
        Count of cycle starts so far (0 for the first).
    point : ndarray, shape (4,)
        [t_s, U, λ, dλ/dt], the samples interpolated linearly at `t_s`.
    previous : ndarray, shape (m, 2)
        (U, λ) of the cycle that ends here (from the previous start, or from the
        first retained sample), with the interpolated end point.
    periodic : bool
        Whether the drive counts as periodic here (then `point` is a stroboscopic point).
    late : bool
        A cycle start reported again, as periodic, once the online detector confirmed
        the period with the next one (its loop was reported the first time).
    """

    t_s: float
    index: int
    point: np.ndarray
    previous: np.ndarray
    periodic: bool
    late: bool = False


@dataclass
class Frame:
    """What the 2-D views show at one instant (all arrays in physical units).

    Attributes
    ----------
    t_s : float
    trail : ndarray, shape (m, 2)
        (λ, dλ/dt) over the last `trail_s`, decimated.
    state : ndarray, shape (2,)
        The current (λ, dλ/dt).
    current : ndarray, shape (k, 2)
        (U, λ) since the last cycle start, decimated.
    hysteresis_state : ndarray, shape (2,)
        The current (U, λ).
    previous : ndarray, shape (j, 2)
        (U, λ) of the last full cycle (empty before the second cycle start).
    """

    t_s: float
    trail: np.ndarray
    state: np.ndarray
    current: np.ndarray
    hysteresis_state: np.ndarray
    previous: np.ndarray


@dataclass
class ViewState:
    """Buffers samples and turns them into :class:`Frame` and :class:`Boundary` records.

    Parameters
    ----------
    period : PeriodEstimate or None
        A known period (cycle starts on its grid). ``None`` detects cycle starts
        online with :class:`PeriodDetector` (every mid-level crossing starts a
        cycle; the points are stroboscopic once the period is confirmed).
    trail_s : float
        Length of the phase-portrait trail (s of simulated time).
    max_points : int
        Most points per drawn strip (trail, current and previous loop).
    max_rows : int
        Most samples kept; a cycle longer than that is drawn from its last `max_rows` samples.
    trail_follows_period : bool
        Make the trail one period long (if that is longer than `trail_s`) once the
        period is known, so that it shows a closed orbit.
    """

    period: PeriodEstimate | None = None
    trail_s: float = 2.0
    max_points: int = 500
    max_rows: int = 200_000
    trail_follows_period: bool = False
    detector: PeriodDetector | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.trail_s) and self.trail_s > 0):
            raise ValueError(f"`trail_s` must be positive and finite, got {self.trail_s!r}")
        if int(self.max_points) < 2:
            raise ValueError(f"`max_points` must be at least 2, got {self.max_points!r}")
        if int(self.max_rows) < 2 * int(self.max_points):
            raise ValueError(f"`max_rows` must be at least 2·max_points, got {self.max_rows!r}")
        if self.period is None:
            self.detector = PeriodDetector()
        self._buf = np.empty((1024, 4))  # rows [t, U, λ, dλ/dt]
        self._lo = 0
        self._hi = 0
        self._start: float | None = None  # current cycle start (None: since the first sample)
        self._start_pt: np.ndarray | None = None
        self._previous = np.empty((0, 2))
        self._last_boundary: Boundary | None = None
        self.n_boundaries = 0

    # -- buffer -------------------------------------------------------------------
    @property
    def rows(self) -> np.ndarray:
        """The retained samples, shape (n, 4): [t, U, λ, dλ/dt]."""
        return self._buf[self._lo:self._hi]

    def _append(self, block: np.ndarray) -> None:
        n = block.shape[0]
        if self._hi + n > self._buf.shape[0]:
            keep = self.rows
            cap = max(self._buf.shape[0], 2 * (keep.shape[0] + n))
            new = np.empty((cap, 4))
            new[:keep.shape[0]] = keep
            self._buf, self._lo, self._hi = new, 0, keep.shape[0]
        self._buf[self._hi:self._hi + n] = block
        self._hi += n

    def _trim(self, t_now: float) -> None:
        # keep the trail, and the current cycle from its start (bounded by max_rows)
        keep_from = t_now - self.trail_window_s
        keep_from = -math.inf if self._start is None else min(keep_from, self._start)
        r = self.rows
        i = int(np.searchsorted(r[:, 0], keep_from, side="left"))
        i = max(i - 1, 0, r.shape[0] - self.max_rows)  # one sample before, to interpolate
        self._lo += i

    @property
    def trail_window_s(self) -> float:
        """The trail length in use: `trail_s`, or one period if longer and asked for."""
        if self.trail_follows_period and self.period_s is not None:
            return max(self.trail_s, self.period_s)
        return self.trail_s

    @property
    def period_s(self) -> float | None:
        """The known or (once confirmed) detected period."""
        if self.period is not None:
            return self.period.period_s
        return self.detector.period_s if self.detector is not None else None

    # -- feeding ------------------------------------------------------------------
    def push(self, t_s, u_V, lam, dlam) -> list[Boundary]:
        """Append samples (time order, after the ones already pushed); return the cycle starts they pass.

        Samples that are not finite, or not later than the last one, are skipped.
        """
        block = np.column_stack([np.asarray(a, dtype=float).reshape(-1)
                                 for a in (t_s, u_V, lam, dlam)])
        last = self._buf[self._hi - 1, 0] if self._hi > self._lo else -math.inf
        good = np.isfinite(block).all(axis=1)
        block = block[good]
        if block.shape[0] == 0:
            return []
        t = block[:, 0]
        inc = np.empty(t.size, dtype=bool)
        inc[0] = t[0] > last
        inc[1:] = t[1:] > np.maximum.accumulate(t)[:-1]
        block = block[inc & (t > last)]
        if block.shape[0] == 0:
            return []
        was_empty = self._hi == self._lo
        self._append(block)
        t_new = block[:, 0]
        if self.period is not None:
            starts = self.period.boundaries(float(t_new[0]) if was_empty else last, float(t_new[-1]))
            if not was_empty:
                starts = starts[starts > last]  # a start at `last` was reported with it
            # outside the drive's span there are no cycles (a loop, a point) to show
            found = [(float(b), True) for b in starts if self.period.in_drive(float(b))]
        else:
            found = self.detector.update(t_new, block[:, 1])
        out = []
        for b, p in found:
            last_b = self._last_boundary
            if (p and last_b is not None and not last_b.periodic and self.detector is not None
                    and abs((b - last_b.t_s) - self.detector.period_s)
                    <= self.detector.rel_tol * self.detector.period_s):
                # the period was confirmed with this start: the one before was periodic too
                out.append(Boundary(last_b.t_s, last_b.index, last_b.point, last_b.previous,
                                    True, late=True))
            out.append(self._boundary(b, p))
            self._last_boundary = out[-1]
        last_b = self._last_boundary
        if (self.detector is not None and self.detector.period_s is not None and last_b is not None
                and not last_b.periodic):
            # confirmed since the last start (by a downward crossing): that start was periodic too
            self._last_boundary = Boundary(last_b.t_s, last_b.index, last_b.point, last_b.previous,
                                           True, late=True)
            out.append(self._last_boundary)
        self._trim(float(t_new[-1]))
        return out

    def _interp(self, t_b: float) -> np.ndarray:
        r = self.rows
        return np.array([t_b] + [float(np.interp(t_b, r[:, 0], r[:, j])) for j in (1, 2, 3)])

    def _boundary(self, t_b: float, periodic: bool) -> Boundary:
        r = self.rows
        pt = self._interp(t_b)
        a = 0 if self._start is None else int(np.searchsorted(r[:, 0], self._start, side="right"))
        b = int(np.searchsorted(r[:, 0], t_b, side="left"))
        loop = r[a:b, 1:3]
        head = [self._start_pt[None, 1:3]] if self._start_pt is not None else []
        prev = np.concatenate(head + [loop, pt[None, 1:3]])
        prev = decimate(prev, self.max_points)
        self._start, self._start_pt, self._previous = t_b, pt, prev
        idx = self.n_boundaries
        self.n_boundaries += 1
        return Boundary(t_b, idx, pt, prev, periodic)

    def frame(self) -> Frame | None:
        """The views at the last pushed sample, or ``None`` before any sample."""
        r = self.rows
        if r.shape[0] == 0:
            return None
        t_now = float(r[-1, 0])
        i = int(np.searchsorted(r[:, 0], t_now - self.trail_window_s, side="left"))
        trail = decimate(r[i:, 2:4], self.max_points)
        if self._start is None:
            cur = r[:, 1:3]
        else:
            a = int(np.searchsorted(r[:, 0], self._start, side="right"))
            cur = np.concatenate([self._start_pt[None, 1:3], r[a:, 1:3]])
        return Frame(t_now, trail.copy(), r[-1, 2:4].copy(), decimate(cur, self.max_points).copy(),
                     r[-1, 1:3].copy(), self._previous)
