"""Bag recording costs: caller-thread cost per record call, write throughput, real-time lag.

Run: ``/work/venv/bin/python bench/bench_bag.py [--messages N] [--repeats R] [--rt-seconds S]``

1. Cost on the caller's thread (what lands on the node's real-time loop) of one
   ``Recorder.record_state`` / ``record_applied`` call, against two baselines
   measured in the same repeat: a bare ``deque.append`` of the same tuple (the
   floor of any queue hand-off) and one publish period of integration (20 steps
   of ``FixedStepDP5.advance_held`` at dt = 1e-4 s, i.e. 500 Hz publishing).
2. Write throughput of a long synthetic run through the threaded recorder
   (messages/s, MB/s of payload and of file), against the same messages written
   synchronously with a bare ``mcap.writer.Writer`` in the same repeat.
3. Lag of the node's integration engine in real time (dt = 1e-4 s, 500 Hz
   publishing), p50/p99/max over `--rt-seconds`, without and with the bag sink.

Figures are medians over the repeats; ratios are medians of per-repeat ratios.
"""
from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dea_twin.bag import cdr, contract as C  # noqa: E402
from dea_twin.bag.recorder import Recorder  # noqa: E402
from dea_twin.config import resolve  # noqa: E402
from dea_twin.integrate import FixedStepDP5  # noqa: E402


def _state_payload(rp):
    integ = FixedStepDP5(rp.params, 1e-4)
    integ.advance_held(2000.0, 100)
    return C.encode_state(10_000_000, integ.y, integ.f, 2000.0, rp.params)


