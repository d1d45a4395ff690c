"""Single twin or bank (runtime/shape.py): every difference answered by the shape, without ROS."""
from __future__ import annotations

from dea_twin.runtime import diagnostics as diag
from dea_twin.runtime.layout import (APPLIED_LABEL, BANK_APPLIED_LABEL, CAUSES, applied_dims,
                                     bank_applied_dims)
from dea_twin.runtime.shape import SINGLE, Bank, shape_for
from support.runtime_fakes import healthy_actuator, healthy_stats

INFO = diag.EngineInfo(running=True, lockstep=True, backend="numba", thread_priority="normal",
                       epoch_ns=0, dt_ns=100_000, publish_stride=10, gent_margin=0.02,
                       command_timeout_s=0.0, preset=None)


def test_no_names_is_the_single_twin_names_a_bank_in_order():
    assert shape_for(()) is SINGLE and shape_for(None) is SINGLE
    b = shape_for(["left", "right"])
    assert isinstance(b, Bank) and b.bank and b.names == ("left", "right") and b.n == 2
    assert not SINGLE.bank and SINGLE.names == () and SINGLE.n == 1
    assert SINGLE.counters == diag.COUNTERS
    assert b.counters == diag.BANK_COUNTERS and "rejected_length" in b.counters


def test_applied_rows_match_their_layout():
    cause = float(CAUSES["command"])
    row = SINGLE.applied_row(12, 0, 1500.0, cause)
    assert row == [12.0, 1500.0, cause] and len(row) == SINGLE.applied_width
    assert SINGLE.applied_dims(5) == applied_dims(5) and SINGLE.applied_dims(5)[1][0] == APPLIED_LABEL
    b = Bank(["a", "b", "c"])
    row = b.applied_row(12, 2, 1500.0, cause)
    assert row == [12.0, 2.0, 1500.0, cause] and len(row) == b.applied_width
    assert b.applied_dims(5) == bank_applied_dims(5) and b.applied_dims(5)[1][0] == BANK_APPLIED_LABEL
    for shape in (SINGLE, b):   # one row of the layout is applied_width values
        assert shape.applied_dims(1)[1][1] == shape.applied_width


def test_topics_replies_and_log_lines():
    b = Bank(["left", "right"])
    assert SINGLE.command_role(0) == "voltage_cmd" and b.command_role(1) == "right/voltage_cmd"
    assert SINGLE.who(None) == "" and b.who(None) == "" and b.who(0) == "actuator `left`: "
    assert SINGLE.configured_intro() == "configured: "
    assert b.configured_intro() == "configured a bank of 2 actuators (left, right): "
    assert (SINGLE.engine_status, b.engine_status) == ("integrator", "engine")


def test_the_single_twin_reports_one_command_input():
    zero = [dict.fromkeys(diag.COUNTERS, 0)]
    per = SINGLE.command_status_slice("/n", "hw", 0, 1, stats=healthy_stats(), info=INFO,
                                      totals=zero, period=[dict(zero[0], clamped=2)],
                                      voltage_limit_V=5000.0, allow_negative=True)
    cmd = diag.worst(per)   # the status the record takes (runtime/report.py)
    assert per == [cmd] and cmd.name == "/n: command input" and cmd.hardware_id == "hw"
    assert cmd.level == diag.WARN and cmd.as_dict()["allow_negative"] == "true"


def test_a_bank_reports_each_actuator_and_the_worst_of_them():
    b = Bank(["left", "mid", "right"])
    acts = (healthy_actuator(), healthy_actuator(fault="frozen"), healthy_actuator())
    zero = [dict.fromkeys(diag.BANK_COUNTERS, 0) for _ in range(3)]
    period = [dict(z) for z in zero]
    period[2]["rejected_length"] = 1
    per = b.command_status_slice("/n", "hw", 0, b.n, stats=healthy_stats(actuators=acts),
                                 info=INFO, totals=zero, period=period, voltage_limit_V=5000.0,
                                 allow_negative=False)
    worst = diag.worst(per)   # the status the record takes (runtime/report.py)
    assert [(s.name, s.hardware_id, s.level) for s in per] == [
        ("/n: left", "hw/left", diag.OK), ("/n: mid", "hw/mid", diag.ERROR),
        ("/n: right", "hw/right", diag.WARN)]
    assert worst is per[1]
    # the batch (diagnostics.actuator_statuses) gives each actuator's own status
    assert per == [diag.actuator_status(f"/n: {name}", f"hw/{name}", a, info=INFO, totals=zero[i],
                                        period=period[i], voltage_limit_V=5000.0)
                   for i, (name, a) in enumerate(zip(b.names, acts))]
