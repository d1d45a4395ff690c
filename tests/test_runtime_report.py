"""The node's ``/diagnostics`` array assembled without ROS (runtime/report.py)."""
from __future__ import annotations

import math
import types

from dea_twin.runtime import diagnostics as diag
from dea_twin.runtime import report
from dea_twin.runtime.shape import SINGLE, Bank
from support.runtime_fakes import healthy_actuator, healthy_stats


def _engine(**kw):
    base = dict(running=True, integ=types.SimpleNamespace(backend="numba"), priority="normal",
                priority_releases=3, epoch_ns=5_000, dt_ns=100_000, stride=10, gent_margin=0.02,
                command_timeout_ns=250_000_000)
    base.update(kw)
    return types.SimpleNamespace(**base)


def _counts(shape):
    return [dict.fromkeys(shape.counters, 0) for _ in range(shape.n)]


def _report(shape, stats, info, **kw):
    args = dict(shape=shape, lifecycle="active", config_error=None, stats=stats, info=info,
                publish_rate_hz=100.0, sink_dropped=0, sink_errors=0, totals=_counts(shape),
                period=_counts(shape), voltage_limit_V=5000.0, allow_negative=False)
    args.update(kw)
    return report.node_report("/ns/dea_twin", "hw", **args)


def test_the_publish_rate_is_per_second_of_the_period():
    r = report.PublishRate(0)
    assert r.update(2_000_000_000, 100) == 50.0
    # no engine: no rate; the period still ends, the count is kept
    assert math.isnan(r.update(3_000_000_000, None))
    assert r.update(4_000_000_000, 300) == 200.0
    assert math.isnan(r.update(4_000_000_000, 400))    # an empty period


def test_engine_info_reads_the_engine_settings():
    info = report.engine_info(_engine(), lockstep=True, preset=None)
    assert info == diag.EngineInfo(running=True, lockstep=True, backend="numba",
                                   thread_priority="normal", epoch_ns=5_000, dt_ns=100_000,
                                   publish_stride=10, gent_margin=0.02, command_timeout_s=0.25,
                                   preset="custom", thread_priority_releases=3)
    assert report.engine_info(_engine(), lockstep=False, preset="vhb4910").preset == "vhb4910"


def test_an_unconfigured_bank_reports_as_an_unconfigured_twin():
    for shape in (SINGLE, Bank(["a", "b"])):
        rep = _report(shape, None, None, lifecycle="unconfigured", config_error="bad preset")
        assert [(s.name, s.level) for s in rep.statuses] == [
            ("/ns/dea_twin: integrator", diag.ERROR), ("/ns/dea_twin: command input", diag.STALE)]
        assert rep.record.stamp_ns == 0 and rep.record.level == diag.STALE
        assert rep.record.message == "configuration failed: bad preset; not configured"
        assert math.isnan(rep.record.real_time_factor)


def test_statuses_come_in_the_published_order_and_the_record_sums_them_up():
    bank = Bank(["left", "right"])
    st = healthy_stats(stamp_ns=7_000, real_time_factor=0.98, published=40,
                       actuators=(healthy_actuator(), healthy_actuator(command_timed_out=True)))
    info = report.engine_info(_engine(), lockstep=True, preset="vhb4910")
    calls = []
    joints = [diag.Status(diag.OK, "/ns/dea_twin: joint_commands", "ok", "hw")]
    recs = [diag.Status(diag.OK, "/ns/dea_twin: recorder", "recording", "hw")]

    def estimator(now_ns, epoch_ns):
        calls.append((now_ns, epoch_ns))
        return [diag.Status(diag.WARN, "/ns/dea_twin: estimator left", "no measurement", "hw")]
    rep = _report(bank, st, info, joints=joints, recorders=recs, estimator=estimator)
    assert [s.name.split(": ")[1] for s in rep.statuses] == [
        "engine", "left", "right", "joint_commands", "recorder", "estimator left"]
    assert calls == [(7_000, 5_000)]
    right = rep.statuses[2]
    assert right.level == diag.WARN and rep.record.level == diag.WARN
    assert rep.record.message == f"running; {right.message}"
    assert rep.record.stamp_ns == 7_000 and rep.record.real_time_factor == 0.98
    assert rep.record.values == {**rep.statuses[0].as_dict(), **right.as_dict()}
    assert rep.record.values["publish_rate_hz"] == "100"
    single = _report(SINGLE, st, info)
    assert [s.name for s in single.statuses] == ["/ns/dea_twin: integrator",
                                                 "/ns/dea_twin: command input"]


