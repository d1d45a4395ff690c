"""The twin node in subprocesses, exercised over topics and services like a real client.

Two instances run side by side in an isolated ROS domain with localhost-only
discovery: ``/t1`` (the default vhb4910 preset) and ``/t2`` (started with a
malformed parameter file and autostart off, as a lifecycle manager runs it: configure
fails, then it is repaired through its parameters and lifecycle services). Every wait is on an event (a matched endpoint, a message, a service
reply) with a timeout, never a fixed sleep.
"""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from support.twin_graph import DT_NS, Client, node_env, state_step, twin_graph

from dea_twin.config import resolve
from dea_twin.model import stresses
from dea_twin.reference import reference_held

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module", params=[False, True], ids=["in_process", "engine_process"])
def ros(request, tmp_path_factory):
    """Two twins, with the integration in the node's process and in one of its own
    (``engine_process``): every test here holds for both."""
    bad = str(tmp_path_factory.mktemp("node") / "bad_params.toml")
    with open(bad, "w") as fh:
        fh.write("base = 'vhb4910'\n[params\nmu_alpha_Pa = = 3\n")   # not TOML
    where = f"engine_process:={str(request.param).lower()}"
    # integers for double parameters, as ROS users type them: taken as those doubles
    with twin_graph({"/t1": ("publish_rate:=500", "real_time_factor:=1", where),
                     "/t2": (f"params_file:={bad}", "autostart:=false", where)}) as (procs, clients):
        yield {"p1": procs["/t1"], "p2": procs["/t2"], "c1": clients["/t1"],
               "c2": clients["/t2"], "bad": bad}


def _epoch(c: Client) -> int:
    d = c.next_diag(lambda d: "integrator" in d and "epoch_ns" in d["integrator"][2],
                    "diagnostics with epoch_ns")
    return int(d["integrator"][2]["epoch_ns"])


def _steps_once_five_at(c: Client, epoch: int, n0: int, k: int, what: str) -> list[int]:
    """The steps of the states received from the `n0`-th on, once five of them are at step `k`
    (the twin stands there): states published before may still be on their way on a loaded
    machine."""
    c.wait(lambda: sum(state_step(m, epoch) == k for m in c.states[n0:]) >= 5,
           f"five states at the {what} step")
    with c.cond:
        return [state_step(m, epoch) for m in c.states[n0:]]


def test_voltage_step_matches_the_reference(ros):
    c = ros["c1"]
    c.wait(lambda: len(c.states) > 0, "a first state from /t1")
    c.wait_matched()
    epoch = _epoch(c)
    r = c.call("reset", Trigger.Request())
    assert r.success, r.message
    k0 = int(r.message.split("step ")[1].split(":")[0])
    c.wait(lambda: any(a[0] == k0 and a[2] == 3 for a in c.applied), "the reset record")
    # republished until applied: under load the first sample can go out before the node's
    # best-effort reader has matched this writer, and one lost sample must not fail the test
    ks = c.send_until_applied(3000.0)[0]
    assert ks >= k0
    m = c.state_after(ks + 2000, epoch)
    k = state_step(m, epoch)
    u = np.zeros(k - k0)
    for step, v, cause in sorted(a for a in c.applied if a[0] >= k0):
        u[step - k0:] = v
    assert set(np.unique(u)) == {0.0, 3000.0}
    p = resolve("vhb4910").params
    dt_s = DT_NS * 1e-9
    # t = k·dt computed exactly as the reference computes its span end ((k0 + n)·dt)
    ref = reference_held(p, dt_s, u, np.array([k * dt_s]), k0=k0)[0]
    assert np.all(np.isfinite(ref))
    pos = np.array(m.position)
    vel = np.array(m.velocity)
    assert list(m.name) == ["stretch", "xi_1", "xi_2", "xi_3"]
    assert len(m.position) == len(m.velocity) == len(m.effort) == 4
    np.testing.assert_allclose(pos, ref[[0, 2, 3, 4]], rtol=0, atol=1e-8)
    assert abs(vel[0] - ref[1]) < 1e-5
    np.testing.assert_allclose(np.array(m.effort), stresses(ref, 3000.0, p), rtol=1e-6)
    assert ref[0] > 3.05   # the step did stretch the membrane


def test_pause_freezes_and_resume_continues(ros):
    c = ros["c1"]
    epoch = _epoch(c)
    r = c.call("pause", SetBool.Request(data=True))
    assert r.success, r.message
    kp = int(r.message.split("step ")[1])
    try:
        n0 = len(c.states)
        # none may ever be past the paused step
        seen = set(_steps_once_five_at(c, epoch, n0, kp, "paused"))
        assert max(seen) == kp, sorted(seen)[-5:]
        d = c.next_diag(lambda d: "integrator" in d, "diagnostics while paused")
        assert d["integrator"][2]["paused"] == "true"
    finally:   # a failure here must not leave /t1 paused for the tests after it
        r = c.call("pause", SetBool.Request(data=False))
    assert r.success
    c.state_after(kp + 100, epoch)


