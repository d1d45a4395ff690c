"""Kernel benchmark: µs per step and real-time factor, measured side by side.

Variants, on the same problem (the paper's 0.1 Hz sine from rest):

* the numba kernel, the whole batch of steps inside one compiled call;
* the same kernel source run as plain Python (the no-numba fallback);
* ``scipy.integrate.solve_ivp`` RK45 at rtol 1e-8, atol 1e-10 (what a user would pick);
* optionally a plain C loop with the same operations in the same order, compiled
  with ``cc -O3`` (on by default when a C compiler exists; ``--no-c`` skips it), the
  compiled limit.

Each repeat runs every variant once (round robin), and each ratio is the median of
the per-repeat ratios against the numba run of the same repeat, so the figures
survive a noisy machine. Nothing is asserted: this prints figures.
"""
from __future__ import annotations

import ctypes
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from .config import resolve
from .integrate import FixedStepDP5, numba_available
from .model import initial_state, pack, rhs
from .signals import parse_waveform
from .tableau import DORMAND_PRINCE

SPEC = "sine:offset=2000,amplitude=2000,freq=0.1"

# The kernel's sine-waveform path transcribed to C, operation for operation (no FMA:
# plain x86-64 has none, and -O3 without -ffast-math keeps IEEE order). It is the generic
# loop (stages in arrays, the tableau read in the loops); the numba kernel runs the same
# operations unrolled on scalars (kernel._run7), so "numba / C" can be below 1.
C_SOURCE = r"""
#include <math.h>
static const double TWO_PI = 6.283185307179586;
static inline double wave(const double *W, double t) { return W[0] + W[1] * sin(TWO_PI * W[2] * t + W[3]); }
static inline double rhs5(double lam, double v, double x1, double x2, double x3, double u,
                          const double *P, double *o) {
    double il = 1.0 / lam, l2 = lam * lam, il2 = il * il, lm4 = il2 * il2, lm5 = lm4 * il;
    double i_ja = 1.0 / P[4], i_jb = 1.0 / P[8], i_m = 1.0 / P[0];
    double d_a = 1.0 - (2.0 * l2 + lm4 - 3.0) * i_ja;
    double spring_a = P[3] * (lam - lm5) / d_a;
    double i_1 = 1.0 / x1, i2_1 = i_1 * i_1, x2_1 = x1 * x1, x4_1 = x2_1 * x2_1;
    double d_1 = 1.0 - (2.0 * l2 * i2_1 + lm4 * x4_1 - 3.0) * i_jb, id_1 = 1.0 / d_1;
    double s_1 = P[5] * (lam * i2_1 - lm5 * x4_1) * id_1;
    double r_1 = P[10] * (l2 * i2_1 * i_1 - lm4 * x2_1 * x1) * id_1;
    double i_2 = 1.0 / x2, i2_2 = i_2 * i_2, x2_2 = x2 * x2, x4_2 = x2_2 * x2_2;
    double d_2 = 1.0 - (2.0 * l2 * i2_2 + lm4 * x4_2 - 3.0) * i_jb, id_2 = 1.0 / d_2;
    double s_2 = P[6] * (lam * i2_2 - lm5 * x4_2) * id_2;
    double r_2 = P[11] * (l2 * i2_2 * i_2 - lm4 * x2_2 * x2) * id_2;
    double i_3 = 1.0 / x3, i2_3 = i_3 * i_3, x2_3 = x3 * x3, x4_3 = x2_3 * x2_3;
    double d_3 = 1.0 - (2.0 * l2 * i2_3 + lm4 * x4_3 - 3.0) * i_jb, id_3 = 1.0 / d_3;
    double s_3 = P[7] * (lam * i2_3 - lm5 * x4_3) * id_3;
    double r_3 = P[12] * (l2 * i2_3 * i_3 - lm4 * x2_3 * x3) * id_3;
    double electro = P[2] * u * u * l2 * lam;
    o[0] = v;
    o[1] = (electro - P[1] * v - spring_a - ((s_1 + s_2) + s_3) + P[9]) * i_m;
    o[2] = r_1; o[3] = r_2; o[4] = r_3;
    double dmin = d_a;
    if (d_1 < dmin) dmin = d_1;
    if (d_2 < dmin) dmin = d_2;
    if (d_3 < dmin) dmin = d_3;
    return dmin;
}
long run_sine(double *state, long k0, long n, double dt, const double *P, const double *A,
              const double *B, const double *C, const double *E, const double *W, double *mon) {
    double y[5], K[35], Y[10], g[5];
    for (int j = 0; j < 5; j++) { y[j] = state[j]; K[j] = state[5 + j]; }
    double uf = state[10], t_memo = NAN, u_memo = 0.0;
    long done = 0;
    for (long i = 0; i < n; i++) {
        long k = k0 + i;
        double tk = k * dt, t1 = (k + 1) * dt, u1, us;
        if (tk == t_memo) u1 = u_memo; else { u1 = wave(W, tk); t_memo = tk; u_memo = u1; }
        if (!(u1 == uf)) {
            if (!(rhs5(y[0], y[1], y[2], y[3], y[4], u1, P, g) > 0.0)) return -done - 1;
            for (int j = 0; j < 5; j++) K[j] = g[j];
            uf = u1;
        }
        us = u1;
        for (int s = 1; s < 7; s++) {
            for (int j = 0; j < 5; j++) {
                double acc = 0.0;
                for (int r = 0; r < s; r++) acc += A[s * 7 + r] * K[r * 5 + j];
                Y[j] = acc;
            }
            double c = C[s], ts = (c == 1.0) ? t1 : ((c == 0.0) ? tk : tk + c * dt);
            if (ts == t_memo) us = u_memo; else { us = wave(W, ts); t_memo = ts; u_memo = us; }
            double dmin = rhs5(y[0] + dt * Y[0], y[1] + dt * Y[1], y[2] + dt * Y[2],
                               y[3] + dt * Y[3], y[4] + dt * Y[4], us, P, g);
            if (!(dmin > 0.0)) return -done - 1;
            if (dmin < mon[1]) mon[1] = dmin;
            for (int j = 0; j < 5; j++) K[s * 5 + j] = g[j];
        }
        for (int j = 0; j < 5; j++) {
            double acc = 0.0, err = 0.0;
            for (int r = 0; r < 7; r++) { acc += B[r] * K[r * 5 + j]; err += E[r] * K[r * 5 + j]; }
            Y[j] = acc; Y[5 + j] = dt * err;
        }
        double est = 0.0;
        for (int j = 0; j < 5; j++) {
            double nj = y[j] + dt * Y[j], sc = fabs(nj) > 1.0 ? fabs(nj) : 1.0, e = fabs(Y[5 + j]) / sc;
            if (e > est) est = e;
            y[j] = nj;
        }
        if (est > mon[0]) mon[0] = est;
        for (int j = 0; j < 5; j++) K[j] = K[30 + j];
        uf = us;
        done++;
    }
    for (int j = 0; j < 5; j++) { state[j] = y[j]; state[5 + j] = K[j]; }
    state[10] = uf;
    return done;
}
"""


