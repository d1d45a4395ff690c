"""Bank kernel speed: µs per actuator-step for N actuators, against the baseline code and N single twins.

Usage: python bench/bench_bank.py [--sizes 1,10,100,1000] [--threads 1,2] [--repeats 5]
                                  [--actuator-steps 200000] [--batch 20] [--json]

Heterogeneous vhb4910 actuators (moduli, dashpots, relaxation times perturbed),
dt = 1e-4 s, three inputs:

* ``stair``: a 500 Hz command stream, a 1 Hz travelling sine (2000 ± 2000 V, phase
  shifted across the actuators) held for 20 steps at a time: every change is a
  small jump, and the steps after it are refined (8 sub-steps), as in the node;
* ``stair100``: the same sine held for 100 steps (a 100 Hz command stream);
* ``const``: 2000 V held (after a settling run), no refinement: the plain step.

Each variant advances in batches of ``--batch`` steps (one batch per publish
period of a 500 Hz node). Per repeat every (input, N) cell times, round robin,
the bank (:class:`~dea_twin.bank.BankIntegrator`) on each thread count of
``--threads``, the baseline bank (the kernels of 7aecb08, the tree before this
work, loaded from git by ``bench/baseline.py``, driven the way that commit's
BankIntegrator drove them, one thread) and N independent :class:`~dea_twin.integrate.FixedStepDP5` twins fed the
same voltages; ratios are medians of the per-repeat ratios. Every variant's
final states are checked bit for bit once against the single twins of its own
code (the baseline's are its FixedStepDP5: its kernel arithmetic is revision 1,
this tree's 2, so their trajectories differ in the last bits, and the baseline
refines a step after a jump in 8 sub-steps where this tree takes 2, 4 or 8).

The single twin's per-call overhead is timed in the same repeats for the current
and the baseline FixedStepDP5: a 20-step ``advance_held`` call minus 20 steps of
a whole run in one call. Run under ``flock /tmp/dea_cpu.lock`` on a shared
machine. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import numpy as np

import baseline

from dea_twin.bank import BankIntegrator
from dea_twin.config import load_preset
from dea_twin.integrate import FixedStepDP5

DT = 1e-4
HOLDS = {"stair": 20, "stair100": 100, "const": 0}   # steps per command (500 Hz, 100 Hz)
SETTLE = 300     # untimed steps before each timed run
CALL_STEPS = 20  # steps of the per-call overhead calls

old_bank_kernel = baseline.module(baseline.REV, "bank.kernel")
OldFixedStepDP5 = baseline.module(baseline.REV, "integrate").FixedStepDP5


class OldBank:
    """The baseline: a BankIntegrator's arrays stepped by the frozen kernel, the call of
    main 7aecb08's ``BankIntegrator._run`` (no samples recorded)."""

    def __init__(self, params):
        self.b = b = BankIntegrator(params, DT, threads=1)
        N = b.n_actuators
        self.nd = np.zeros(N, dtype=np.int64)

    def advance_held(self, u):
        b = self.b
        u = np.ascontiguousarray(u, dtype=np.float64)
        self.nd[:] = 0
        old_bank_kernel.run_bank(
            b.n_actuators, b.k, u.shape[0], b.dt_s, b._Y, b._F, b._UF, b._ST, b._FK, self.nd,
            b._MON0, b._MON1, b._PT, u, True, b._A, b._B, b._E, b._NS, 0, b._no_y, b._no_u,
            b.refine_factor, b.refine_tol, b._K, b._Z, b._S, b._SE, b._EST, b._BAD, b._Yc,
            b._Uc, b._PTc, b._MON1c, b._BADc, b._R)
        b.k += u.shape[0]

    def get_full_state(self, i):
        return self.b.get_full_state(i)


