"""Cost of the observer per measurement against the open-loop twin over the same interval.

For each measurement rate the step interval between measurements is n = 1/(rate·dt)
steps; one predict+update (``Observer.process``: mean over n steps by the twin's
kernel, covariance by Van Loan, Joseph update, history and health bookkeeping)
is timed against ``FixedStepDP5.advance_held`` over the same n steps (what the
open-loop twin spends on that interval). Round-robin repeats, median reported.
The CPU share is rate × cost: the observer sustains a rate in real time, on
one core beside nothing else, while it stays below 1.

Run:  flock /tmp/dea_cpu.lock .venv/bin/python bench/bench_observer.py [--json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from dea_twin.config import resolve
from dea_twin.integrate import FixedStepDP5
from dea_twin.observer.filter import Observer, ObserverConfig
from dea_twin.observer.plant import sine_commands, simulate_plant


def bench(rate_hz: float, estimate_params=(), *, seconds: float = 2.0, repeats: int = 3):
    rp = resolve("vhb4910")
    p, dt = rp.params, rp.recommended_dt_s
    every = int(round(1.0 / (rate_hz * dt)))
    n = int(seconds / dt)
    cmds = sine_commands(n, dt, every=100)
    run = simulate_plant(p, dt, n, cmds, measure_every=every, noise_std=1e-3, seed=0)
    u = np.zeros(n)
    for i, (k, v) in enumerate(cmds):
        u[k:] = v
    t_obs, t_twin = [], []
    cfg = ObserverConfig(estimate_params=tuple(estimate_params))
    for _ in range(repeats):
        obs = Observer(p, dt, config=cfg)
        for k, v in cmds:
            obs.add_input(k, v)
        obs.process(int(run.stamps_ns[0]), float(run.values[0]))   # compile / warm up
        t0 = time.perf_counter()
        for s, z in zip(run.stamps_ns[1:], run.values[1:]):
            obs.process(int(s), float(z))
        t_obs.append((time.perf_counter() - t0) / (len(run.values) - 1))
        twin = FixedStepDP5(p, dt)
        twin.advance_held(u[:every])
        t0 = time.perf_counter()
        for j in range(1, len(run.values)):
            twin.advance_held(u[j * every:(j + 1) * every])
        t_twin.append((time.perf_counter() - t0) / (len(run.values) - 1))
    c_obs, c_twin = statistics.median(t_obs), statistics.median(t_twin)
    return {"rate_Hz": rate_hz, "steps_per_measurement": every,
            "estimate_params": list(estimate_params),
            "observer_us": 1e6 * c_obs, "twin_us": 1e6 * c_twin, "ratio": c_obs / c_twin,
            "cpu_share": rate_hz * c_obs, "twin_cpu_share": rate_hz * c_twin}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    rows = []
    for params in ((), ("mu_alpha_scale", "eta_beta_scale")):
        for rate in (500.0, 1000.0, 2000.0):
            rows.append(bench(rate, params, seconds=a.seconds, repeats=a.repeats))
    if a.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'rate':>7} {'steps':>5} {'tracked':>24} {'observer µs':>12} {'twin µs':>8} "
          f"{'ratio':>6} {'CPU share':>9}")
    for r in rows:
        print(f"{r['rate_Hz']:7.0f} {r['steps_per_measurement']:5d} "
              f"{','.join(r['estimate_params']) or '-':>24} {r['observer_us']:12.1f} "
              f"{r['twin_us']:8.1f} {r['ratio']:6.1f} {r['cpu_share']:9.3f}")


if __name__ == "__main__":
    main()
