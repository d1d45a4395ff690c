"""Offline simulation: a waveform in, a sampled trajectory out (fixed-step twin or reference)."""
from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass
from typing import Callable, TextIO

import numpy as np

from . import electrical
from .integrate import FixedStepDP5, StepFailure, check_dt
from .model import Params, initial_state, pack
from .reference import reference_waveform
from .runtime import layout

__all__ = ["Trajectory", "simulate", "steps_for", "write_csv", "csv_header"]


def csv_header() -> tuple[str, ...]:
    """Columns of ``simulate``'s CSV: ``t,U,lambda,dlambda,xi1,xi2,xi3`` and every output
    channel of :data:`dea_twin.runtime.layout.CHANNELS` that a state alone gives (with the
    step before it, for the current: ``capacitance,charge,current,power,energy,field,
    breakdown_margin``)."""
    return layout.csv_columns(with_rates=False)

#: Steps per kernel call in long runs (keeps the progress bar alive; results do not depend on it).
CHUNK_STEPS = 200_000


@dataclass
class Trajectory:
    """Sampled trajectory.

    Attributes
    ----------
    t_s : ndarray, shape (m,)
    u_V : ndarray, shape (m,)
        Voltage the membrane gets at each sample time (right limit at an edge: the value the
        next step starts with), after the amplifier when its limits are set.
    y : ndarray, shape (m, 5)
        States [λ, dλ/dt, ξ1, ξ2, ξ3].
    failure : StepFailure or None
        Why the run stopped early, if it did.
    wall_s : float
        Wall time of the integration (s).
    n_steps : int
        Fixed steps taken (0 for the reference).
    max_error_estimate : float
        Largest embedded local error estimate of the fixed-step run.
    electrical : ElectricalRows or None
        Capacitance, charge, current, power, energy, field and breakdown margin at each
        sample (:mod:`dea_twin.electrical`); the current is the average over the step
        that ends at the sample.
    slew_limited_steps, current_limited_steps : int
        Steps the amplifier spent slew- or current-limited.
    """

    t_s: np.ndarray
    u_V: np.ndarray
    y: np.ndarray
    failure: StepFailure | None
    wall_s: float
    n_steps: int
    max_error_estimate: float = float("nan")
    solver: str = "fixed"
    backend: str = ""
    electrical: electrical.ElectricalRows | None = None
    slew_limited_steps: int = 0
    current_limited_steps: int = 0
    #: sample times as whole steps of `time_step_s` (t_s = steps · time_step_s), for exact text
    steps: np.ndarray | None = None
    time_step_s: float = float("nan")
    #: λ and U one step before each sample (NaN at the first), for the step-averaged current
    prev_lambda: np.ndarray | None = None
    prev_u_V: np.ndarray | None = None
    dt_s: float = float("nan")


#: Most steps one run may take (1e10 steps: about 12 h of compute at 4 µs/step).
MAX_STEPS = 1e10


def steps_for(duration_s: float, dt_s: float, what: str = "duration") -> int:
    """Number of steps of length `dt_s` in `duration_s`; it must be a whole number."""
    if not (math.isfinite(duration_s) and duration_s >= 0):
        raise ValueError(f"`{what}` must be non-negative and finite, got {duration_s!r}")
    ratio = duration_s / dt_s
    if not ratio <= MAX_STEPS:
        raise ValueError(f"`{what}` = {duration_s!r} s is {ratio:.3g} steps of dt = {dt_s!r} s; "
                         f"at most {MAX_STEPS:.0e} steps per run (shorten it or raise dt)")
    n = round(ratio)
    if abs(n * dt_s - duration_s) > 1e-9 * max(duration_s, dt_s):
        raise ValueError(f"`{what}` = {duration_s!r} s must be a whole multiple of dt = {dt_s!r} s")
    return int(n)


