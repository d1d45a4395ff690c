"""Bank kernel speed: µs per actuator-step for N actuators against N single twins.

Usage: python bench/bench_bank.py [--sizes 1,10,100,1000] [--repeats 5]
                                  [--actuator-steps 200000] [--batch 20] [--json]

Heterogeneous vhb4910 actuators (moduli, dashpots, relaxation times perturbed),
dt = 1e-4 s, two inputs:

* ``stair``: a 500 Hz command stream, a 1 Hz travelling sine (2000 ± 2000 V, phase
  shifted across the actuators) held for 20 steps at a time: every change is a
  small jump, and the steps after it are refined (8 sub-steps), as in the node;
* ``const``: 2000 V held (after a settling run), no refinement: the plain step.

Each variant advances in batches of ``--batch`` steps (one batch per publish
period of a 500 Hz node). Per repeat every (input, N) cell times, round robin,
the bank (:class:`~dea_twin.bank.BankIntegrator`) and N independent
:class:`~dea_twin.integrate.FixedStepDP5` twins fed the same voltages; the ratio
is the median of the per-repeat ratios. The single-actuator step (one whole run
in one call) is timed in the same repeats. Run under ``flock /tmp/dea_cpu.lock``
on a shared machine. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import numpy as np

from dea_twin.bank import BankIntegrator
from dea_twin.config import load_preset
from dea_twin.integrate import FixedStepDP5

DT = 1e-4
HOLD = 20        # steps per command (500 Hz at dt = 1e-4 s)
SETTLE = 300     # untimed steps before each timed run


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
    if kind == "const":
        return np.full((k.size, N), 2000.0)
    t_cmd = (k // HOLD) * HOLD * DT
    phase = 2.0 * np.pi * np.arange(N) / N
    return 2000.0 + 2000.0 * np.sin(2.0 * np.pi * 1.0 * t_cmd[:, None] - phase[None, :])


def time_bank(params, u, batch):
    bank = BankIntegrator(params, DT)
    bank.advance_held(u[:SETTLE])
    t = time.perf_counter()
    for lo in range(SETTLE, u.shape[0], batch):
        bank.advance_held(u[lo:lo + batch])
    return time.perf_counter() - t, bank


def time_singles(params, u, batch):
    twins = [FixedStepDP5(p, DT) for p in params]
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,10,100,1000", help="comma-separated N values")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--actuator-steps", type=int, default=200_000,
                    help="actuator-steps per timed run (n = this / N, at least 400)")
    ap.add_argument("--batch", type=int, default=HOLD, help="steps per advance_held call")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args(argv)
    sizes = [int(x) for x in a.sizes.split(",")]
    base = load_preset("vhb4910").params
    cells = {}
    for kind in ("stair", "const"):
        for N in sizes:
            n = max(400, a.actuator_steps // N)
            params = [perturbed(base, i) for i in range(N)]
            cells[kind, N] = dict(params=params, u=inputs(kind, n, N), n=n, bank=[], singles=[])
    single = {kind: [] for kind in ("stair", "const")}
    n1 = max(400, a.actuator_steps)
    u1 = {kind: inputs(kind, n1, 1)[:, 0].copy() for kind in single}
    # compile / load the caches outside the timings, and check the bits once
    for (kind, N), c in cells.items():
        _, bank = time_bank(c["params"], c["u"][: SETTLE + 2 * a.batch], a.batch)
        _, twins = time_singles(c["params"], c["u"][: SETTLE + 2 * a.batch], a.batch)
        assert all(np.array_equal(bank.get_full_state(i), tw.get_full_state())
                   for i, tw in enumerate(twins)), "bank and single twins differ"
    for _ in range(a.repeats):
        for (kind, N), c in cells.items():
            tb, _ = time_bank(c["params"], c["u"], a.batch)
            ts, _ = time_singles(c["params"], c["u"], a.batch)
            c["bank"].append(tb / (c["n"] * N))
            c["singles"].append(ts / (c["n"] * N))
        for kind in single:
            single[kind].append(time_single_whole(base, u1[kind]) / n1)
    out = {"dt_s": DT, "batch_steps": a.batch, "repeats": a.repeats, "cells": [],
           "single_us_per_step": {k: statistics.median(v) * 1e6 for k, v in single.items()}}
    for (kind, N), c in cells.items():
        ratios = [b / s for b, s in zip(c["bank"], c["singles"])]
        out["cells"].append({
            "input": kind, "N": N, "steps": c["n"],
            "bank_us_per_actuator_step": statistics.median(c["bank"]) * 1e6,
            "singles_us_per_actuator_step": statistics.median(c["singles"]) * 1e6,
            "ratio_bank_to_singles": statistics.median(ratios),
            "bank_us_per_step": statistics.median(c["bank"]) * 1e6 * N})
    if a.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"dt = {DT:g} s, batches of {a.batch} steps, median of {a.repeats} round-robin repeats")
    print(f"{'input':6} {'N':>5} {'bank µs/act-step':>17} {'N singles':>10} {'ratio':>7} "
          f"{'bank µs/step':>13}")
    for c in out["cells"]:
        print(f"{c['input']:6} {c['N']:5d} {c['bank_us_per_actuator_step']:17.3f} "
              f"{c['singles_us_per_actuator_step']:10.3f} {c['ratio_bank_to_singles']:7.3f} "
              f"{c['bank_us_per_step']:13.2f}")
    s = out["single_us_per_step"]
    print(f"single actuator, FixedStepDP5, whole run in one call: {s['stair']:.3f} µs/step "
          f"(stair), {s['const']:.3f} µs/step (const)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
