"""A twin run recorded without ROS: the engine publishes through a BagSink what the node
publishes (the state and every output topic of the contract), 3 kV from step ~400."""
from __future__ import annotations

import threading
import time

from dea_twin.config import resolve

__all__ = ["engine_bag"]


def engine_bag(path, *, late_wakeup_s: float | None = None):
    """The engine (ROS-free) records into a bag through BagSink, publishing what the node
    publishes: the state and every output topic (`bag.contract.encode_outputs`).

    Lockstep by default (one publish period per batch). With `late_wakeup_s` the engine runs
    in real time and every wait for the next boundary oversleeps to that many seconds, so
    each batch catches up several publish boundaries and publishes them after it, as a late
    wake-up does. Returns the engine's final stats.
    """
    from dea_twin import __version__
    from dea_twin.bag import cdr, contract as C
    from dea_twin.bag.sink import BagSink
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.runtime.engine import Engine
    from dea_twin.runtime.sinks import PublishedMessage, RunInfo, SinkDispatcher
    rp = resolve("vhb4910")
    sink = BagSink(path, flush_interval_s=0.05)
    disp = SinkDispatcher([sink])
    topics = {"state": "/dea/state", "voltage_cmd": "/dea/voltage_cmd", "dummy_out": "/dea/dummy_out",
              "electrical": "/dea/electrical",
              "applied_input": "/dea/dea_twin/applied_input", "diagnostics": "/diagnostics"}
    reached = {"k": 0}
    cond = threading.Condition()

    def on_publish(s):
        data = cdr.encode_joint_state(s.stamp_ns, C.STATE_NAMES, s.position, s.velocity, s.effort)
        disp.emit(PublishedMessage(topics["state"], C.STATE_TYPE, None, time.time_ns(), data))
        for role, blob in C.encode_outputs(s.stamp_ns, s.outputs):
            disp.emit(PublishedMessage(topics[role], C.STATE_TYPE, None, time.time_ns(), blob))
        with cond:
            reached["k"] = s.step
            cond.notify_all()

    lockstep = late_wakeup_s is None
    integ = FixedStepDP5(rp.params, 1e-4)
    integ.advance_held(0.0, 0)      # compiled before the clock starts: no catch-up from it
    eng = Engine(integ, dt_ns=100_000, publish_stride=20, epoch_ns=0,
                 on_publish=on_publish, dispatcher=disp, lockstep=lockstep,
                 real_time_factor=0.0 if lockstep else 1.0)
    if not lockstep:
        eng._sleep_until_boundary = lambda: time.sleep(late_wakeup_s)
    disp.start()
    disp.emit(RunInfo(params=rp.as_dict(), dt_ns=100_000, preset=rp.preset, version=__version__,
                      epoch_ns=0, start_wall_ns=time.time_ns(), node_name="dea_twin",
                      namespace="/dea", mode="lockstep" if lockstep else "realtime",
                      publish_clock=False, first_step=0,
                      topics=topics))
    eng.start()
    with cond:
        assert cond.wait_for(lambda: reached["k"] >= 400, timeout=60)
    eng.submit(3000.0, time.monotonic_ns())
    with cond:   # 800 steps published past the step that took the command
        assert cond.wait_for(lambda: eng.u[0] == 3000.0 and reached["k"] >= eng.u_since[0] + 800,
                             timeout=60)
    stats = eng.stats()
    eng.stop()
    disp.stop(timeout_s=30)
    sink.close()
    return stats
