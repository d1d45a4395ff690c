"""The integration thread and the sink dispatcher, without ROS (exact checks, lockstep)."""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np

from dea_twin.config import resolve
from dea_twin.integrate import FixedStepDP5
from dea_twin.runtime.engine import LAG_BIN_NS, Engine
from dea_twin.runtime.sinks import AppliedInput, CallbackSink, RunEvent, Sample, SinkDispatcher
from support.waits import wait_delivered


def _engine(records, *, stride=10, timeout_s=0.0, sample_period_s=None):
    rp = resolve("vhb4910")
    integ = FixedStepDP5(rp.params, 1e-4)
    states = []
    disp = SinkDispatcher([CallbackSink(on_applied=records.append, on_event=records.append,
                                        on_sample=records.append, sample_period_s=sample_period_s)])
    disp.start()
    eng = Engine(integ, dt_ns=100_000, publish_stride=stride, epoch_ns=0, on_publish=states.append,
                 dispatcher=disp, lockstep=True, real_time_factor=0.0,
                 command_timeout_s=timeout_s)
    return rp, eng, disp, states


def _assert_replays(rp, applied, last):
    """The per-step inputs rebuilt from the AppliedInput records alone, integrated offline,
    end bit for bit in the last published state."""
    u = np.zeros(last.step)
    for a in applied:
        u[a.step:] = a.voltage_V
    ref = FixedStepDP5(rp.params, 1e-4)
    ref.advance_held(u)
    assert tuple(ref.y.tolist()) == last.actuators[0].y


