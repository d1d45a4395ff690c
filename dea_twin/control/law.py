"""The controller's law, one tick at a time: feedforward from the inversion + PI(I) on U² (pure).

The plant is linear in w = U²: eq. (1) reads m λ'' + (η_α/H) λ' + g(λ, ξ) − 2σ = E(λ)·w
with E(λ) = e·ε/H²·λ³ (Pa per V²). So the law works on the force, and only the last step
turns it into a voltage:

    F = K_p·e + ∫ K_i·e dt,   F_fb = F + ω_z ∫ F dt,          e = λ*(t) − λ_measured(t)
    w = w_ff(t + lead) + F_fb / E(λ*(t + lead)),   U = √clamp(w, 0, U_max²)

* **Feedforward** w_ff: the inversion of :mod:`dea_twin.control.plan`, on line — the ξ_i
  of the controller's model are integrated along λ* (RK4, steps ≤ ``xi_step_s``), and
  eq. (1) is solved for U² at t + lead, where ``lead`` is how far ahead the command
  takes hold (the loop's latency plus half a hold interval: the mean of w over the
  interval it is held).
* **Feedback**, PI in force units: K_p = ω_c·c and K_i = ω_c·k with c = η_α/H and k the
  membrane's instantaneous stiffness at the rest state (−m ∂λ''/∂λ of the model, the
  Maxwell branches frozen). The zero of the PI then cancels the Kelvin–Voigt pole
  c·s + k, the loop gain is ω_c/s below the membrane's resonance, and ω_c
  (``bandwidth_hz``·2π) is the crossover: with a loop delay τ the phase margin is
  90° − ω_c·τ (61° at 20 Hz with 4 ms); where the delay (taken to be the lead) would
  leave less than 45°, the gains are scaled down to ω_c = π/(4τ) (:meth:`Controller.gain_scale`).
  Integral action removes any static mismatch
  (a stiffer plant, a shifted dead load). The second integrator, C(s) = PI(s)·(1 + ω_z/s)
  with ω_z = ``second_integrator``·ω_c (0.25: 14° of the margin), makes the loop type 2:
  what is left of the open-loop error at a frequency f below the crossover is
  |S| ≈ (f/f_c)²·f_c/f_z instead of f/f_c, five times less at 1 Hz with f_c = 20 Hz
  (4.9e-5 instead of 2.5e-4 RMS on the 15 % stiffer plant, offline).
* **Anti-windup**: conditional integration. Neither integral is advanced in a tick
  whose command is clipped at 0 V while the error asks for less voltage, or clipped at
  U_max while it asks for more; so it never winds up against either limit.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..model import Params, initial_state, jacobian, lock_stretch, pack
from . import _inverse
from .reference import (DEFAULT_LEAD_IN_S, DEFAULT_TRANSITION_S, LeadIn, Reference,
                        SetpointTransition, TargetError)

__all__ = ["LawConfig", "Tick", "Controller", "gains", "simulate_loop", "LoopRun"]


@dataclass(frozen=True)
class LawConfig:
    """Settings of the law (units in the names)."""

    bandwidth_hz: float = 20.0
    feedback: bool = True
    u_max_V: float = 5000.0
    lead_in_s: float = DEFAULT_LEAD_IN_S
    transition_s: float = DEFAULT_TRANSITION_S
    xi_step_s: float = 1e-3
    max_tick_gap_s: float = 0.05      # longer gaps between ticks: the integral is not advanced
    second_integrator: float = 0.25   # ω_z/ω_c of the second integrator (0: a plain PI)

    def __post_init__(self) -> None:
        for name in ("bandwidth_hz", "u_max_V", "xi_step_s", "max_tick_gap_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"`{name}` must be a positive number, got {v!r}")
        for name in ("lead_in_s", "transition_s", "second_integrator"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"`{name}` must be >= 0, got {v!r}")


@dataclass
class Tick:
    """What one tick computed."""

    t_s: float              # the measurement's time (controller time, from the start)
    lam_ref: float          # λ*(t)
    dlam_ref: float
    error: float            # λ*(t) − λ measured
    u2_ff: float            # feedforward U² at t + lead (negative: infeasible there)
    u2: float               # commanded U² before clipping
    u_V: float              # the command
    clipped: str            # '', 'zero' or 'limit'
    integral_Pa: float


def gains(params: Params, bandwidth_hz: float) -> tuple[float, float]:
    """(K_p in Pa per unit stretch, K_i in Pa per unit stretch and second) of the PI."""
    m = params.mass_factor_kg_m
    J = jacobian(initial_state(params), 0.0, params)
    c = -m * J[1, 1]
    k = -m * J[1, 0]
    wc = 2.0 * math.pi * bandwidth_hz
    return wc * c, wc * k


class Controller:
    """Feedforward + PI for one actuator. Times are seconds from the start of tracking.

    Call :meth:`start` with the first measurement, then :meth:`tick` for each one
    (in time order); :meth:`set_target` switches to a live set-point.
    """

    def __init__(self, params: Params, target: Reference, config: LawConfig = LawConfig()):
        self.params = params
        self.P = pack(params)
        self.target = target
        self.config = config
        self.kp, self.ki = gains(params, config.bandwidth_hz)
        self.lock = lock_stretch(params.J_alpha)
        self.started = False
        self.segments: list[tuple[float, Reference]] = []
        self.integral = 0.0
        self.integral2 = 0.0
        self.t_last: float | None = None
        self.t_xi = 0.0
        self.xi = tuple(params.xi0)
        self.counts = {"ticks": 0, "clipped_zero": 0, "clipped_limit": 0, "infeasible": 0,
                       "setpoints": 0, "setpoints_refused": 0}

    # -- the reference ---------------------------------------------------------------
    def start(self, lam_measured: float, xi=None) -> None:
        """Begin at t = 0 from the measured stretch (at rest: the lead-in starts there)."""
        if not (math.isfinite(lam_measured) and 0.0 < lam_measured < self.lock):
            raise TargetError(f"the measured stretch {lam_measured!r} is outside the model's "
                              f"domain (0, {self.lock:.6g})")
        self.segments = [(0.0, LeadIn(self.target, float(lam_measured), self.config.lead_in_s))]
        if xi is not None and all(math.isfinite(x) and x > 0 for x in xi):
            self.xi = tuple(float(x) for x in xi)
        self.t_xi = 0.0
        self.integral = 0.0
        self.integral2 = 0.0
        self.t_last = None
        self.started = True

    def reference(self, t_s: float) -> Reference:
        ref = self.segments[0][1]
        for t0, r in self.segments:
            if t_s >= t0:
                ref = r
        return ref

    def eval_ref(self, t):
        """(λ*, λ*', λ*'') at the times `t` (array), across live set-point changes."""
        t = np.asarray(t, dtype=np.float64)
        if len(self.segments) == 1:
            return self.segments[0][1].eval(t)
        out = [np.empty_like(t) for _ in range(3)]
        for i, (t0, r) in enumerate(self.segments):
            t1 = self.segments[i + 1][0] if i + 1 < len(self.segments) else math.inf
            m = (t >= t0) & (t < t1) if i else (t < t1)
            if m.any():
                for o, v in zip(out, r.eval(t[m])):
                    o[m] = v
        return tuple(out)

    def set_target(self, value: float) -> bool:
        """A live set-point: from the reference as it is at the model's time to `value`.

        Returns False (and counts it) for a value outside (0, λ_lock).
        """
        if not (isinstance(value, float) and math.isfinite(value) and 0.0 < value < self.lock):
            self.counts["setpoints_refused"] += 1
            return False
        self.counts["setpoints"] += 1
        if not self.started:
            from .reference import Constant
            self.target = Constant(value)
            return True
        t0 = self.t_xi
        lam, dl, ddl = (float(v[0]) for v in self.eval_ref(np.array([t0])))
        self.segments = [s for s in self.segments if s[0] < t0][-1:] + [
            (t0, SetpointTransition(t0, lam, dl, ddl, value, self.config.transition_s))]
        return True

    # -- one tick ----------------------------------------------------------------------
    def gain_scale(self, delay_s: float) -> float:
        """≤ 1: the crossover is lowered to π/4 / delay where the loop's delay would leave
        less than 45° of phase margin at ``bandwidth_hz`` (a loaded machine, a slow sensor)."""
        wc = 2.0 * math.pi * self.config.bandwidth_hz
        if not (delay_s > 0.0):
            return 1.0
        return min(1.0, (0.25 * math.pi / delay_s) / wc)

    def tick(self, t_s: float, lam_measured: float, lead_s: float = 0.0) -> Tick:
        """The command for a measurement at `t_s`, to take hold `lead_s` later."""
        cfg = self.config
        t_ff = max(t_s + lead_s, self.t_xi)
        span = t_ff - self.t_xi
        n = max(1, math.ceil(span / cfg.xi_step_s - 1e-9)) if span > 0.0 else 0
        h = span / n if n else 0.0
        # one evaluation of the reference per tick: the ξ stages, t + lead, t
        ts = np.empty(2 * n + 3)
        ts[:2 * n + 1] = self.t_xi + 0.5 * h * np.arange(2 * n + 1)
        ts[2 * n + 1] = t_ff
        ts[2 * n + 2] = t_s
        lam, dl, ddl = self.eval_ref(ts)
        x1, x2, x3 = self.xi
        for j in range(n):
            x1, x2, x3 = _inverse.xi_rk4_step(float(lam[2 * j]), float(lam[2 * j + 1]),
                                              float(lam[2 * j + 2]), x1, x2, x3, h, self.P)
        self.xi = (x1, x2, x3)
        self.t_xi = t_ff
        lam_ff = float(lam[-2])
        u2_ff, _ = _inverse.u2_required(lam_ff, float(dl[-2]), float(ddl[-2]), x1, x2, x3, self.P)
        lam_r, dl_r = float(lam[-1]), float(dl[-1])
        err = lam_r - lam_measured
        w_max = cfg.u_max_V * cfg.u_max_V
        E = self.P[2] * lam_ff ** 3
        dt = 0.0 if self.t_last is None else t_s - self.t_last
        if not (0.0 < dt <= cfg.max_tick_gap_s):
            dt = 0.0
        r = self.gain_scale(lead_s)
        wz = cfg.second_integrator * 2.0 * math.pi * cfg.bandwidth_hz * r
        pi = r * self.kp * err + self.integral
        integral = self.integral + r * self.ki * err * dt if cfg.feedback else 0.0
        integral2 = self.integral2 + pi * dt if cfg.feedback else 0.0
        fb = (r * self.kp * err + integral + wz * integral2) / E if cfg.feedback else 0.0
        w = u2_ff + fb
        clipped = ""
        if w <= 0.0:
            clipped = "zero"
            if err < 0.0:                      # would wind further below 0 V
                integral, integral2 = self.integral, self.integral2
        elif w >= w_max:
            clipped = "limit"
            if err > 0.0:                      # would wind further above the limit
                integral, integral2 = self.integral, self.integral2
        self.integral = integral
        self.integral2 = integral2
        self.t_last = t_s
        u = math.sqrt(min(max(w, 0.0), w_max))
        c = self.counts
        c["ticks"] += 1
        if clipped == "zero":
            c["clipped_zero"] += 1
        elif clipped == "limit":
            c["clipped_limit"] += 1
        if u2_ff < 0.0:
            c["infeasible"] += 1
        return Tick(t_s, lam_r, dl_r, err, u2_ff, w, u, clipped, integral)


@dataclass
class LoopRun:
    """An offline closed loop: measurement times, plant stretch, target, commands."""

    t_s: np.ndarray
    lam: np.ndarray
    lam_ref: np.ndarray
    u_V: np.ndarray
    cpu_per_tick_s: np.ndarray = field(repr=False)

    def rms_error(self, from_s: float = 1.0) -> float:
        m = self.t_s >= from_s
        return float(np.sqrt(np.mean((self.lam[m] - self.lam_ref[m]) ** 2)))


def simulate_loop(plant: Params, controller: Controller, duration_s: float, dt_s: float, *,
                  period_s: float = 2e-3, delay_s: float = 2e-3, lead_s: float | None = None
                  ) -> LoopRun:
    """The law against a twin `plant` without ROS: a measurement every `period_s`, each
    command taking hold `delay_s` after its measurement and held until the next one (as
    the node holds commands), the plant integrated by the twin's kernel.

    `lead_s` defaults to ``delay_s + period_s / 2``.
    """
    from ..integrate import FixedStepDP5
    lead = delay_s + 0.5 * period_s if lead_s is None else lead_s
    per = round(period_s / dt_s)
    dly = round(delay_s / dt_s)
    n = round(duration_s / dt_s)
    integ = FixedStepDP5(plant, dt_s)
    u_steps = np.zeros(n + dly + per)
    ts, lams, refs, us, cpu = [], [], [], [], []
    controller.start(float(integ.y[0]), xi=integ.y[2:])
    k = 0
    while k < n:
        lam = float(integ.y[0])
        c0 = time.thread_time()
        tk = controller.tick(k * dt_s, lam, lead)
        cpu.append(time.thread_time() - c0)
        u_steps[k + dly:] = tk.u_V
        ts.append(k * dt_s)
        lams.append(lam)
        refs.append(tk.lam_ref)
        us.append(tk.u_V)
        m = min(per, n - k)
        res = integ.advance_held(u_steps[k:k + m])
        if res.failure is not None:
            break
        k += m
    return LoopRun(np.array(ts), np.array(lams), np.array(refs), np.array(us), np.array(cpu))