def test_parameter_validation(ros):
    c = ros["c1"]
    res = c.set_params(voltage_limit=-1.0)
    assert not res[0].successful
    res = c.set_params(dt=0.0002)
    assert not res[0].successful and "unconfigured" in res[0].reason
    res = c.set_params(lockstep=True)
    assert not res[0].successful and "read-only" in res[0].reason
    res = c.set_params(publish_rate=20000.0)
    assert not res[0].successful and "faster than one state per step" in res[0].reason
    res = c.set_params(voltage_limit=30000.0)   # beyond the stability bound for dt = 1e-4
    assert not res[0].successful and "use dt <=" in res[0].reason
    res = c.set_params(publish_rate=250)   # an INTEGER for a double parameter
    assert res[0].successful, res[0].reason
    d = c.next_diag(lambda d: d.get("integrator", (0, "", {}))[2].get("publish_stride") == "40",
                    "publish_stride 40 after publish_rate 250")
    assert d
    assert c.set_params(publish_rate=500.0)[0].successful


def test_command_timeout_falls_back_to_zero(ros):
    c = ros["c1"]
    assert c.set_params(command_timeout=0.2)[0].successful
    try:   # (back to none however this ends: the tests after it hold their voltages)
        # the earlier command is stale at once; the timeout of interest follows the new one
        cmd = c.send_until_applied(1200.0)
        c.wait(lambda: any(a[2] == 2 and a[0] > cmd[0] for a in c.applied), "a timeout record")
        to = next(a for a in c.applied if a[2] == 2 and a[0] > cmd[0])
        assert to[1] == 0.0
        if c.sends == 1:   # 0.2 s after the (only) command, on the step grid
            assert abs((to[0] - cmd[0]) - 2000) <= 2
        else:              # a repeated command restarts the timeout
            assert to[0] - cmd[0] >= 1998
    finally:
        assert c.set_params(command_timeout=0.0)[0].successful


def test_bad_inputs_are_rejected_counted_and_the_node_keeps_publishing(ros):
    c = ros["c1"]
    assert c.call("reset", Trigger.Request()).success
    epoch = _epoch(c)
    c.wait_matched()
    # the command topic is best effort: a sample can be lost (above all before the node's
    # reader has matched this writer), so each kind of bad input is re-sent until the
    # node's counters show it arrived, and only the missing ones are re-sent
    want = {"rejected_nonfinite": [math.nan, math.inf, -math.inf], "rejected_negative": [-100.0],
            "clamped": [1e9]}
    counts = c.send_until_counted(want)
    assert counts == {"rejected_nonfinite": 3, "rejected_negative": 1, "clamped": 1}
    c.wait(lambda: any(a[1] == 5000.0 for a in c.applied), "the clamped value applied")
    # a 10 kHz flood for 0.5 s, best effort
    t0 = time.monotonic_ns()
    for i in range(5000):
        due = t0 + i * 100_000
        while time.monotonic_ns() < due:
            pass
        c.pub_be.publish(Float64(data=1000.0 + (i % 7) * 100.0))
    c.send_until_applied(2000.0)
    # best effort at 10 kHz: DDS drops part of the flood; what arrives is counted
    d = c.next_diag(lambda d: "command input" in d and
                    float(d["command input"][2]["applied_voltage_V"]) == 2000.0
                    and int(d["command input"][2]["received"]) >= 100,
                    "diagnostics after the flood")
    v = d["command input"][2]
    # the flood was valid: the counts of bad inputs are still exactly those above
    assert int(v["rejected_nonfinite"]) == 3
    assert int(v["rejected_negative"]) == 1
    assert int(v["clamped"]) == 1
    assert (int(v["accepted"]) + 5 + int(v["undecodable"]) + int(v["ignored_inactive"])
            + int(v["dropped_overflow"])) == int(v["received"])
    # still alive: states keep coming, services answer
    k = state_step(c.states[-1], epoch)
    c.state_after(k + 50, epoch)
    assert c.call("pause", SetBool.Request(data=False)).success


def test_gent_lock_margin_faults_until_reset(ros):
    c = ros["c1"]
    assert c.call("reset", Trigger.Request()).success
    epoch = _epoch(c)
    # D_alpha is about 0.857 at rest and 0.79 relaxed at 4 kV: 0.83 lies in between
    assert c.set_params(gent_margin=0.83)[0].successful
    c.send_until_applied(4000.0)
    d = c.next_diag(lambda d: d.get("integrator", (0,))[0] == 2, "an ERROR diagnostic")
    assert "Gent" in d["integrator"][1]
    kf = int(d["integrator"][2]["fault_step"])
    n0 = len(c.states)
    # from the first at the frozen step on, every state is that one, and none is past it
    steps = _steps_once_five_at(c, epoch, n0, kf, "frozen")
    assert set(steps[steps.index(kf):]) == {kf} and max(steps) == kf, steps[-8:]
    assert c.set_params(gent_margin=0.02)[0].successful
    assert c.call("reset", Trigger.Request()).success
    # fault cleared (the level may still be WARN if the loaded machine made the node lag)
    d = c.next_diag(lambda d: "integrator" in d and d["integrator"][0] in (0, 1)
                    and d["integrator"][2]["fault"] == "", "a diagnostic without fault after reset")
    c.state_after(kf + 100, epoch)


