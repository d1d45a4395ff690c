"""The electrical side of the membrane: what an amplifier and its monitors see (pure functions).

The membrane is a capacitor of area (λL)² and thickness h = H/λ² (incompressible,
equi-biaxial). With the voltage U_k in force at t_k (the applied input of the step
that starts at t_k) and the stretch λ_k at t_k:

==================  ==============================================================  =====
capacitance         C_k = ε L² λ_k⁴ / H                                             F
charge              Q_k = C_k U_k                                                   C
current             I_k = (Q_k − Q_{k−1}) / dt + U_k / R_leak  (I_0 = U_0 / R_leak)  A
power               P_k = U_k I_k                                                   W
stored energy       W_k = ½ C_k U_k²                                                J
true field          E_k = U_k λ_k² / H                                              V/m
breakdown margin    m_k = |E_k| / E_B(λ_k)   (1 = breakdown)                        –
==================  ==============================================================  =====

Dielectric breakdown follows Huang, Shian, Diebold, Suo & Clarke (Appl. Phys. Lett.
101, 122905, 2012) for acrylic VHB: E_B(λ) = E_B0·(h / 1 mm)^a·λ^b with h = H/λ²
(defaults 51e6 V/m, a = −0.25, b = 0.63). It is evaluated as the identical
E_B0·(H / 1 mm)^a·λ^(b − 2a), from constants packed once (:data:`dea_twin.model.P_BD_COEF`,
:data:`~dea_twin.model.P_BD_EXP`), so that the kernels' breakdown check (a copy, held to
this source by ``tests/test_electrical.py``) decides exactly as :func:`breakdown_margin`.

The amplifier (:func:`amplifier_step`): with a slew limit S and a current limit I_max
the membrane gets U_k = U_{k−1} + clamp(U_cmd,k − U_{k−1}, −Δ_k, +Δ_k),
Δ_k = min(S·dt, I_max·dt / C_k), U_{−1} = 0, held over the step; unlimited, and
wherever the command lies within ±Δ_k, U_k = U_cmd,k exactly.

Every function takes scalars or numpy arrays (elementwise) and a :class:`~dea_twin.model.Params`
or its packed array.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .model import P_BD_COEF, P_BD_EXP, P_CAP, P_LEAK, P_THICK, Params, pack

__all__ = ["capacitance", "charge", "field", "breakdown_field", "breakdown_margin",
           "stored_energy", "current", "power", "amplifier_step", "ElectricalRows",
           "electrical_rows", "breakdown_voltage_at", "CHANNELS",
           "AMP_FREE", "AMP_SLEW", "AMP_CURRENT", "Envelope", "envelope"]

#: The electrical outputs: (name, unit, meaning), in the order they are published.
CHANNELS = (
    ("capacitance", "F", "membrane capacitance C = εL²λ⁴/H"),
    ("charge", "C", "charge Q = C·U"),
    ("current", "A", "step-averaged displacement current (Q_k − Q_{k−1})/dt plus leakage U/R_leak"),
    ("power", "W", "electrical power U·I delivered by the amplifier"),
    ("energy", "J", "stored electrostatic energy ½·C·U²"),
    ("field", "V/m", "true electric field E = U·λ²/H"),
    ("breakdown_margin", "-", "|E| / E_B(λ), Huang et al. 2012 (1 = dielectric breakdown)"),
)

#: What limited an amplifier step (:func:`amplifier_step`).
AMP_FREE, AMP_SLEW, AMP_CURRENT = 0, 1, 2


def _P(params) -> np.ndarray:
    return pack(params) if isinstance(params, Params) else params


def capacitance(lam, params):
    """C = εL²λ⁴/H (F)."""
    P = _P(params)
    l2 = lam * lam
    return P[P_CAP] * (l2 * l2)


def charge(lam, u, params):
    """Q = C·U (C)."""
    return capacitance(lam, params) * u


def field(lam, u, params):
    """True field E = U·λ²/H (V/m), signed like U."""
    P = _P(params)
    return u * (lam * lam) / P[P_THICK]


def _pow(x, e):
    """x^e elementwise by the C library's pow, as the kernels' breakdown check computes it.

    Not numpy's power: its loops have SIMD variants picked by the CPU (SVML's on AVX-512)
    whose last bits differ from the C library's, so a breakdown margin recorded on one
    machine would not replay bit for bit on another. The compiled loop
    :func:`dea_twin.kernel.pow_each` takes it (where numba is off, the same loop on numpy
    scalars, whose power is the same C function); NaN or infinity where pow gives them."""
    from . import kernel
    x = np.asarray(x, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    if e.ndim == 0:                        # one exponent (a single twin's rows)
        e = np.full(x.shape, e)
    elif x.shape != e.shape:
        x, e = np.broadcast_arrays(x, e)
    # fresh C-ordered copies: one signature of the compiled loop, whatever came in
    xs = np.array(x, dtype=np.float64, order="C").reshape(-1)
    es = np.array(e, dtype=np.float64, order="C").reshape(-1)
    out = np.empty(xs.size)
    with np.errstate(all="ignore"):
        kernel.pow_each(xs, es, out)
    return out.reshape(x.shape)[()]        # a 0-d result as a numpy scalar


def breakdown_field(lam, params):
    """E_B(λ) = E_B0·(h / 1 mm)^a·λ^b with h = H/λ² (V/m)."""
    P = _P(params)
    return P[P_BD_COEF] * _pow(lam, P[P_BD_EXP])


def breakdown_margin(lam, u, params):
    """|E| / E_B(λ) (–); 1 is dielectric breakdown."""
    P = _P(params)
    e = abs(u) * (lam * lam) / P[P_THICK]
    return e / (P[P_BD_COEF] * _pow(lam, P[P_BD_EXP]))


def stored_energy(lam, u, params):
    """W = ½·C·U² (J)."""
    return 0.5 * capacitance(lam, params) * u * u


def _leak(u, params):
    """The leakage current U/R_leak (A), as U·(1/R_leak) from the packed conductance (0: none)."""
    return u * _P(params)[P_LEAK]


def current(lam, u, lam_prev, u_prev, dt_s: float, params):
    """I_k = (Q_k − Q_{k−1})/dt + U_k/R_leak (A); `lam_prev`/`u_prev` None: I_0 = U_0/R_leak."""
    if lam_prev is None:
        return _leak(u, params) + 0.0 * u
    q = charge(lam, u, params)
    q_prev = charge(lam_prev, u_prev, params)
    return (q - q_prev) / dt_s + _leak(u, params)


def power(u, i):
    """P = U·I (W)."""
    return u * i


def amplifier_step(u_prev: float, u_cmd: float, lam: float, dt_s: float,
                   params: Params) -> tuple[float, int]:
    """The voltage the membrane gets over the step that starts at stretch `lam`, and what limited it.

    Returns ``(U_k, AMP_FREE | AMP_SLEW | AMP_CURRENT)``. The kernels' copy
    (:func:`dea_twin.kernel.amp_step`) does the same operations.
    """
    slew = math.inf if params.amplifier_slew_V_s is None else params.amplifier_slew_V_s
    imax = math.inf if params.amplifier_current_A is None else params.amplifier_current_A
    return _amp(u_prev, u_cmd, capacitance(lam, params), slew * dt_s, imax * dt_s)


def _amp(u_prev, u_cmd, cap, d_slew, q_max):
    d_cur = q_max / cap
    d = d_slew if d_slew <= d_cur else d_cur
    why = AMP_SLEW if d_slew <= d_cur else AMP_CURRENT
    diff = u_cmd - u_prev
    if diff > d:
        return u_prev + d, why
    if diff < -d:
        return u_prev - d, why
    return u_cmd, AMP_FREE


@dataclass(frozen=True)
class ElectricalRows:
    """The electrical outputs of consecutive rows (arrays of one length), named as :data:`CHANNELS`."""

    capacitance: np.ndarray
    charge: np.ndarray
    current: np.ndarray
    power: np.ndarray
    energy: np.ndarray
    field: np.ndarray
    breakdown_margin: np.ndarray

    def columns(self) -> list[np.ndarray]:
        return [getattr(self, name) for name, _, _ in CHANNELS]


def electrical_rows(lam, u, lam_prev, u_prev, dt_s: float, params) -> ElectricalRows:
    """The outputs at rows (λ_k, U_k), with (λ_{k−1}, U_{k−1}) one step earlier for the current.

    `lam_prev`/`u_prev` may hold NaN where there is no previous step (the first row:
    the current is then U_0/R_leak).
    """
    lam = np.asarray(lam, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    lam_prev = np.asarray(lam_prev, dtype=np.float64)
    u_prev = np.asarray(u_prev, dtype=np.float64)
    P = _P(params)
    c = capacitance(lam, P)
    q = c * u
    first = np.isnan(lam_prev) | np.isnan(u_prev)
    with np.errstate(invalid="ignore"):
        i = np.where(first, _leak(u, P) + 0.0 * u, current(lam, u, lam_prev, u_prev, dt_s, P))
    return ElectricalRows(c, q, i, power(u, i), 0.5 * c * u * u, field(lam, u, P),
                          breakdown_margin(lam, u, P))


def breakdown_voltage_at(lam: float, params: Params) -> float:
    """The voltage (V) at which the field reaches E_B at stretch `lam`: E_B(λ)·H/λ²."""
    P = _P(params)
    return float(breakdown_field(lam, P) * P[P_THICK] / (lam * lam))


@dataclass(frozen=True)
class Envelope:
    """Where the operating envelope of a parameter set ends (voltages in V).

    Attributes
    ----------
    breakdown_voltage_rest_V : float
        The voltage whose field reaches E_B at the rest stretch λ0: a voltage applied at once
        from rest breaks the membrane down from the first step above it.
    breakdown_voltage_relaxed_V, breakdown_stretch_relaxed : float
        The lowest voltage on the relaxed (quasi-static, ξ = λ) curve at which the margin
        reaches 1, and its stretch; NaN when the curve reaches the Gent lock first.
    limit_point_voltage_V, limit_point_stretch : float
        The quasi-static pull-in limit point (:func:`dea_twin.analysis.statics.static_curve`);
        NaN where the curve has none.
    lock_stretch : float
        The Gent lock of branch α.
    """

    breakdown_voltage_rest_V: float
    breakdown_voltage_relaxed_V: float
    breakdown_stretch_relaxed: float
    limit_point_voltage_V: float
    limit_point_stretch: float
    lock_stretch: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def envelope(params: Params, *, n: int = 4000) -> Envelope:
    """The :class:`Envelope` of `params`: breakdown at rest and along the relaxed curve, pull-in."""
    from scipy.optimize import brentq

    from .analysis.statics import static_curve, voltage_at_stretch
    P = pack(params)
    curve = static_curve(params, n=n)
    lam, u = curve.stretch, curve.voltage_V
    ok = np.isfinite(u)
    m = np.where(ok, breakdown_margin(lam, np.where(ok, u, 0.0), P), np.nan)
    bd_u = bd_l = math.nan
    above = np.flatnonzero(ok & (m >= 1.0))
    if above.size:
        j = int(above[0])
        if j == 0:
            bd_l, bd_u = float(lam[0]), float(u[0])
        else:
            def g(x):
                return float(breakdown_margin(x, voltage_at_stretch(x, params), P)) - 1.0
            bd_l = float(brentq(g, float(lam[j - 1]), float(lam[j]), xtol=1e-13, rtol=1e-15))
            bd_u = float(voltage_at_stretch(bd_l, params))
    return Envelope(
        breakdown_voltage_rest_V=breakdown_voltage_at(params.lambda0, P),
        breakdown_voltage_relaxed_V=bd_u, breakdown_stretch_relaxed=bd_l,
        limit_point_voltage_V=(math.nan if curve.limit_voltage_V is None
                               else float(curve.limit_voltage_V)),
        limit_point_stretch=(math.nan if curve.limit_stretch is None
                             else float(curve.limit_stretch)),
        lock_stretch=float(curve.lock_stretch))
