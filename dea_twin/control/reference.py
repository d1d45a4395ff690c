"""Stretch references λ*(t) with analytic first and second derivatives (pure, ROS-free).

A target stretch is written in the waveform grammar of :mod:`dea_twin.signals`
(``sine:offset=3.1,amplitude=0.05,freq=1``, ``step:level=3.2,at=1,base=3``,
``square``, ``triangle``, ``csv:path=FILE`` with ``t,lambda`` rows), read in stretch
units instead of volts. The inversion needs λ*, dλ*/dt and d²λ*/dt², so every
reference here evaluates all three analytically:

* **Smooth kinds** (``constant``, ``sine``, ``chirp``) are differentiated in closed form.
* **Piecewise-linear kinds** (``step``, ``square``, ``triangle``, ``csv``) are smoothed by
  convolution with the minimum-jerk kernel of width T (the ``transition``): the
  derivative of the quintic smoothstep S5(x) = 10x³ − 15x⁴ + 6x⁵. A jump then becomes
  exactly the minimum-jerk transition between its two levels, centred on the edge
  (from t_e − T/2 to t_e + T/2); a corner becomes the same kernel's blend of its two
  slopes; edges closer than T simply overlap (the convolution is linear). Between
  edges farther apart than T the smoothed target is the target itself. The result
  is C²: λ* and its first two derivatives are continuous, so the voltage is too.
* **The lead-in** (:class:`LeadIn`) blends the rest stretch into the target with the
  7th-order smoothstep S7(x) = 35x⁴ − 84x⁵ + 70x⁶ − 20x⁷, whose first three derivatives
  vanish at both ends. At rest (λ' = λ'' = 0, relaxed branches) eq. (1) needs U² = 0, and
  with λ* − λ0 ∝ t⁴ the voltage needed rises like t: from 0 V with a finite slew rate.
  (With the quintic it would rise like √t, an infinite slew rate that a table of
  voltages reproduces poorly.)
* **Live set-points** (:class:`SetpointTransition`) go from the reference as it is at
  the moment of the command (its value, rate and acceleration) to the new stretch with
  the minimum-jerk blend over T, causally (nothing is known before the command).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..signals import Waveform, WaveformError, parse_waveform

__all__ = ["TargetError", "Reference", "SmoothTarget", "PiecewiseLinearTarget", "LeadIn",
           "SetpointTransition", "Constant", "parse_target", "smoothstep5", "smoothstep7",
           "SMOOTH_KINDS", "PIECEWISE_KINDS", "DEFAULT_TRANSITION_S", "DEFAULT_LEAD_IN_S"]

#: Minimum-jerk transition time (s) of steps, squares, corners and live set-points.
DEFAULT_TRANSITION_S = 0.1
#: Lead-in from the rest state to the target (s).
DEFAULT_LEAD_IN_S = 0.5

SMOOTH_KINDS = ("constant", "sine", "chirp")
PIECEWISE_KINDS = ("step", "square", "triangle", "csv")


class TargetError(ValueError):
    """A target stretch is malformed or outside the model's domain; the message says why."""


def smoothstep5(x):
    """Minimum-jerk smoothstep S5 and its first two derivatives (clamped outside [0, 1])."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    s = x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    s1 = 30.0 * x * x * (1.0 - x) ** 2
    s2 = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)
    return s, s1, s2


def _ramp5(x):
    """∫_0^x S5: the minimum-jerk kernel applied to a unit corner (x − 1/2 beyond 1)."""
    x = np.asarray(x, dtype=np.float64)
    c = np.clip(x, 0.0, 1.0)
    inside = c ** 4 * (2.5 + c * (-3.0 + c))
    return np.where(x >= 1.0, x - 0.5, inside)


def smoothstep7(x):
    """7th-order smoothstep S7 (three vanishing derivatives at both ends) and S7', S7''."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    s = x ** 4 * (35.0 + x * (-84.0 + x * (70.0 - 20.0 * x)))
    s1 = 140.0 * x ** 3 * (1.0 - x) ** 3
    s2 = 420.0 * x * x * (1.0 - x) ** 2 * (1.0 - 2.0 * x)
    return s, s1, s2


