"""Frequency response of the twin under U = offset + amplitude·sin(2πft).

For each frequency, :func:`analyse_frequency`:

1. integrates from rest (the U = 0 equilibrium; U jumps to `offset` at t = 0⁺)
   for a few cycles with the fixed-step kernel;
2. finds the periodic steady state by shooting (:func:`~.shooting.shoot`) on the
   period map of that same discrete flow, starting from the last cycle, and the
   Floquet multipliers of the orbit; when that fails, it runs on from rest for the
   whole budget and retries once from the last cycle reached;
3. continues the run from rest and measures, once per period (the stroboscopic
   or Poincaré section t = nT), the distance to the orbit's section point:
   ``d_n = max(|Δλ|, |Δλ'|/(2πf), max_i |Δξ_i|)``. The settle time is the first
   nT after which d stays ≤ ``settle_rel_tol · amplitude_pp``. When the run
   budget ends first, it is extrapolated from the slowest multiplier,
   ``n = N + log(tol/d_N)/log|μ_max|``, and flagged ``settle_extrapolated``;
4. computes the metrics of :mod:`.metrics` on one period of the orbit.

The step is dt = T/n_T ≤ `dt_max_s`, with n_T a whole multiple of the number of
samples per period, so the period is a whole number of steps and the samples fall
on steps. It is checked against the explicit stability bound.

The per-frequency function takes and returns plain picklable data, so the same
function runs inline, in a process pool (:func:`sweep`) or on Dask (:mod:`.dmap`).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..integrate import FixedStepDP5, check_dt
from ..model import Params, initial_state
from ..signals import parse_waveform
from . import metrics
from ..electrical import breakdown_margin
from .shooting import FlowError, VERDICT_STABLE, shoot

__all__ = ["PAPER_FREQS_HZ", "METRIC_KEYS", "FrequencyResult", "analyse_frequency",
           "sweep", "steps_per_period", "sine_waveform"]

PAPER_FREQS_HZ = (0.01, 0.02, 0.05, 0.1, 0.2, 1.0, 10.0)

#: Keys of one row of the sweep table (CSV columns, JSON object keys), in order.
METRIC_KEYS = ("freq_hz", "amplitude_pp", "phase_lag_deg", "loop_area_V", "loop_width_mid",
               "mean_lambda", "xi1_pp", "xi2_pp", "xi3_pp", "floquet_abs", "verdict",
               "settle_time_s", "settle_cycles", "settle_extrapolated", "residual",
               "newton_iterations", "dt_s", "steps_per_period", "offset_V", "amplitude_V")

SAMPLES_PER_PERIOD = 2000     # metric samples on the orbit
PLOT_SAMPLES_FIRST = 200      # per cycle, first cycles from rest
PLOT_SAMPLES_LATER = 20       # per cycle, later cycles from rest
MAX_STEPS_PER_PERIOD = 200_000_000  # about a minute per period with the numba kernel


@dataclass
class FrequencyResult:
    """Metrics (:attr:`row`, keys :data:`METRIC_KEYS`) and traces for the plots."""

    row: dict
    multipliers: np.ndarray           # complex, sorted by decreasing modulus
    orbit_t_s: np.ndarray             # one period of the orbit, shape (N,)
    orbit_u_V: np.ndarray
    orbit_y: np.ndarray               # shape (N, 5)
    rest_t_s: np.ndarray              # response from rest, decimated
    rest_u_V: np.ndarray
    rest_y: np.ndarray
    poincare_dist: np.ndarray         # d_n, n = 0 … N simulated
    settle_tol: float
    message: str = ""
    extra: dict = field(default_factory=dict)


def sine_waveform(freq_hz: float, offset_V: float, amplitude_V: float):
    return parse_waveform(f"sine:offset={offset_V!r},amplitude={amplitude_V!r},freq={freq_hz!r}")


def steps_per_period(freq_hz: float, dt_max_s: float, samples: int = SAMPLES_PER_PERIOD) -> int:
    """Smallest multiple of `samples` with T/n ≤ `dt_max_s`."""
    if not (math.isfinite(freq_hz) and freq_hz > 0):
        raise ValueError(f"frequency must be positive and finite, got {freq_hz!r}")
    if not (math.isfinite(dt_max_s) and dt_max_s > 0):
        raise ValueError(f"`dt_max_s` must be positive and finite, got {dt_max_s!r}")
    blocks = math.ceil((1.0 / freq_hz) / (dt_max_s * samples) * (1.0 - 1e-12))
    n = samples * max(1, blocks)
    if n > MAX_STEPS_PER_PERIOD:
        raise ValueError(f"frequency {freq_hz:g} Hz needs {n:.3g} steps of at most {dt_max_s:g} s "
                         f"per period (limit {MAX_STEPS_PER_PERIOD:.0e}); use frequencies >= "
                         f"{1.0 / (MAX_STEPS_PER_PERIOD * dt_max_s):.3g} Hz")
    return n


class _PeriodMap:
    """Φ(y) = state after one period from t = 0, with the kernel."""

    def __init__(self, params: Params, dt_s: float, wave, n_steps: int) -> None:
        self.integ = FixedStepDP5(params, dt_s)
        self.wave = wave
        self.n = n_steps

    def __call__(self, y: np.ndarray) -> np.ndarray:
        self.integ.reset(k0=0, y0=y)
        res = self.integ.advance_waveform(self.wave, self.n)
        if res.failure is not None:
            raise FlowError(str(res.failure))
        return self.integ.y


def _nan_row(freq_hz, offset_V, amplitude_V, dt_s, n_T) -> dict:
    row = {k: math.nan for k in METRIC_KEYS}
    row.update(freq_hz=freq_hz, floquet_abs=[], verdict="not_converged", settle_cycles=None,
               settle_time_s=None, settle_extrapolated=False, newton_iterations=0, dt_s=dt_s,
               steps_per_period=n_T, offset_V=offset_V, amplitude_V=amplitude_V)
    return row


def analyse_frequency(params: Params, freq_hz: float, *, offset_V: float = 2000.0,
                      amplitude_V: float = 2000.0, dt_max_s: float, transient_cycles: int = 2,
                      settle_rel_tol: float = 1e-2, settle_budget_steps: int = 20_000_000,
                      newton_tol: float = 1e-11, keep_traces: bool = True) -> FrequencyResult:
    """Periodic orbit, Floquet multipliers, settle time and metrics at one frequency.

    Parameters
    ----------
    params : Params
    freq_hz : float
        Excitation frequency f (Hz).
    offset_V, amplitude_V : float
        U(t) = offset + amplitude·sin(2πft).
    dt_max_s : float
        Largest step allowed (the preset's recommended dt); the step used is T/n_T.
    transient_cycles : int
        Cycles from rest before shooting starts from the last one (≥ 1).
    settle_rel_tol : float
        Settle tolerance relative to the orbit's `amplitude_pp`.
    settle_budget_steps : int
        Most steps spent on the run from rest; beyond, the settle time is extrapolated.
    newton_tol : float
        Shooting tolerance on the weighted residual (same weights as d_n).
    keep_traces : bool
        Keep the decimated response from rest (for the plots).

    Raises
    ------
    ValueError
        Bad arguments, or a step beyond the stability bound (:class:`StepSizeError`).
    """
    if transient_cycles < 1:
        raise ValueError(f"`transient_cycles` must be >= 1, got {transient_cycles!r}")
    if not (settle_rel_tol > 0):
        raise ValueError(f"`settle_rel_tol` must be > 0, got {settle_rel_tol!r}")
    wave = sine_waveform(freq_hz, offset_V, amplitude_V)
    T = 1.0 / freq_hz
    n_T = steps_per_period(freq_hz, dt_max_s)
    dt = T / n_T
    check_dt(params, dt, wave.max_abs_V)
    weights = np.array([1.0, 1.0 / (2.0 * math.pi * freq_hz), 1.0, 1.0, 1.0])
    y_rest = initial_state(params)

    # 1. the first cycles from rest
    rest = FixedStepDP5(params, dt)
    s1 = n_T // PLOT_SAMPLES_FIRST
    r1 = rest.advance_waveform(wave, transient_cycles * n_T, stride=s1)
    rest_y = [y_rest[None, :], r1.samples_y]
    rest_k = [np.array([0]), r1.sample_steps]
    rest_u = [np.array([wave(0.0)]), r1.samples_u]
    section = [y_rest] + [r1.samples_y[(c + 1) * PLOT_SAMPLES_FIRST - 1]
                          for c in range(r1.n_done // n_T)]
    if r1.failure is not None:
        row = _nan_row(freq_hz, offset_V, amplitude_V, dt, n_T)
        return FrequencyResult(row, np.array([], complex), np.zeros(0), np.zeros(0),
                               np.zeros((0, 5)), np.concatenate(rest_k) * dt,
                               np.concatenate(rest_u), np.concatenate(rest_y), np.zeros(0),
                               math.nan, message=f"the run from rest failed: {r1.failure}",
                               extra={"failure": r1.failure.status})

    s2 = n_T // PLOT_SAMPLES_LATER
    block = max(1, 2_000_000 // n_T)
    max_cycles = max(len(section) - 1, settle_budget_steps // n_T)
    stopped = [False]

    def run_on(cycles: int) -> None:
        """Continue the run from rest by `cycles` periods (section points and traces)."""
        r2 = rest.advance_waveform(wave, cycles * n_T, stride=s2)
        if keep_traces:
            rest_y.append(r2.samples_y)
            rest_k.append(r2.sample_steps)
            rest_u.append(r2.samples_u)
        done = r2.n_done // n_T
        section.extend(r2.samples_y[PLOT_SAMPLES_LATER - 1::PLOT_SAMPLES_LATER][:done])
        stopped[0] = r2.failure is not None

    # 2. shooting from the last cycle
    pmap = _PeriodMap(params, dt, wave, n_T)
    orbit = shoot(pmap, section[-2], phi_guess=section[-1], weights=weights, tol=newton_tol)
    if not orbit.converged and max_cycles > len(section) - 1:
        # a poor first guess (e.g. a snap-through transient): run on from rest, retry from there
        run_on(max_cycles - (len(section) - 1))
        if not stopped[0] and len(section) >= 2:
            retry = shoot(pmap, section[-2], phi_guess=section[-1], weights=weights,
                          tol=newton_tol)
            if retry.converged or not (retry.residual >= orbit.residual):
                orbit = retry
    row = _nan_row(freq_hz, offset_V, amplitude_V, dt, n_T)
    row.update(floquet_abs=[float(abs(m)) for m in orbit.multipliers], verdict=orbit.verdict,
               residual=orbit.residual, newton_iterations=orbit.iterations)
    if not orbit.converged:
        return FrequencyResult(row, orbit.multipliers, np.zeros(0), np.zeros(0), np.zeros((0, 5)),
                               np.concatenate(rest_k) * dt, np.concatenate(rest_u),
                               np.concatenate(rest_y), np.zeros(0), math.nan,
                               message=orbit.message)

    # 4. one period of the orbit
    integ = FixedStepDP5(params, dt, y0=orbit.y0)
    s = n_T // SAMPLES_PER_PERIOD
    ro = integ.advance_waveform(wave, n_T, stride=s)
    oy = np.vstack([orbit.y0[None, :], ro.samples_y[:-1]])
    ou = np.concatenate([[wave(0.0)], ro.samples_u[:-1]])
    ot = np.arange(SAMPLES_PER_PERIOD) * (s * dt)
    lam = oy[:, 0]
    amp = metrics.peak_to_peak(lam)
    row.update(amplitude_pp=amp, mean_lambda=float(lam.mean()),
               xi1_pp=metrics.peak_to_peak(oy[:, 2]), xi2_pp=metrics.peak_to_peak(oy[:, 3]),
               xi3_pp=metrics.peak_to_peak(oy[:, 4]))
    if amplitude_V != 0.0:
        row.update(phase_lag_deg=metrics.phase_lag_deg(ou, lam),
                   loop_area_V=metrics.loop_area(ou, lam),
                   loop_width_mid=metrics.loop_width_at(ou, lam, offset_V))

    # 3. settle time on the Poincaré section, continuing the run from rest
    tol = settle_rel_tol * amp if amp > 0 else 1e-12
    def dist_to_orbit(x):
        return float(np.max(weights * np.abs(x - orbit.y0)))

    while (dist_to_orbit(section[-1]) > tol and len(section) - 1 < max_cycles
           and not stopped[0]):
        run_on(min(block, max_cycles - (len(section) - 1)))
    dist = [dist_to_orbit(x) for x in section]
    d = np.array(dist)
    above = np.nonzero(d > tol)[0]
    mu_max = orbit.max_abs_multiplier
    extrapolated = False
    if above.size == 0:
        n_settle = 0
    elif above[-1] < d.size - 1:
        n_settle = int(above[-1] + 1)
    elif orbit.verdict == VERDICT_STABLE and 0.0 < mu_max < 1.0:
        N = d.size - 1
        n_settle = N + max(1, math.ceil(math.log(tol / d[-1]) / math.log(mu_max)))
        extrapolated = True
    else:
        n_settle = None
    row.update(settle_cycles=n_settle,
               settle_time_s=None if n_settle is None else n_settle * T,
               settle_extrapolated=extrapolated)
    return FrequencyResult(row, orbit.multipliers, ot, ou, oy,
                           np.concatenate(rest_k) * dt, np.concatenate(rest_u),
                           np.concatenate(rest_y), d, tol, message=orbit.message,
                           extra={"flow_evals": orbit.flow_evals,
                                  "breakdown_margin_max": float(np.max(
                                      breakdown_margin(lam, ou, params)))})


def _case(args):
    params, f, kw = args
    return analyse_frequency(params, f, **kw)


def sweep(params: Params, freqs_hz: Sequence[float], *, dt_max_s: float, workers: int | None = None,
          **kwargs) -> list[FrequencyResult]:
    """:func:`analyse_frequency` for each frequency, in a process pool when `workers` > 1.

    `workers` defaults to the number of CPUs; results come back in the order of `freqs_hz`.
    """
    freqs = [float(f) for f in freqs_hz]
    if not freqs:
        raise ValueError("`freqs_hz` must not be empty")
    for f in freqs:
        steps_per_period(f, dt_max_s)  # validates f early, before any worker starts
    kwargs["dt_max_s"] = dt_max_s
    n_workers = min(len(freqs), workers or os.cpu_count() or 1)
    jobs = [(params, f, kwargs) for f in freqs]
    if n_workers <= 1:
        return [_case(j) for j in jobs]
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    # longest jobs (lowest frequencies: most steps per period) first, for load balance
    order = sorted(range(len(freqs)), key=lambda i: freqs[i])
    with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn")) as pool:
        futs = {i: pool.submit(_case, jobs[i]) for i in order}
        return [futs[i].result() for i in range(len(freqs))]