def simulate(params: Params, waveform, duration_s: float, dt_s: float, sample_period_s: float,
             *, solver: str = "fixed", backend: str = "auto", check_step: bool = True,
             progress: Callable[[float], None] | None = None, y0=None) -> Trajectory:
    """Simulate from the rest state (or `y0`) under `waveform` for `duration_s`.

    For ``solver="fixed"`` the sample period must be a whole multiple of `dt_s`;
    for ``solver="reference"`` (scipy DOP853, rtol 1e-10) `dt_s` only sets the step
    guard and any sample period > 0 is accepted.

    Raises
    ------
    ValueError
        On bad durations, periods, or a `dt_s` beyond the stability bound
        (:class:`~dea_twin.integrate.StepSizeError`).
    """
    if solver not in ("fixed", "reference"):
        raise ValueError(f"`solver` must be 'fixed' or 'reference', got {solver!r}")
    if not (math.isfinite(sample_period_s) and sample_period_s > 0):
        raise ValueError(f"`sample_period` must be positive and finite, got {sample_period_s!r}")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"`dt` must be positive and finite, got {dt_s!r}")
    if check_step:
        check_dt(params, dt_s, waveform.max_abs_V)
    y_start = initial_state(params) if y0 is None else np.asarray(y0, dtype=np.float64)
    if solver == "reference":
        if params.amplifier_limited:
            raise ValueError("the scipy reference integrates the ideal voltage: it has no "
                             "amplifier; use --solver fixed, or leave out `amplifier_slew_V_s` "
                             "and `amplifier_current_A`")
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"`duration` must be non-negative and finite, got {duration_s!r}")
        m = int(math.floor(duration_s / sample_period_s + 1e-9))
        t = np.arange(m + 1) * sample_period_s
        # each sample and one step dt before it (for the step-averaged current), in order
        tb = t[1:] - dt_s
        both = np.sort(np.concatenate([t, tb[tb > 0.0]]))
        t0 = time.perf_counter()
        yb = reference_waveform(params, waveform, both, y0=y_start, progress=progress)
        wall = time.perf_counter() - t0
        at = {float(v): j for j, v in enumerate(both)}
        y = yb[[at[float(v)] for v in t]]
        u = np.asarray(waveform(t), dtype=np.float64)
        prev = np.array([at.get(float(v), -1) for v in np.concatenate([[-1.0], tb])])
        lam_prev = np.where(prev >= 0, yb[prev, 0], math.nan)
        lam_prev[0] = math.nan
        u_prev = np.where(prev >= 0, np.asarray(waveform(np.maximum(both[prev], 0.0))), math.nan)
        u_prev[0] = math.nan
        rows = electrical.electrical_rows(y[:, 0], u, lam_prev, u_prev, dt_s, params)
        return Trajectory(t, u, y, None, wall, 0, solver="reference", backend="scipy-dop853",
                          electrical=rows, steps=np.arange(m + 1), time_step_s=sample_period_s,
                          prev_lambda=lam_prev, prev_u_V=u_prev, dt_s=dt_s)
    n = steps_for(duration_s, dt_s)
    stride = steps_for(sample_period_s, dt_s, "sample_period")
    if stride == 0:
        raise ValueError(f"`sample_period` must be at least dt = {dt_s!r} s")
    integ = FixedStepDP5(params, dt_s, y0=y_start, backend=backend)
    amp = integ.amplifier_limited

    def next_voltage() -> float:
        """U_k of the step that starts now: the waveform's right limit, or what the amplifier makes of it."""
        k = integ.k
        cmd = waveform.value_on_piece(waveform.piece((k + 0.5) * dt_s), k * dt_s)
        if not amp:
            return cmd
        return electrical.amplifier_step(integ.u_applied, cmd, float(integ.y[0]), dt_s, params)[0]

    # the kernel records each sample and the step before it (for the step-averaged current)
    keep_y, keep_u, keep_ly, keep_lu, keep_k = [], [], [], [], []
    last_y = y_start.copy()
    last_u = next_voltage()
    keep_y.append(last_y.reshape(1, 5))
    keep_u.append(np.array([last_u]))
    keep_ly.append(np.array([math.nan]))
    keep_lu.append(np.array([math.nan]))
    keep_k.append(np.zeros(1, dtype=np.int64))
    done = 0
    integ.advance_waveform(waveform, 0)  # load/compile the kernel outside the timed span
    t0 = time.perf_counter()
    while done < n:
        k0 = integ.k
        batch = min(CHUNK_STEPS, n - done)
        res = integ.advance_waveform(waveform, batch, stride=-stride)
        done += res.n_done
        if res.n_done:
            # rows: the chunk's start, then the recorded ones (k0 < k <= k0 + n_done)
            ys = np.concatenate([last_y.reshape(1, 5), res.samples_y])
            ks = np.concatenate([[k0], res.sample_steps])
            if amp:
                # what the membrane got over the step starting at each row
                end = k0 + res.n_done
                nxt = res.failure.voltage_V if res.failure else next_voltage()
                us = np.where(ks < end, res.applied_u[np.minimum(ks - k0, res.n_done - 1)], nxt)
            else:
                us = np.concatenate([[last_u], res.samples_u])
            pick = np.flatnonzero((ks % stride == 0) & (ks > k0))
            keep_y.append(ys[pick])
            keep_u.append(us[pick])
            keep_ly.append(ys[pick - 1, 0])
            keep_lu.append(us[pick - 1])
            keep_k.append(ks[pick])
            if ks[-1] == k0 + res.n_done:
                last_y, last_u = ys[-1].copy(), float(us[-1])
            else:   # the chunk ended between samples: its last state is the integrator's
                last_y = integ.y
                last_u = (res.failure.voltage_V if res.failure and amp else next_voltage())
        if progress is not None:
            progress(done / n if n else 1.0)
        if res.failure is not None:
            break
    wall = time.perf_counter() - t0
    y = np.concatenate(keep_y)
    u = np.concatenate(keep_u)
    lam_prev, u_prev = np.concatenate(keep_ly), np.concatenate(keep_lu)
    rows = electrical.electrical_rows(y[:, 0], u, lam_prev, u_prev, dt_s, params)
    steps = np.concatenate(keep_k)
    return Trajectory(steps * dt_s, u, y, integ.failure, wall, done,
                      integ.max_error_estimate, backend=integ.backend, electrical=rows,
                      slew_limited_steps=integ.slew_limited_steps,
                      current_limited_steps=integ.current_limited_steps, steps=steps,
                      time_step_s=dt_s, prev_lambda=lam_prev, prev_u_V=u_prev, dt_s=dt_s)