def test_package_import_does_not_import_rclpy():
    code = ("import sys, dea_twin.node, dea_twin.node.commands, dea_twin.runtime.sinks, "
            "dea_twin.runtime.engine; assert 'rclpy' not in sys.modules, 'rclpy imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_lockstep_run_is_bit_identical_to_the_recorded_inputs():
    records = []
    rp, eng, disp, states = _engine(records)
    eng.start()
    # commands are applied at the engine's current step in lockstep mode
    for v in (1000.0, 2500.0, 0.0, 4000.0):
        eng.submit(v, 0)
        wait_delivered(lambda: any(isinstance(r, AppliedInput) and r.voltage_V == v and r.cause == "command"
                          for r in records), f"{v} V applied", eng.dispatcher)
    eng.stop()
    disp.stop()
    applied = [r for r in records if isinstance(r, AppliedInput)]
    assert applied[0] == AppliedInput(0, 0.0, "start")
    assert [r.voltage_V for r in applied[1:]] == [1000.0, 2500.0, 0.0, 4000.0]
    # the first command may come before the engine's first step: applied at step 0 then, after
    # the start's record (the later one holds); each other command came after a step
    assert applied[1].step >= 0 and all(a.step < b.step for a, b in zip(applied[1:], applied[2:]))
    assert [r.kind for r in records if isinstance(r, RunEvent)] == ["stop"]
    _assert_replays(rp, applied, states[-1])
    assert all(s.step % 10 == 0 for s in states)
    assert all(s.stamp_ns == s.step * 100_000 for s in states)


def test_command_wait_applies_each_answer_at_the_step_it_answers():
    """Lockstep with `command_wait`: a controller thread answers every published state a
    little later (as over ROS); each answer holds from the step of the state it answered,
    and the recorded inputs still replay bit for bit."""
    import queue
    import threading
    records, answered = [], []
    rp = resolve("vhb4910")
    disp = SinkDispatcher([CallbackSink(on_applied=records.append)])
    disp.start()
    inbox: queue.Queue = queue.Queue()
    states = []

    def on_publish(s):
        states.append(s)
        inbox.put(s.step)
    eng = Engine(FixedStepDP5(rp.params, 1e-4), dt_ns=100_000, publish_stride=20, epoch_ns=0,
                 on_publish=on_publish, dispatcher=disp, lockstep=True, real_time_factor=0.0,
                 command_wait_s=30.0)

    def controller():
        for j in range(60):
            step = inbox.get(timeout=30.0)
            time.sleep(0.001 * (j % 3))          # answers come late, by varying amounts
            answered.append((step, 1000.0 + 300.0 * (j % 7)))
            eng.submit(answered[-1][1], time.monotonic_ns())
    th = threading.Thread(target=controller, daemon=True)
    eng.start()
    th.start()
    th.join(60.0)
    assert not th.is_alive(), "the controller thread did not get 60 states"
    wait_delivered(lambda: sum(isinstance(r, AppliedInput) and r.cause == "command"
                               for r in records) >= 60, "60 answers applied", disp)
    eng.stop()
    disp.stop()
    cmds = [(r.step, r.voltage_V) for r in records if r.cause == "command"]
    assert cmds == answered
    assert eng.stats(new_period=False).command_waits_timed_out == 0
    _assert_replays(rp, records, states[-1])


def test_command_wait_that_runs_out_is_counted_and_the_twin_goes_on():
    records = []
    rp, eng, disp, states = _engine(records, stride=20)
    eng.command_wait_ns = 20_000_000          # 20 ms, and no controller answers
    eng.start()
    wait_delivered(lambda: len(states) >= 4, "4 states without answers", disp)
    n = eng.stats(new_period=False).command_waits_timed_out
    eng.stop()
    disp.stop()
    assert n >= 3
    assert [s.step for s in states[:4]] == [20, 40, 60, 80]   # one period per wait


def test_reset_keeps_time_moving_and_restores_the_state():
    records = []
    rp, eng, disp, states = _engine(records)
    eng.start()
    eng.submit(3000.0, 0)
    wait_delivered(lambda: states and states[-1].step > 2000, "2000 steps", eng.dispatcher)
    k = eng.request("reset")
    assert k is not None and k >= 2000
    assert eng.request("pause", True) is not None
    eng.stop()
    disp.stop()
    assert AppliedInput(k, 0.0, "reset") in records
    after = [s for s in states if s.step > k]
    assert after, "no state after the reset"
    # integrated from the initial (rest) state under 0 V: it stays at rest
    y0 = [rp.params.lambda0, 0.0, *rp.params.xi0]
    assert all(np.max(np.abs(np.array(s.actuators[0].y) - y0)) < 1e-12 for s in after)
    assert all(s.actuators[0].u_V == 0.0 for s in after)


def test_command_timeout_falls_back_to_zero():
    records = []
    rp, eng, disp, states = _engine(records, timeout_s=0.0)
    # lockstep maps commands to the current step; the timeout needs wall-clock pacing
    eng.lockstep = False
    eng.command_timeout_ns = 50_000_000
    eng.start()
    eng.submit(1500.0, time.monotonic_ns())
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not any(
            isinstance(r, AppliedInput) and r.cause == "timeout" for r in records):
        eng.dispatcher.flush()
        time.sleep(0.01)
    eng.stop()
    disp.stop()
    applied = [r for r in records if isinstance(r, AppliedInput)]
    cmd = next(r for r in applied if r.cause == "command")
    to = next(r for r in applied if r.cause == "timeout")
    assert cmd.voltage_V == 1500.0 and to.voltage_V == 0.0
    # 50 ms after the command's receive time, on the step grid (500 steps at dt = 1e-4)
    assert abs((to.step - cmd.step) - 500) <= 1


def test_dispatcher_survives_a_broken_sink_and_throttles_samples():
    seen = []

    def broken(rec):
        raise RuntimeError("boom")

    logs = []
    disp = SinkDispatcher([CallbackSink(on_applied=broken),
                           CallbackSink(on_applied=seen.append, on_sample=seen.append,
                                        sample_period_s=0.01)], log=logs.append)
    disp.start()
    for k in range(5):
        disp.emit(AppliedInput(k, float(k)))
    for k in range(100):
        disp.emit(Sample(k, k * 1e-3, 0.0, (0.0,) * 5, (0.0,) * 5, (0.0,) * 4, k))
    disp.stop()
    assert [r.step for r in seen if isinstance(r, AppliedInput)] == list(range(5))
    samples = [r.step for r in seen if isinstance(r, Sample)]
    assert samples == list(range(0, 100, 10))
    assert disp.errors == 5 and len(logs) == 1


def test_no_command_is_lost_in_real_time():
    """A command due at the last step of a batch that ends between publish boundaries (a late
    wake-up) was taken from the queue and never applied: about 7 in 1500 here before the fix."""
    import random
    records = []
    disp = SinkDispatcher([CallbackSink(on_applied=records.append)])
    disp.start()
    eng = Engine(FixedStepDP5(resolve("vhb4910").params, 1e-4), dt_ns=100_000, publish_stride=20,
                 epoch_ns=0, on_publish=lambda s: None, dispatcher=disp, lockstep=False)
    eng.start(wall_epoch=True)
    rng = random.Random(1)
    values = [1000.0 + i for i in range(1500)]   # each differs from the one before: each applied
    try:
        for v in values:
            eng.submit(v, time.monotonic_ns())
            t = time.perf_counter() + rng.uniform(0.0, 0.002)
            while time.perf_counter() < t:   # busy, holding the GIL: the engine wakes late
                pass
        wait_delivered(lambda: any(r.voltage_V == values[-1] for r in records), "the last value",
                       disp)
    finally:
        eng.stop()
        disp.stop()
    applied = [r.voltage_V for r in records if r.cause == "command"]
    assert sorted(set(values) - set(applied)) == []
    assert applied == values      # in order, each once


def test_breakdown_is_a_fault_until_reset_and_warns_before():
    """Dielectric breakdown freezes the engine like the Gent lock (ERROR until ~/reset); the
    breakdown margin of the published states is reported and WARNs above the derating."""
    from dea_twin.electrical import breakdown_margin
    from dea_twin.runtime import diagnostics as D
    records = []
    rp, eng, disp, states = _engine(records)
    eng.start()
    eng.submit(6000.0, 0)       # m ≈ 0.31 at once, relaxing to ≈ 0.4: never breaks down
    wait_delivered(lambda: states and states[-1].step > 100, "100 steps", eng.dispatcher)
    last = states[-1]           # its margin was tracked before it was handed out, so ...
    st = eng.stats()            # ... the run's largest margin counts it
    assert 0.25 < st.breakdown_margin < 0.5 and st.fault is None
    assert st.breakdown_margin_run >= breakdown_margin(last.actuators[0].y[0], 6000.0, rp.params)
    # the electrical outputs of a published state: MODEL.md's formulas, the current from
    # the step before it (the engine stops one step short of each published state)
    from dea_twin import electrical as el
    out = dict(zip([n for n, _, _ in el.CHANNELS], last.outputs["electrical"]))
    lam = last.actuators[0].y[0]
    assert out["capacitance"] == el.capacitance(lam, rp.params)
    assert out["field"] == el.field(lam, 6000.0, rp.params)
    assert out["breakdown_margin"] == breakdown_margin(lam, 6000.0, rp.params)
    assert out["energy"] == 0.5 * out["capacitance"] * 6000.0 * 6000.0   # ½·C·U·U
    assert np.isfinite(out["current"]) and out["power"] == 6000.0 * out["current"]
    eng.submit(25_000.0, 0)     # the field jumps past E_B: the step is the failure
    wait_delivered(lambda: eng.fault is not None, "the breakdown fault", eng.dispatcher)
    st = eng.stats()
    assert "dielectric breakdown" in st.fault
    info = D.EngineInfo(running=True, lockstep=True, backend="numba", thread_priority="normal",
                        epoch_ns=0, dt_ns=100_000, publish_stride=10, gent_margin=0.02,
                        command_timeout_s=0.0, preset="vhb4910")
    s = D.integrator_status("n: integrator", "hw", lifecycle="active", stats=st, info=info)
    assert s.level == D.ERROR and "dielectric breakdown" in s.message and "~/reset" in s.message
    frozen = eng.integ.y.copy()
    assert breakdown_margin(frozen[0], 25_000.0, rp.params) < 5.0   # the last valid state
    k = eng.request("reset")
    assert k is not None and eng.fault is None
    eng.stop()
    disp.stop()
    assert any(isinstance(r, RunEvent) and r.kind == "fault" and "breakdown" in r.detail
               for r in records)


def test_amplifier_limited_engine_replays_from_its_commands():
    """Behind a current-limited amplifier the run is a deterministic function of the commands:
    integrating the recorded commands offline gives the published states bit for bit."""
    rp = resolve("vhb4910")
    p = rp.params.replace(amplifier_current_A=2e-4)
    integ = FixedStepDP5(p, 1e-4)
    integ.advance_held(0.0, 0)   # compile the amplifier's kernel before the timed waits
    records, states = [], []
    disp = SinkDispatcher([CallbackSink(on_applied=records.append, on_event=records.append)])
    disp.start()
    eng = Engine(integ, dt_ns=100_000, publish_stride=10, epoch_ns=0, on_publish=states.append,
                 dispatcher=disp, lockstep=True, real_time_factor=0.0)
    eng.start()
    for v in (3000.0, 500.0):
        eng.submit(v, 0)
        wait_delivered(lambda: any(isinstance(r, AppliedInput) and r.voltage_V == v
                                   for r in records), f"{v} V applied", eng.dispatcher)
        k = states[-1].step if states else 0
        wait_delivered(lambda: states and states[-1].step > k + 300, "300 steps", eng.dispatcher)
    st = eng.stats()
    eng.stop()
    disp.stop()
    assert st.current_limited_steps > 40 and st.slew_limited_steps == 0
    applied = [r for r in records if isinstance(r, AppliedInput)]
    last = states[-1]
    u = np.zeros(last.step)
    for a in applied:
        u[a.step:] = a.voltage_V
    ref = FixedStepDP5(p, 1e-4)
    ref.advance_held(u)
    assert tuple(ref.y.tolist()) == last.actuators[0].y


def test_a_command_taken_after_its_step_was_published_holds_from_the_next_step():
    """In real time, a command whose arrival maps to a step whose state already went out (the
    batch that published it was computed before the command was taken) holds from the next
    step: the published state carried the voltage it had, and the applied-input rows, from
    which a replay rebuilds each message's voltage, must say the same. Before any publish,
    or in lockstep, it holds from the current step."""
    for lockstep, publish, want in ((False, True, 1), (False, False, 0), (True, True, 0)):
        rp = resolve("vhb4910")
        eng = Engine(FixedStepDP5(rp.params, 1e-4), dt_ns=100_000, publish_stride=10,
                     epoch_ns=0, on_publish=lambda s: None, lockstep=lockstep,
                     real_time_factor=0.0 if lockstep else 1.0,
                     command_timeout_s=0.0)
        eng._origin_mono, eng._origin_k = 1_000_000_000, 0
        if publish:
            eng._publish(fresh=True)          # the state of step 0 goes out
        eng.submit(2500.0, 1_000_000_000)    # received when step 0 was due
        assert [c[:3] for c in eng._take_commands(10)] == [(want, 0, 2500.0)], (lockstep, publish)


def test_real_time_wakes_of_a_bank_leave_half_a_millisecond_at_each_boundary():
    """The wake-ups of the integration thread: each publish boundary; in real time every 2 ms
    before it in longer periods. A bank, whose boundary would find more than 2000
    actuator-steps to compute, also wakes 0.5 ms before each boundary (five steps of 1e-4 s
    left there, not its period's), with slices of at most a quarter of the period counted back
    from that point. A single twin's 20 steps cost microseconds: it wakes as before. Lockstep
    wakes only at boundaries."""
    from dea_twin.bank.integrator import BankIntegrator

    def engine(stride, lockstep, n):
        p = resolve("vhb4910").params
        integ = FixedStepDP5(p, 1e-4) if n == 1 else BankIntegrator([p] * n, 1e-4)
        return Engine(integ, dt_ns=100_000, publish_stride=stride, epoch_ns=0,
                      on_publish=lambda s: None, lockstep=lockstep)

    def wakes(eng, upto):
        out = []
        while eng._plant.k < upto:
            w = eng._next_wake_step()
            eng._plant.advance(np.zeros(eng.n), w - eng._plant.k)
            out.append(w)
        return out

    assert wakes(engine(20, False, 300), 40) == [5, 10, 15, 20, 25, 30, 35, 40]   # 500 Hz
    assert wakes(engine(200, False, 1000), 200) == [15, 35, 55, 75, 95, 115, 135, 155, 175,
                                                    195, 200]                      # 50 Hz
    assert wakes(engine(40, False, 300), 40) == [5, 15, 25, 35, 40]              # 250 Hz
    assert wakes(engine(20, False, 100), 40) == [20, 40]         # 2000 actuator-steps: none
    assert wakes(engine(5, False, 1000), 15) == [5, 10, 15]      # no longer than the lead
    assert wakes(engine(20, False, 1), 60) == [20, 40, 60]       # the single twin
    assert wakes(engine(200, False, 1), 100) == list(range(20, 101, 20))
    assert wakes(engine(20, True, 300), 60) == [20, 40, 60]
    eng = engine(5, False, 1000)
    eng.request("set", {"publish_stride": 200})                  # a live publish-rate change
    assert wakes(eng, 55) == [15, 35, 55]
    eng = engine(1, False, 300)
    eng.stride = 20              # set after construction (as the node once did): the wakes follow
    assert wakes(eng, 40) == [5, 10, 15, 20, 25, 30, 35, 40]


def test_lag_figures_count_each_published_state_not_each_wake_up():
    """A bank at 500 Hz wakes four times per publish period (a late one, behind real time,
    publishes several states at once); the lag histogram holds one entry per published
    state, whatever the wake-ups were: those between boundaries publish nothing, and their
    short lags would dilute the percentiles."""
    from dea_twin.bank.integrator import BankIntegrator
    p = resolve("vhb4910").params
    integ = BankIntegrator([p] * 300, 1e-4)
    integ.advance_held(np.zeros(300), n=1)     # the kernel loaded before the clock starts
    published = []
    eng = Engine(integ, dt_ns=100_000, publish_stride=20, epoch_ns=0, on_publish=published.append)
    eng.start()
    deadline = time.monotonic() + 30.0
    while len(published) < 40:
        assert time.monotonic() < deadline, "timed out waiting for 40 published states"
        time.sleep(0.01)
    eng.stop()
    fresh = sum(1 for s in published if s.fresh)
    assert int(eng.hist_run.sum()) == fresh
    st = eng.stats()
    assert 0 < st.lag_p50_run_ms <= st.lag_p99_run_ms <= st.lag_max_run_ms + LAG_BIN_NS * 1e-6


def test_stats_holds_the_engine_lock_only_to_copy(monkeypatch):
    """The integration thread takes the statistics lock at the end of every iteration;
    stats() builds its per-actuator records (milliseconds for a bank of 1000) after releasing
    it, and a new period starts from fresh arrays while the snapshot keeps the old ones."""
    from dea_twin.runtime import stats as stats_mod
    records = []
    rp, eng, disp, states = _engine(records)
    built, original = [], stats_mod.ActuatorStats

    def checked(**kw):
        built.append(eng._lock.locked())
        return original(**kw)

    eng._plant.advance(np.full(1, 3000.0), 50)
    eng._track_margin(np.array([0.3]))
    monkeypatch.setattr(stats_mod, "ActuatorStats", checked)   # the records' own
    first = eng.stats()
    second = eng.stats()
    disp.stop()
    assert built == [False, False]
    assert first.breakdown_margin == 0.3 and first.breakdown_margin_run == 0.3
    assert second.breakdown_margin == 0.0 and second.breakdown_margin_run == 0.3
