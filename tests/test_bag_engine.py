"""The bag sink on the node's real integration engine (ROS-free): replay must be bit for bit.

The engine (`dea_twin.runtime.engine`) runs in lockstep as fast as it can; commands,
a reset and a pause arrive from this thread at whatever step the engine has reached,
so the applied steps differ from run to run. The bag must reproduce each run exactly.
"""
from __future__ import annotations

import dataclasses
import threading
import time

from dea_twin.bag import cdr, contract as C
from dea_twin.bag.reader import scan
from dea_twin.bag.replay import replay
from dea_twin.bag.sink import BagSink
from dea_twin.runtime import sinks as sinks_mod


def _run_engine(path, steps_between: int = 400, changes=None):
    from dea_twin import __version__
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.runtime.engine import Engine
    from dea_twin.runtime.sinks import PublishedMessage, RunInfo, SinkDispatcher

    rp = resolve("vhb4910")
    if changes:
        rp = dataclasses.replace(rp, params=rp.params.replace(**changes))
    dt_ns = 100_000
    integ = FixedStepDP5(rp.params, dt_ns * 1e-9)
    integ.advance_held(0.0, 0)   # compile its kernel before the timed waits
    sink = BagSink(path, flush_interval_s=0.05)
    disp = SinkDispatcher([sink])
    topics = {"state": "/dea/state", "voltage_cmd": "/dea/voltage_cmd",
              "applied_input": "/dea/dea_twin/applied_input", "diagnostics": "/diagnostics"}
    reached = {}
    lock = threading.Condition()

    def on_publish(s):
        data = cdr.encode_joint_state(s.stamp_ns, C.STATE_NAMES, s.position, s.velocity, s.effort)
        disp.emit(PublishedMessage(topics["state"], C.STATE_TYPE, None, time.time_ns(), data))
        with lock:
            reached["k"] = s.step
            lock.notify_all()

    eng = Engine(integ, dt_ns=dt_ns, publish_stride=20, epoch_ns=0, on_publish=on_publish,
                 dispatcher=disp, lockstep=True, real_time_factor=0.0)
    disp.start()
    disp.emit(RunInfo(params=rp.as_dict(), dt_ns=dt_ns, preset=rp.preset, version=__version__,
                      epoch_ns=0, start_wall_ns=time.time_ns(), node_name="dea_twin",
                      namespace="/dea", mode="lockstep", publish_clock=False, first_step=0,
                      topics=topics))

    def wait_steps(n):
        with lock:
            k0 = reached.get("k", 0)
            assert lock.wait_for(lambda: reached.get("k", 0) >= k0 + n, timeout=60)

    eng.start()
    for u in (2000.0, 3000.0, 3000.0, 1500.0):
        wait_steps(steps_between)
        eng.submit(u, time.monotonic_ns())
        disp.emit(sinks_mod.CommandRecord(time.time_ns(), cdr.encode_float64(u), u, "accepted", u,
                                          topics["voltage_cmd"]))
    wait_steps(steps_between)
    assert eng.request("reset") is not None
    wait_steps(steps_between)
    eng.submit(2500.0, time.monotonic_ns())
    wait_steps(steps_between)
    eng.request("pause", True)
    eng.request("pause", False)
    wait_steps(steps_between)
    eng.stop()
    disp.stop(timeout_s=30)
    return sink


def test_engine_run_replays_bit_for_bit(tmp_path):
    path = tmp_path / "engine.mcap"
    sink = _run_engine(path)
    s = sink.status
    assert s.level == 0 and s.dropped == 0 and s.finished
    res = scan(path, keep_all=True)
    assert res.complete
    applied = [r for _, _, d in res.messages["/dea/dea_twin/applied_input"]
               for r in C.decode_applied(d)]
    causes = [r.event for r in applied]
    assert causes[0] == C.EVENT_START and C.EVENT_RESET in causes
    assert causes.count(C.EVENT_COMMAND) >= 3
    events = [e for e in res.metadata_record("dea_twin_events")["events"].split('"kind": ')[1:]]
    assert any(e.startswith('"reset"') for e in events)
    rep = replay(path, "twin")
    assert rep["bitwise_equal"], rep
    assert rep["messages_compared"] >= 140
    ref = replay(path, "reference", tolerance=1e-6)
    assert ref["passed"], ref


def test_amplifier_limited_run_replays_bit_for_bit(tmp_path):
    """Behind a current- and slew-limited amplifier the recorded commands replay the run bit
    for bit: the amplifier is part of the deterministic stepping, and the states' stresses are
    those at the voltage the membrane got."""
    path = tmp_path / "amp.mcap"
    _run_engine(path, changes={"amplifier_current_A": 2e-4, "amplifier_slew_V_s": 2e6})
    rep = replay(path, "twin")
    assert rep["bitwise_equal"], rep
    assert rep["messages_compared"] >= 140
