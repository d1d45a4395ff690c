"""The bank node in real time, measured from a second process, beside the baseline code's node.

Each run starts the node as a subprocess (``python -m dea_twin.node``, its own ROS
domain, namespace ``/bench``) with ``actuators`` = N names, a publish rate, dt = 1e-4 s
and a bag recording (``record_path``; off with ``--no-record``). This process is the
independent client: it sends every actuator a new voltage ``--change-hz`` times a second
on ``commands`` (one Float64MultiArray of N values, alternating 1.5 kV / 2.5 kV, each
actuator shifted so that its value changes at every message) and subscribes to ``state``
(raw CDR: only the header stamp is read). Printed per run:

* sim/wall from the subscriber: (last stamp − first stamp) / (their receive times), and
  the node's own ``sim_over_wall_run`` from ``/diagnostics``;
* lag p50/p99: the engine's, one entry per published state (node's ``/diagnostics``,
  since the ``~/reset`` that starts the measurement; trees before f80ddaa counted every
  wake-up, which at 500 Hz diluted the percentiles), and the subscriber's stamp→receive
  latency (the stamp is the wall time at which the state is valid, so this includes the
  lag and the transport: comparable across trees);
* the integration thread's scheduling at the end, and how often it gave SCHED_FIFO up during
  the span (``thread_priority_releases``, from the span's first ``/diagnostics`` to its last;
  "?" for trees that do not report it);
* states received / expected, the node's CPU % (user+sys of its process over the
  measured span), the sink drops (records lost on the way to the bag);
* each busy thread's share of a core over the span, by the name the node gives it in the
  operating system (integration, executor, sinks, bag writer, the middleware's as ``dds``):
  where the CPU goes, a figure the host's noise moves far less than the lag's tail.

The baseline is the code of a git revision (``--baseline``, default ``main``), exported
with ``git archive`` into a temporary directory and put first on the node's PYTHONPATH;
its numba cache is its own (the first baseline run compiles its kernels, outside the
measured span). ``--baseline none`` runs this tree only.

    python bench/bench_bank_node.py [--seconds S] [--configs 1000@50,300@500]
        [--change-hz 100] [--baseline REV|none] [--no-record] [--search 500,50]
        [--engine-process both|off|on]

By default this tree's node runs twice per configuration, in turn: as it is, and with
``engine_process:=true`` (the integration in a process of its own; its threads and CPU are
counted with the node's); ``--engine-process off`` or ``on`` runs one of them.

``--search RATES`` also bisects, for this tree (with ``engine_process:=true`` unless
``--engine-process off``), the largest N that keeps real time at each publish rate. Targets (issue 27): sim/wall ≥ 0.99 and lag p99 ≤ 5 ms at 50 Hz,
≤ 1 ms at 500 Hz, with recording on, over the independent subscriber.

Numbers depend on the machine and on what else runs on it (measure on a quiet one); on a
KVM guest the header says how its idle vCPUs wait (``guest_halt_poll_ns``), which moves them.
"""
from __future__ import annotations

import argparse
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from baseline import export_tree

DT_S = 1e-4


def _stat_cpu_s(path: str) -> float:
    """User + system CPU seconds of a ``/proc/.../stat`` file (a process's or a thread's)."""
    with open(path) as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _family(pid: int) -> list[int]:
    """The node's process and its children (the engine's process, with ``engine_process``)."""
    pids = [pid]
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            pids += [int(c) for c in fh.read().split()]
    except OSError:
        pass
    return pids


def _cpu_s(pid: int) -> float:
    total = 0.0
    for p in _family(pid):
        try:
            total += _stat_cpu_s(f"/proc/{p}/stat")
        except OSError:   # the child ended
            pass
    return total