def build_c_kernel():
    """Compile :data:`C_SOURCE` with ``cc -O3`` into a temporary shared library; None if no compiler."""
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        return None
    tmp = tempfile.mkdtemp(prefix="dea_twin_bench_")
    try:   # the loaded library stays mapped after its file is gone: leave nothing in /tmp
        src, lib = os.path.join(tmp, "k.c"), os.path.join(tmp, "k.so")
        with open(src, "w") as f:
            f.write(C_SOURCE)
        r = subprocess.run([cc, "-O3", "-fPIC", "-shared", "-o", lib, src, "-lm"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            print(f"C build failed: {r.stderr.strip()}", file=sys.stderr)
            return None
        so = ctypes.CDLL(lib)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    dp = ctypes.POINTER(ctypes.c_double)
    so.run_sine.argtypes = [dp, ctypes.c_long, ctypes.c_long, ctypes.c_double] + [dp] * 7
    so.run_sine.restype = ctypes.c_long
    return so


def _ptr(a: np.ndarray):
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def measure(params, dt_s: float, n_numba: int, n_python: int, sim_ivp_s: float, repeats: int,
            with_c: bool) -> dict:
    w = parse_waveform(SPEC)
    variants: dict[str, list[float]] = {"numba": [], "python": [], "solve_ivp_rk45": []}
    c_lib = build_c_kernel() if with_c else None
    if c_lib is not None:
        variants["c_O3"] = []
    nb = FixedStepDP5(params, dt_s, backend="numba" if numba_available() else "python")
    # the C loop is the plain fixed-step method: compare its bits with an unrefined run
    nb_plain = FixedStepDP5(params, dt_s, backend=nb.backend, refine_factor=1)
    nb.advance_waveform(w, 10)  # compile / load the cache outside the timings
    py = FixedStepDP5(params, dt_s, backend="python")
    A, B, C, E = DORMAND_PRINCE.arrays()
    P = pack(params)
    identical = None
    from scipy.integrate import solve_ivp
    for _ in range(repeats):
        nb.reset(k0=0)
        t = time.perf_counter()
        nb.advance_waveform(w, n_numba)
        variants["numba"].append((time.perf_counter() - t) / n_numba)
        py.reset(k0=0)
        t = time.perf_counter()
        py.advance_waveform(w, n_python)
        variants["python"].append((time.perf_counter() - t) / n_python)
        t = time.perf_counter()
        sol = solve_ivp(lambda tt, y: rhs(tt, y, w(tt), P), (0.0, sim_ivp_s), initial_state(params),
                        method="RK45", rtol=1e-8, atol=1e-10)
        # cost per *simulated* dt, so the µs/step column compares like with like
        variants["solve_ivp_rk45"].append((time.perf_counter() - t) / (sim_ivp_s / dt_s))
        if c_lib is not None:
            state = np.concatenate([initial_state(params), np.zeros(5), [np.nan]])
            mon = np.array([0.0, np.inf])
            t = time.perf_counter()
            c_lib.run_sine(_ptr(state), 0, n_numba, dt_s, _ptr(P), _ptr(A), _ptr(B), _ptr(C),
                           _ptr(E), _ptr(w.wp), _ptr(mon))
            variants["c_O3"].append((time.perf_counter() - t) / n_numba)
            nb_plain.reset(k0=0)
            nb_plain.advance_waveform(w, n_numba)
            identical = bool(np.array_equal(state[:5], nb_plain.y))
    base = variants["numba"]
    out = {"dt_s": dt_s, "repeats": repeats, "numba_available": numba_available(),
           "solve_ivp_steps_per_sim_s": int(sol.t.size / sim_ivp_s), "variants": {}}
    for name, vals in variants.items():
        ratios = [v / b for v, b in zip(vals, base)]
        us = statistics.median(vals) * 1e6
        out["variants"][name] = {"us_per_step": us, "rtf": dt_s / (us * 1e-6),
                                 "ratio_to_numba": statistics.median(ratios)}
    if c_lib is not None:
        out["c_bit_identical_to_numba"] = identical
    return out


def main(args) -> int:
    rp = resolve(args.preset, args.params_file)
    dt = rp.recommended_dt_s
    n_numba = max(1000, int(round(args.sim_seconds / dt)))
    n_python = max(500, n_numba // 100)
    res = measure(rp.params, dt, n_numba, n_python, sim_ivp_s=min(1.0, args.sim_seconds),
                  repeats=args.repeats, with_c=getattr(args, "with_c", True))
    res["preset"] = rp.preset
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"kernel benchmark, preset {rp.preset}, dt = {dt:g} s, paper's 0.1 Hz sine, "
          f"median of {args.repeats} round-robin repeats")
    print(f"{'variant':18s} {'us/step':>10s} {'x real time':>12s} {'time / numba':>13s}")
    for name, v in res["variants"].items():
        print(f"{name:18s} {v['us_per_step']:10.3f} {v['rtf']:12.1f} {v['ratio_to_numba']:13.2f}")
    print(f"(solve_ivp RK45 rtol 1e-8 takes ~{res['solve_ivp_steps_per_sim_s']} adaptive steps "
          "per simulated second; its µs/step is wall time per simulated dt)")
    if "c_O3" in res["variants"]:
        print(f"numba / C -O3: {1 / res['variants']['c_O3']['ratio_to_numba']:.2f}x;  C result "
              f"bit-identical to numba (both without sub-step refinement): "
              f"{res['c_bit_identical_to_numba']}")
    return 0
