"""The engine running a bank of N actuators (no ROS): each one a single twin, faults kept apart."""
from __future__ import annotations


import numpy as np
import pytest

from dea_twin.bank.integrator import BankIntegrator
from dea_twin.config import resolve
from dea_twin.integrate import FixedStepDP5
from dea_twin.runtime.engine import Engine
from dea_twin.runtime.sinks import AppliedInput, CallbackSink, RunEvent, SinkDispatcher
from support.waits import wait_delivered

DT = 1e-4


@pytest.fixture
def params_list():
    p = resolve("vhb4910").params
    return [p, p.replace(mu_alpha_Pa=16000.0), p.replace(tau_beta_s=[0.5, 5.0, 50.0])]


def _engine(params_list, records, states, **kw):
    bank = BankIntegrator(params_list, DT)
    disp = SinkDispatcher([CallbackSink(on_applied=records.append, on_event=records.append)])
    disp.start()
    eng = Engine(bank, dt_ns=100_000, publish_stride=10, epoch_ns=0, on_publish=states.append,
                 dispatcher=disp, lockstep=True, real_time_factor=0.0, **kw)
    return eng, disp


def _applied(records, i):
    return [r for r in records if isinstance(r, AppliedInput) and r.actuator == i]


def _single_states(params, applied, last_step, stride=10):
    """The single twin under the same applied inputs: its state at every multiple of `stride`."""
    u = np.zeros(last_step)
    for a in applied:
        u[a.step:] = a.voltage_V
    ref = FixedStepDP5(params, DT)
    res = ref.advance_held(u, stride=stride)
    return dict(zip(res.sample_steps.tolist(), res.samples_y))


def test_each_actuator_of_a_bank_is_bit_for_bit_a_single_twin(params_list):
    records, states = [], []
    eng, disp = _engine(params_list, records, states)
    eng.start()
    for i, v in ((0, 1000.0), (2, 3500.0), (1, 2500.0), (0, 4000.0), (2, 0.0)):
        eng.submit(v, 0, actuator=i)
        wait_delivered(lambda: any(r.voltage_V == v and r.cause == "command" and r.actuator == i
                          for r in _applied(records, i)), f"{v} V applied to {i}", disp)
        k = eng.stats(new_period=False).step
        wait_delivered(lambda: states and states[-1].step > k + 2000, "2000 steps more", disp)
    eng.stop()
    disp.stop()
    last = states[-1].step
    for i, p in enumerate(params_list):
        applied = _applied(records, i)
        assert applied[0] == AppliedInput(0, 0.0, "start", i)
        ref = _single_states(p, applied, last)
        got = {s.step: np.array(s.actuators[i].y) for s in states}
        common = sorted(set(ref) & set(got))
        assert len(common) > 100
        for k in common:
            assert (got[k].view(np.uint64) == ref[k].view(np.uint64)).all(), (i, k)
    # the message arrays hold every actuator, 4 joints each
    assert len(states[-1].position) == len(states[-1].velocity) == 12


def test_a_fault_freezes_one_actuator_and_the_others_go_on(params_list):
    records, states = [], []
    # D_alpha is about 0.857 at rest and 0.79 relaxed at 4 kV: only actuator 1 reaches 0.83
    eng, disp = _engine(params_list, records, states, gent_margin=0.83)
    eng.start()
    eng.submit(4000.0, 0, actuator=1)
    eng.submit(1000.0, 0, actuator=0)
    wait_delivered(lambda: eng.stats(new_period=False).actuators[1].fault is not None,
          "the fault of actuator 1", disp)
    st = eng.stats(new_period=False)
    kf = st.actuators[1].fault_step
    assert "Gent" in st.actuators[1].fault and st.fault is None
    assert st.actuators[0].fault is None and st.actuators[2].fault is None
    # the records are built when read, alike by index, from the end or by slice
    acts = st.actuators
    assert len(acts) == 3 and list(acts) == [acts[0], acts[1], acts[2]]
    assert acts[-2] == acts[1] and acts[1:] == (acts[1], acts[2]) and acts[::2] == (acts[0], acts[2])
    with pytest.raises(IndexError):
        acts[3]
    n0 = len(states)
    wait_delivered(lambda: len(states) > n0 + 50, "states after the fault", disp)
    after = [s for s in states[n0:] if s.step > kf + 20]
    frozen = {s.actuators[1].y for s in after}
    assert len(frozen) == 1                          # actuator 1 stands still
    assert len({s.actuators[0].y for s in after}) > 1      # actuator 0 moves on
    assert after[-1].step > kf                       # and so does time
    # a command to the frozen actuator is not applied; a reset of it alone revives it
    k = eng.request("reset", 1)
    assert AppliedInput(k, 0.0, "reset", 1) in records or wait_delivered(
        lambda: AppliedInput(k, 0.0, "reset", 1) in records, "the reset record", disp) is None
    assert eng.stats(new_period=False).actuators[1].fault is None
    eng.stop()
    disp.stop()
    assert any(isinstance(r, RunEvent) and r.kind == "fault" and "actuator 1" in r.detail
               for r in records)
    assert not any(isinstance(r, RunEvent) and r.kind == "fault" and "actuator 0" in r.detail
                   for r in records)


def test_single_twin_engine_keeps_its_statistics_shape():
    p = resolve("vhb4910").params
    eng = Engine(FixedStepDP5(p, DT), dt_ns=100_000, publish_stride=10, epoch_ns=0,
                 on_publish=lambda s: None, lockstep=True, real_time_factor=0.0)
    st = eng.stats()
    assert eng.n == 1 and len(st.actuators) == 1
    assert st.u_held_V == 0.0 and st.fault is None and st.timeouts == 0