def write_csv(traj: Trajectory, out: TextIO | str, params: Params | None = None) -> None:
    """Write the :func:`csv_header` rows (SI units, shortest exact floats).

    ``t`` is printed from the step count as an exact decimal (``0.015``, not
    ``0.015000000000000001``). `params` is needed when the output contract has channels
    beyond the state (:func:`dea_twin.runtime.layout.output_topics`).
    """
    close = False
    if isinstance(out, str):
        out = open(out, "w", newline="")
        close = True
    try:
        buf = io.StringIO()
        buf.write(",".join(csv_header()) + "\n")
        cols = [traj.u_V.reshape(-1, 1), traj.y]
        topics = layout.output_topics()
        if topics:
            if params is None:
                raise ValueError("`params` is needed to write the output channels "
                                 f"{', '.join(c.name for t in topics.values() for c in t)}")
            P = pack(params)
            prev = None
            if traj.prev_lambda is not None:
                prev = (traj.prev_lambda, traj.prev_u_V, traj.dt_s)
            cols += [layout.output_values(topic, traj.y, traj.u_V, P, prev=prev)
                     for topic in topics]
        rows = np.column_stack(cols).tolist()
        if traj.steps is not None and math.isfinite(traj.time_step_s):
            times = [layout.step_time_text_s(k, traj.time_step_s) for k in traj.steps.tolist()]
        else:
            times = [repr(float(t)) for t in traj.t_s]
        for t, row in zip(times, rows):
            buf.write(t + "," + ",".join(map(repr, row)) + "\n")
        out.write(buf.getvalue())
    finally:
        if close:
            out.close()