class Reference:
    """λ*(t) with derivatives: ``eval(t) -> (λ, dλ/dt, d²λ/dt²)`` for scalars or arrays."""

    def eval(self, t):  # pragma: no cover - interface
        raise NotImplementedError

    def value(self, t: float) -> float:
        return float(self.eval(np.asarray([float(t)]))[0][0])


@dataclass(frozen=True)
class Constant(Reference):
    value_: float

    def eval(self, t):
        t = np.asarray(t, dtype=np.float64)
        z = np.zeros_like(t)
        return z + self.value_, z, z.copy()


@dataclass(frozen=True)
class SmoothTarget(Reference):
    """A smooth waveform kind (constant, sine, chirp), differentiated in closed form."""

    wave: Waveform

    def eval(self, t):
        t = np.asarray(t, dtype=np.float64)
        v = self.wave.values
        z = np.zeros_like(t)
        if self.wave.kind == "constant":
            return z + v["value"], z, z.copy()
        if self.wave.kind == "sine":
            w = 2.0 * math.pi * v["freq"]
            ph = w * t + v["phase"]
            a = v["amplitude"]
            return v["offset"] + a * np.sin(ph), a * w * np.cos(ph), -a * w * w * np.sin(ph)
        # chirp: phase θ = 2π(f0 t + k t²/2), k = (f1 − f0)/t1
        k = (v["f1"] - v["f0"]) / v["t1"]
        th = 2.0 * math.pi * (v["f0"] * t + 0.5 * k * t * t)
        th1 = 2.0 * math.pi * (v["f0"] + k * t)
        th2 = 2.0 * math.pi * k
        a = v["amplitude"]
        return (v["offset"] + a * np.sin(th), a * np.cos(th) * th1,
                -a * np.sin(th) * th1 * th1 + a * np.cos(th) * th2)


@dataclass(frozen=True)
class PiecewiseLinearTarget(Reference):
    """A piecewise-linear target convolved with the minimum-jerk kernel of width `transition_s`.

    Written as a base line a + b·t plus, at each edge t_e, a jump Δ0 and a change of
    slope Δ1; the kernel turns a jump into Δ0·S5(x) and a change of slope into
    Δ1·T·R(x), x = (t − t_e)/T + 1/2, R = ∫S5 (exactly: the convolution of each term).
    """

    base_a: float
    base_b: float
    edges_s: np.ndarray
    jumps: np.ndarray
    slope_jumps: np.ndarray
    transition_s: float

    def eval(self, t):
        t = np.asarray(t, dtype=np.float64)
        T = self.transition_s
        te, d0, d1 = self.edges_s, self.jumps, self.slope_jumps
        lam = self.base_a + self.base_b * t
        dl = np.full_like(t, self.base_b)
        ddl = np.zeros_like(t)
        if te.size == 0:
            return lam, dl, ddl
        # edges wholly passed (x >= 1): their full jump and slope, by prefix sums
        c0 = np.concatenate([[0.0], np.cumsum(d0)])
        c1 = np.concatenate([[0.0], np.cumsum(d1)])
        c1t = np.concatenate([[0.0], np.cumsum(d1 * te)])
        full = np.searchsorted(te, t - 0.5 * T, side="right")
        lam = lam + c0[full] + c1[full] * t - c1t[full]
        dl = dl + c1[full]
        # edges being crossed (0 < x < 1): the kernel's share
        hi = np.searchsorted(te, t + 0.5 * T, side="left")
        n_part = int(np.max(hi - full)) if t.size else 0
        for j in range(n_part):
            idx = full + j
            on = idx < hi
            i = np.where(on, idx, 0)
            x = (t - te[i]) / T + 0.5
            s, s1, s2 = smoothstep5(x)
            r = _ramp5(x)
            lam = lam + np.where(on, d0[i] * s + d1[i] * T * r, 0.0)
            dl = dl + np.where(on, d0[i] * s1 / T + d1[i] * s, 0.0)
            ddl = ddl + np.where(on, d0[i] * s2 / (T * T) + d1[i] * s1 / T, 0.0)
        return lam, dl, ddl

    @classmethod
    def from_waveform(cls, wave: Waveform, transition_s: float, t0_s: float, t1_s: float
                      ) -> "PiecewiseLinearTarget":
        """The edges of `wave` that matter for t in [t0, t1], read from its own pieces."""
        lo, hi = t0_s - transition_s, t1_s + transition_s
        knots = wave.breakpoints(lo, hi)
        bounds = [lo, *knots, hi]
        lines = []   # (value at left end, slope) of each interval, from the waveform's own piece
        for a, b in zip(bounds[:-1], bounds[1:]):
            p = wave.piece(0.5 * (a + b))
            va, vb = wave.value_on_piece(p, a), wave.value_on_piece(p, b)
            lines.append((p, (vb - va) / (b - a) if b > a else 0.0))
        te, d0, d1 = [], [], []
        for j, k in enumerate(knots):
            (pl, sl), (pr, sr) = lines[j], lines[j + 1]
            te.append(k)
            d0.append(wave.value_on_piece(pr, k) - wave.value_on_piece(pl, k))
            d1.append(sr - sl)
        p0, s0 = lines[0]
        a = wave.value_on_piece(p0, lo) - s0 * lo
        return cls(a, s0, np.array(te), np.array(d0), np.array(d1), float(transition_s))


