"""The live observer's cost per measurement and the largest rate it sustains beside the twin.

Two parts, for the single twin and a bank of 8 (one measurement message holding all 8):

1. **Cost per measurement** of the node's observer path, without a ROS graph:
   :meth:`ObserverSink.submit` (parse, queue) + :meth:`ObserverSink.step` (the
   predict+update of every actuator, the new estimates) + the output arrays of the
   three messages — against the open-loop twin integrating the same interval
   (``FixedStepDP5`` / ``BankIntegrator.advance_held`` over the same steps). Printed
   as µs and as the ratio observer / twin.
2. **Largest rate in real time**: the real :class:`~dea_twin.runtime.engine.Engine`
   runs in real time with its dispatcher and the :class:`ObserverSink` (every thread of
   the node but the executor: no DDS), a feeder submits measurements at R Hz for
   `seconds` s, R doubling from 100 Hz. R is sustained when the observer has processed
   all but 0.1 s worth of them at the end, the twin kept real time (sim/wall ≥ 0.99)
   and nothing was dropped. The largest sustained R is printed with the ratio
   R / (the twin's publish rate, 500 Hz).

    python bench/bench_observer_node.py [--seconds 2] [--max-rate 8000] [--json]

Numbers depend on the machine and on what else runs on it (measure on a quiet one).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from types import SimpleNamespace

import numpy as np

from dea_twin.config import resolve
from dea_twin.integrate import FixedStepDP5
from dea_twin.observer.filter import ObserverConfig
from dea_twin.observer.live import ObserverSink, covariance_array, estimate_arrays, innovation_array
from dea_twin.observer.plant import sine_commands, simulate_plant
from dea_twin.runtime.sinks import AppliedInput, PublishedMessage, RunInfo, SinkDispatcher

RP = resolve("vhb4910")
P, DT = RP.params, RP.recommended_dt_s
DT_NS = round(DT * 1e9)


def _names(n: int) -> tuple[str, ...]:
    return tuple(f"a{i}" for i in range(n)) if n > 1 else ()


def _sink(n: int, cfg: ObserverConfig) -> ObserverSink:
    s = ObserverSink(cfg, hold_s=0.0)
    s.configure([P] * n, DT, DT_NS, _names(n))
    s.on_start(RunInfo({}, DT_NS, None, "", 0, 0, "bench", "/", "realtime", False, 0,
                       {"state": "/state"}))
    return s


def cost(n: int, rate_hz: float, *, seconds: float = 2.0, repeats: int = 3,
         estimate_params=()) -> dict:
    every = int(round(1.0 / (rate_hz * DT)))
    steps = int(seconds / DT)
    cmds = sine_commands(steps, DT, every=100)
    run = simulate_plant(P, DT, steps, cmds, measure_every=every, noise_std=1e-3, seed=0)
    names = _names(n)
    joint = [f"{a}/stretch" for a in names] if names else ["stretch"]
    cfg = ObserverConfig(estimate_params=tuple(estimate_params))
    u = np.zeros(steps + every)
    for k, v in cmds:
        u[k:] = v
    t_obs, t_twin = [], []
    for _ in range(repeats):
        s = _sink(n, cfg)
        for k, v in cmds:
            for i in range(n):
                s.on_applied(AppliedInput(k, v, "command", i))
        s._known_step = steps + every   # every input known: nothing is held
        s.submit(joint, [float(run.values[0])] * n, int(run.stamps_ns[0]))
        s.step()
        t0 = time.perf_counter()
        for st, z in zip(run.stamps_ns[1:], run.values[1:]):
            s.submit(joint, [float(z)] * n, int(st))
            b = s.step()
            estimate_arrays(b.estimates, names, cfg.estimate_params)
            covariance_array(b.estimates, bool(names))
            innovation_array(b.rows, bool(names))
        t_obs.append((time.perf_counter() - t0) / (len(run.values) - 1))
        if n == 1:
            twin = FixedStepDP5(P, DT)
            twin.advance_held(u[:every])
            t0 = time.perf_counter()
            for j in range(1, len(run.values)):
                twin.advance_held(u[j * every:(j + 1) * every])
        else:
            from dea_twin.bank.integrator import BankIntegrator
            twin = BankIntegrator([P] * n, DT)
            twin.advance_held(np.zeros(n), every)
            t0 = time.perf_counter()
            for j in range(1, len(run.values)):
                twin.advance_held(np.full(n, u[j * every]), every)
        t_twin.append((time.perf_counter() - t0) / (len(run.values) - 1))
    c_obs, c_twin = statistics.median(t_obs), statistics.median(t_twin)
    return {"actuators": n, "rate_Hz": rate_hz, "steps_per_measurement": every,
            "observer_us": 1e6 * c_obs, "twin_us": 1e6 * c_twin, "ratio": c_obs / c_twin,
            "observer_us_per_actuator": 1e6 * c_obs / n}


def realtime(n: int, rate_hz: float, *, seconds: float = 2.0) -> dict:
    """Twin (real time) + dispatcher + ObserverSink, measurements submitted at `rate_hz`."""
    from dea_twin.runtime.engine import Engine
    names = _names(n)
    joint = [f"{a}/stretch" for a in names] if names else ["stretch"]
    disp = SinkDispatcher()
    s = ObserverSink(ObserverConfig())
    s.configure([P] * n, DT, DT_NS, names)
    disp.add(s)
    disp.start()
    if n == 1:
        integ = FixedStepDP5(P, DT)
    else:
        from dea_twin.bank.integrator import BankIntegrator
        integ = BankIntegrator([P] * n, DT)
    eng = None

    def on_publish(out):
        sec, ns = divmod(out.stamp_ns, 1_000_000_000)
        msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=ns)))
        disp.emit(PublishedMessage("/state", "sensor_msgs/msg/JointState", msg, 0))

    eng = Engine(integ, dt_ns=DT_NS, publish_stride=20, epoch_ns=0, on_publish=on_publish,
                 dispatcher=disp, initial_voltage_V=2000.0)
    # the plant: the twin's own parameters under the same 2 kV, measured at every step
    truth = simulate_plant(P, DT, int((seconds + 1.0) / DT), [(0, 2000.0)], measure_every=1,
                           noise_std=1e-3, seed=1).values
    eng.start(wall_epoch=True, on_started=lambda: disp.emit(RunInfo(
        {}, DT_NS, None, "", eng.epoch_ns, 0, "bench", "/", "realtime", False, 0,
        {"state": "/state"})))
    s.start()
    t_end = time.monotonic() + 5
    while s.observers is None and time.monotonic() < t_end:
        time.sleep(0.01)
    sent = 0
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    while True:
        now = time.monotonic()
        if now - t0 >= seconds:
            break
        due = int((now - t0) / period) + 1
        while sent < due:
            stamp = time.time_ns() - 5_000_000   # measured 5 ms ago
            k = min(max(1, (stamp - eng.epoch_ns) // DT_NS), len(truth))
            stamp = eng.epoch_ns + k * DT_NS
            s.submit(joint, [float(truth[k - 1])] * n, stamp)
            sent += 1
        time.sleep(min(period, 0.001))
    time.sleep(0.05)
    processed = s.processed // max(1, n)
    st = eng.stats(new_period=False)
    eng.stop()
    s.stop()
    disp.stop()
    dropped = sum(r["dropped_overflow"] for r in s.refused)
    ok = (sent - processed <= 0.1 * rate_hz and st.sim_over_wall_run >= 0.99 and not dropped)
    return {"actuators": n, "rate_Hz": rate_hz, "sent": sent, "processed": processed,
            "sim_over_wall": st.sim_over_wall_run, "lag_p99_ms": st.lag_p99_run_ms,
            "dropped": dropped, "sustained": bool(ok)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--max-rate", type=float, default=8000.0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    costs = [cost(n, r, seconds=a.seconds, repeats=a.repeats) for n in (1, 8)
             for r in (200.0, 1000.0)]
    live = []
    best = {}
    for n in (1, 8):
        r = 100.0
        while r <= a.max_rate:
            res = realtime(n, r, seconds=a.seconds)
            live.append(res)
            if not res["sustained"]:
                break
            best[n] = r
            r *= 2
    if a.json:
        print(json.dumps({"cost": costs, "realtime": live, "largest_sustained_Hz": best}, indent=2))
        return
    print("cost per measurement (submit + predict/update of every actuator + output arrays)")
    print(f"{'N':>3} {'rate':>6} {'steps':>5} {'observer µs':>12} {'twin µs':>8} {'ratio':>6} "
          f"{'µs/actuator':>11}")
    for c in costs:
        print(f"{c['actuators']:3d} {c['rate_Hz']:6.0f} {c['steps_per_measurement']:5d} "
              f"{c['observer_us']:12.1f} {c['twin_us']:8.1f} {c['ratio']:6.1f} "
              f"{c['observer_us_per_actuator']:11.1f}")
    print("\nin real time beside the twin (engine + dispatcher + observer threads, no DDS)")
    print(f"{'N':>3} {'rate':>6} {'sent':>6} {'done':>6} {'sim/wall':>8} {'lag p99 ms':>10} {'kept':>5}")
    for r in live:
        print(f"{r['actuators']:3d} {r['rate_Hz']:6.0f} {r['sent']:6d} {r['processed']:6d} "
              f"{r['sim_over_wall']:8.4f} {r['lag_p99_ms']:10.3f} {'yes' if r['sustained'] else 'no':>5}")
    for n in (1, 8):
        b = best.get(n)
        print(f"largest sustained rate, N = {n}: "
              + (f"{b:g} Hz ({b / 500.0:g}× the twin's 500 Hz state rate)" if b else "below 100 Hz"))


if __name__ == "__main__":
    main()