def test_dielectric_breakdown_faults_until_reset(ros):
    """20 kV from rest: the field (180 MV/m) passes E_B(3) ≈ 177 MV/m on the first step; the
    node faults (ERROR naming the breakdown, the last valid state republished) until ~/reset."""
    c = ros["c1"]
    assert c.call("reset", Trigger.Request()).success
    epoch = _epoch(c)
    assert c.set_params(voltage_limit=20_000.0)[0].successful
    try:
        c.send_until_applied(20_000.0)
        d = c.next_diag(lambda d: d.get("integrator", (0,))[0] == 2, "an ERROR diagnostic")
        assert "dielectric breakdown" in d["integrator"][1] and "~/reset" in d["integrator"][1]
        kf = int(d["integrator"][2]["fault_step"])
        n0 = len(c.states)
        # from the first at the frozen step on, every state is that one, and none is past it
        steps = _steps_once_five_at(c, epoch, n0, kf, "frozen")
        assert set(steps[steps.index(kf):]) == {kf} and max(steps) == kf, steps[-8:]
        assert c.call("reset", Trigger.Request()).success
        d = c.next_diag(lambda d: "integrator" in d and d["integrator"][0] in (0, 1)
                        and d["integrator"][2]["fault"] == "", "a diagnostic without fault")
        c.state_after(kf + 100, epoch)
    finally:
        assert c.set_params(voltage_limit=5000.0)[0].successful


def test_malformed_params_file_then_repair_while_another_instance_runs(ros):
    c1, c2 = ros["c1"], ros["c2"]
    configure = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE))
    assert not c2.call("change_state", configure).success
    d = c2.next_diag(lambda d: "integrator" in d and d["integrator"][0] == 2,
                     "an ERROR diagnostic from /t2")
    level, msg, _ = d["integrator"]
    assert level == 2 and "configuration failed" in msg and "cannot parse" in msg
    assert c2.call("get_state", GetState.Request()).current_state.label == "unconfigured"
    res = c2.set_params(params_file="", preset="seed-paper-trends")
    assert all(r.successful for r in res)
    for tid in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
        r = c2.call("change_state", ChangeState.Request(transition=Transition(id=tid)))
        assert r.success
    c2.wait(lambda: len(c2.states) > 5, "states from the repaired /t2")
    # commands to /t1 do not reach /t2
    c1.send_until_applied(1500.0)
    d2 = c2.next_diag(lambda d: "command input" in d, "/t2 diagnostics")
    assert float(d2["command input"][2]["applied_voltage_V"]) == 0.0
    assert d2["integrator"][2]["dt_ns"] == "10000"
    res = c2.set_params(preset="vhb4910")
    assert not res[0].successful and "unconfigured" in res[0].reason


@pytest.mark.parametrize("which,sig", [("p1", signal.SIGINT), ("p2", signal.SIGTERM)])
def test_clean_shutdown(ros, which, sig):
    p = ros[which]
    assert p.poll() is None, "the node died during the tests"
    p.send_signal(sig)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    assert "Traceback" not in err and "terminate called" not in err, err
    # one line says that it stops, on which signal and where the twin stood
    stop_lines = [ln for ln in err.splitlines() if f"stopping on {sig.name}:" in ln]
    assert len(stop_lines) == 1, err
    assert "simulated" in stop_lines[0], err


@pytest.mark.parametrize("arg,text", [("publish_rate:=abc", "`publish_rate` must be a double"),
                                      ("gent_margin:=5", "`gent_margin` = 5 is out of range"),
                                      ("lockstep:=3", "`lockstep` must be a bool")])
def test_bad_parameter_at_start_is_one_line_and_exit_2(arg, text):
    p = subprocess.run([sys.executable, "-m", "dea_twin.node", "--ros-args", "-p", arg],
                       env=node_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert text in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


@pytest.mark.parametrize("arg,text", [("preset:=vhb491", "unknown preset 'vhb491'"),
                                      ("actuators:=[a, a]", "given more than once"),
                                      ("dt:=0.01", "stability bound")])
def test_failing_configuration_with_autostart_exits_2_at_once(arg, text):
    """Started on its own (autostart), a node whose configuration fails says why in one
    ERROR line and exits 2 instead of waiting unconfigured for a manager that is not there."""
    p = subprocess.run([sys.executable, "-m", "dea_twin.node", "--ros-args", "-p", arg],
                       env=node_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    # one ERROR line (and, were the numba cache cold, the notice that it compiles)
    lines = [ln for ln in p.stderr.strip().splitlines() if "compil" not in ln]
    assert len(lines) == 1 and "[ERROR]" in lines[0] and text in lines[0], p.stderr
    assert "configuration failed" in lines[0] and "Exiting (status 2)" in lines[0]
