"""Control figures: plan exactness, closed vs open loop on a stiffer plant, CPU per tick.

* **Plan**: `make_plan` on the 1 Hz ±0.05 sine around 3.1 (and, on seed-paper-trends where
  that target is infeasible, around 3.15), fed to the twin as `simulate` reads the file;
  RMS of λ − λ* from 1 s on, rows every 1 ms and every step.
* **Loop** (`simulate_loop`, no ROS): the law against a vhb4910 plant with every modulus
  × 1.15 (τ kept), a measurement every 2 ms, each command taking hold 2 ms after it and
  held until the next; feedback on and off (the open-loop plan).
* **CPU per tick**: one `Controller.tick` (thread CPU time, median of all ticks), against
  the baseline of the same run: the twin's kernel over the same 2 ms (20 steps).

Run:  flock /tmp/dea_cpu.lock .venv/bin/python bench/bench_control.py [--plot FILE.png] [--json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from dea_twin.config import resolve
from dea_twin.control.law import Controller, LawConfig, simulate_loop
from dea_twin.control.plan import check_plan, make_plan
from dea_twin.control.reference import parse_target
from dea_twin.integrate import FixedStepDP5

SINE = "sine:offset=3.1,amplitude=0.05,freq=1"


def plan_figures() -> dict:
    out = {}
    for preset, spec in (("vhb4910", SINE), ("seed-paper-trends", SINE),
                         ("seed-paper-trends", "sine:offset=3.15,amplitude=0.05,freq=1")):
        rp = resolve(preset)
        for rows in (1e-3, rp.recommended_dt_s):
            plan = make_plan(rp.params, spec, 4.0, row_period_s=rows)
            c = check_plan(plan, rp.params, rp.recommended_dt_s, from_s=1.0)
            out[f"{preset} {spec} rows {rows:g}"] = {
                "feasible": plan.feasible, "rms_from_1s": c["rms_error"],
                "infeasible_s": sum(iv.t1_s - iv.t0_s for iv in plan.intervals
                                    if iv.status != "feasible")}
    return out


def loop_figures(duration_s: float = 6.0):
    rp = resolve("vhb4910")
    p = rp.params
    plant = p.replace(mu_alpha_Pa=p.mu_alpha_Pa * 1.15, mu_beta_Pa=[m * 1.15 for m in p.mu_beta_Pa])
    target = parse_target(SINE)[0]
    runs = {}
    for name, cfg in (("closed", LawConfig()), ("pi", LawConfig(second_integrator=0.0)),
                      ("open", LawConfig(feedback=False))):
        runs[name] = simulate_loop(plant, Controller(p, target, cfg), duration_s,
                                   rp.recommended_dt_s)
    # baseline: the twin's kernel over the 2 ms between two ticks
    integ = FixedStepDP5(p, rp.recommended_dt_s)
    integ.advance_held(np.full(20, 2000.0))
    base = []
    for k in range(2000):
        c0 = time.thread_time()
        integ.advance_held(np.full(20, 2000.0 + k))
        base.append(time.thread_time() - c0)
    return runs, statistics.median(base)


def plot(runs, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    c, o = runs["closed"], runs["open"]
    ax[0].plot(c.t_s, c.lam_ref, "k-", lw=2.5, label="target λ* (lead-in 0.5 s)")
    ax[0].plot(o.t_s, o.lam, "C1-", lw=1.2, label=f"open loop (the plan): RMS {o.rms_error():.2e}")
    ax[0].plot(c.t_s, c.lam, "C0--", lw=1.2, label=f"closed loop: RMS {c.rms_error():.2e}")
    pi = runs["pi"]
    ax[0].set_ylabel("stretch λ (–)")
    ax[0].legend(loc="lower right", fontsize=8)
    ax[0].set_title("vhb4910 model, plant 15 % stiffer (every modulus × 1.15): 1 Hz ±0.05 around 3.1")
    ax[1].plot(o.t_s, o.u_V, "C1-", lw=1, label="open loop")
    ax[1].plot(c.t_s, c.u_V, "C0-", lw=1, label="closed loop (feedforward + PI + 2nd integrator, 20 Hz)")
    ax[1].set_ylabel("voltage U (V)")
    ax[1].legend(loc="lower right", fontsize=8)
    ax[2].semilogy(o.t_s, np.abs(o.lam - o.lam_ref) + 1e-9, "C1-", lw=1, label="open loop")
    ax[2].semilogy(pi.t_s, np.abs(pi.lam - pi.lam_ref) + 1e-9, "C2-", lw=0.8,
                   label=f"closed loop, plain PI: RMS {pi.rms_error():.2e}")
    ax[2].semilogy(c.t_s, np.abs(c.lam - c.lam_ref) + 1e-9, "C0-", lw=1, label="closed loop")
    ax[2].axhline(5e-4, color="k", ls=":", lw=1, label="5e-4")
    ax[2].set_ylabel("|λ − λ*|")
    ax[2].set_xlabel("t (s); a measurement every 2 ms, each command held from 2 ms after it")
    ax[2].legend(loc="lower right", fontsize=8)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plot", default=None, metavar="FILE.png")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    plans = plan_figures()
    runs, base = loop_figures()
    tick = statistics.median(runs["closed"].cpu_per_tick_s.tolist())
    out = {"plans": plans,
           "loop": {"closed_rms_from_1s": runs["closed"].rms_error(),
                    "plain_pi_rms_from_1s": runs["pi"].rms_error(),
                    "open_rms_from_1s": runs["open"].rms_error(),
                    "ratio": runs["open"].rms_error() / runs["closed"].rms_error()},
           "cpu_per_tick_us": 1e6 * tick, "twin_per_2ms_us": 1e6 * base,
           "tick_over_twin": tick / base}
    if args.plot:
        plot(runs, args.plot)
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print("plan fed back to the twin (RMS of λ − λ* from 1 s on):")
    for k, v in plans.items():
        print(f"  {k:70s} {'feasible' if v['feasible'] else 'INFEASIBLE %.2f s' % v['infeasible_s']:>18s}"
              f"  {v['rms_from_1s']:.2e}")
    lp = out["loop"]
    print(f"loop on the 15 % stiffer plant: closed {lp['closed_rms_from_1s']:.2e} (plain PI "
          f"{lp['plain_pi_rms_from_1s']:.2e}), open {lp['open_rms_from_1s']:.2e} "
          f"({lp['ratio']:.0f}x)")
    print(f"CPU per tick: {out['cpu_per_tick_us']:.0f} µs; the twin over the same 2 ms: "
          f"{out['twin_per_2ms_us']:.0f} µs (ratio {out['tick_over_twin']:.1f})")


if __name__ == "__main__":
    main()