def perturbed(base, seed):
    r = np.random.default_rng(seed)
    return dataclasses.replace(
        base, mu_alpha_Pa=base.mu_alpha_Pa * r.uniform(0.8, 1.2),
        eta_alpha_Ns_m=base.eta_alpha_Ns_m * r.uniform(0.5, 2.0),
        mu_beta_Pa=tuple(m * r.uniform(0.8, 1.2) for m in base.mu_beta_Pa),
        tau_beta_s=tuple(t * r.uniform(0.5, 2.0) for t in base.tau_beta_s), eta_beta_Ns_m=None)


def inputs(kind: str, n: int, N: int) -> np.ndarray:
    """Held voltages (V), shape (SETTLE + n, N)."""
    k = np.arange(SETTLE + n)
    hold = HOLDS[kind]
    if hold == 0:
        return np.full((k.size, N), 2000.0)
    t_cmd = (k // hold) * hold * DT
    phase = 2.0 * np.pi * np.arange(N) / N
    return 2000.0 + 2000.0 * np.sin(2.0 * np.pi * 1.0 * t_cmd[:, None] - phase[None, :])


def time_bank(params, u, batch, threads=None):
    bank = OldBank(params) if threads == "old" else BankIntegrator(params, DT, threads=threads)
    bank.advance_held(u[:SETTLE])
    t = time.perf_counter()
    for lo in range(SETTLE, u.shape[0], batch):
        bank.advance_held(u[lo:lo + batch])
    return time.perf_counter() - t, bank


def time_singles(params, u, batch, cls=FixedStepDP5):
    twins = [cls(p, DT) for p in params]
    cols = [np.ascontiguousarray(u[:, a]) for a in range(len(params))]
    for tw, c in zip(twins, cols):
        tw.advance_held(c[:SETTLE])
    t = time.perf_counter()
    for lo in range(SETTLE, u.shape[0], batch):
        for tw, c in zip(twins, cols):
            tw.advance_held(c[lo:lo + batch])
    return time.perf_counter() - t, twins


def time_single_whole(p, u):
    tw = FixedStepDP5(p, DT)
    tw.advance_held(u[:SETTLE])
    t = time.perf_counter()
    tw.advance_held(u[SETTLE:])
    return time.perf_counter() - t


def time_single_calls(cls, p, u):
    """Seconds per advance_held call of CALL_STEPS steps (the voltages of `u`)."""
    tw = cls(p, DT)
    tw.advance_held(u[:SETTLE])
    calls = [np.ascontiguousarray(u[lo:lo + CALL_STEPS])
             for lo in range(SETTLE, u.size - CALL_STEPS + 1, CALL_STEPS)]
    t = time.perf_counter()
    for c in calls:
        tw.advance_held(c)
    return (time.perf_counter() - t) / len(calls)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,10,100,1000", help="comma-separated N values")
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts of the bank")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--actuator-steps", type=int, default=200_000,
                    help="actuator-steps per timed run (n = this / N, at least 400)")
    ap.add_argument("--batch", type=int, default=HOLDS["stair"], help="steps per advance_held call")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args(argv)
    sizes = [int(x) for x in a.sizes.split(",")]
    threads = [int(x) for x in a.threads.split(",")]
    variants = [*threads, "old"]
    base = load_preset("vhb4910").params
    cells = {}
    for kind in HOLDS:
        for N in sizes:
            n = max(400, a.actuator_steps // N)
            params = [perturbed(base, i) for i in range(N)]
            cells[kind, N] = dict(params=params, u=inputs(kind, n, N), n=n, singles=[],
                                  **{f"bank_{v}": [] for v in variants})
    single = {kind: [] for kind in HOLDS}
    calls = {"new": [], "old": []}
    n1 = max(400, a.actuator_steps)
    u1 = {kind: inputs(kind, n1, 1)[:, 0].copy() for kind in single}
    # compile / load the caches outside the timings, and check the bits once
    for (kind, N), c in cells.items():
        short = c["u"][: SETTLE + 2 * a.batch]
        twins = {cls: time_singles(c["params"], short, a.batch, cls)[1]
                 for cls in (FixedStepDP5, OldFixedStepDP5)}
        for v in variants:
            _, bank = time_bank(c["params"], short, a.batch, v)
            own = twins[OldFixedStepDP5 if v == "old" else FixedStepDP5]
            assert all(np.array_equal(bank.get_full_state(i)[:11], tw.get_full_state()[:11])
                       for i, tw in enumerate(own)), f"bank ({v}) and its single twins differ"
    for cls in (FixedStepDP5, OldFixedStepDP5):
        time_single_calls(cls, base, u1["stair"][: SETTLE + 4 * CALL_STEPS])
    for _ in range(a.repeats):
        for (kind, N), c in cells.items():
            for v in variants:
                tb, _ = time_bank(c["params"], c["u"], a.batch, v)
                c[f"bank_{v}"].append(tb / (c["n"] * N))
            ts, _ = time_singles(c["params"], c["u"], a.batch)
            c["singles"].append(ts / (c["n"] * N))
        for kind in single:
            single[kind].append(time_single_whole(base, u1[kind]) / n1)
        calls["new"].append(time_single_calls(FixedStepDP5, base, u1["const"]))
        calls["old"].append(time_single_calls(OldFixedStepDP5, base, u1["const"]))
    med = statistics.median
    step_const = med(single["const"])
    out = {"dt_s": DT, "batch_steps": a.batch, "repeats": a.repeats, "threads": threads,
           "baseline": f"{baseline.REV} (bench/baseline.py, from git)", "cells": [],
           "single_us_per_step": {k: med(v) * 1e6 for k, v in single.items()},
           "single_call_overhead_us": {
               k: (med(v) - CALL_STEPS * step_const) * 1e6 for k, v in calls.items()},
           "single_call_us": {k: med(v) * 1e6 for k, v in calls.items()}}
    for (kind, N), c in cells.items():
        cell = {"input": kind, "N": N, "steps": c["n"],
                "old_us_per_actuator_step": med(c["bank_old"]) * 1e6,
                "singles_us_per_actuator_step": med(c["singles"]) * 1e6}
        for t in threads:
            cell[f"bank_us_per_actuator_step_t{t}"] = med(c[f"bank_{t}"]) * 1e6
            cell[f"ratio_to_old_t{t}"] = med([x / y for x, y in zip(c[f"bank_{t}"],
                                                                    c["bank_old"])])
        cells_ratio = [x / y for x, y in zip(c[f"bank_{threads[0]}"], c["singles"])]
        cell["ratio_to_singles"] = med(cells_ratio)
        out["cells"].append(cell)
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"dt = {DT:g} s, batches of {a.batch} steps, median of {a.repeats} round-robin "
          f"repeats; µs per actuator-step; old = {out['baseline']}, one thread")
    head = "".join(f" {'T=' + str(t):>8} {'/old':>6}" for t in threads)
    print(f"{'input':8} {'N':>5} {'old':>8}{head} {'N singles':>10} {'/singles':>9}")
    for c in out["cells"]:
        row = "".join(f" {c[f'bank_us_per_actuator_step_t{t}']:8.4f} "
                      f"{c[f'ratio_to_old_t{t}']:6.3f}" for t in threads)
        print(f"{c['input']:8} {c['N']:5d} {c['old_us_per_actuator_step']:8.4f}{row} "
              f"{c['singles_us_per_actuator_step']:10.3f} {c['ratio_to_singles']:9.3f}")
    s1 = out["single_us_per_step"]
    print("single actuator, FixedStepDP5, whole run in one call: "
          + ", ".join(f"{v:.3f} µs/step ({k})" for k, v in s1.items()))
    o, cl = out["single_call_overhead_us"], out["single_call_us"]
    print(f"single twin, advance_held of {CALL_STEPS} steps: {cl['new']:.2f} µs per call, "
          f"overhead {o['new']:.2f} µs (old: {cl['old']:.2f} µs, overhead {o['old']:.2f} µs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
