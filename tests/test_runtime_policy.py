"""The node's rules as pure functions (dea_twin.runtime.policy), without ROS."""
from __future__ import annotations

import math

import pytest

from dea_twin.config import resolve
from dea_twin.integrate import StepSizeError
from dea_twin.runtime import policy


@pytest.mark.parametrize("v,limit,neg,want", [
    (1000.0, 5000.0, False, ("accepted", 1000.0)),
    (6000.0, 5000.0, False, ("clamped", 5000.0)),
    (-6000.0, 5000.0, True, ("clamped", -5000.0)),
    (-1.0, 5000.0, False, ("rejected_negative", None)),
    (-1.0, 5000.0, True, ("accepted", -1.0)),
    (math.nan, 5000.0, True, ("rejected_nonfinite", None)),
    (math.inf, 5000.0, False, ("rejected_nonfinite", None)),
])
def test_command_verdicts(v, limit, neg, want):
    assert policy.command_verdict(v, limit, neg) == want


def test_dt_choice_and_whole_nanoseconds():
    rp = resolve("vhb4910")
    assert policy.choose_dt(2.5e-5, rp, 5000.0)[:2] == (2.5e-5, 25_000)
    dt_s, dt_ns, _ = policy.choose_dt(0.0, rp, 5000.0)
    assert dt_ns == round(rp.recommended_dt_s * 1e9) and dt_s == dt_ns * 1e-9
    with pytest.raises(ValueError, match="not a whole number of nanoseconds"):
        policy.whole_ns_dt(1.00000001e-4 + 3e-17)


def test_publish_stride_and_engine_settings():
    assert policy.publish_stride(500.0, 100_000) == 20
    assert policy.publish_stride(1e9, 100_000) == 1
    assert policy.engine_settings({"publish_rate": 100.0, "gent_margin": 0.05, "frame_id": "x"},
                                  100_000) == {"publish_stride": 100, "gent_margin": 0.05}


def test_parameter_change_problems():
    rp = resolve("vhb4910")
    cur = {"voltage_limit": 5000.0, "publish_rate": 500.0}.get
    ok = dict(lifecycle_label="active", configure_time={"preset", "dt"}, dt_ns=100_000,
              params=rp.params)
    assert policy.parameter_change_problem({"publish_rate": 1000.0}, cur, **ok) is None
    assert "only be changed while the node is unconfigured" in policy.parameter_change_problem(
        {"preset": "x"}, cur, **ok)
    assert "faster than one state per step" in policy.parameter_change_problem(
        {"publish_rate": 20_000.0}, cur, **ok)
    assert "stability" in policy.parameter_change_problem({"voltage_limit": 1e7}, cur, **ok)
    assert policy.parameter_change_problem(
        {"dt": 1e-4}, cur, lifecycle_label="unconfigured", configure_time={"dt"}, dt_ns=None) is None


def test_optional_sinks_come_from_one_table(tmp_path, monkeypatch):
    from dea_twin.bag.sink import BagSink
    from dea_twin.runtime import sinks as S
    off = {"record_path": "", "rerun_save": "", "rerun_serve": False, "rerun_spawn": False,
           "foxglove_port": 0}
    said: list[str] = []
    assert S.optional_sinks(off.get, said.append) == ([], []) and said == []
    on = dict(off, record_path=str(tmp_path / "r.mcap"), foxglove_port=8765)

    def broken(v, report, name, info):
        raise ImportError("no foxglove-sdk")
    kinds = tuple(S.SinkKind(k.label, k.parameters, broken) if k.label == "Foxglove server" else k
                  for k in S.OPTIONAL_SINKS)
    monkeypatch.setattr(S, "OPTIONAL_SINKS", kinds)
    recorders, viewers = S.optional_sinks(on.get, said.append, "/dea/dea_twin")
    assert [type(r) for r in recorders] == [BagSink] and viewers == []
    assert said == ["Foxglove server unavailable: no foxglove-sdk"]
    recorders[0].close()


def test_verdicts_of_a_whole_message_are_each_values_verdict():
    import math

    import numpy as np
    from dea_twin.runtime.policy import VERDICTS, command_verdict, command_verdicts
    values = [0.0, 1500.0, -1.0, 6000.0, -6000.0, math.nan, math.inf, -math.inf, 5000.0, -0.0]
    for allow in (False, True):
        codes, passed = command_verdicts(np.array(values), 5000.0, allow)
        for v, c, p in zip(values, codes, passed):
            verdict, want = command_verdict(v, 5000.0, allow)
            assert VERDICTS[c] == verdict, (v, allow)
            assert (math.isnan(p) and want is None) or p == want, (v, allow)