def _thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds (user+sys) of the threads of the node's process and its children by their
    operating-system name (the node names its own since the tree that added
    ``runtime/osthread.py``; older trees' show as ``python``); the middleware's threads
    together as ``dds``."""
    out: dict[str, float] = {}
    for p in _family(pid):
        try:
            tids = os.listdir(f"/proc/{p}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                with open(f"/proc/{p}/task/{tid}/comm") as fh:
                    name = fh.read().strip()
                cpu_s = _stat_cpu_s(f"/proc/{p}/task/{tid}/stat")
            except OSError:   # the thread ended
                continue
            name = "dds" if name.startswith("dds.") else name
            out[name] = out.get(name, 0.0) + cpu_s
    return out


def _threads_text(t0: dict[str, float], t1: dict[str, float], wall_s: float) -> str:
    """The busiest threads' share of a core over the span, e.g. ``dea_twin-engine 73 %``."""
    use = {k: 100.0 * (t1[k] - t0.get(k, 0.0)) / wall_s for k in t1}
    busy = sorted(((v, k) for k, v in use.items() if v >= 0.5), reverse=True)
    return ", ".join(f"{k} {v:.0f} %" for v, k in busy) or "none busy"


def _target_lag_ms(rate_hz: float) -> float:
    return 5.0 if rate_hz <= 50 else 1.0


class _Client:
    """The independent subscriber and command source (rclpy, its own context)."""

    def __init__(self, domain: int, n: int, change_hz: float) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import Trigger

        from dea_twin.bag.cdr import encode_float64_multi_array
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("bench_client", context=self.ctx)
        self.lock = threading.Lock()
        self.recv: list[tuple[int, int]] = []
        self.diag_raw: bytes | None = None
        self.diag_first: bytes | None = None   # the first /diagnostics of the measured span
        self.measuring = threading.Event()
        self.first_state = threading.Event()
        self.n, self.change_hz = n, change_hz
        i = np.arange(n)
        # two payloads: every actuator's value differs between them
        self.payloads = [encode_float64_multi_array((1500.0 + 1000.0 * ((i + j) % 2)).tolist())
                         for j in (0, 1)]
        self.sent = 0
        self.node.create_subscription(JointState, "/bench/state", self._on_state,
                                      QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
                                      raw=True)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10, raw=True)
        self.pub = self.node.create_publisher(Float64MultiArray, "/bench/commands", 10)
        self.reset = self.node.create_client(Trigger, "/bench/dea_twin/reset")
        self._Trigger = Trigger
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.stop = threading.Event()
        self.spin = threading.Thread(target=self._spin, daemon=True)
        self.spin.start()
        self.driver: threading.Thread | None = None

    def _spin(self) -> None:
        while not self.stop.is_set():
            self.ex.spin_once(timeout_sec=0.05)

    def _on_state(self, raw: bytes) -> None:
        t = time.time_ns()
        self.first_state.set()
        if self.measuring.is_set():
            sec, nsec = struct.unpack_from("<iI", raw, 4)
            with self.lock:
                self.recv.append((t, sec * 1_000_000_000 + nsec))

    def _on_diag(self, raw: bytes) -> None:
        if self.measuring.is_set():
            self.diag_raw = raw
            if self.diag_first is None:
                self.diag_first = raw

    def drive(self) -> None:
        def loop() -> None:
            period_ns = int(1e9 / self.change_hz)
            t0 = time.monotonic_ns()
            j = 0
            while not self.stop.is_set():
                d = t0 + j * period_ns - time.monotonic_ns()
                if d > 0:
                    self.stop.wait(d * 1e-9)
                self.pub.publish(self.payloads[j % 2])
                self.sent += 1
                j += 1
        self.driver = threading.Thread(target=loop, daemon=True)
        self.driver.start()

    def call_reset(self, timeout_s: float = 10.0) -> bool:
        if not self.reset.wait_for_service(timeout_sec=timeout_s):
            return False
        fut = self.reset.call_async(self._Trigger.Request())
        done = threading.Event()
        fut.add_done_callback(lambda f: done.set())
        return done.wait(timeout_s)

    def node_figures(self, first: bool = False) -> dict:
        raw = self.diag_first if first else self.diag_raw
        if raw is None:
            return {}
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.serialization import deserialize_message
        m = deserialize_message(raw, DiagnosticArray)
        for s in m.status:
            if s.name in ("/bench/dea_twin: engine", "/bench/dea_twin: integrator"):
                return {kv.key: kv.value for kv in s.values}
        return {}

    def close(self) -> None:
        import rclpy
        self.stop.set()
        if self.driver is not None:
            self.driver.join(2)
        self.spin.join(2)
        self.ex.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _idle_note() -> str:
    """How this machine's idle vCPUs wait, where that moves the figures: a KVM guest whose
    cpuidle driver is ``haltpoll`` halts a vCPU at once with ``guest_halt_poll_ns`` 0, and each
    wake-up of the integration thread then starts cold (msgs_doc/node.md)."""
    try:
        with open("/sys/devices/system/cpu/cpuidle/current_driver") as fh:
            driver = fh.read().strip()
        with open("/sys/module/haltpoll/parameters/guest_halt_poll_ns") as fh:
            poll_ns = int(fh.read().strip())
    except (OSError, ValueError):
        return ""
    return f", cpuidle {driver} (guest_halt_poll_ns {poll_ns})" if driver == "haltpoll" else ""


