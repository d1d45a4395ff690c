"""Cost of the live Foxglove sink per published state, against no sink in the same run.

Run: ``.venv/bin/python bench/bench_foxglove.py [--states N] [--repeats R] [--rt-seconds S]``
(on a shared machine: ``flock /tmp/dea_cpu.lock ...``).

1. Dispatcher-thread cost of one ``FoxgloveSink.on_published`` call with a state's CDR
   (the hook runs on the node's sink thread, never on the integration thread): with no
   client, and with a Foxglove protocol client subscribed (``tests/foxglove/live_client.mjs``
   over a real WebSocket; needs Node.js) at the default 30 Hz thinning and unthinned
   (every state sent), against a no-op sink's call in the same repeat.
2. The real-time loop (the twin's Engine, dt = 1e-4 s, 500 Hz publishing, commands at
   100 Hz): integration lag p50/p99/max and whole-process CPU time per published state,
   without any sink, with a no-op sink that wants CDR (the floor the node pays once any
   sink, e.g. the bag, wants CDR: the dispatcher queue and the serialization), and with the
   Foxglove sink serving a subscribed client at its default 30 Hz and with thinning off
   (every state: the heaviest case), in the same repeat. CPU is this process's (the client is another process).

Figures are medians over the repeats; ratios are medians of per-repeat ratios.
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dea_twin.bag import cdr, contract as C  # noqa: E402
from dea_twin.config import resolve  # noqa: E402
from dea_twin.foxglove import FoxgloveSink  # noqa: E402
from dea_twin.integrate import FixedStepDP5  # noqa: E402
from dea_twin.runtime.sinks import PublishedMessage, RunInfo, Sink, SinkDispatcher  # noqa: E402

TOPICS = {"state": "/state", "voltage_cmd": "/voltage_cmd", "diagnostics": "/diagnostics",
          "applied_input": "/dea_twin/applied_input"}


def _info(rp) -> RunInfo:
    return RunInfo(params=rp.as_dict(), dt_ns=100_000, preset=rp.preset, version="bench",
                   epoch_ns=0, start_wall_ns=time.time_ns(), node_name="bench", namespace="/",
                   mode="realtime", publish_clock=False, first_step=0, topics=TOPICS)


def _payload(rp) -> bytes:
    integ = FixedStepDP5(rp.params, 1e-4)
    integ.advance_held(2000.0, 100)
    return C.encode_state(10_000_000, integ.y, integ.f, 2000.0, rp.params)


class Client:
    """A subscribed Foxglove protocol client (Node.js), or None where Node.js is missing."""

    def __init__(self, js_dir: Path | None, sink: FoxgloveSink) -> None:
        self.p = None
        if js_dir is None:
            return
        self.p = subprocess.Popen(["node", str(js_dir / "live_client.mjs"), sink.url, "100000000",
                                   "600000", "/state"], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        end = time.monotonic() + 20.0
        while sink.subscriptions < 1:
            if time.monotonic() > end or self.p.poll() is not None:
                raise RuntimeError("the Foxglove client did not subscribe within 20 s")
            time.sleep(0.01)

    def close(self) -> None:
        if self.p is not None:
            self.p.kill()
            self.p.wait(5)


def hook_cost(rp, n: int, js_dir: Path | None) -> dict:
    payload = _payload(rp)
    recs = [PublishedMessage("/state", C.STATE_TYPE, None, k * 2_000_000, payload)
            for k in range(n)]
    out = {}

    def timed(sink) -> float:
        t = time.perf_counter_ns()
        for r in recs:
            sink.on_published(r)
        return (time.perf_counter_ns() - t) / n

    out["noop_ns"] = timed(Sink())
    for name, rate, with_client in (("no_client", 30.0, False), ("client_30hz", 30.0, True),
                                    ("client_every_state", 0.0, True)):
        if with_client and js_dir is None:
            continue
        sink = FoxgloveSink(port=0, max_rate_hz=rate)
        sink.on_start(_info(rp))
        client = Client(js_dir if with_client else None, sink)
        try:
            out[f"{name}_ns"] = timed(sink)
        finally:
            sink.close()      # the server closes the connection first: the client ends cleanly
            client.close()
    return out


class _CdrSink(Sink):
    wants_cdr = True     # what the node always pays once any sink wants CDR (the bag, Foxglove)


def rt_run(rp, seconds: float, js_dir: Path | None, mode: str) -> dict:
    from dea_twin.runtime.engine import Engine
    integ = FixedStepDP5(rp.params, 1e-4)
    integ.advance_held(0.0, 1)
    integ.reset(k0=0)
    sinks, sink, client = [], None, None
    if mode in ("foxglove", "foxglove30"):
        sink = FoxgloveSink(port=0, max_rate_hz=0.0 if mode == "foxglove" else 30.0)
        sinks.append(sink)
    elif mode == "noop":
        sinks.append(_CdrSink())
    disp = SinkDispatcher(sinks)

    def on_publish(s):
        if disp.active:   # what the node does: the message, its CDR (here encoded in place)
            data = cdr.encode_joint_state(s.stamp_ns, C.STATE_NAMES,
                                          s.position, s.velocity, s.effort)
            disp.emit(PublishedMessage("/state", C.STATE_TYPE, None, time.time_ns(), data))

    eng = Engine(integ, dt_ns=100_000, publish_stride=20, epoch_ns=time.time_ns(),
                 on_publish=on_publish, dispatcher=disp)
    disp.start()
    disp.emit(_info(rp))
    if sink is not None:
        assert disp.flush(5.0)
        client = Client(js_dir, sink)
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    eng.start()
    t_end = time.monotonic() + seconds
    u = 0.0
    while time.monotonic() < t_end:
        u = 4000.0 - u
        eng.submit(u, time.monotonic_ns())
        time.sleep(0.01)
    st = eng.stats(new_period=False)
    eng.stop()
    disp.flush(10.0)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    disp.stop(timeout_s=10)   # closes the sink's server
    if client is not None:
        client.close()
    cpu_s = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {"lag_p50_ms": st.lag_p50_run_ms, "lag_p99_ms": st.lag_p99_run_ms,
            "lag_max_ms": st.lag_max_run_ms, "published": st.published,
            "cpu_us_per_state": 1e6 * cpu_s / max(st.published, 1),
            "logged": sink.logged if sink is not None else 0}


def install_js(tmp: Path) -> Path | None:
    if not (shutil.which("node") and shutil.which("npm")):
        print("   (Node.js missing: no subscribed-client figures)")
        return None
    d = tmp / "js"
    shutil.copytree(ROOT / "tests" / "foxglove", d)
    subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--prefer-offline"], cwd=d,
                   check=True, capture_output=True, timeout=300)
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", type=int, default=50_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rt-seconds", type=float, default=3.0)
    args = ap.parse_args()
    rp = resolve("vhb4910")
    FixedStepDP5(rp.params, 1e-4).advance_held(0.0, 10)   # numba cache load
    hooks, rt0, rtn, rt30, rt1 = [], [], [], [], []
    with tempfile.TemporaryDirectory() as d:
        js = install_js(Path(d))
        for _ in range(args.repeats):
            hooks.append(hook_cost(rp, args.states, js))
            if args.rt_seconds > 0:
                rt0.append(rt_run(rp, args.rt_seconds, js, "none"))
                rtn.append(rt_run(rp, args.rt_seconds, js, "noop"))
                rt30.append(rt_run(rp, args.rt_seconds, js, "foxglove30"))
                rt1.append(rt_run(rp, args.rt_seconds, js, "foxglove"))
    med = lambda rows, k: statistics.median(r[k] for r in rows)  # noqa: E731
    ratio = lambda rows, a, b: statistics.median(r[a] / r[b] for r in rows)  # noqa: E731
    print(f"bench_foxglove: {args.repeats} repeats, {os.cpu_count()} CPUs, "
          f"Python {sys.version.split()[0]}")
    print(f"1) dispatcher-thread cost of on_published per state ({args.states} states)")
    print(f"   no-op sink (baseline)            {med(hooks, 'noop_ns'):8.0f} ns   1.00")
    for k, label in (("no_client_ns", "Foxglove, no client"),
                     ("client_30hz_ns", "Foxglove, client, 30 Hz thinning"),
                     ("client_every_state_ns", "Foxglove, client, every state")):
        if k in hooks[0]:
            print(f"   {label:32s} {med(hooks, k):8.0f} ns   {ratio(hooks, k, 'noop_ns'):6.1f}x")
    if rt0:
        print(f"2) real-time loop, dt 1e-4 s, 500 Hz publishing, {args.rt_seconds:g} s per run")
        for name, rows in (("no sink", rt0), ("no-op CDR sink", rtn),
                           ("Foxglove, 30 Hz", rt30), ("Foxglove, all", rt1)):
            print(f"   {name:18s} lag p50 {med(rows, 'lag_p50_ms'):6.3f} ms  p99 "
                  f"{med(rows, 'lag_p99_ms'):6.3f} ms  max {med(rows, 'lag_max_ms'):6.3f} ms  "
                  f"CPU {med(rows, 'cpu_us_per_state'):6.1f} us/state")
        for rows, name in ((rt30, "Foxglove, 30 Hz"), (rt1, "Foxglove, all")):
            for base, label in ((rt0, "no sink"), (rtn, "no-op CDR sink")):
                pair = lambda k: statistics.median(b[k] / a[k]  # noqa: E731
                                                   for a, b in zip(base, rows))
                print(f"   {name} vs {label:15s}: lag p99 {pair('lag_p99_ms'):.2f}x, "
                      f"CPU per state {pair('cpu_us_per_state'):.2f}x")
        print(f"   states sent to the client per run: {med(rt30, 'logged'):.0f} (30 Hz), "
              f"{med(rt1, 'logged'):.0f} (all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