BANK_TOML = """base = "vhb4910"
[actuators.left]
mu_alpha_Pa = 16000.0
[actuators.right]
"""


def test_configure_plan_of_the_single_twin_and_of_a_bank(tmp_path):
    from support.runtime_fakes import parameter_values
    warned: list[str] = []
    plan = policy.configure_plan(parameter_values(), warned.append)
    rp = resolve("vhb4910")
    assert plan.bank.names == () and plan.actuators == (plan.base,) and plan.base.params == rp.params
    assert plan.dt_ns == round(plan.dt_s * 1e9) == round(rp.recommended_dt_s * 1e9)
    assert (plan.cmd_reliability, plan.state_reliability) == ("best_effort", "best_effort")
    f = tmp_path / "bank.toml"
    f.write_text(BANK_TOML)
    plan = policy.configure_plan(parameter_values(params_file=str(f), initial_stretch=1.2,
                                                  dt=5e-5, state_reliability="reliable"),
                                 warned.append)
    assert plan.bank.names == ("left", "right") and plan.dt_ns == 50_000
    assert [a.params.lambda0 for a in plan.actuators] == [1.2, 1.2]
    assert plan.actuators[0].params.mu_alpha_Pa == 16000.0 and plan.state_reliability == "reliable"
    assert plan.base.sources[-1] == "initial_stretch=1.2" and warned == []


def test_configure_plan_refusals_are_one_line():
    from support.runtime_fakes import parameter_values
    with pytest.raises(ValueError, match=r"^`publish_rate` = 20000 Hz is faster than one state"):
        policy.configure_plan(parameter_values(publish_rate=20_000.0), print)
    with pytest.raises(ValueError, match="`cmd_reliability` must be 'best_effort' or 'reliable'"):
        policy.configure_plan(parameter_values(cmd_reliability="sometimes"), print)
    with pytest.raises(ValueError, match="not a whole number of nanoseconds"):
        policy.configure_plan(parameter_values(dt=1.00000001e-4 + 3e-17), print)
    with pytest.raises(StepSizeError):
        policy.configure_plan(parameter_values(dt=0.05), print)


def test_a_moved_default_step_is_said():
    from support.runtime_fakes import parameter_values
    warned: list[str] = []
    # far above the presets' limit, the recommended step is not stable: the default moves
    plan = policy.configure_plan(parameter_values(voltage_limit=40_000.0), warned.append)
    assert len(warned) == 1 and warned[0].startswith("`dt` = 0: ")
    assert plan.dt_s < resolve("vhb4910").recommended_dt_s


def test_initial_stretch_zero_keeps_the_preset():
    rp = resolve("vhb4910")
    assert policy.with_initial_stretch(rp, 0.0) is rp
    assert policy.with_initial_stretch(rp, 1.5).params == rp.params.replace(lambda0=1.5)


def test_service_replies_and_the_exit_line():
    assert policy.reset_reply(configured=False, lifecycle="unconfigured", step=None) == (
        False, "not configured (unconfigured); nothing to reset")
    assert policy.reset_reply(configured=True, lifecycle="active", step=None) == (
        False, "the integration thread did not answer")
    assert policy.reset_reply(configured=True, lifecycle="active", step=42,
                              who="actuator `left`: ", u0_V=0.0) == (
        True, "reset at step 42: actuator `left`: initial state restored, held command 0 V, "
              "counters cleared")
    assert policy.pause_reply(configured=True, lifecycle="active", step=9, pause=True) == (
        True, "paused at step 9")
    assert policy.pause_reply(configured=True, lifecycle="active", step=9, pause=False) == (
        True, "running from step 9")
    assert policy.pause_reply(configured=False, lifecycle="inactive", step=None, pause=True) == (
        False, "not configured (inactive)")
    assert policy.run_summary("inactive", None) == "inactive, nothing simulated"
    assert policy.run_summary("active", 2000, 100_000) == \
        "active, 2000 steps simulated (t = 0.2 s)"
    assert "Exiting (status 2)" in policy.config_failure_hint(True)
    assert "stays UNCONFIGURED" in policy.config_failure_hint(False)
    assert policy.configured_line("configured: ", preset=None, dt_s=1e-4, stride=20,
                                  lockstep=True, publish_clock=True, backend="numba") == (
        "configured: preset custom, dt = 0.0001 s, publish every 20 steps, lockstep, "
        "publishing /clock, backend numba")