def run_once(n: int, rate_hz: float, seconds: float, *, tree: Path | None, cache_dir: str | None,
             record_dir: str | None, change_hz: float, domain: int, label: str = "",
             engine_process: bool = False) -> dict:
    """One node run: `tree` None is this checkout, else the exported baseline; with
    `engine_process`, the node's parameter of that name set."""
    tmp = tempfile.mkdtemp(prefix="dea_bbn_")
    yaml = Path(tmp) / "params.yaml"
    names = [f"a{i}" for i in range(n)]
    lines = ["/**:", "  ros__parameters:", f"    publish_rate: {float(rate_hz)!r}",
             f"    dt: {DT_S!r}", f"    actuators: [{', '.join(names)}]"]
    if engine_process:
        lines.append("    engine_process: true")
    bag = None
    if record_dir is not None:
        bag = os.path.join(record_dir, f"bank_{label}_{n}_{rate_hz:g}.mcap")
        lines.append(f"    record_path: '{bag}'")
    yaml.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + os.pathsep + env.get("PYTHONPATH", "")
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    proc = subprocess.Popen([sys.executable, "-m", "dea_twin.node", "--ros-args", "-r",
                             "__ns:=/bench", "--params-file", str(yaml)], env=env,
                            cwd=tmp, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err_lines: list[str] = []
    threading.Thread(target=lambda: err_lines.extend(proc.stderr), daemon=True).start()
    cl = _Client(domain, n, change_hz)
    try:
        if not cl.first_state.wait(300.0):
            raise RuntimeError(f"no state from the node in 300 s: {''.join(err_lines[-5:])}")
        t_end = time.monotonic() + 10
        while cl.pub.get_subscription_count() == 0 and time.monotonic() < t_end:
            time.sleep(0.01)
        cl.drive()
        time.sleep(1.5)                 # settle: first commands, page faults (not measured)
        if not cl.call_reset():
            raise RuntimeError("the node's ~/reset did not answer")
        time.sleep(0.2)
        cpu0, thr0, w0 = _cpu_s(proc.pid), _thread_cpu_s(proc.pid), time.monotonic()
        cl.measuring.set()
        time.sleep(seconds)             # the measured span itself, not a synchronisation
        t_wait = time.monotonic() + 3.0
        d0 = cl.diag_raw
        while cl.diag_raw is d0 and time.monotonic() < t_wait:
            time.sleep(0.05)            # one more /diagnostics inside the span
        cl.measuring.clear()
        cpu1, thr1, w1 = _cpu_s(proc.pid), _thread_cpu_s(proc.pid), time.monotonic()
        fig, fig0 = cl.node_figures(), cl.node_figures(first=True)
    finally:
        cl.close()
        proc.send_signal(2)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        if bag is not None:
            for p in Path(record_dir).glob(f"bank_{label}_{n}_{rate_hz:g}*"):
                p.unlink()
        for p in Path(tmp).iterdir():
            p.unlink()
        os.rmdir(tmp)
    with cl.lock:
        r = np.array(cl.recv, dtype=np.int64).reshape(-1, 2)
    wall = w1 - w0
    lat = (r[:, 0] - r[:, 1]) * 1e-6 if len(r) else np.array([np.nan])
    span_stamp = (r[-1, 1] - r[0, 1]) if len(r) > 1 else 0
    span_recv = (r[-1, 0] - r[0, 0]) if len(r) > 1 else 0
    expected = span_stamp * 1e-9 * rate_hz + 1 if span_stamp else np.nan
    f = lambda k: float(fig.get(k, "nan"))   # noqa: E731
    return {"n": n, "rate_hz": rate_hz, "label": label,
            "sim_over_wall": span_stamp / span_recv if span_recv else np.nan,
            "lat_p50_ms": float(np.percentile(lat, 50)), "lat_p99_ms": float(np.percentile(lat, 99)),
            "received": len(r), "expected": expected,
            "node_sim_over_wall": f("sim_over_wall_run"),
            "lag_p50_ms": f("lag_p50_run_ms"), "lag_p99_ms": f("lag_p99_run_ms"),
            "cpu_percent": 100.0 * (cpu1 - cpu0) / wall,
            "threads": _threads_text(thr0, thr1, wall),
            "sink_dropped": fig.get("sink_dropped", "?"), "exit": proc.returncode,
            "priority": fig.get("thread_priority", "?"),
            # trees before thread_priority_releases report none: "?"
            "releases": (int(fig["thread_priority_releases"]) -
                         int(fig0.get("thread_priority_releases", fig["thread_priority_releases"]))
                         if "thread_priority_releases" in fig else "?")}


def keeps(r: dict) -> bool:
    """Real time over the subscriber and the engine, and nothing lost on the way to the bag."""
    lag = _target_lag_ms(r["rate_hz"])
    return (r["sim_over_wall"] >= 0.99 and r["node_sim_over_wall"] >= 0.99
            and r["lag_p99_ms"] <= lag and str(r["sink_dropped"]) in ("0", "?")
            and r["received"] >= 0.99 * r["expected"])


def _line(r: dict) -> str:
    return (f"sim/wall {r['sim_over_wall']:.4f} (node {r['node_sim_over_wall']:.4f}), "
            f"lag p50/p99 {r['lag_p50_ms']:.2f}/{r['lag_p99_ms']:.2f} ms, "
            f"stamp->recv p50/p99 {r['lat_p50_ms']:.2f}/{r['lat_p99_ms']:.2f} ms, "
            f"states {r['received']}/{r['expected']:.0f}, CPU {r['cpu_percent']:.0f} %, "
            f"sink drops {r['sink_dropped']}, integration thread {r['priority']} "
            f"(SCHED_FIFO given up {r['releases']} times in the span); "
            f"threads: {r['threads']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="measured span per run")
    ap.add_argument("--configs", default="1000@50,300@500", help="N@rate_hz, comma-separated")
    ap.add_argument("--change-hz", type=float, default=100.0,
                    help="new voltage for every actuator this often (default 100)")
    ap.add_argument("--baseline", default="main", help="git revision of the baseline, or none")
    ap.add_argument("--no-record", action="store_true", help="run without recording a bag")
    ap.add_argument("--search", default="", help="publish rates to bisect the largest N at (this tree)")
    ap.add_argument("--max-n", type=int, default=4096)
    ap.add_argument("--engine-process", choices=("off", "on", "both"), default="both",
                    help="this tree's node as it is (off), with engine_process:=true (on), or "
                         "both, in turn (default)")
    a = ap.parse_args(argv)
    try:
        configs = [(int(c.split("@")[0]), float(c.split("@")[1])) for c in a.configs.split(",") if c]
        search = [float(x) for x in a.search.split(",") if x]
    except (ValueError, IndexError):
        print("bench_bank_node: error: --configs takes N@RATE,... and --search RATE,...",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="dea_bench_bank_node_") as work:
        record_dir = None if a.no_record else os.path.join(work, "bags")
        if record_dir:
            os.mkdir(record_dir)
        trees = {"off": [("new", None, None)], "on": [("new:process", None, None)],
                 "both": [("new", None, None), ("new:process", None, None)]}[a.engine_process]
        if a.baseline != "none":
            try:
                base = export_tree(a.baseline, work)
            except subprocess.CalledProcessError as exc:
                print(f"bench_bank_node: error: cannot export {a.baseline!r}: "
                      f"{exc.stderr.decode().strip()}", file=sys.stderr)
                return 2
            cache = os.path.join(work, "numba_cache")
            trees.insert(0, (f"base {a.baseline}", base, cache))
        print(f"bank node, dt {DT_S:g} s, every voltage changed at {a.change_hz:g} Hz, "
              f"recording {'off' if record_dir is None else 'on'}, {a.seconds:g} s per run, "
              f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}{_idle_note()}")
        domain = 100 + os.getpid() % 60
        rows = []
        for n, rate in configs:
            print(f"N = {n} at {rate:g} Hz (target: sim/wall >= 0.99, lag p99 <= "
                  f"{_target_lag_ms(rate):g} ms):", flush=True)
            for label, tree, cache in trees:
                domain += 1
                r = run_once(n, rate, a.seconds, tree=tree, cache_dir=cache,
                             record_dir=record_dir, change_hz=a.change_hz, domain=domain,
                             label=label.split()[0].replace(":", "_"),
                             engine_process=label.endswith(":process"))
                rows.append(r)
                print(f"  {label:>12s}: {'kept    ' if keeps(r) else 'NOT kept'} {_line(r)}",
                      flush=True)
        print("\nsummary (sim/wall over the subscriber; lag p50/p99 the engine's; CPU of the node):")
        print(f"  {'config':>10s} {'code':>12s} {'sim/wall':>9s} {'lag p50':>8s} {'lag p99':>8s} "
              f"{'CPU':>5s}  target")
        for r, (n, rate) in zip(rows, [c for c in configs for _ in trees]):
            lab = next(lb for lb, _, _ in trees if lb.split()[0].replace(":", "_") == r["label"])
            print(f"  {f'{n}@{rate:g}':>10s} {lab:>12s} {r['sim_over_wall']:9.4f} "
                  f"{r['lag_p50_ms']:6.2f}ms {r['lag_p99_ms']:6.2f}ms {r['cpu_percent']:4.0f}%  "
                  f"{'kept' if keeps(r) else 'NOT kept'}")
        for rate in search:
            print(f"\nlargest N at {rate:g} Hz (this tree):", flush=True)
            good, bad, nn = None, None, 2
            while nn <= a.max_n:
                domain += 1
                r = run_once(nn, rate, a.seconds, tree=None, cache_dir=None, record_dir=record_dir,
                             change_hz=a.change_hz, domain=domain, label="search",
                             engine_process=a.engine_process != "off")
                print(f"    N = {nn:5d}: {_line(r)}", flush=True)
                if not keeps(r):
                    bad = nn
                    break
                good, nn = nn, nn * 2
            lo = good or 1
            while bad is not None and bad - lo > max(1, lo // 8):
                mid = (lo + bad) // 2
                domain += 1
                r = run_once(mid, rate, a.seconds, tree=None, cache_dir=None,
                             record_dir=record_dir, change_hz=a.change_hz, domain=domain,
                             label="search", engine_process=a.engine_process != "off")
                print(f"    N = {mid:5d}: {_line(r)}", flush=True)
                lo, bad = (mid, bad) if keeps(r) else (lo, mid)
            print(f"  largest N kept: {good and lo}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
