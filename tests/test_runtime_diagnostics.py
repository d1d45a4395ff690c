"""The diagnostics rules as pure functions (no ROS graph)."""
import dataclasses
import math

from dea_twin.runtime import diagnostics as D
from dea_twin.runtime.stats import EngineStats


def _stats(**kw) -> EngineStats:
    base = dict(step=1000, t_s=0.1, stamp_ns=10**8, u_held_V=2000.0, u_since_step=900,
                paused=False, fault=None, fault_step=None, real_time_factor=1.0,
                sim_over_wall_run=1.0, lag_p50_ms=0.2, lag_p99_ms=0.5, lag_max_ms=0.8,
                lag_p50_run_ms=0.2, lag_p99_run_ms=0.5, lag_max_run_ms=0.8, step_overruns=0,
                iterations=50, published=50, gent_min_denominator=0.85,
                gent_min_denominator_run=0.85, integrator_error_estimate=1e-9,
                integrator_error_estimate_run=1e-9, paused_total_s=0.0, command_age_s=0.01,
                command_timed_out=False, timeouts=0, dropped_overflow=0, pending_commands=0,
                stamp_offset_s=0.0)
    base.update(kw)
    return EngineStats(**base)


INFO = D.EngineInfo(running=True, lockstep=False, backend="numba", thread_priority="normal",
                    epoch_ns=0, dt_ns=100_000, publish_stride=20, gent_margin=0.02,
                    command_timeout_s=0.0, preset="vhb4910")


def _level(stats, info=INFO):
    return D.integrator_status("n: integrator", "hw", lifecycle="active", stats=stats, info=info)


def test_integrator_levels():
    assert _level(_stats()).level == D.OK and _level(_stats()).message == "running"
    s = _level(_stats(fault="the step would cross a Gent lock", fault_step=7))
    assert s.level == D.ERROR and "call ~/reset" in s.message and s.as_dict()["fault_step"] == "7"
    assert _level(_stats(paused=True)).message == "paused at step 1000"
    assert _level(_stats(real_time_factor=0.9)).level == D.WARN
    # behind by more than one publish period (2 ms) with overruns: falling behind
    assert _level(_stats(step_overruns=3, lag_max_ms=2.5)).message == "falling behind real time"
    assert _level(_stats(step_overruns=3, lag_max_ms=1.5)).level == D.OK
    # lockstep never falls behind real time
    lock = dataclasses.replace(INFO, lockstep=True)
    assert _level(_stats(real_time_factor=0.5), lock).level == D.OK
    assert _level(_stats(gent_min_denominator=0.09)).message == "close to the Gent lock"
    stopped = dataclasses.replace(INFO, running=False)
    assert _level(_stats(), stopped).level == D.STALE


def test_breakdown_margin_levels():
    s = _level(_stats(breakdown_margin=0.79))
    assert s.level == D.OK and s.as_dict()["breakdown_margin"] == "0.79"
    s = _level(_stats(breakdown_margin=0.85))
    assert s.level == D.WARN and s.message.startswith("close to dielectric breakdown")
    assert _level(_stats(breakdown_margin=0.85, breakdown_warn_margin=0.9)).level == D.OK
    s = _level(_stats(fault="step 7 at t = 0.0007 s (U = 25000 V) not taken: dielectric "
                            "breakdown: ...", fault_step=7, breakdown_margin=0.9))
    assert s.level == D.ERROR and "dielectric breakdown" in s.message
    v = _level(_stats(slew_limited_steps=3, current_limited_steps=4, membrane_voltage_V=120.0,
                      limit_point_voltage_V=float("nan"))).as_dict()
    assert (v["slew_limited_steps"], v["current_limited_steps"], v["membrane_voltage_V"],
            v["limit_point_voltage_V"]) == ("3", "4", "120", "nan")


def test_not_configured_and_failed_configuration():
    s = D.integrator_status("n: integrator", "hw", lifecycle="unconfigured")
    assert s.level == D.STALE and s.as_dict() == {"lifecycle_state": "unconfigured"}
    s = D.integrator_status("n: integrator", "hw", lifecycle="unconfigured",
                            config_error="unknown preset 'x'")
    assert s.level == D.ERROR and s.message == "configuration failed: unknown preset 'x'"
    assert D.command_status("n: command input", "hw").level == D.STALE


def test_command_levels_and_values():
    zero = dict.fromkeys(D.COUNTERS, 0)
    st = _stats()
    ok = D.command_status("c", "hw", stats=st, info=INFO, totals=zero, period=zero,
                          voltage_limit_V=5000.0)
    assert ok.level == D.OK and ok.as_dict()["applied_voltage_V"] == "2000"
    assert [k for k, _ in ok.values][-2:] == ["dropped_overflow", "dropped_overflow_period"]
    for key, text in (("rejected_nonfinite", "rejected 1"), ("undecodable", "rejected 1"),
                      ("dropped_overflow", "rejected 0"), ("clamped", "clamped 1")):
        period = dict(zero, **{key: 1})
        s = D.command_status("c", "hw", stats=st, info=INFO, totals=period, period=period)
        assert s.level == D.WARN and s.message.startswith(text), (key, s.message)
    s = D.command_status("c", "hw", stats=_stats(command_timed_out=True), info=INFO,
                         totals=zero, period=zero)
    assert s.level == D.WARN and "timed out" in s.message


def test_values_are_text():
    assert D.fmt(True) == "true" and D.fmt(0.123456789) == "0.123457" and D.fmt(3) == "3"
    assert D.fmt(math.inf) == "inf"
    s = _level(_stats())
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in s.values)


