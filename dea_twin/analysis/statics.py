"""Quasi-static (relaxed, ξ = λ) voltage–stretch curve, pull-in limit point and Gent lock.

With the Maxwell branches relaxed the force balance reads
``e·ε(U/H)²λ³ = 2μ_α(λ − λ⁻⁵)/D_α(λ) − 2σ``, so the voltage is an explicit
function of the stretch on λ0 ≤ λ < λ_lock:
``U(λ) = H·sqrt((2μ_α(λ − λ⁻⁵)/D_α − 2σ)/(e·ε·λ³))``. A limit point (pull-in)
is a local maximum of U(λ); the curve then has no equilibrium on its branch
above that voltage.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import P_ELEC, P_J_A, P_TWO_MU_A, P_TWO_SIGMA, Params, lock_stretch, pack

__all__ = ["StaticCurve", "voltage_at_stretch", "static_curve"]


def voltage_at_stretch(lam, params: Params) -> np.ndarray | float:
    """Relaxed equilibrium voltage U(λ) (V) for λ0 ≤ λ < λ_lock (NaN outside)."""
    P = pack(params)
    a = np.asarray(lam, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        d_a = 1.0 - (2.0 * a ** 2 + a ** -4 - 3.0) / P[P_J_A]
        num = P[P_TWO_MU_A] * (a - a ** -5) / d_a - P[P_TWO_SIGMA]
        u2 = num / (P[P_ELEC] * a ** 3)
        u = np.where((d_a > 0) & (u2 >= 0) & (a >= params.lambda0 * (1 - 1e-12)),
                     np.sqrt(np.maximum(u2, 0.0)), np.nan)
    return float(u) if u.ndim == 0 else u


@dataclass
class StaticCurve:
    """The relaxed curve and its landmarks."""

    stretch: np.ndarray          # λ grid from λ0 towards the lock
    voltage_V: np.ndarray        # U(λ)
    lock_stretch: float          # Gent lock of branch α
    limit_stretch: float | None  # pull-in limit point (local max of U), if any
    limit_voltage_V: float | None
    query_stretch: float | None
    query_voltage_V: float | None

    def as_dict(self) -> dict:
        return {"lock_stretch": self.lock_stretch, "limit_stretch": self.limit_stretch,
                "limit_voltage_V": self.limit_voltage_V, "query_stretch": self.query_stretch,
                "query_voltage_V": self.query_voltage_V}


def static_curve(params: Params, *, n: int = 4000, stretch: float | None = None) -> StaticCurve:
    """U(λ) on λ0 … λ_lock, the first local maximum of U (pull-in) and U at `stretch`.

    Raises
    ------
    ValueError
        When `stretch` is outside [λ0, λ_lock) or `n` < 10.
    """
    from scipy.optimize import minimize_scalar
    if n < 10:
        raise ValueError(f"`n` must be >= 10, got {n!r}")
    lam0 = params.lambda0
    lam_lock = lock_stretch(params.J_alpha)
    if stretch is not None and not (lam0 <= stretch < lam_lock):
        raise ValueError(f"`stretch` must lie in [λ0, λ_lock) = [{lam0:g}, {lam_lock:.6g}), "
                         f"got {stretch!r}")
    # cluster points towards the lock, where U rises steeply
    s = np.linspace(0.0, 1.0, n)
    grid = lam0 + (lam_lock - lam0) * (1.0 - (1.0 - s) ** 2) * (1.0 - 1e-9)
    u = voltage_at_stretch(grid, params)
    lim_l = lim_u = None
    du = np.diff(u)
    falls = np.nonzero(du < 0)[0]
    if falls.size:
        i = int(falls[0])
        lo, hi = grid[max(i - 1, 0)], grid[min(i + 2, n - 1)]
        r = minimize_scalar(lambda x: -voltage_at_stretch(x, params), bounds=(lo, hi),
                            method="bounded", options={"xatol": 1e-12})
        lim_l, lim_u = float(r.x), float(-r.fun)
    q_u = None if stretch is None else float(voltage_at_stretch(stretch, params))
    return StaticCurve(grid, u, lam_lock, lim_l, lim_u, stretch, q_u)
