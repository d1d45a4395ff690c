"""Real-time figures of the twin node, measured from a second process.

For each configuration the node runs as a subprocess (``python -m dea_twin.node``)
in an isolated ROS domain while this process drives it with the paper's sine at
500 Hz and receives its ``state`` topic. Printed per configuration:

* sim/wall, lag p50/p99/max and step overruns, from the node's own diagnostics
  (the statistics are reset by ``~/reset`` when the measurement starts);
* the node's CPU % (user+sys of the node process / wall time);
* the achieved publish rate (states received here per second);
* stamp→receive latency in this process (receive wall time − header stamp, where
  the stamp is the wall time at which the state is valid: it includes the node's
  lag, so it bounds publish→receive from above);
* a baseline measured in the same run: the offline kernel's wall time per
  simulated second for the same preset and dt, and the node's CPU time per
  simulated second as a multiple of it (the cost of real-time operation and ROS).

Usage: ``python bench/bench_node.py [--duration S]``. Other processes on the
machine change these figures; run it on a quiet machine for numbers to quote.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time

import numpy as np

CONFIGS = [("vhb4910", 1e-4), ("seed-paper-trends", 1e-5)]


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _kernel_baseline(preset: str, dt: float) -> float:
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    integ = FixedStepDP5(resolve(preset).params, dt)
    integ.advance_held(0.0, 1)
    n = round(1.0 / dt)
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        integ.advance_held(2000.0, n)
        best = min(best, time.perf_counter() - t)
    return best   # wall s per simulated s


def run_one(preset: str, dt: float, duration_s: float, domain: int, executor: str = "events") -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               DEA_TWIN_EXECUTOR=executor)
    proc = subprocess.Popen([sys.executable, "-m", "dea_twin.node", "--ros-args", "-r", "__ns:=/bench",
                             "-p", f"preset:={preset}", "-p", f"dt:={dt}"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = rclpy.create_node("bench_client", context=ctx)
    lock = threading.Lock()
    recv: list[tuple[int, int]] = []
    diag: list[dict] = []
    measuring = threading.Event()

    def on_state(m):
        if measuring.is_set():
            t = time.time_ns()
            with lock:
                recv.append((t, m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec))

    def on_diag(m):
        for s in m.status:
            if s.name == "/bench/dea_twin: integrator":
                with lock:
                    diag.append({kv.key: kv.value for kv in s.values})

    node.create_subscription(JointState, "/bench/state", on_state,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    pub = node.create_publisher(Float64, "/bench/voltage_cmd", 10)
    reset = node.create_client(Trigger, "/bench/dea_twin/reset")
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    stop = threading.Event()
    try:
        if not reset.wait_for_service(timeout_sec=30.0):
            raise RuntimeError(f"node did not come up: {proc.stderr.read() if proc.poll() else ''}")
        t_end = time.monotonic() + 30
        while pub.get_subscription_count() == 0 and time.monotonic() < t_end:
            time.sleep(0.01)

        def drive():
            i = 0
            t0 = time.monotonic_ns()
            while not stop.is_set():
                due = t0 + i * 2_000_000
                d = due - time.monotonic_ns()
                if d > 0:
                    stop.wait(d * 1e-9)
                pub.publish(Float64(data=2000.0 + 2000.0 * np.sin(2 * np.pi * 0.1 * i * 0.002)))
                i += 1
        drv = threading.Thread(target=drive, daemon=True)
        fut = reset.call_async(Trigger.Request())
        done = threading.Event()
        fut.add_done_callback(lambda f: done.set())
        done.wait(10)
        cpu0, w0 = _cpu_s(proc.pid), time.monotonic()
        measuring.set()
        drv.start()
        n_diag0 = len(diag)
        time.sleep(duration_s)   # the measurement span itself, not a synchronisation
        t_wait = time.monotonic() + 3
        while len(diag) <= n_diag0 + 1 and time.monotonic() < t_wait:
            time.sleep(0.05)
        measuring.clear()
        cpu1, w1 = _cpu_s(proc.pid), time.monotonic()
        stop.set()
        drv.join(2)
    finally:
        stop.set()
        proc.send_signal(2)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        ex.shutdown(timeout_sec=1.0)
        spin.join(2)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    with lock:
        d = diag[-1] if diag else {}
        r = np.array(recv, dtype=np.int64).reshape(-1, 2)
    lat_ms = (r[:, 0] - r[:, 1]) * 1e-6 if len(r) else np.array([np.nan])
    span = (r[-1, 1] - r[0, 1]) * 1e-9 if len(r) > 1 else np.nan
    wall = w1 - w0
    sim_s = float(d.get("sim_over_wall_run", "nan")) * wall
    return {
        "preset": preset, "dt": dt, "wall_s": wall,
        "sim_over_wall": float(d.get("sim_over_wall_run", "nan")),
        "lag_p50_ms": float(d.get("lag_p50_run_ms", "nan")),
        "lag_p99_ms": float(d.get("lag_p99_run_ms", "nan")),
        "lag_max_ms": float(d.get("lag_max_run_ms", "nan")),
        "overruns": d.get("step_overruns", "?"),
        "cpu_pct": 100 * (cpu1 - cpu0) / wall,
        "rate_hz": (len(r) - 1) / span if span == span and span > 0 else np.nan,
        "lat_p50_ms": float(np.percentile(lat_ms, 50)), "lat_p99_ms": float(np.percentile(lat_ms, 99)),
        "lat_max_ms": float(np.max(lat_ms)),
        "node_cpu_per_sim_s": (cpu1 - cpu0) / sim_s if sim_s > 0 else np.nan,
    }


def _report(res: dict, base: float) -> None:
    print(f"  [{res['executor']}]")
    print(f"    sim/wall            {res['sim_over_wall']:.5f}")
    print(f"    lag p50/p99/max     {res['lag_p50_ms']:.3f} / {res['lag_p99_ms']:.3f} / "
          f"{res['lag_max_ms']:.3f} ms  (overruns {res['overruns']})")
    print(f"    node CPU            {res['cpu_pct']:.1f} %")
    print(f"    publish rate        {res['rate_hz']:.1f} Hz received (nominal 500)")
    print(f"    stamp->receive      p50 {res['lat_p50_ms']:.3f} / p99 {res['lat_p99_ms']:.3f} / "
          f"max {res['lat_max_ms']:.3f} ms")
    print(f"    node CPU per sim s  {res['node_cpu_per_sim_s'] / base:.1f}x the offline kernel's wall "
          f"time per sim s ({base * 1e3:.2f} ms, same run)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run (default 20)")
    ap.add_argument("--executors", default="events",
                    help="comma-separated executors to compare, round-robin: events,single "
                         "(default events; the first is the baseline of the CPU ratio)")
    ap.add_argument("--repeats", type=int, default=1, help="round-robin repeats (default 1)")
    args = ap.parse_args(argv)
    execs = [e.strip() for e in args.executors.split(",") if e.strip()]
    for e in execs:
        if e not in ("events", "single"):
            ap.error(f"unknown executor {e!r}; use events or single")
    domain = 150 + os.getpid() % 50
    print(f"node benchmark, {args.duration:g} s per run, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start (other processes on the machine "
          "change these figures)")
    for preset, dt in CONFIGS:
        print(f"\n{preset} dt={dt:g} s")
        ratios: dict = {e: [] for e in execs[1:]}
        for _ in range(max(1, args.repeats)):
            base = _kernel_baseline(preset, dt)
            per = {}
            for e in execs:
                res = run_one(preset, dt, args.duration, domain, e)
                res["executor"] = e
                per[e] = res
                _report(res, base)
            for e in execs[1:]:
                ratios[e].append(per[e]["cpu_pct"] / per[execs[0]]["cpu_pct"])
        for e, r in ratios.items():
            print(f"  node CPU {e} / {execs[0]}: median {np.median(r):.2f} over {len(r)} repeat(s)")
    print(f"\nload average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