def caller_cost(rp, tmp: Path, n: int, burst: int = 100) -> dict:
    """ns per call; record calls in bursts of `burst` with the writer drained in between
    (the node's pattern: a few records per publish period), and as one flood of `n`."""
    payload = _state_payload(rp)
    integ = FixedStepDP5(rp.params, 1e-4)
    integ.advance_held(2000.0, 20)
    m = 2000
    t = time.perf_counter_ns()
    for _ in range(m):
        integ.advance_held(2000.0, 20)
    period_ns = (time.perf_counter_ns() - t) / m
    q: collections.deque = collections.deque()
    item = (None, "/state", payload, 0, 0)
    t = time.perf_counter_ns()
    for _ in range(n):
        q.append(item)
    deque_ns = (time.perf_counter_ns() - t) / n
    rec = Recorder(tmp / "cost.mcap")
    rec.record_metadata(rp, dt_s=1e-4, epoch_ns=0)
    out = {}
    for name, call in (("record_state", lambda k: rec.record_state(payload, k)),
                       ("record_applied", lambda k: rec.record_applied(k, 1000.0 + k, "command"))):
        total = 0
        for b in range(n // burst):
            while rec.status.queued:      # let the writer drain between bursts
                time.sleep(0.001)
            t = time.perf_counter_ns()
            for k in range(b * burst, (b + 1) * burst):
                call(k)
            total += time.perf_counter_ns() - t
        out[f"{name}_ns"] = total / (n // burst * burst)
        t = time.perf_counter_ns()
        for k in range(n):
            call(n + k)
        out[f"{name}_flood_ns"] = (time.perf_counter_ns() - t) / n
    s = rec.close()
    assert s.dropped == 0 and s.level == 0, s
    return {"deque_ns": deque_ns, "publish_period_integration_ns": period_ns, **out}


def throughput(rp, tmp: Path, n: int) -> dict:
    from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    from dea_twin.bag.msgdefs import schema_text
    payload = _state_payload(rp)
    path = tmp / "tp.mcap"
    t = time.perf_counter()
    rec = Recorder(path)
    rec.record_metadata(rp, dt_s=1e-4, epoch_ns=0)
    for k in range(n):
        rec.record_state(payload, k * 2_000_000)
        if k % 50 == 0:
            rec.record_applied(k * 20, float(k), "command")
    s = rec.close()
    wall = time.perf_counter() - t
    assert s.dropped == 0 and s.level == 0, s
    msgs = s.written - 1
    size = path.stat().st_size
    base = tmp / "base.mcap"
    t = time.perf_counter()
    with open(base, "wb") as f:
        w = Writer(f, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile=Profile.ROS2, library="bench")
        sid = w.register_schema(C.STATE_TYPE, SchemaEncoding.ROS2,
                                schema_text(C.STATE_TYPE).encode())
        cid = w.register_channel("/state", MessageEncoding.CDR, sid)
        for k in range(msgs):
            w.add_message(cid, k * 2_000_000, payload, k * 2_000_000, k)
        w.finish()
    base_wall = time.perf_counter() - t
    return {"messages": msgs, "wall_s": wall, "msgs_per_s": msgs / wall,
            "payload_MB_per_s": s.bytes_written / wall / 1e6, "file_MB_per_s": size / wall / 1e6,
            "file_bytes": size, "payload_bytes": s.bytes_written,
            "baseline_msgs_per_s": msgs / base_wall}


def rt_lag(rp, tmp: Path, seconds: float, with_bag: bool) -> dict:
    from dea_twin.runtime.engine import Engine
    from dea_twin.runtime.sinks import PublishedMessage, RunInfo, SinkDispatcher
    integ = FixedStepDP5(rp.params, 1e-4)
    integ.advance_held(0.0, 1)
    integ.reset(k0=0)
    sinks = []
    if with_bag:
        from dea_twin.bag.sink import BagSink
        sinks.append(BagSink(tmp / "rt.mcap"))
    disp = SinkDispatcher(sinks)

    def on_publish(s):
        if disp.active:
            data = cdr.encode_joint_state(s.stamp_ns, C.STATE_NAMES,
                                          s.position, s.velocity, s.effort)
            disp.emit(PublishedMessage("/state", C.STATE_TYPE, None, time.time_ns(), data))

    eng = Engine(integ, dt_ns=100_000, publish_stride=20, epoch_ns=time.time_ns(),
                 on_publish=on_publish, dispatcher=disp)
    disp.start()
    disp.emit(RunInfo(params=rp.as_dict(), dt_ns=100_000, preset=rp.preset, version="bench",
                      epoch_ns=eng.epoch_ns, start_wall_ns=time.time_ns(), node_name="bench",
                      namespace="/", mode="realtime", publish_clock=False, first_step=0,
                      topics={"state": "/state"}))
    eng.start()
    t_end = time.monotonic() + seconds
    u = 0.0
    while time.monotonic() < t_end:
        u = 4000.0 - u
        eng.submit(u, time.monotonic_ns())   # a command every 10 ms: 100 Hz
        time.sleep(0.01)
    st = eng.stats(new_period=False)
    eng.stop()
    disp.stop(timeout_s=10)
    return {"lag_p50_ms": st.lag_p50_run_ms, "lag_p99_ms": st.lag_p99_run_ms,
            "lag_max_ms": st.lag_max_run_ms, "sim_over_wall": st.sim_over_wall_run}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rt-seconds", type=float, default=3.0)
    args = ap.parse_args()
    rp = resolve("vhb4910")
    FixedStepDP5(rp.params, 1e-4).advance_held(0.0, 10)   # numba cache load
    costs, tps, lag0, lag1 = [], [], [], []
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for _ in range(args.repeats):
            costs.append(caller_cost(rp, tmp, 100_000))
            tps.append(throughput(rp, tmp, args.messages))
            if args.rt_seconds > 0:
                lag0.append(rt_lag(rp, tmp, args.rt_seconds, False))
                lag1.append(rt_lag(rp, tmp, args.rt_seconds, True))
    med = lambda rows, k: statistics.median(r[k] for r in rows)  # noqa: E731
    ratio = lambda rows, a, b: statistics.median(r[a] / r[b] for r in rows)  # noqa: E731
    print(f"bench_bag: {args.repeats} repeats, {os.cpu_count()} CPUs, Python {sys.version.split()[0]}")
    print("1) cost on the caller's thread per call")
    print(f"   deque.append baseline           {med(costs, 'deque_ns'):8.0f} ns   1.00")
    for k in ("record_state_ns", "record_applied_ns", "record_state_flood_ns",
              "record_applied_flood_ns"):
        label = k[:-3].replace("_flood", " (flood)")
        print(f"   {label:32s} {med(costs, k):8.0f} ns   {ratio(costs, k, 'deque_ns'):6.2f}x "
              f"deque, {100 * ratio(costs, k, 'publish_period_integration_ns'):6.2f}% of a "
              "publish period's integration")
    print(f"   20 DP5 steps (one 500 Hz period) {med(costs, 'publish_period_integration_ns'):7.0f} ns"
          " (advance_held call, writer idle)")
    print(f"2) write throughput, {tps[0]['messages']} messages (JointState + applied input)")
    print(f"   threaded recorder   {med(tps, 'msgs_per_s'):10.0f} msg/s   "
          f"{med(tps, 'payload_MB_per_s'):6.1f} MB/s payload   {med(tps, 'file_MB_per_s'):6.2f} MB/s "
          f"file (zstd: {tps[0]['file_bytes'] / tps[0]['payload_bytes']:.3f} of payload)")
    print(f"   bare mcap Writer    {med(tps, 'baseline_msgs_per_s'):10.0f} msg/s   "
          f"ratio recorder/bare {ratio(tps, 'msgs_per_s', 'baseline_msgs_per_s'):.2f}")
    if lag0:
        print(f"3) engine lag in real time, dt 1e-4 s, 500 Hz publishing, {args.rt_seconds:g} s")
        for name, rows in (("without bag", lag0), ("with bag sink", lag1)):
            print(f"   {name:14s} p50 {med(rows, 'lag_p50_ms'):6.3f} ms  p99 "
                  f"{med(rows, 'lag_p99_ms'):6.3f} ms  max {med(rows, 'lag_max_ms'):6.3f} ms  "
                  f"sim/wall {med(rows, 'sim_over_wall'):.4f}")
        print(f"   p99 ratio with/without: {statistics.median(b['lag_p99_ms'] / a['lag_p99_ms'] for a, b in zip(lag0, lag1)):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
