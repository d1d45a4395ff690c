"""Metrics of one period of a periodic response (ROS-free, numpy only).

Every function takes samples that are uniform in time over exactly one period,
the end point excluded (``t_k = k·T/N``, k = 0 … N−1). On such samples the
discrete Fourier transform and the trapezoidal rule are spectrally accurate for
smooth periodic signals, so the metrics below are exact for trigonometric
polynomials of degree < N/2 and converge fast otherwise.

Definitions (the contract of ``dea-twin sweep``):

``amplitude_pp``
    max λ − min λ over the period (extrema of the trigonometric interpolant).
``phase_lag_deg``
    phase of the fundamental Fourier component of U minus that of λ, in degrees,
    wrapped to (−180, 180]; positive when λ lags U.
``loop_area_V``
    |∮ λ dU| over the period in the (U, λ) plane, as T·mean(λ·dU/dt) with dU/dt
    from the spectral derivative of the samples (V, since λ is dimensionless).
``loop_width_mid``
    |λ_rising − λ_falling| where U crosses `offset` upwards and downwards
    (linear interpolation between samples; exact when a sample lies on the crossing).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["peak_to_peak", "phase_lag_deg", "loop_area", "loop_width_at", "wrap_deg"]

_OVERSAMPLE = 8


def _periodic(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 or a.size < 4:
        raise ValueError(f"`{name}` must be 1-D with at least 4 samples of one period, "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be finite")
    return a


def wrap_deg(angle_deg: float) -> float:
    """Wrap an angle (degrees) to (−180, 180]."""
    a = math.fmod(angle_deg, 360.0)
    if a <= -180.0:
        a += 360.0
    elif a > 180.0:
        a -= 360.0
    return a


def _trig_derivs(c: np.ndarray, w: np.ndarray, theta: float):
    """x, x', x'' of the trigonometric interpolant with one-sided coefficients `c`·`w`."""
    k = np.arange(c.size)
    e = c * w * np.exp(1j * k * theta)
    return (float(np.real(e.sum())), float(np.real((1j * k * e).sum())),
            float(np.real((-(k * k) * e).sum())))


def _refine_extremum(c: np.ndarray, w: np.ndarray, theta: float) -> float:
    # Newton on x'(θ) = 0 from a point of the fine grid (already within a fraction of a sample)
    for _ in range(6):
        _, d1, d2 = _trig_derivs(c, w, theta)
        if d2 == 0.0:
            break
        step = d1 / d2
        theta -= step
        if abs(step) < 1e-15:
            break
    return _trig_derivs(c, w, theta)[0]


def peak_to_peak(x) -> float:
    """max − min of a periodic signal sampled over one period.

    The extrema are those of the trigonometric interpolant of the samples: located
    on an 8× Fourier-interpolated grid, then polished by Newton's method.
    """
    a = _periodic(x, "x")
    n = a.size
    spec = np.fft.rfft(a)
    fine = np.fft.irfft(spec, n=_OVERSAMPLE * n) * _OVERSAMPLE
    c = spec / n
    w = np.full(c.size, 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    theta = 2.0 * np.pi / fine.size
    hi = _refine_extremum(c, w, theta * int(np.argmax(fine)))
    lo = _refine_extremum(c, w, theta * int(np.argmin(fine)))
    hi = max(hi, fine.max(), a.max())
    lo = min(lo, fine.min(), a.min())
    return float(hi - lo)


def _fundamental_phase(a: np.ndarray) -> float:
    c = np.fft.rfft(a)[1]
    if abs(c) == 0.0:
        raise ValueError("the signal has no fundamental component; its phase is undefined")
    return math.degrees(math.atan2(c.imag, c.real))


def phase_lag_deg(u, lam) -> float:
    """Phase of the fundamental of `u` minus that of `lam` (deg), in (−180, 180]."""
    a = _periodic(u, "u")
    b = _periodic(lam, "lam")
    if a.size != b.size:
        raise ValueError("`u` and `lam` must have the same length")
    return wrap_deg(_fundamental_phase(a) - _fundamental_phase(b))


def loop_area(u, lam) -> float:
    """|∮ λ dU| of a closed loop sampled uniformly in time over one period."""
    a = _periodic(u, "u")
    b = _periodic(lam, "lam")
    if a.size != b.size:
        raise ValueError("`u` and `lam` must have the same length")
    n = a.size
    k = np.fft.rfftfreq(n, d=1.0 / n)          # harmonic numbers 0 … n/2
    spec = np.fft.rfft(a) * (1j * k)           # d/dθ with θ = 2πt/T
    if n % 2 == 0:
        spec[-1] = 0.0                          # the Nyquist term has no odd derivative
    du_dtheta = np.fft.irfft(spec, n=n)
    # ∮ λ dU = ∫_0^{2π} λ dU/dθ dθ = 2π · mean(λ dU/dθ)
    return float(abs(2.0 * np.pi * np.mean(b * du_dtheta)))


def _crossing_values(u: np.ndarray, lam: np.ndarray, level: float, rising: bool) -> list[float]:
    n = u.size
    out = []
    for i in range(n):
        j = (i + 1) % n
        a, b = u[i] - level, u[j] - level
        if rising and a <= 0.0 < b or (not rising) and a >= 0.0 > b:
            if a == 0.0:
                out.append(float(lam[i]))
            else:
                s = a / (a - b)
                out.append(float(lam[i] + s * (lam[j] - lam[i])))
    return out


def loop_width_at(u, lam, level: float) -> float:
    """|λ_rising − λ_falling| where `u` crosses `level` upwards and downwards.

    Raises
    ------
    ValueError
        When `u` does not cross `level` exactly once in each direction.
    """
    a = _periodic(u, "u")
    b = _periodic(lam, "lam")
    up = _crossing_values(a, b, level, True)
    down = _crossing_values(a, b, level, False)
    if len(up) != 1 or len(down) != 1:
        raise ValueError(f"`u` must cross `level` = {level!r} once upwards and once downwards "
                         f"per period (found {len(up)} and {len(down)})")
    return abs(up[0] - down[0])