def test_qos_of_every_role_and_the_parameters_it_reads():
    from dea_twin.runtime.qos import QOS, qos
    params = {"state_reliability": "reliable", "cmd_reliability": "best_effort",
              "measurement_reliability": "reliable"}
    assert qos("state", params) == (10, "reliable", "volatile")
    assert qos("voltage_cmd", params) == (10, "best_effort", None)
    assert qos("applied_input", {}) == (1000, "reliable", "transient_local")
    assert qos("joint_commands", {}).reliability == "reliable"
    for role in QOS:
        assert qos(role, params).reliability in policy.RELIABILITIES


def test_applied_rows_are_batched_in_the_shapes_layout():
    from dea_twin.runtime.layout import CAUSES
    from dea_twin.runtime.shape import SINGLE, Bank
    from dea_twin.runtime.sinks import AppliedInput, AppliedRows, RunEvent
    sent = []
    shape = [SINGLE]
    rows = AppliedRows(lambda: shape[0], lambda dims, data: sent.append((dims, data)) or True)
    rows.on_applied(AppliedInput(step=0, voltage_V=0.0, cause="start"))   # flushed at once
    rows.on_applied(AppliedInput(step=5, voltage_V=100.0, cause="command"))
    rows.on_applied(AppliedInput(step=9, voltage_V=200.0, cause="command"))
    assert len(sent) == 1 and rows.buf == [5.0, 100.0, 1.0, 9.0, 200.0, 1.0]
    rows.on_event(RunEvent("pause", 10, 0))
    assert sent[1][0] == SINGLE.applied_dims(2)
    assert list(sent[1][1]) == [5.0, 100.0, 1.0, 9.0, 200.0, 1.0]
    assert rows.rows_published == 3 and rows.buf == []
    shape[0] = Bank(["a", "b"])
    for k in range(256):
        rows.on_applied(AppliedInput(step=k, voltage_V=1.0, cause="command", actuator=k % 2))
    assert sent[-1][0] == shape[0].applied_dims(256) and list(sent[-1][1][4:8]) == [
        1.0, 1.0, 1.0, float(CAUSES["command"])]
    rows.on_applied(AppliedInput(step=300, voltage_V=0.0, cause="timeout", actuator=1))
    assert list(sent[-1][1]) == [300.0, 1.0, 0.0, float(CAUSES["timeout"])]
    lost = AppliedRows(lambda: SINGLE, lambda dims, data: False)   # no publisher (unconfigured)
    lost.on_applied(AppliedInput(step=0, voltage_V=0.0, cause="reset"))
    assert lost.rows_published == 0 and lost.buf == []


def test_a_banks_rows_of_one_step_are_the_rows_one_by_one():
    import numpy as np
    from dea_twin.runtime.shape import SINGLE, Bank
    from dea_twin.runtime.sinks import AppliedInputs, AppliedRows
    recs = [AppliedInputs(0, np.arange(300), np.full(300, 0.0), "start"),
            AppliedInputs(7, np.array([3, 9, 200]), np.array([10.0, -2.5, 3000.0]), "command"),
            AppliedInputs(8, np.arange(290), np.linspace(0.0, 4000.0, 290), "command"),
            AppliedInputs(12, np.array([5]), np.array([0.0]), "timeout")]
    for shape in (SINGLE, Bank([f"a{i}" for i in range(300)])):
        whole, rows = [], []
        a = AppliedRows(lambda: shape, lambda dims, data: whole.append((dims, list(data))) or True)
        b = AppliedRows(lambda: shape, lambda dims, data: rows.append((dims, list(data))) or True)
        for rec in recs:
            a.on_applied_rows(rec)
            for row in rec.rows():
                b.on_applied(row)
            # anything but a command goes out at once, as one row at a time does
            if rec.cause == "command":
                assert a.buf and a.buf == b.buf
            else:
                assert a.buf == b.buf == []
        flat = lambda sent: [x for _, data in sent for x in data]   # noqa: E731
        assert flat(whole) == flat(rows) and a.rows_published == b.rows_published == 594
        w = shape.applied_width
        assert all(dims == shape.applied_dims(len(data) // w) and len(data) <= 4 * 256
                   for dims, data in whole)
    # a bank's rows go out at most 256 to a message, a start's in two, not one per row
    assert [len(data) // 4 for _, data in whole] == [256, 44, 256, 38]


def test_a_command_wait_outside_lockstep_is_said_to_be_ignored():
    from support.runtime_fakes import parameter_values
    warned: list[str] = []
    policy.configure_plan(parameter_values(command_wait=1.0), warned.append)
    assert warned == ["`command_wait` applies in lockstep only: ignored in real time"]
    warned.clear()
    policy.configure_plan(parameter_values(command_wait=1.0, lockstep=True), warned.append)
    assert warned == []