def test_the_integrator_status_says_how_often_sched_fifo_was_given_up():
    import dataclasses
    v = _level(_stats(), dataclasses.replace(INFO, thread_priority="SCHED_FIFO 10",
                                             thread_priority_releases=2)).as_dict()
    assert (v["thread_priority"], v["thread_priority_releases"]) == ("SCHED_FIFO 10", "2")
    keys = [k for k, _ in _level(_stats()).values]
    assert keys.index("thread_priority_releases") == keys.index("thread_priority") + 1


def test_recorder_status():
    class W:
        level, message = 2, "recording stopped: disk full"
    assert D.recorder_status("r", "hw", W(), [("bag_path", "/x")]).level == D.ERROR
    assert D.recorder_status("r", "hw", None, []).message == "waiting for activation"


def _one_by_one(name, hardware_id, act, *, info, totals, period, voltage_limit_V=math.nan):
    """A bank actuator's status built the straightforward way, key by key: what
    :func:`D.actuator_statuses` must give, value text for value text."""
    values = {
        "applied_voltage_V": act.u_held_V, "applied_since_step": act.u_since_step,
        "fault": act.fault or "", "fault_step": act.fault_step if act.fault else "",
        "gent_min_denominator": act.gent_min_denominator,
        "gent_min_denominator_run": act.gent_min_denominator_run,
        "gent_margin": info.gent_margin,
        "integrator_error_estimate": act.integrator_error_estimate,
        "command_age_s": act.command_age_s, "command_timed_out": act.command_timed_out,
        "timeouts": act.timeouts, "voltage_limit_V": voltage_limit_V,
        "breakdown_margin": act.breakdown_margin, "breakdown_margin_run": act.breakdown_margin_run,
        "breakdown_warn_margin": act.breakdown_warn_margin,
        "membrane_voltage_V": act.membrane_voltage_V,
        "slew_limited_steps": act.slew_limited_steps,
        "current_limited_steps": act.current_limited_steps,
    }
    for key in D.BANK_COUNTERS:
        values[key] = totals.get(key, 0)
        values[key + "_period"] = period.get(key, 0)
    if act.fault is not None:
        level, message = D.ERROR, f"fault: {act.fault} (call its reset service)"
    elif act.gent_min_denominator < 5 * info.gent_margin:
        level, message = D.WARN, "close to the Gent lock"
    elif act.breakdown_margin >= act.breakdown_warn_margin:
        level, message = D.WARN, (f"close to dielectric breakdown: field at "
                                  f"{act.breakdown_margin:.3g} of the breakdown field")
    else:
        level, message = D.command_level({k: period.get(k, 0) for k in D.BANK_COUNTERS},
                                         act.command_timed_out)
        if level == D.OK:
            message = "running"
    return D.Status(level, name, message, hardware_id,
                    tuple((k, D.fmt(v)) for k, v in values.items()))


def test_the_bank_statuses_are_those_built_one_by_one():
    """Every level and message, values of other types than the engine's (numpy, -0.0, nan,
    mixed in a column), counters missing: the column-wise batch gives the same statuses."""
    import numpy as np
    from support.runtime_fakes import healthy_actuator
    acts = [healthy_actuator(u_held_V=2000.0 + i / 7, u_since_step=i, command_age_s=0.01 * i,
                             integrator_error_estimate=1e-9 * i, breakdown_margin=0.1,
                             membrane_voltage_V=1999.5, timeouts=i % 3) for i in range(6)]
    acts += [healthy_actuator(fault="step 7 not taken: ü", fault_step=7),
             healthy_actuator(fault="frozen", fault_step=None), healthy_actuator(fault=""),
             healthy_actuator(gent_min_denominator=0.09),
             healthy_actuator(gent_min_denominator=0.1),
             healthy_actuator(breakdown_margin=0.85),
             healthy_actuator(command_timed_out=True, command_age_s=math.inf),
             healthy_actuator(u_held_V=-0.0, command_age_s=math.nan, u_since_step=2 ** 70),
             healthy_actuator(u_held_V=np.float64(1e-7), command_timed_out=np.bool_(False),
                              timeouts=np.int64(3), breakdown_margin=np.float32(0.25)),
             healthy_actuator(u_held_V=3000, slew_limited_steps=True)]
    period = [{} if i % 4 == 0 else dict.fromkeys(D.BANK_COUNTERS, 0) for i in range(len(acts))]
    for i, key in zip((1, 2, 3, 5, 13), ("rejected_length", "dropped_overflow", "clamped",
                                          "undecodable", "rejected_negative")):
        period[i][key] = 2
    totals = [{k: 10 * i + j for j, k in enumerate(D.BANK_COUNTERS) if (i + j) % 5}
              for i in range(len(acts))]
    names = [f"/n: a{i}" for i in range(len(acts))]
    hws = [f"hw/a{i}" for i in range(len(acts))]
    want = [_one_by_one(names[i], hws[i], a, info=INFO, totals=totals[i], period=period[i],
                        voltage_limit_V=5000.0) for i, a in enumerate(acts)]
    got = D.actuator_statuses(names, hws, acts, info=INFO, totals=totals, period=period,
                              voltage_limit_V=5000.0)
    assert got == want
    assert {s.level for s in got} == {D.OK, D.WARN, D.ERROR}
    assert {s.message for s in got} >= {
        "running", "close to the Gent lock", "command stale: timed out, holding 0 V",
        "rejected 2 command(s) in the last period", "rejected 0 command(s) in the last period",
        "clamped 2 command(s) to ±voltage_limit"}
    assert [D.actuator_status(names[i], hws[i], a, info=INFO, totals=totals[i], period=period[i],
                              voltage_limit_V=5000.0) for i, a in enumerate(acts)] == want
    assert D.actuator_statuses([], [], [], info=INFO, totals=[], period=[]) == []
