"""A slow disk under the recorder: every fsync stalls; the integrator must keep real time.

    python bench/reliability/slow_disk.py --seconds 20 --stall 0.5 --out slow_disk.json

The real engine (``dea_twin.runtime.engine.Engine``, ROS-free, the node's own) runs in real
time (vhb4910, dt = 1e-4 s, a state every 20 steps, a command every 10 ms) with the bag sink
attached, while ``os.fsync`` in this process sleeps ``--stall`` seconds per call: the bag
writer's thread stalls at every chunk, as on a slow or congested disk. Reported: the engine's
sim/wall and lag, the largest backlog of the writer, what was dropped, and whether the bag,
once drained, holds every state and replays bit for bit.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path


def slow_disk_run(path: str, seconds: float = 10.0, stall_s: float = 0.5) -> dict:
    from dea_twin import __version__
    from dea_twin.bag import cdr
    from dea_twin.bag import contract as C
    from dea_twin.bag.reader import scan
    from dea_twin.bag.replay import replay
    from dea_twin.bag.sink import BagSink
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.runtime.engine import Engine
    from dea_twin.runtime.sinks import PublishedMessage, RunInfo, SinkDispatcher

    real_fsync = os.fsync
    stalls = [0]

    def slow_fsync(fd):
        stalls[0] += 1
        time.sleep(stall_s)
        return real_fsync(fd)

    rp = resolve("vhb4910")
    dt_ns, stride = 100_000, 20
    integ = FixedStepDP5(rp.params, dt_ns * 1e-9)
    sink = BagSink(path)
    disp = SinkDispatcher([sink])
    topics = {"state": "/slow/state", "voltage_cmd": "/slow/voltage_cmd",
              "applied_input": "/slow/dea_twin/applied_input", "diagnostics": "/diagnostics"}
    seen = {"published": 0}
    lock = threading.Lock()

    def on_publish(s):
        data = cdr.encode_joint_state(s.stamp_ns, C.STATE_NAMES, s.position, s.velocity, s.effort)
        disp.emit(PublishedMessage(topics["state"], C.STATE_TYPE, None, s.stamp_ns, data))
        with lock:
            seen["published"] += 1

    epoch = time.time_ns()
    eng = Engine(integ, dt_ns=dt_ns, publish_stride=stride, epoch_ns=epoch,
                 on_publish=on_publish, dispatcher=disp, lockstep=False, nice_increment=0)
    os.fsync = slow_fsync
    max_queued = 0
    try:
        disp.start()
        disp.emit(RunInfo(params=rp.as_dict(), dt_ns=dt_ns, preset=rp.preset,
                          version=__version__, epoch_ns=epoch, start_wall_ns=time.time_ns(),
                          node_name="dea_twin", namespace="/slow", mode="real time",
                          publish_clock=False, first_step=0, topics=topics))
        eng.start()
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < seconds:
            i += 1
            eng.submit(2000.0 + 2000.0 * math.sin(2 * math.pi * 1.0 * i * 0.01),
                       time.monotonic_ns())
            rec = getattr(sink, "recorder", None)
            if rec is not None:
                max_queued = max(max_queued, rec.status.queued)
            time.sleep(0.01)
        eng.stop()   # then its figures: a state published after them would be one too many
        st = eng.stats(new_period=False)
        t_drain = time.monotonic()
        disp.stop(timeout_s=120)
        drain_s = time.monotonic() - t_drain
    finally:
        os.fsync = real_fsync
    status = sink.status
    res = scan(path)
    rep = replay(path, "twin")
    n_states = res.topic(topics["state"]).count if res.topic(topics["state"]) else 0
    return {
        "seconds": seconds, "stall_s": stall_s, "fsync_stalls": stalls[0],
        "sim_over_wall_run": st.sim_over_wall_run, "lag_p99_run_ms": st.lag_p99_run_ms,
        "lag_max_run_ms": st.lag_max_run_ms, "step_overruns": st.step_overruns,
        "published": st.published, "published_seen": seen["published"],
        "writer_max_queued": max_queued, "writer_dropped": status.dropped if status else None,
        "dispatcher_dropped": disp.dropped, "drain_s": round(drain_s, 2),
        "bag_complete": res.complete, "bag_states": n_states,
        "replay_bitwise": bool(rep["bitwise_equal"]), "replay_compared": rep["messages_compared"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--stall", type=float, default=0.5, help="seconds each fsync sleeps")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        r = slow_disk_run(str(Path(d) / "slow.mcap"), a.seconds, a.stall)
    print(json.dumps(r, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(r, indent=2))
    ok = (r["replay_bitwise"] and r["bag_states"] == r["published"] and r["bag_complete"]
          and abs(r["sim_over_wall_run"] - 1) < 0.01)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