@dataclass(frozen=True)
class LeadIn(Reference):
    """From `start` (at rest) into `inner` over [0, `duration_s`] with the S7 blend."""

    inner: Reference
    start: float
    duration_s: float

    def eval(self, t):
        t = np.asarray(t, dtype=np.float64)
        f, f1, f2 = self.inner.eval(t)
        T = self.duration_s
        if T <= 0.0:
            return f, f1, f2
        s, s1, s2 = smoothstep7(t / T)
        d = f - self.start
        lam = self.start + d * s
        dl = f1 * s + d * s1 / T
        ddl = f2 * s + 2.0 * f1 * s1 / T + d * s2 / (T * T)
        return lam, dl, ddl


@dataclass(frozen=True)
class SetpointTransition(Reference):
    """From the motion (λ, λ', λ'') at `t0_s` to the constant `target` with the S5 blend over T."""

    t0_s: float
    lam0: float
    dlam0: float
    ddlam0: float
    target: float
    transition_s: float

    def eval(self, t):
        t = np.asarray(t, dtype=np.float64)
        T = self.transition_s
        u = np.maximum(t - self.t0_s, 0.0)
        q = self.lam0 + self.dlam0 * u + 0.5 * self.ddlam0 * u * u
        q1 = self.dlam0 + self.ddlam0 * u
        q2 = np.full_like(t, self.ddlam0)
        if T <= 0.0:
            s, s1, s2 = np.ones_like(t), np.zeros_like(t), np.zeros_like(t)
            T = 1.0
        else:
            s, s1, s2 = smoothstep5(u / T)
        d = self.target - q
        lam = q + d * s
        dl = q1 * (1.0 - s) + d * s1 / T
        ddl = q2 * (1.0 - s) - 2.0 * q1 * s1 / T + d * s2 / (T * T)
        return lam, dl, ddl


def parse_target(spec: str, *, transition_s: float = DEFAULT_TRANSITION_S, t0_s: float = 0.0,
                 t1_s: float = math.inf) -> tuple[Reference, Waveform]:
    """The smoothed reference of a target spec, for times in [t0, t1] (s).

    Raises
    ------
    TargetError
        For a malformed spec (the waveform grammar's message, about the target), a
        non-smooth target with ``transition_s <= 0``, or non-finite limits.
    """
    try:
        wave = parse_waveform(spec)
    except WaveformError as exc:
        raise TargetError(f"target: {exc}".replace("`t,U`", "`t,lambda`")) from None
    if wave.kind in SMOOTH_KINDS:
        return SmoothTarget(wave), wave
    if not (math.isfinite(transition_s) and transition_s > 0.0):
        raise TargetError(f"a {wave.kind} target has edges or corners: smoothing it needs a "
                          f"transition time > 0 s, got {transition_s!r}")
    if not math.isfinite(t1_s):
        raise TargetError("a piecewise target needs a finite time span")
    return PiecewiseLinearTarget.from_waveform(wave, transition_s, t0_s, t1_s), wave
