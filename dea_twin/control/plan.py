"""The voltage for a wanted stretch: exact inversion of the KV-GM model (pure, ROS-free).

Given a C² stretch trajectory λ*(t) (a smoothed target behind a lead-in from the rest
state, :mod:`dea_twin.control.reference`), the branches' viscous stretches follow from
the stretch history alone (eq. (2) along λ*), and eq. (1) is linear in U²:

    U²(t) = [m λ*'' + (η_α/H) λ*' + g_α(λ*) + Σ g_βi(λ*, ξ_i) − 2σ] / (e·ε/H² · λ*³)

(:mod:`dea_twin.control._inverse`, on the twin's own right-hand side). Each instant is
then one of :data:`STATUSES`:

* ``feasible``: 0 ≤ U² ≤ U_max² (and below breakdown, when the rig says where that is);
* ``infeasible``: U² < 0 — the target retracts faster than the membrane's passive
  recovery can; the plan holds 0 V there;
* ``voltage_limited``: U² > U_max²; the plan holds U_max;
* ``beyond_breakdown``: the rig's breakdown margin reaches 1 (:class:`RigLimits`; no
  rig model exists yet, so this needs a ``breakdown_margin`` function).

The rows of the plan are at t_j = j·h (``row_period_s``). The twin reads such a table
as piecewise linear in t and evaluates it at the Runge–Kutta stage times of each step
(offline, ``simulate --waveform csv:path=``), so with rows on step boundaries the table
adds only the error of interpolating U linearly between rows: the chord through U(t_j)
misses U by up to (h²/8)|U''| and its mean over a row interval by (h²/12)U''. Rows
holding U(t_j) itself cost ~1.3e-7 RMS in λ at h = 1 ms on the issue's 1 Hz sine
(~1.3e-9 with a row every 1e-4 s step). The plan's rows take out the mean's share
(:func:`_mean_preserving`, O(h⁴)): 6e-10 at 1 ms on vhb4910, where what is left is the
twin's own integration error, the lead-in's first rows (U rises from 0 V like t) and the
h⁴ term. ``dea-twin drive`` instead samples the table at its ``--rate`` and the node holds
each sample for whole steps (zero-order hold): that costs about |dλ*/dt|/(2·rate)
(a lag of half a sample, ~3e-4 at 500 Hz on the same sine), whatever the row spacing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..model import Params, lock_stretch, pack
from ..signals import Waveform
from ..kernel import W_PWL
from . import _inverse
from .reference import (DEFAULT_LEAD_IN_S, DEFAULT_TRANSITION_S, LeadIn, Reference, TargetError,
                        parse_target)

__all__ = ["STATUSES", "RigLimits", "Interval", "Plan", "make_plan", "check_plan",
           "plan_waveform", "write_plan_csv", "write_detail_csv", "DEFAULT_ROW_PERIOD_S",
           "invert", "u2_tolerance"]

STATUSES = ("feasible", "infeasible", "voltage_limited", "beyond_breakdown")
FEASIBLE, INFEASIBLE, VOLTAGE_LIMITED, BEYOND_BREAKDOWN = range(4)

#: Time between plan rows (s): a whole number of steps of both presets' recommended dt.
DEFAULT_ROW_PERIOD_S = 1e-3
#: Largest RK4 step of the ξ integration (s); also at most τ_min/300 (see :func:`make_plan`).
MAX_XI_STEP_S = 1e-4


@dataclass(frozen=True)
class RigLimits:
    """Limits of the rig that drives the membrane.

    `u_max_V`: the amplifier's largest voltage (None: unlimited). `breakdown_margin`:
    a function (λ array, U array) -> E/E_B array, 1 = dielectric breakdown (None: not
    known; no rig model of the project provides one yet, so ``beyond_breakdown`` is
    reported only when a caller passes it).
    """

    u_max_V: float | None = None
    breakdown_margin: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None


@dataclass
class Interval:
    """A maximal time span of one status, with what it needs and (after a check) what it gets."""

    status: str
    t0_s: float
    t1_s: float
    u_needed_min_V: float          # sqrt of the smallest U² needed (negative: -sqrt(-U²))
    u_needed_max_V: float
    max_deviation: float = math.nan   # max |λ − λ*| of the twin under the plan, set by check_plan
    lam_min: float = math.nan         # the twin's stretch range in the interval
    lam_max: float = math.nan

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Plan:
    """A voltage plan: rows (t, U), the target it inverts, per-point statuses and intervals."""

    t_s: np.ndarray
    u_V: np.ndarray
    lam: np.ndarray               # λ* at the rows
    dlam: np.ndarray
    ddlam: np.ndarray
    u2_V2: np.ndarray             # U² needed at the rows (unclipped)
    status: np.ndarray            # status code per row
    intervals: list[Interval]
    reference: Reference
    spec: str
    duration_s: float
    row_period_s: float
    lead_in_s: float
    transition_s: float | None    # None: a smooth target, no smoothing
    xi_step_s: float
    lam_start: float
    limits: RigLimits
    twin_lam: np.ndarray | None = None     # λ of the twin under the plan at the rows (check_plan)
    check: dict = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return all(iv.status == "feasible" for iv in self.intervals)

    def summary(self) -> dict:
        return {"target": self.spec, "duration_s": self.duration_s,
                "row_period_s": self.row_period_s, "rows": int(self.t_s.size),
                "lead_in_s": self.lead_in_s, "transition_s": self.transition_s,
                "xi_step_s": self.xi_step_s, "lambda_start": self.lam_start,
                "u_max_V": self.limits.u_max_V, "u_plan_max_V": float(self.u_V.max()),
                "feasible": self.feasible,
                "intervals": [iv.as_dict() for iv in self.intervals], "check": dict(self.check)}


def u2_tolerance(params: Params) -> float:
    """|U²| (V²) below which a needed U² counts as 0: a force of 1e-9 of the dead load 2σ."""
    P = pack(params)
    return 1e-9 * (2.0 * params.sigma_Pa) / (P[2] * params.lambda0 ** 3)


def invert(params: Params, reference: Reference, t_grid: np.ndarray, xi0=None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """ξ along `reference` and the U² it needs on an equally spaced grid starting at t_grid[0].

    Returns (λ*, λ*', λ*'', ξ (n, 3), U² (n,), min Gent denominator (n,)).
    """
    n = t_grid.size
    h = float(t_grid[1] - t_grid[0]) if n > 1 else 0.0
    half = t_grid[0] + 0.5 * h * np.arange(2 * n - 1)
    lam_h, dlam_h, ddlam_h = reference.eval(half)
    lam, dlam, ddlam = lam_h[::2].copy(), dlam_h[::2].copy(), ddlam_h[::2].copy()
    _check_stretch(params, lam_h, half)
    P = pack(params)
    x0 = params.xi0 if xi0 is None else tuple(float(x) for x in xi0)
    xi = np.empty(3 * n)
    _inverse.xi_along(np.ascontiguousarray(lam_h), x0[0], x0[1], x0[2], h, P, xi)
    u2 = np.empty(n)
    dmin = np.empty(n)
    _inverse.u2_along(lam, dlam, ddlam, xi, P, u2, dmin)
    return lam, dlam, ddlam, xi.reshape(n, 3), u2, dmin


def _check_stretch(params: Params, lam: np.ndarray, t: np.ndarray) -> None:
    """λ* must be positive, finite and below the α lock before anything is integrated along it."""
    bad = ~np.isfinite(lam) | (lam <= 0.0)
    if bad.any():
        j = int(np.argmax(bad))
        raise TargetError(f"the stretch to follow must be positive and finite; it is {lam[j]:.6g} "
                          f"at t = {t[j]:.6g} s (lead-in included)")
    lock = lock_stretch(params.J_alpha)
    over = lam >= lock
    if over.any():
        j = int(np.argmax(over))
        raise TargetError(f"the target stretch {lam[j]:.6g} at t = {t[j]:.6g} s crosses a Gent "
                          f"lock of the model (branch α locks at λ = {lock:.6g}); keep the target "
                          "below it")


def _check_domain(params: Params, lam: np.ndarray, dmin: np.ndarray, t: np.ndarray) -> None:
    lock = lock_stretch(params.J_alpha)
    over = ~(dmin > 0.0)
    if over.any():
        j = int(np.argmax(over))
        raise TargetError(f"the target stretch {lam[j]:.6g} at t = {t[j]:.6g} s crosses a Gent "
                          f"lock of the model (branch α locks at λ = {lock:.6g}); keep the target "
                          "below it")


def _statuses(u2: np.ndarray, lam: np.ndarray, limits: RigLimits, tol: float) -> np.ndarray:
    st = np.full(u2.shape, FEASIBLE, dtype=np.int8)
    st[u2 < -tol] = INFEASIBLE
    if limits.u_max_V is not None:
        st[u2 > limits.u_max_V ** 2] = VOLTAGE_LIMITED
    if limits.breakdown_margin is not None:
        u = np.sqrt(np.clip(u2, 0.0, None if limits.u_max_V is None else limits.u_max_V ** 2))
        m = np.asarray(limits.breakdown_margin(lam, u))
        st[(m >= 1.0) & (st == FEASIBLE)] = BEYOND_BREAKDOWN
    return st


def _signed_sqrt(x: float) -> float:
    return math.copysign(math.sqrt(abs(x)), x)


def _intervals(t: np.ndarray, st: np.ndarray, u2: np.ndarray) -> list[Interval]:
    out = []
    edges = np.flatnonzero(np.diff(st)) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [st.size]])
    for a, b in zip(starts, ends):
        seg = u2[a:b]
        out.append(Interval(STATUSES[int(st[a])], float(t[a]), float(t[min(b, st.size - 1)]),
                            _signed_sqrt(float(seg.min())), _signed_sqrt(float(seg.max()))))
    return out


def _mean_preserving(u: np.ndarray, st: np.ndarray, u2: np.ndarray, tol: float, hi: float
                     ) -> np.ndarray:
    """Row values whose linear interpolant has U's mean over each row interval, to O(h⁴).

    The chord through U(t_j) overshoots the mean of a curved U by U''h²/12 on each
    interval; v_j = U_j − (U_{j+1} − 2U_j + U_{j−1})/12 takes that out (the force of
    eq. (1), U²λ³, responds to the mean: the membrane filters anything faster than
    its Kelvin–Voigt time). Rows next to a clipped row (0 V, U_max) keep U_j: there U
    has a kink, and the correction would be wrong.
    """
    v = u.copy()
    ok = (st == FEASIBLE) & (u2 > tol) & (u2 < hi)
    inner = np.zeros(u.shape, dtype=bool)
    inner[1:-1] = ok[:-2] & ok[1:-1] & ok[2:]
    corr = np.zeros(u.shape)
    corr[1:-1] = (u[2:] - 2.0 * u[1:-1] + u[:-2]) / 12.0
    v[inner] = np.clip(u[inner] - corr[inner], 0.0, hi)
    return v


def make_plan(params: Params, spec: str, duration_s: float, *,
              row_period_s: float = DEFAULT_ROW_PERIOD_S, lead_in_s: float = DEFAULT_LEAD_IN_S,
              transition_s: float = DEFAULT_TRANSITION_S, limits: RigLimits = RigLimits()
              ) -> Plan:
    """Invert the model along the target `spec` (stretch) for `duration_s` from the rest state.

    Raises
    ------
    TargetError
        A malformed target, one outside the model's domain (non-positive stretch, a Gent
        lock), or bad durations/periods.
    """
    for name, v in (("duration", duration_s), ("row period", row_period_s)):
        if not (math.isfinite(v) and v > 0.0):
            raise TargetError(f"the {name} must be a positive number of seconds, got {v!r}")
    if not (math.isfinite(lead_in_s) and lead_in_s >= 0.0):
        raise TargetError(f"the lead-in must be >= 0 s, got {lead_in_s!r}")
    n_rows = round(duration_s / row_period_s)
    if n_rows < 1 or abs(n_rows * row_period_s - duration_s) > 1e-9 * duration_s:
        raise TargetError(f"the duration {duration_s!r} s must be a whole number (>= 1) of row "
                          f"periods of {row_period_s!r} s")
    if n_rows > 20_000_000:
        raise TargetError(f"{n_rows} rows is too many: raise the row period or shorten the plan")
    target, wave = parse_target(spec, transition_s=transition_s, t0_s=0.0, t1_s=duration_s)
    lam_start = params.lambda0
    ref: Reference = LeadIn(target, lam_start, lead_in_s)
    # ξ step: at most 1e-4 s and τ_min/300 (RK4 error ~ (h/τ)^4 ≪ 1e-9), a divisor of the row period
    tau_min = min(params.tau_beta_s)
    h_max = min(MAX_XI_STEP_S, tau_min / 300.0)
    sub = max(1, math.ceil(row_period_s / h_max - 1e-9))
    h = row_period_s / sub
    n = n_rows * sub + 1
    t_fine = h * np.arange(n)
    lam, dlam, ddlam, xi, u2, dmin = invert(params, ref, t_fine)
    _check_domain(params, lam, dmin, t_fine)
    st = _statuses(u2, lam, limits, u2_tolerance(params))
    intervals = _intervals(t_fine, st, u2)
    rows = slice(0, n, sub)
    u2r = u2[rows]
    hi = math.inf if limits.u_max_V is None else limits.u_max_V ** 2
    u = _mean_preserving(np.sqrt(np.clip(u2r, 0.0, hi)), st[rows], u2r, u2_tolerance(params), hi)
    t_rows = row_period_s * np.arange(n_rows + 1)
    return Plan(t_rows, u, lam[rows].copy(), dlam[rows].copy(), ddlam[rows].copy(), u2r.copy(),
                st[rows].copy(), intervals, ref, wave.spec if wave else spec, float(duration_s),
                float(row_period_s), float(lead_in_s),
                None if wave.kind in ("constant", "sine", "chirp") else float(transition_s),
                float(h), float(lam_start), limits)


def plan_waveform(plan: Plan) -> Waveform:
    """The plan as the ``csv`` waveform that ``csv:path=`` of its file parses to (same values)."""
    return Waveform("csv", {"path": "<plan>"}, W_PWL, np.zeros(1), plan.t_s.copy(),
                    plan.u_V.copy())


def check_plan(plan: Plan, params: Params, dt_s: float, *, from_s: float | None = None) -> dict:
    """Run the twin under the plan (as ``simulate`` would) and compare λ with λ* at the rows.

    Fills ``plan.twin_lam``, each interval's deviation and stretch range, and
    ``plan.check`` (RMS and max of λ − λ* from `from_s`, default the end of the lead-in).
    """
    from ..simulate import simulate
    traj = simulate(params, plan_waveform(plan), plan.duration_s, dt_s, plan.row_period_s)
    lam = np.full(plan.t_s.shape, np.nan)
    lam[:traj.y.shape[0]] = traj.y[:, 0]
    plan.twin_lam = lam
    err = lam - plan.lam
    t0 = plan.lead_in_s if from_s is None else from_s
    sel = plan.t_s >= t0 - 1e-12
    for iv in plan.intervals:
        m = (plan.t_s >= iv.t0_s - 1e-12) & (plan.t_s <= iv.t1_s + 1e-12)
        if m.any():
            iv.max_deviation = float(np.nanmax(np.abs(err[m])))
            iv.lam_min = float(np.nanmin(lam[m]))
            iv.lam_max = float(np.nanmax(lam[m]))
    plan.check = {"dt_s": dt_s, "from_s": t0,
                  "rms_error": float(np.sqrt(np.nanmean(err[sel] ** 2))) if sel.any() else math.nan,
                  "max_error": float(np.nanmax(np.abs(err[sel]))) if sel.any() else math.nan,
                  "max_error_all": float(np.nanmax(np.abs(err))),
                  "failure": None if traj.failure is None else str(traj.failure)}
    return plan.check


def write_plan_csv(plan: Plan, path: str) -> None:
    """``t,U`` rows (s, V), shortest exact floats: what ``csv:path=`` reads back bit for bit."""
    with open(path, "w", newline="") as fh:
        fh.write("t,U\n")
        fh.write("".join(f"{t!r},{u!r}\n" for t, u in zip(plan.t_s.tolist(), plan.u_V.tolist())))


def write_detail_csv(plan: Plan, path: str) -> None:
    """Per row: t, λ*, λ*', λ*'', U² needed, U, status, and the twin's λ (after a check)."""
    twin = plan.twin_lam if plan.twin_lam is not None else np.full(plan.t_s.shape, np.nan)
    with open(path, "w", newline="") as fh:
        fh.write("t,lambda_target,dlambda_target,ddlambda_target,U2_needed,U,status,lambda_twin\n")
        for row in zip(plan.t_s.tolist(), plan.lam.tolist(), plan.dlam.tolist(),
                       plan.ddlam.tolist(), plan.u2_V2.tolist(), plan.u_V.tolist(),
                       plan.status.tolist(), twin.tolist()):
            fh.write(",".join(map(repr, row[:6])) + f",{STATUSES[row[6]]},{row[7]!r}\n")
