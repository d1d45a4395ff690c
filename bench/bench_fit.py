"""Benchmark: `dea-twin fit` on 8 tensile files of ~400 samples with 9 free parameters, and on
an actuator run (``--actuator-s``, default 120 s at 200 Hz) with five free parameters.

Fit side: :func:`dea_twin.calibration.fit.fit` with the compiled uniaxial forward
model (fixed-step Dormand–Prince in numba, sub-steps from the local stiffness),
from ``--starts`` starts, on synthetic data of a known material plus noise.

Baseline: the same least-squares problem with a plain scipy forward model: one
``solve_ivp`` call per file (LSODA, rtol 1e-8, atol 1e-10, λ(t) interpolated
linearly, outputs at the samples). Per forward evaluation (all 8 files) both are
timed in the same process, round-robin; the baseline's fit time is the numba
fit's evaluation count times its per-evaluation time (``extrapolated``), or a
real fit with ``--scipy-fit`` (one start; slow).

Actuator side: one synthetic run of the twin (U = 2000 + 2000·sin(2π·0.2 t) V, sampled at
200 Hz, noise 2e-4 in λ) fitted for electrostatic_factor, eta_alpha_Ns_m and tau_beta_s[0..2]
(or ``--actuator-free default``: the 11 unknowns `dea-twin fit` frees for an actuator run)
from the preset, with the Jacobian's actuator rows by forward differences (``jac="fd"``: one
perturbed run per free parameter, the columns on one thread per CPU) and by forward
sensitivities (``jac="sensitivity"``: the run and its derivatives in one pass), in the same
process; it prints which of the two ``jac="auto"`` (the default) takes. Both solve the same least-squares problem; the fitted values must agree
to a small fraction of their standard errors (the Jacobians differ by the forward difference's
truncation error, so the solver's path differs in the last digits), and the sensitivity
Jacobian at the optimum is compared with the difference quotient. Then one Jacobian of a
``--jacobian-s`` run (20 s) is timed both ways for 5 and 11 free parameters on 1 and 2 threads.
Last, the whole fit of that run from ``--surrogate-starts`` starts (4, the default of
`dea-twin fit`), as `fit` runs it (each start first on the surrogate of
``fit.SURROGATE_INERTIA``) against every iteration on the exact model (``surrogate=1``), in
the same process: times, ratio and how far apart the fitted values are.

    .venv/bin/python bench/bench_fit.py [--starts 4] [--repeats 3] [--scipy-fit]
                                        [--actuator-s 120] [--actuator-starts 1] [--skip-tensile]
                                        [--actuator-free five|default] [--jacobian-s 20]
                                        [--surrogate-starts 4]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from dea_twin.calibration import fit as F
from dea_twin.calibration import tensile as T
from dea_twin.calibration.data import Dataset
from dea_twin.config import load_preset

SPECS = [
    "cycle:max=2,rate=0.01,dt=0.5", "cycle:max=3,rate=0.01,dt=1", "cycle:max=3,rate=0.03,dt=0.33",
    "cycle:max=3,rate=0.05,dt=0.2", "cycle:max=4,rate=0.05,dt=0.3", "cycle:max=2.5,rate=0.02,dt=0.4",
    "relax:to=2,rate=0.5,hold=200,dt=0.5", "relax:to=3,rate=0.5,hold=200,dt=0.5",
]
NOISE_PA = 200.0
#: the law of the published tensile figures (one law: `fit --law auto` fits two)
LAW = "film"


def make_data(truth, seed=0):
    rng = np.random.default_rng(seed)
    sets = []
    for spec in SPECS:
        t, lam = T.parse_history(spec)
        s = T.simulate_tensile(truth, t, lam, law=LAW).stress_Pa + rng.normal(0, NOISE_PA, t.size)
        sets.append(Dataset(spec, "tensile", t, lam, s, "kPa", 1e3))
    return sets


def plain_forward(params, d, law):
    """One solve_ivp call over the whole file: the forward model a first attempt would use."""
    from scipy.integrate import solve_ivp
    k = T.LAWS[law]
    H = params.thickness_m
    mu_b = np.array(params.mu_beta_Pa)
    c = 4.0 * H * mu_b / np.array(params.eta_beta_Ns_m)
    Jb = params.J_beta
    t, lam_d = d.t_s, d.drive

    def f(tt, x):
        lt = np.interp(tt, t, lam_d)
        r = lt / x
        dd = 1.0 - (r ** 2 + 2.0 / r - 3.0) / Jb
        return c * (lt ** 2 / x - x ** 2 / lt) / (x ** k * dd)

    sol = solve_ivp(f, (t[0], t[-1]), np.full(3, lam_d[0]), method="LSODA", t_eval=t,
                    rtol=1e-8, atol=1e-10)
    if not sol.success:
        raise ValueError(sol.message)
    xs = sol.y.T
    L = lam_d[:, None]
    r = L / xs
    d_b = 1.0 - (r ** 2 + 2.0 / r - 3.0) / Jb
    ldot = T._rates_at_samples(t, lam_d)
    return (T.equilibrium_stress(params, lam_d)
            + np.sum(mu_b * (L / xs ** 2 - xs / L ** 2) / d_b, axis=1)
            + params.eta_alpha_Ns_m / (4.0 * H) * lam_d ** k / lam_d ** 2 * ldot)


class ScipyProblem(F.Problem):
    """The same problem with the plain solve_ivp forward model."""

    def predict(self, p, grid=None, datasets=None):
        sets = self.datasets if datasets is None else datasets
        return [plain_forward(p, d, self.law) for d in sets], [None] * len(sets)


def _sine_run(seconds: float):
    from dea_twin.signals import parse_waveform
    from dea_twin.simulate import simulate
    base = load_preset("vhb4910").params
    truth = base.replace(electrostatic_factor=1.3, eta_alpha_Ns_m=2.0,
                         tau_beta_s=[1.2, 6.56, 61.25])
    tr = simulate(truth, parse_waveform("sine:offset=2000,amplitude=2000,freq=0.2"), seconds,
                  1e-4, 0.005)
    lam = tr.y[:, 0] + np.random.default_rng(5).normal(0.0, 2e-4, tr.t_s.size)
    return base, Dataset("actuator.csv", "actuator", tr.t_s, tr.u_V, lam, "–", 1.0)


def jacobian_bench(seconds: float, repeats: int = 3) -> None:
    """One Jacobian both ways, per number of free parameters and threads (best of `repeats`,
    each at a point whose residuals the solver has just had)."""
    base, ds = _sine_run(seconds)
    print(f"one Jacobian of a {seconds:g} s run at 200 Hz ({int(round(seconds / 1e-4))} steps of "
          f"1e-4 s), near the preset, best of {repeats}: fd / sensitivity")
    for label, names in (("5 free", ["electrostatic_factor", "eta_alpha_Ns_m", "tau_beta_s"]),
                         ("11 free (the default)", F.default_free([ds]))):
        free = F.make_free(names, base, [ds])
        for threads in (1, 2):
            best = {}
            for mode in ("fd", "sensitivity"):
                prob = F.Problem(base, [ds], free, threads=threads, jac=mode)
                z = prob.z_of(base)
                prob.jacobian(z)
                times = []
                for k in range(repeats):
                    zz = z + 1e-3 * (k + 1)
                    prob.residuals(zz)
                    t0 = time.perf_counter()
                    prob.jacobian(zz)
                    times.append(time.perf_counter() - t0)
                best[mode] = min(times)
            print(f"  {label:22s} {threads} thread(s): {best['fd']:6.3f} s / "
                  f"{best['sensitivity']:6.3f} s   ratio {best['fd'] / best['sensitivity']:.2f}x")


def actuator_bench(seconds: float, n_starts: int, free_names: str = "five") -> None:
    """Old vs new actuator fit on the same data, in the same process."""
    base, ds = _sine_run(seconds)
    names = (["electrostatic_factor", "eta_alpha_Ns_m", "tau_beta_s"] if free_names == "five"
             else F.default_free([ds]))     # "default": what `dea-twin fit RUN.csv` frees
    free = F.make_free(names, base, [ds])
    print(f"actuator run: {seconds:g} s at 200 Hz ({ds.n} samples, {int(round(seconds / 1e-4))} "
          f"steps of 1e-4 s per model run), {len(free)} free parameters, {n_starts} start(s)")
    F.warm_actuator_kernels(base)                       # compile / load the kernels
    print(f"  (jac=\"auto\", the default, takes {F.Problem(base, [ds], free).jacobian_mode()} "
          f"here: {len(free)} free parameters, {F.Problem(base, [ds], free)._pool_threads()} "
          "thread(s))")
    out = {}
    for mode in ("fd", "sensitivity"):
        prob = F.Problem(base, [ds], free, jac=mode)
        t0 = time.perf_counter()
        res = F.fit(prob, n_starts=n_starts, outlier_sigma=0)
        wall = time.perf_counter() - t0
        out[mode] = (res, wall)
        print(f"  fit (jac={mode:11s}): {wall:7.1f} s, {res.problem.n_runs} model passes, "
              f"{res.nfev} function + {res.njev} Jacobian evaluations, residual scale "
              f"{res.residual_scale:.4f}")
    (r1, w1), (r2, w2) = out["fd"], out["sensitivity"]
    ok = np.isfinite(r2.stderr_log) & (r2.stderr_log > 0)
    dev = np.abs(r2.z - r1.z)[ok] / r2.stderr_log[ok]
    print(f"  ratio fd/sensitivity {w1 / w2:.2f}x; |Δ fitted| / σ at most "
          f"{np.max(dev) if dev.size else float('nan'):.1e} ({int(ok.sum())} identified): "
          + ", ".join(f"{l} {v:.6g} ± {e:.2g}" for l, v, e in zip(r2.labels, r2.values, r2.stderr)))
    prob = F.Problem(base, [ds], free, jac="fd")
    J_fd = prob.jacobian(r2.z)
    J_s = F.Problem(base, [ds], free, jac="sensitivity").jacobian(r2.z)
    col = np.max(np.abs(J_s), axis=0)
    print("  Jacobian at the optimum, max |J_sens − J_fd| / max |J_sens| per column: "
          + ", ".join(f"{l} {e:.1e}" for l, e in zip(r2.labels,
                                                      np.max(np.abs(J_s - J_fd), axis=0) / col)))
    if seconds < 120:
        scale = 120.0 / seconds
        print(f"  a 120 s run is {scale:.0f}x longer: about {w1 * scale:.0f} s fd, "
              f"{w2 * scale:.0f} s sensitivity per {n_starts} start(s) (extrapolated)")


def surrogate_bench(seconds: float, n_starts: int) -> None:
    """The default fit (starts begun on the surrogate) against the exact model alone."""
    base, ds = _sine_run(seconds)
    free = F.make_free(["electrostatic_factor", "eta_alpha_Ns_m", "tau_beta_s"], base, [ds])
    F.warm_actuator_kernels(base)
    k = F.Problem(base, [ds], free).surrogate_factor()
    print(f"fit of the {seconds:g} s run, {len(free)} free parameters, {n_starts} starts "
          f"(jac=\"auto\", the threads of `fit`): starts begun on the surrogate (k = {k}) / "
          "exact model only")
    out = {}
    for label, sur in (("surrogate", F.SURROGATE_INERTIA), ("exact only", 1)):
        t0 = time.perf_counter()
        res = F.fit(F.Problem(base, [ds], free, surrogate=sur), n_starts=n_starts,
                    outlier_sigma=0)
        out[label] = (res, time.perf_counter() - t0)
        print(f"  {label:10s}: {out[label][1]:7.1f} s, {res.problem.n_runs} model passes, "
              f"exact iterations {res.nfev} function + {res.njev} Jacobian, start costs "
              + ", ".join(f"{s['cost']:.6g}" for s in res.starts))
    (a, wa), (b, wb) = out["surrogate"], out["exact only"]
    ok = np.isfinite(b.stderr_log) & (b.stderr_log > 0)
    print(f"  ratio {wb / wa:.2f}x; |Δ fitted| / σ at most "
          f"{np.max(np.abs(a.z - b.z)[ok] / b.stderr_log[ok]):.1e}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3, help="round-robin repeats per forward model")
    ap.add_argument("--scipy-fit", action="store_true", help="also run the solve_ivp fit (slow)")
    ap.add_argument("--actuator-s", type=float, default=120.0,
                    help="length of the actuator run (s; 0: skip the actuator benchmark)")
    ap.add_argument("--actuator-starts", type=int, default=1)
    ap.add_argument("--actuator-free", choices=("five", "default"), default="five",
                    help="five: e, eta_alpha, tau_beta[0..2]; default: the 11 unknowns that "
                         "`dea-twin fit` frees for an actuator run")
    ap.add_argument("--jacobian-s", type=float, default=20.0,
                    help="run length (s) of the per-Jacobian timings (0: skip them)")
    ap.add_argument("--skip-tensile", action="store_true", help="only the actuator benchmark")
    ap.add_argument("--surrogate-starts", type=int, default=4,
                    help="starts of the surrogate-vs-exact fit of the actuator run (0: skip it)")
    args = ap.parse_args(argv)
    if args.actuator_s > 0:
        actuator_bench(args.actuator_s, args.actuator_starts, args.actuator_free)
    if args.jacobian_s > 0:
        jacobian_bench(args.jacobian_s)
    if args.actuator_s > 0 and args.surrogate_starts > 0:
        surrogate_bench(args.actuator_s, args.surrogate_starts)
    if args.skip_tensile:
        return 0

    base = load_preset("vhb4910").params
    truth = base.replace(tau_beta_s=list(T.twin_tau_s((0.6074, 6.56, 61.25), base.lambda0)),
                         J_alpha=60.0, J_beta=40.0, mu_alpha_Pa=12e3)
    sets = make_data(truth)
    n_samples = sum(d.n for d in sets)
    free = F.make_free(F.default_free(sets), base, sets)
    prob = F.Problem(base, sets, free, law=LAW)
    sprob = ScipyProblem(base, sets, free, law=LAW, sigma=list(prob.sigma))
    z = prob.z_of(truth)
    # Problem.residuals keeps its last result: time the evaluation itself (_residuals)
    prob._residuals(z, None, None)        # compile / load the kernel outside the timings
    t_nb, t_sp = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        prob._residuals(z, None, None)
        t_nb.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        sprob._residuals(z, None, None)
        t_sp.append(time.perf_counter() - t0)
    e_nb, e_sp = statistics.median(t_nb), statistics.median(t_sp)
    r_nb, r_sp = prob.residuals(z), sprob.residuals(z)
    print(f"{len(sets)} tensile files, {n_samples} samples, {len(free)} free parameters")
    print(f"forward model, all files: numba {e_nb * 1e3:8.2f} ms   solve_ivp {e_sp * 1e3:8.1f} ms   "
          f"ratio {e_sp / e_nb:6.0f}x   (max |Δresidual| {np.max(np.abs(r_nb - r_sp)):.2e} σ)")

    t0 = time.perf_counter()
    res = F.fit(prob, n_starts=args.starts)
    wall = time.perf_counter() - t0
    evals = prob.n_runs + (res.problem.n_runs if res.problem is not prob else 0)
    print(f"fit (numba, {args.starts} starts): {wall:6.1f} s, {res.nfev} function + {res.njev} "
          f"Jacobian evaluations = {evals} forward runs, residual scale {res.residual_scale:.3f}; "
          f"{'under' if wall < 60 else 'OVER'} the 60 s goal")
    dev = (res.z - prob.z_of(truth)) / res.stderr_log
    print("  |fit − truth| / σ: " + ", ".join(f"{l} {abs(d):.1f}" for l, d in zip(res.labels, dev)))
    if args.scipy_fit:
        t0 = time.perf_counter()
        sres = F.fit(sprob, n_starts=1, outlier_sigma=0)
        swall = time.perf_counter() - t0
        print(f"fit (solve_ivp, 1 start): {swall:6.1f} s measured; ratio to the numba fit "
              f"{swall / wall * args.starts:.0f}x per start")
        del sres
    else:
        print(f"fit (solve_ivp, same evaluations): {evals * e_sp:8.0f} s extrapolated; ratio "
              f"{evals * e_sp / wall:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
