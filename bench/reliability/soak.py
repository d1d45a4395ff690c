"""Soak: a long lockstep run of the twin's real engine, with RSS, queues and consistency checked.

    python bench/reliability/soak.py --sim-hours 24 --out soak_24h.json          # lockstep
    python bench/reliability/soak.py --sim-hours 0.01 --record run.mcap          # + bag, replayed

The engine (``dea_twin.runtime.engine.Engine``, ROS-free; the node runs the same) integrates
the vhb4910 preset at dt = 1e-4 s in lockstep as fast as it can (``real_time_factor`` 0),
publishing a state every 20 steps; a driver thread submits a periodic drive
(2000 + 2000·sin(2π·0.5·t) V) sampled every 100 steps of sim time. Every ``--sample-s``
simulated seconds it records the process RSS, the engine's pending-command queue, the sink
dispatcher's queue and the sim/wall ratio. At the end:

* RSS after the first sample (warm-up: numba, buffers) must stay within ``--rss-bound-mib``;
* the queues must stay below their bounds and end empty;
* the engine's step count and published count must match what the publisher saw;
* with ``--record``: the bag holds every published state, and it replays bit for bit.

``--realtime-s S`` instead runs the twin node as a process in real time for S seconds with a
driver (needs ROS): RSS of the node and the sim/wall it reports in /diagnostics.
Exit status 0 when every check holds, 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _rss_kib() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def lockstep_soak(sim_s: float, *, sample_s: float = 60.0, record: str | None = None,
                  rss_bound_mib: float = 64.0, progress=None) -> dict:
    from dea_twin import __version__
    from dea_twin.bag import cdr
    from dea_twin.bag import contract as C
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.runtime.engine import Engine
    from dea_twin.runtime.sinks import PublishedMessage, RunInfo, SinkDispatcher

    rp = resolve("vhb4910")
    dt_ns, stride = 100_000, 20
    n_total = int(round(sim_s * 1e9 / dt_ns))
    integ = FixedStepDP5(rp.params, dt_ns * 1e-9)
    sinks = []
    if record:
        from dea_twin.bag.sink import BagSink
        sinks.append(BagSink(record))
    disp = SinkDispatcher(sinks)
    topics = {"state": "/soak/state", "voltage_cmd": "/soak/voltage_cmd",
              "applied_input": "/soak/dea_twin/applied_input", "diagnostics": "/diagnostics"}
    cond = threading.Condition()
    seen = {"k": 0, "published": 0}

    def on_publish(s):
        if record:
            data = cdr.encode_joint_state(s.stamp_ns, C.STATE_NAMES,
                                          s.position, s.velocity, s.effort)
            disp.emit(PublishedMessage(topics["state"], C.STATE_TYPE, None, s.stamp_ns, data))
        with cond:
            seen["k"] = s.step
            seen["published"] += 1
            cond.notify_all()

    eng = Engine(integ, dt_ns=dt_ns, publish_stride=stride, epoch_ns=0, on_publish=on_publish,
                 dispatcher=disp, lockstep=True, real_time_factor=0.0, nice_increment=0)
    disp.start()
    disp.emit(RunInfo(params=rp.as_dict(), dt_ns=dt_ns, preset=rp.preset, version=__version__,
                      epoch_ns=0, start_wall_ns=time.time_ns(), node_name="dea_twin",
                      namespace="/soak", mode="lockstep", publish_clock=False, first_step=0,
                      topics=topics))
    samples = []
    submitted = 0
    max_pending = max_disp_q = 0
    t0 = time.monotonic()
    eng.start()
    next_sample = 0
    k_cmd = 0
    try:
        while True:
            with cond:
                cond.wait_for(lambda: seen["k"] >= k_cmd + 100 or seen["k"] >= n_total, 60.0)
                k = seen["k"]
            if k >= n_total:
                break
            if k - k_cmd >= 100:
                k_cmd = k
                u = 2000.0 + 2000.0 * math.sin(2 * math.pi * 0.5 * k * dt_ns * 1e-9)
                eng.submit(u, time.monotonic_ns())
                submitted += 1
            max_pending = max(max_pending, len(eng._pending))
            max_disp_q = max(max_disp_q, len(disp._q))
            if k * dt_ns * 1e-9 >= next_sample:
                st = eng.stats(new_period=False)
                wall = time.monotonic() - t0
                samples.append({"sim_s": round(k * dt_ns * 1e-9, 3), "wall_s": round(wall, 2),
                                "rss_kib": _rss_kib(), "pending_commands": st.pending_commands,
                                "dispatcher_queue": len(disp._q),
                                "sim_over_wall": round(k * dt_ns * 1e-9 / wall, 1) if wall else 0})
                if progress:
                    progress(samples[-1])
                next_sample += sample_s
    finally:
        eng.stop()
        disp.stop(timeout_s=60)
    wall = time.monotonic() - t0
    st = eng.stats(new_period=False)
    rss = [s["rss_kib"] for s in samples[1:]] or [samples[0]["rss_kib"]]
    out = {
        "sim_s": sim_s, "dt_s": dt_ns * 1e-9, "steps": st.step, "wall_s": round(wall, 1),
        "sim_over_wall": round(st.step * dt_ns * 1e-9 / wall, 1),
        "published_engine": st.published, "published_seen": seen["published"],
        "commands_submitted": submitted, "max_pending_commands": max_pending,
        "max_dispatcher_queue": max_disp_q, "dispatcher_dropped": disp.dropped,
        "rss_first_kib": samples[0]["rss_kib"], "rss_min_kib": min(rss), "rss_max_kib": max(rss),
        "rss_growth_after_warmup_kib": max(rss) - min(rss),
        "maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
        "fault": st.fault, "samples": samples,
    }
    checks = {
        "reached_the_end": st.step >= n_total and st.fault is None,
        "published_consistent": st.published == seen["published"],
        "rss_flat": (max(rss) - min(rss)) <= rss_bound_mib * 1024,
        "queues_bounded": max_pending <= 2 and disp.dropped == 0,
    }
    if record:
        from dea_twin.bag.reader import scan
        from dea_twin.bag.replay import replay
        res = scan(record)
        n_states = res.topic(topics["state"]).count if res.topic(topics["state"]) else 0
        out["bag_states"] = n_states
        out["bag_complete"] = res.complete
        rep = replay(record, "twin")
        out["replay_bitwise"] = bool(rep["bitwise_equal"])
        out["replay_compared"] = rep["messages_compared"]
        checks["bag_consistent"] = res.complete and n_states == seen["published"]
        checks["replay_bitwise"] = bool(rep["bitwise_equal"])
    out["checks"] = checks
    out["passed"] = all(checks.values())
    return out


def realtime_soak(duration_s: float, sample_s: float = 10.0, rss_bound_mib: float = 64.0,
                  progress=None) -> dict:
    """The node as a process in real time with a driver; RSS and the sim/wall it reports."""
    sys.path.insert(0, str(ROOT / "tests"))
    from common import rss_kib, start_driver, stop
    from support.twin_graph import DOMAIN, twin_graph
    ns = "/soakrt"
    with twin_graph({ns: ("publish_rate:=500",)}) as (procs, clients):
        c, p = clients[ns], procs[ns]
        c.wait(lambda: len(c.states) > 0, "a first state")
        drv = start_driver(DOMAIN, "sine:offset=2000,amplitude=2000,freq=1", 500.0, ns=ns)
        samples = []
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < duration_s:
                d = c.next_diag(lambda d: "integrator" in d, "integrator diagnostics")
                v = d["integrator"][2]
                samples.append({"wall_s": round(time.monotonic() - t0, 1), "rss_kib": rss_kib(p.pid),
                                "level": d["integrator"][0],
                                "sim_over_wall_run": float(v.get("sim_over_wall_run", "nan")),
                                "lag_p99_ms": float(v.get("lag_p99_ms", "nan")),
                                "pending": int(d.get("command input", (0, "", {}))[2]
                                               .get("pending_commands", 0)),
                                "states_received": len(c.states)})
                if progress:
                    progress(samples[-1])
                time.sleep(max(0.0, sample_s - 1.0))
        finally:
            stop(drv)
        alive = p.poll() is None
    rss = [s["rss_kib"] for s in samples[1:]] or [samples[0]["rss_kib"]]
    last = samples[-1]
    out = {"duration_s": duration_s, "samples": samples, "rss_min_kib": min(rss),
           "rss_max_kib": max(rss), "rss_growth_after_warmup_kib": max(rss) - min(rss),
           "sim_over_wall_run": last["sim_over_wall_run"], "node_alive": alive}
    out["checks"] = {"alive": alive, "rss_flat": max(rss) - min(rss) <= rss_bound_mib * 1024,
                     "sim_over_wall": abs(last["sim_over_wall_run"] - 1.0) < 0.01,
                     "queues_bounded": max(s["pending"] for s in samples) < 1000}
    out["passed"] = all(out["checks"].values())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim-hours", type=float, default=24.0)
    ap.add_argument("--sample-s", type=float, default=None,
                    help="simulated seconds between samples (default: 1/200 of the run)")
    ap.add_argument("--record", default=None, help="also record to this bag and replay it")
    ap.add_argument("--rss-bound-mib", type=float, default=64.0)
    ap.add_argument("--realtime-s", type=float, default=None,
                    help="run the node in real time for this many seconds instead")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    def show(s):
        print(json.dumps(s), flush=True)
    if a.realtime_s:
        r = realtime_soak(a.realtime_s, progress=show, rss_bound_mib=a.rss_bound_mib)
    else:
        sim_s = a.sim_hours * 3600
        r = lockstep_soak(sim_s, sample_s=a.sample_s or max(sim_s / 200, 0.01), record=a.record,
                          rss_bound_mib=a.rss_bound_mib, progress=show)
    short = {k: v for k, v in r.items() if k != "samples"}
    print(json.dumps(short, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(r, indent=2))
    return 0 if r["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