def test_bank_message_arrays_are_the_single_twins_bit_for_bit(params_list):
    from dea_twin.model import pack
    from dea_twin.runtime.layout import bank_state_arrays, state_arrays
    rng = np.random.default_rng(3)
    ps = params_list * 20
    n = len(ps)
    PT = np.stack([pack(p) for p in ps], axis=1)
    Y = np.column_stack([rng.uniform(2.9, 3.6, n), rng.normal(0, 5, n), rng.uniform(2.9, 3.6, (n, 3))])
    F = rng.normal(0, 3, (n, 5))
    F[4] = np.nan   # unknown derivative (right after a reset)
    U = rng.uniform(0, 4000, n)
    pos, vel, eff = bank_state_arrays(Y, F, U, PT)
    from dea_twin.runtime.layout import _bank_state_arrays_by_table
    for got, want in zip((pos, vel, eff), _bank_state_arrays_by_table(Y, F, U, PT)):
        assert ((got.view(np.uint64) == want.view(np.uint64)) | (np.isnan(got) & np.isnan(want))).all()
    for i in range(n):
        for got, want in zip((pos[i], vel[i], eff[i]), state_arrays(Y[i], F[i], U[i], ps[i])):
            want = np.array(want)
            assert ((got.view(np.uint64) == want.view(np.uint64))
                    | (np.isnan(got) & np.isnan(want))).all(), i
    # the column-major copies a bank hands out (BankIntegrator.y, .f): the same bits
    for got, want in zip(bank_state_arrays(np.asfortranarray(Y), np.asfortranarray(F), U, PT),
                         (pos, vel, eff)):
        assert ((got.view(np.uint64) == want.view(np.uint64)) | (np.isnan(got) & np.isnan(want))).all()


def test_bank_state_copies_are_column_major(params_list):
    from dea_twin.bank.integrator import BankIntegrator
    bank = BankIntegrator(params_list * 4, DT)
    bank.advance_held(np.full(bank.n_actuators, 2000.0), 30)
    for got, rows in ((bank.y, bank._Y), (bank.f, bank._F)):
        assert got.shape == (bank.n_actuators, 5) and got.flags.f_contiguous
        assert (got == rows.T).all() and not np.shares_memory(got, rows)


def test_bank_behind_amplifiers_is_each_single_twin_with_its_limits(params_list):
    """Amplifier limits on some actuators: each one's published states, membrane voltages and
    limited-step counters are the single twin's behind the same limits, bit for bit; the
    actuator statuses carry the counters."""
    from dea_twin.runtime.diagnostics import EngineInfo, actuator_status
    limited = [params_list[0].replace(amplifier_current_A=2e-4),
               params_list[1].replace(amplifier_slew_V_s=5e5), params_list[2]]
    records, states = [], []
    eng, disp = _engine(limited, records, states)
    eng.start()
    for n, (i, v) in enumerate(((0, 3000.0), (1, 2500.0), (2, 3500.0), (0, 1000.0), (1, 0.0))):
        eng.submit(v, 0, actuator=i)
        # the first may wait for a kernel compile (tens of seconds on a loaded machine)
        wait_delivered(lambda: any(r.voltage_V == v and r.cause == "command" and r.actuator == i
                                   for r in _applied(records, i)), f"{v} V applied to {i}", disp,
                       timeout_s=180.0 if n == 0 else 30.0)
        k = eng.stats(new_period=False).step
        wait_delivered(lambda: states and states[-1].step > k + 500, "500 steps more", disp)
    eng.stop()
    disp.stop()
    st = eng.stats(new_period=False)
    last = states[-1].step
    for i, p in enumerate(limited):
        u = np.zeros(last)
        for a in _applied(records, i):
            u[a.step:] = a.voltage_V
        ref = FixedStepDP5(p, DT)
        res = ref.advance_held(u, stride=10)
        want = dict(zip(res.sample_steps.tolist(), res.samples_y))
        applied = res.applied_u if res.applied_u is not None else u
        got = {s.step: s.actuators[i] for s in states}
        common = sorted(set(want) & set(got))
        assert len(common) > 100
        # in lockstep a command is picked up at the step already published: its state holds
        # the voltage from before it
        moved = {a.step for a in _applied(records, i)}
        for k in common:
            assert (np.array(got[k].y).view(np.uint64) == want[k].view(np.uint64)).all(), (i, k)
            if k < last and k not in moved:
                # the voltage from step k on: what the single twin applied over step k
                assert got[k].u_V == applied[k], (i, k)
        assert st.actuators[i].slew_limited_steps == ref.slew_limited_steps, i
        assert st.actuators[i].current_limited_steps == ref.current_limited_steps, i
    assert st.actuators[0].current_limited_steps > 40 and st.actuators[1].slew_limited_steps > 40
    assert st.current_limited_steps == st.actuators[0].current_limited_steps
    info = EngineInfo(running=True, lockstep=True, backend="numba", thread_priority="", dt_ns=100_000,
                      publish_stride=10, epoch_ns=0, gent_margin=0.02, preset="vhb4910",
                      command_timeout_s=0.0)
    values = dict(actuator_status("a1", "hw", st.actuators[1], info=info, totals={},
                                  period={}).values)
    assert values["slew_limited_steps"] == str(st.actuators[1].slew_limited_steps)
    assert "membrane_voltage_V" in values and "current_limited_steps" in values
