"""How many actuators one bank node keeps in real time, per publish rate (dt = 1e-4 s).

For each publish rate (500, 100, 50 Hz) the node runs in this process (``DeaTwinNode``
with ``actuators`` = N names, real time, publishing ``state`` and ``joint_states``) for
a few seconds under a held 2 kV per actuator, recording its bag (``record_path``; off
with ``--no-record``), and the engine's figures are read back: sim/wall, lag p99 and
the process CPU. N grows (×2) while the run keeps real time
(sim/wall ≥ 0.999 and lag p99 ≤ 1 ms) and is then bisected; the largest N that kept
it is printed with its figures, and the single twin is printed first as the baseline
of the same run.

    python bench/bench_bank_node.py [--seconds S] [--rates 500,100,50] [--max-n 4096] [--no-record]

The issue's two targets, N = 100 at 500 Hz and N = 1000 at 50 Hz, are run and
printed at the end as kept / not kept.

Numbers depend on the machine and on what else runs on it (measure on a quiet one).
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import threading
import time

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(180 + os.getpid() % 40))


RECORD_DIR: str | None = None    # set by main(): where the bags go (None: no recording)


def _after_batch(eng) -> tuple[int, int]:
    """(step, monotonic ns) just after the engine finished a batch (its step changed)."""
    k = eng.stats(new_period=False).step
    end = time.monotonic() + 2.0
    while time.monotonic() < end:
        k2 = eng.stats(new_period=False).step
        if k2 != k:
            return k2, time.monotonic_ns()
        time.sleep(2e-4)
    return k, time.monotonic_ns()     # no batch in 2 s: the engine stalled (sim/wall shows it)


def run_once(n: int, rate_hz: float, seconds: float) -> dict:
    import rclpy
    from rclpy.parameter import Parameter

    from dea_twin.node.session import make_executor
    from dea_twin.node.twin_node import DeaTwinNode
    from dea_twin.runtime.engine import _percentile_ns

    names = [f"a{i}" for i in range(n)] if n > 1 else []
    over = [Parameter("publish_rate", value=float(rate_hz))]
    if names:
        over.append(Parameter("actuators", value=names))
    bag = None
    if RECORD_DIR is not None:
        bag = os.path.join(RECORD_DIR, f"bank_{n}_{rate_hz:g}.mcap")
        over.append(Parameter("record_path", value=bag))
    rclpy.init()
    node = DeaTwinNode(parameter_overrides=over)
    ex = make_executor()
    stop = threading.Event()
    spin = None

    def spin_loop() -> None:
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.05)

    try:
        node.trigger_configure()
        if node.engine is None:
            raise RuntimeError(node.config_error)
        for i in range(max(1, n)):
            node.engine.submit(2000.0, time.monotonic_ns(), i)   # applied at the start
        ex.add_node(node)
        spin = threading.Thread(target=spin_loop)
        spin.start()
        node.trigger_activate()
        time.sleep(1.0)                       # settle (first publishes, page faults)
        eng = node.engine
        # sim/wall from two snapshots taken right after a batch (a step change), timed here:
        # the engine's own period figure restarts at every /diagnostics of the node
        k0, w0 = _after_batch(eng)
        h0 = eng.hist_run.copy()
        c0 = resource.getrusage(resource.RUSAGE_SELF)
        time.sleep(seconds)
        k1, w1 = _after_batch(eng)
        h1 = eng.hist_run.copy()
        st = eng.stats(new_period=False)
        c1 = resource.getrusage(resource.RUSAGE_SELF)
        wall = (w1 - w0) * 1e-9
        cpu = 100.0 * ((c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)) / wall
        out = {"n": n, "rate_hz": rate_hz,
               "sim_over_wall": (k1 - k0) * eng.dt_ns / (w1 - w0),
               "lag_p99_ms": _percentile_ns(h1 - h0, 0.99) * 1e-6,
               "lag_max_ms": st.lag_max_run_ms, "cpu_percent": cpu,
               "sink_dropped": node.dispatcher.dropped}
        return out
    finally:
        stop.set()
        node.shutdown()
        if bag is not None:
            for f in (bag,):
                if os.path.exists(f):
                    os.remove(f)
        if spin is not None:
            spin.join(2.0)
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()


def keeps(r: dict) -> bool:
    """Real time, and with a recording nothing dropped on the way to the bag."""
    return r["sim_over_wall"] >= 0.999 and r["lag_p99_ms"] <= 1.0 and r["sink_dropped"] == 0


def _line(r: dict) -> str:
    return (f"sim/wall {r['sim_over_wall']:.5f}, lag p99 {r['lag_p99_ms']:.3f} ms, "
            f"CPU {r['cpu_percent']:.0f} %, sink drops {r['sink_dropped']}")


def largest_n(rate_hz: float, seconds: float, max_n: int) -> tuple[dict | None, list]:
    trials = []
    good, bad = None, None
    n = 2
    while n <= max_n:
        r = run_once(n, rate_hz, seconds)
        trials.append(r)
        print(f"    N = {n:5d}: {_line(r)}", flush=True)
        if not keeps(r):
            bad = n
            break
        good = r
        n *= 2
    lo = good["n"] if good else 1
    hi = bad if bad else None
    while hi is not None and hi - lo > max(1, lo // 8):
        mid = (lo + hi) // 2
        r = run_once(mid, rate_hz, seconds)
        trials.append(r)
        print(f"    N = {mid:5d}: {_line(r)}", flush=True)
        if keeps(r):
            lo, good = mid, r
        else:
            hi = mid
    return good, trials


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--rates", default="500,100,50")
    ap.add_argument("--max-n", type=int, default=4096)
    ap.add_argument("--no-record", action="store_true", help="run without recording a bag")
    a = ap.parse_args(argv)
    global RECORD_DIR
    import tempfile
    tmp = None if a.no_record else tempfile.TemporaryDirectory(prefix="dea_bench_bank_")
    RECORD_DIR = None if tmp is None else tmp.name
    print(f"recording: {'off' if tmp is None else 'on (record_path in ' + tmp.name + ')'}")
    rates = [float(x) for x in a.rates.split(",")]
    base = run_once(1, 500.0, a.seconds)
    print(f"single twin, 500 Hz: {_line(base)}")
    rows = []
    for rate in rates:
        print(f"publish rate {rate:g} Hz:", flush=True)
        good, _ = largest_n(rate, a.seconds, a.max_n)
        rows.append((rate, good))
    print("\nlargest N in real time (sim/wall >= 0.999, lag p99 <= 1 ms), dt = 1e-4 s:")
    print(f"  {'rate':>8s} {'N':>6s} {'sim/wall':>9s} {'lag p99':>9s} {'CPU':>6s} {'CPU / single':>13s}")
    for rate, g in rows:
        if g is None:
            print(f"  {rate:8g} {'<2':>6s}")
            continue
        print(f"  {rate:8g} {g['n']:6d} {g['sim_over_wall']:9.5f} {g['lag_p99_ms']:7.3f} ms "
              f"{g['cpu_percent']:5.0f}% {g['cpu_percent'] / max(base['cpu_percent'], 1e-9):12.1f}x")
    print("\ntargets:")
    for n, rate in ((100, 500.0), (1000, 50.0)):
        r = run_once(n, rate, a.seconds)
        print(f"  N = {n:4d} at {rate:g} Hz: {'kept' if keeps(r) else 'NOT kept'} ({_line(r)})",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
