"""Benchmark: the seven-frequency sweep by shooting vs a naive settle-and-measure with solve_ivp.

Shooting side: :func:`dea_twin.analysis.sweep.sweep` (periodic orbit by Newton shooting,
Floquet multipliers by central differences, settle time measured on the Poincaré
section, metrics), all with the fixed-step numba kernel, in one process
(``--workers 1``, the default here, for a like-for-like ratio).

Naive side: for each frequency, ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-8,
atol 1e-10) from rest over the settle time the sweep found plus one period,
then the metrics of the last period. It gets no Floquet multipliers at all.
Integrating that whole horizon takes long (thousands of cycles at 10 Hz), so by
default each frequency is integrated over a shorter span from rest
(``--naive-span`` seconds, at least one period where that is affordable) and
its wall time is scaled linearly to the full horizon; the output says
``extrapolated`` for every such row. ``--naive-full`` integrates the full horizons.

Both sides run in the same process, one after the other; the ratio is
naive / shooting wall time.

    /work/venv/bin/python bench/bench_sweep.py [--preset vhb4910] [--freqs ...]
"""
from __future__ import annotations

import argparse
import math
import sys
import time



def naive_wall(params, f, horizon_s, span_s, offset, amplitude, full):
    from scipy.integrate import solve_ivp
    from dea_twin.model import initial_state, pack, rhs
    P = pack(params)
    w = 2 * math.pi * f

    def fun(t, y):
        return rhs(t, y, offset + amplitude * math.sin(w * t), P)

    run_s = horizon_s if full else min(horizon_s, span_s)
    t0 = time.perf_counter()
    sol = solve_ivp(fun, (0.0, run_s), initial_state(params), method="RK45", rtol=1e-8,
                    atol=1e-10)
    wall = time.perf_counter() - t0
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed at {f} Hz: {sol.message}")
    return wall * horizon_s / run_s, run_s < horizon_s, sol.nfev


def main(argv=None) -> int:
    from dea_twin.analysis.sweep import PAPER_FREQS_HZ, sweep
    from dea_twin.config import load_preset
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="vhb4910")
    ap.add_argument("--freqs", default=",".join(f"{f:g}" for f in PAPER_FREQS_HZ))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--naive-span", type=float, default=5.0,
                    help="simulated seconds of the naive run per frequency (default 5)")
    ap.add_argument("--naive-full", action="store_true", help="no extrapolation (slow)")
    args = ap.parse_args(argv)
    rp = load_preset(args.preset)
    freqs = [float(x) for x in args.freqs.split(",")]
    offset = amplitude = 2000.0

    # warm-up: numba kernel (cached) and the RHS used by the naive side
    sweep(rp.params, [10.0], dt_max_s=rp.recommended_dt_s, workers=1, settle_budget_steps=0)

    t0 = time.perf_counter()
    results = sweep(rp.params, freqs, dt_max_s=rp.recommended_dt_s, workers=args.workers,
                    offset_V=offset, amplitude_V=amplitude)
    shoot_wall = time.perf_counter() - t0

    print(f"preset {args.preset}, U = {offset:g} + {amplitude:g} sin(2πft) V, "
          f"{len(freqs)} frequencies")
    print(f"{'f (Hz)':>8} {'settle (s)':>11} {'horizon (s)':>12} {'naive wall (s)':>15}  note")
    naive_total = 0.0
    any_extrap = False
    for r in results:
        row = r.row
        T = 1.0 / row["freq_hz"]
        settle = row["settle_time_s"] if row["settle_time_s"] is not None else math.nan
        horizon = (settle if math.isfinite(settle) else 0.0) + T
        span = max(args.naive_span, min(T, 4 * args.naive_span))
        wall, extrap, nfev = naive_wall(rp.params, row["freq_hz"], horizon, span, offset,
                                        amplitude, args.naive_full)
        any_extrap |= extrap
        naive_total += wall
        note = (f"extrapolated from {min(horizon, span):g} s simulated" if extrap
                else "integrated in full")
        if row["settle_extrapolated"]:
            note += "; settle time itself extrapolated from the slowest multiplier"
        print(f"{row['freq_hz']:>8g} {settle:>11.4g} {horizon:>12.4g} {wall:>15.2f}  {note}")
    print(f"shooting sweep (orbits + Floquet multipliers + settle + metrics), "
          f"{args.workers} process(es): {shoot_wall:.2f} s")
    print(f"naive solve_ivp settle-and-measure (no multipliers): {naive_total:.2f} s"
          + (" (EXTRAPOLATED, see notes above)" if any_extrap else ""))
    print(f"ratio naive / shooting = {naive_total / shoot_wall:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