def test_the_estimator_gets_no_stamp_before_the_first_state():
    calls = []
    _report(SINGLE, healthy_stats(stamp_ns=0), report.engine_info(_engine(epoch_ns=0),
                                                                 lockstep=True, preset=None),
            estimator=lambda now, epoch: calls.append((now, epoch)) or [])
    assert calls == [(None, 0)]


def test_recorders_are_numbered_after_the_first():
    class Rec:
        def __init__(self, level):
            self.status = types.SimpleNamespace(level=level, message=f"level {level}")

        def diagnostic_values(self):
            return [("bag_path", "/x.mcap")]
    out = report.recorder_statuses("/n", "hw", [Rec(0), Rec(2)])
    assert [(s.name, s.level, s.message) for s in out] == [
        ("/n: recorder", diag.OK, "level 0"), ("/n: recorder 1", diag.ERROR, "level 2")]
    assert out[0].values == (("bag_path", "/x.mcap"),)


def test_a_bank_built_a_slice_at_a_time_is_the_array_built_at_once_byte_for_byte():
    """The node builds a bank's statuses a slice per timer tick: whatever the slice size,
    the statuses, the record and the CDR are those of the array built at once
    (:func:`encode_diagnostic_array`, which tests/test_bag.py holds to rclpy's)."""
    from dea_twin.bag.cdr import encode_diagnostic_array
    names = [f"a{i}" for i in range(37)]
    bank = Bank(names)
    acts = [healthy_actuator(u_held_V=100.0 * i, command_age_s=0.001 * i) for i in range(37)]
    acts[5] = healthy_actuator(fault="Gent lock", fault_step=40)            # ERROR
    acts[20] = healthy_actuator(gent_min_denominator=0.05)                  # WARN
    acts[33] = healthy_actuator(fault="Gent lock", fault_step=90)           # ERROR, later
    st = healthy_stats(stamp_ns=9_000_000_001, actuators=tuple(acts))
    info = report.engine_info(_engine(), lockstep=False, preset="vhb4910")
    totals, period = _counts(bank), _counts(bank)
    period[7]["clamped"] = 3
    recs = [diag.Status(diag.OK, "/ns/dea_twin: recorder", "recording", "hw", (("k", "v"),))]
    args = dict(shape=bank, lifecycle="active", config_error=None, stats=st, info=info,
                publish_rate_hz=100.0, sink_dropped=0, sink_errors=0, totals=totals,
                period=period, voltage_limit_V=5000.0, allow_negative=False, recorders=recs)
    whole = report.node_report("/ns/dea_twin", "hw", **args)
    want = encode_diagnostic_array(st.stamp_ns, [(s.level, s.name, s.message, s.hardware_id,
                                                  s.values) for s in whole.statuses])
    assert whole.record.level == diag.ERROR and whole.statuses[6].level == diag.ERROR
    assert whole.record.values == {**whole.statuses[0].as_dict(), **whole.statuses[6].as_dict()}
    for size in (1, 4, 16, 36, 37, 100):
        b = report.ReportBuild("/ns/dea_twin", "hw", slice_size=size, **args)
        steps = 1
        while not b.step():
            steps += 1
        assert steps == -(-37 // size)
        assert b.finish() == whole
        assert b.encode(st.stamp_ns) == want
    # finish() builds what is left; encode() finishes
    assert report.ReportBuild("/ns/dea_twin", "hw", slice_size=5, **args).encode(
        st.stamp_ns) == want
