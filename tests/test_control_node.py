"""`dea-twin control` over ROS against a twin 15 % stiffer than the controller's model.

Each run starts a plant twin (`dea-twin node`, every modulus × 1.15, relaxation times
kept) and the controller (`dea-twin control --duration`) as processes in an isolated
domain with localhost-only discovery; a client here records the plant's `state` and the
controller's topics. Every wait is on an event or a process exit, with a timeout.
"""
from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from support.diagnostics import statuses
from support.domains import isolated_context
from support.events import Events
from support.spin import spinning
from support.twin_graph import DOMAIN, node_env

from dea_twin.control.law import Controller, LawConfig, simulate_loop
from dea_twin.control.reference import LeadIn, parse_target

pytestmark = pytest.mark.ros

TIMEOUT = 60.0
SINE = "sine:offset=3.1,amplitude=0.05,freq=1"
DURATION = 3.0
STIFF = ("base = 'vhb4910'\n[params]\nmu_alpha_Pa = 17664.0\n"
         "mu_beta_Pa = [29969.0, 30509.5, 12454.5]\n")   # every modulus × 1.15, τ kept


def _higher_priority():
    """The plant stands in for a physical actuator, which no CPU load delays: its process
    (the twin's command callbacks) runs 10 nice levels up where the test may do that."""
    try:
        os.nice(-10)
    except OSError:
        pass


def _popen(*args):
    return subprocess.Popen([sys.executable, "-m", *args], env=node_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_higher_priority)


class Watcher(Events):
    """The plant's states and the controller's outputs and diagnostics in namespace `ns`."""

    timeout_s = TIMEOUT

    def __init__(self, ns: str, context) -> None:
        super().__init__()
        self.ns = ns
        self.node = rclpy.create_node(f"watch_{ns.strip('/')}", context=context)
        self.states: list[tuple[int, float]] = []
        self.errors: list[tuple[int, float]] = []
        self.targets: list[tuple[int, float]] = []
        self.volts: list[float] = []
        self.diag: list[tuple[int, str, dict]] = []
        n = self.node
        be = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
        n.create_subscription(JointState, f"{ns}/state", lambda m: self._add(self.states, m), be)
        n.create_subscription(JointState, f"{ns}/tracking_error",
                              lambda m: self._add(self.errors, m), be)
        n.create_subscription(JointState, f"{ns}/stretch_target",
                              lambda m: self._add(self.targets, m), be)
        n.create_subscription(Float64, f"{ns}/voltage_cmd", self._on_u, be)
        # reliable: the controller's last status, published as it exits, is waited for
        n.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                              QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        self.cmd = n.create_publisher(Float64, f"{ns}/stretch_cmd", 10)

    def _add(self, dest, m):
        ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        with self.cond:
            dest.append((ns, float(m.position[0])))
            self.cond.notify_all()

    def _on_u(self, m):
        with self.cond:
            self.volts.append(m.data)
            self.cond.notify_all()

    def _on_diag(self, m):
        status = statuses(m, f"{self.ns}/dea_control").get("controller")
        if status is not None:
            with self.cond:
                self.diag.append(status)
                self.cond.notify_all()


@contextlib.contextmanager
def graph(ns: str, twin_params=(), control_args=(), control_params=(), with_twin=True,
          params_file=None):
    procs = []
    ctx = isolated_context(DOMAIN)
    w = Watcher(ns, ctx)
    try:
        with spinning(ctx, w.node):
            if with_twin:
                args = ["dea_twin.node", "--ros-args", "-r", f"__ns:={ns}"]
                if params_file:
                    args += ["-p", f"params_file:={params_file}"]
                for p in twin_params:
                    args += ["-p", p]
                procs.append(_popen(*args))
                # a cold numba cache compiles the (bank) kernel first: minutes on a loaded machine
                w.wait(lambda: len(w.states) > 0, "a first state of the plant", timeout=300.0)
            args = ["dea_twin", "control", *control_args, "--ros-args", "-r", f"__ns:={ns}"]
            for p in control_params:
                args += ["-p", p]
            ctl = _popen(*args)
            procs.append(ctl)
            yield w, ctl, procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)
        rclpy.try_shutdown(context=ctx)


#: The plant runs in lockstep and waits for the controller's answer to each state it
#: publishes (`command_wait`), as fast as the round trips go: each command then holds from
#: the step of the state it answered, so the figures are those of the law and its ROS
#: plumbing, not of how loaded this shared machine is at the moment (at a load of 10-20 the
#: twin's command callbacks alone were seen 100-160 ms late, which a plant paced by wall
#: time, even at a twentieth of real time, turns into delay).
PLANT = ("lockstep:=true", "real_time_factor:=0.0", "command_wait:=2.0")
#: A lost state (best effort) stalls the pair for up to `command_wait`.
LOOP_PARAMS = ("measurement_timeout:=3.0",)


def _run_loop(tmp_path, ns, *control_params):
    stiff = tmp_path / f"stiff_{ns.strip('/')}.toml"
    stiff.write_text(STIFF)
    with graph(ns, params_file=str(stiff), twin_params=PLANT,
               control_args=("--target", SINE, "--duration", str(DURATION)),
               control_params=LOOP_PARAMS + control_params) as (w, ctl, _):
        out, err = ctl.communicate(timeout=TIMEOUT + 30 * DURATION)
        assert ctl.returncode == 0, err
        w.wait(lambda: any(d[2].get("start_stamp_ns", "0") != "0" for d in w.diag),
               "a diagnostic with the start stamp")
        d = next(d for d in reversed(w.diag) if d[2].get("start_stamp_ns", "0") != "0")
        t0 = int(d[2]["start_stamp_ns"])
        # the client here may run behind: wait for the plant's states up to the end
        w.wait(lambda: w.states and w.states[-1][0] >= t0 + int(DURATION * 1e9),
               "the plant's states up to the end of the run")
        with w.cond:
            states = list(w.states)
            errors = list(w.errors)
            diags = list(w.diag)
        return t0, states, errors, diags, err


def _rms_from_plant(t0, states):
    """RMS of λ_plant − λ* from 1 s on, λ* computed here from the spec (not the controller's)."""
    ref = LeadIn(parse_target(SINE)[0], 3.0, 0.5)
    t = np.array([(s - t0) * 1e-9 for s, _ in states])
    lam = np.array([v for _, v in states])
    m = (t >= 1.0) & (t <= DURATION)
    # best effort to a client on a loaded machine: some are lost, the rest are enough
    assert m.sum() > 0.4 * 500 * (DURATION - 1.0), f"only {m.sum()} plant states received"
    return float(np.sqrt(np.mean((lam[m] - ref.eval(t[m])[0]) ** 2)))


@pytest.fixture(scope="module")
def loops(tmp_path_factory):
    """Both loops at once, in namespaces of their own: each is paced by its ROS round trips
    (a state out, a command back), which leave the CPU mostly idle."""
    tmp = tmp_path_factory.mktemp("control")
    with ThreadPoolExecutor(2) as pool:
        closed = pool.submit(_run_loop, tmp, "/cl")
        open_ = pool.submit(_run_loop, tmp, "/ol", "feedback:=false")
        return {"closed": closed.result(), "open": open_.result()}


def test_closed_loop_tracks_a_stiffer_plant_twenty_times_better_than_open_loop(loops):
    rms_c = _rms_from_plant(loops["closed"][0], loops["closed"][1])
    rms_o = _rms_from_plant(loops["open"][0], loops["open"][1])
    print(f"closed-loop rms {rms_c:.3e}, open-loop rms {rms_o:.3e}, ratio {rms_o / rms_c:.1f}")
    assert 8e-3 < rms_o < 3e-2        # measured 1.57e-2 offline (the plan on the stiffer plant)
    assert rms_c <= 5e-4              # the issue's bound; offline (no ROS) 4.9e-5
    assert rms_o / rms_c >= 20.0
    # the controller's own tracking_error agrees with the plant's stretch
    t0, _, errors, _, _ = loops["closed"]
    e = np.array([v for s, v in errors if (s - t0) * 1e-9 >= 1.0])
    assert e.size > 0.4 * 500 * (DURATION - 1.0)
    assert abs(float(np.sqrt(np.mean(e ** 2))) - rms_c) < 0.3 * rms_c + 2e-5


def test_controller_reports_cpu_per_tick_and_its_status(loops):
    _, _, _, diags, err = loops["closed"]
    lvl, msg, kv = diags[-1]
    assert "tracking" in msg or "holding 0 V" in msg
    p50 = float(kv["cpu_per_tick_us_p50"])
    p99 = float(kv["cpu_per_tick_us_p99"])
    print(f"controller CPU per tick: p50 {p50:.0f} µs, p99 {p99:.0f} µs, mean "
          f"{kv['cpu_per_tick_us_mean']} µs; lead {kv['lead_s']} s, latency {kv['latency_s']} s")
    assert 0 < p50 <= p99 < 2000.0    # within the 2 ms between measurements
    assert float(kv["kp_Pa"]) > 0 and float(kv["ki_Pa_s"]) > 0
    assert "rms error after the lead-in" in err and "holding 0 V" in err


def test_a_run_shorter_than_a_diagnostics_period_still_reports_its_figures(tmp_path):
    """The controller publishes its diagnostics once more as it stops: with a period of 60 s,
    the only status carrying the run's start is that last one, which the controller waits to
    see acknowledged by its reliable subscribers before it exits."""
    with graph("/short", twin_params=PLANT,
               control_args=("--target", SINE, "--duration", "1"),
               control_params=LOOP_PARAMS + ("diagnostics_period:=60.0",)) as (w, ctl, _):
        _, err = ctl.communicate(timeout=TIMEOUT)
        assert ctl.returncode == 0, err
        _, msg, kv = w.wait(lambda: next((d for d in w.diag
                                          if d[2].get("start_stamp_ns", "0") != "0"), None),
                            "the controller's last diagnostic", timeout=10.0)
        assert int(kv["ticks"]) > 0 and "stopped after" in err


def test_offline_loop_agrees_with_the_issue_figures(vhb):
    """The same law without ROS (modelled 2 ms delay): a deterministic figure of the law."""
    p = vhb.params
    plant = p.replace(mu_alpha_Pa=p.mu_alpha_Pa * 1.15, mu_beta_Pa=[m * 1.15 for m in p.mu_beta_Pa])
    target = parse_target(SINE)[0]
    closed = simulate_loop(plant, Controller(p, target), 4.0, 1e-4)
    pi = simulate_loop(plant, Controller(p, target, LawConfig(second_integrator=0.0)), 4.0, 1e-4)
    open_ = simulate_loop(plant, Controller(p, target, LawConfig(feedback=False)), 4.0, 1e-4)
    # measured: 4.9e-5 (PI + second integrator), 2.5e-4 (plain PI), 1.57e-2 (open loop)
    assert closed.rms_error() < 1e-4 and pi.rms_error() < 3e-4 and open_.rms_error() > 1e-2
    again = simulate_loop(plant, Controller(p, target), 4.0, 1e-4)
    np.testing.assert_array_equal(again.u_V, closed.u_V)   # deterministic


def test_missing_measurements_give_zero_volts_and_an_error(tmp_path):
    with graph("/miss", control_args=("--target", SINE, "--duration", "60"),
               control_params=("measurement_timeout:=0.1",), with_twin=False) as (w, ctl, procs):
        w.wait(lambda: len(w.volts) >= 5, "0 V while nothing is measured")
        assert set(w.volts) == {0.0}
        w.wait(lambda: any("no measurement yet" in d[1] for d in w.diag), "the waiting status")
        # a plant appears, is tracked, and dies: 0 V within the timeout, and an ERROR
        twin = _popen("dea_twin.node", "--ros-args", "-r", "__ns:=/miss")
        procs.append(twin)
        w.wait(lambda: any(v > 1000.0 for v in w.volts), "a tracking voltage")
        twin.kill()
        twin.wait(10)
        with w.cond:
            n0 = len(w.volts)
        w.wait(lambda: len(w.volts) > n0 + 5 and w.volts[-1] == 0.0, "0 V after the plant died")
        w.wait(lambda: any(d[0] == 2 and "no new measurement" in d[1] for d in w.diag),
               "an ERROR status for the missing measurements")


def test_live_stretch_cmd_overrides_and_bad_ones_are_refused(tmp_path):
    with graph("/live", control_args=("--target", "constant:value=3.05", "--duration", "60"),
               control_params=("transition:=0.1",)) as (w, ctl, _):
        w.wait(lambda: len(w.targets) > 100, "the controller tracking")
        for bad in (math.nan, -1.0, 50.0):
            w.cmd.publish(Float64(data=bad))
        t_end = time.monotonic() + TIMEOUT
        while True:   # best effort: resend until the controller reports the new target
            w.cmd.publish(Float64(data=3.12))
            with w.cond:
                if w.cond.wait_for(lambda: w.targets and abs(w.targets[-1][1] - 3.12) < 1e-9, 0.5):
                    break
            assert time.monotonic() < t_end, "stretch_cmd 3.12 was never tracked"
        w.wait(lambda: any(int(d[2].get("setpoints_refused", 0)) >= 1 for d in w.diag),
               "the refused stretch_cmd counted")
        # the plant follows the new set-point
        w.wait(lambda: w.states and abs(w.states[-1][1] - 3.12) < 2e-3, "the plant at 3.12")
        # the transition was smooth: the target never moved faster than the minimum-jerk
        # transition's peak rate (1.875·Δ/T, Δ at most 3.12 − 3.0 from the lead-in) plus the
        # lead-in's (2.19·Δ/T), whatever the time between ticks (a jump: ~Δ / 2 ms = 50/s)
        with w.cond:                  # one snapshot: the spin thread appends meanwhile
            targets = list(w.targets)
        st = np.array([s for s, _ in targets], dtype=float) * 1e-9
        tv = np.array([v for _, v in targets])
        rate = np.abs(np.diff(tv)) / np.diff(st)
        assert rate.max() < 1.05 * (1.875 * 0.12 / 0.1 + 2.1875 * 0.05 / 0.5), rate.max()


def test_bad_targets_are_one_line_errors():
    for spec, needle in (("sine:offset=3.1", "needs `amplitude`"),
                         ("constant:value=9", "Gent lock"),
                         ("step:level=3.2,at=1", "positive"),
                         ("bogus:x=1", "unknown waveform kind")):
        r = subprocess.run([sys.executable, "-m", "dea_twin", "control", "--target", spec],
                           capture_output=True, text=True, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr
        assert lines[0].startswith("dea-twin control: error: ") and needle in lines[0], lines


def test_bank_actuator_and_estimate_as_the_measurement():
    """`actuator` picks a bank actuator's joint and topic; `measurement:=estimate` the
    observer's topic (here published by the test, in the layout of `estimate`)."""
    with graph("/bank", twin_params=("actuators:=[a, b]",),
               control_args=("--target", "constant:value=3.05", "--duration", "60"),
               control_params=("actuator:=a", "start_delay:=0.2")) as (w, ctl, _):
        pos = {}

        def on_bank(m):
            with w.cond:
                pos.update(zip(m.name, m.position))
                w.cond.notify_all()
        w.node.create_subscription(JointState, "/bank/state", on_bank,
                                   QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        w.wait(lambda: abs(pos.get("a/stretch", 0) - 3.05) < 2e-3, "actuator a at 3.05")
        assert abs(pos["b/stretch"] - 3.0) < 1e-9      # b is left alone
        w.wait(lambda: any(d[2].get("joint") == "a/stretch" for d in w.diag), "the joint reported")
    with graph("/est", control_args=("--target", "constant:value=3.05", "--duration", "60"),
               control_params=("measurement:=estimate", "start_delay:=0.2"),
               with_twin=False) as (w, ctl, _):
        pub = w.node.create_publisher(JointState, "/est/estimate", 10)
        t_end = time.monotonic() + TIMEOUT
        while not any(d[2].get("started") == "true" for d in w.diag):
            m = JointState()
            ns = time.time_ns()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(ns, 1_000_000_000)
            m.name = ["stretch", "xi_1", "xi_2", "xi_3"]
            m.position = [3.0, 3.0, 3.0, 3.0]
            pub.publish(m)
            with w.cond:
                w.cond.wait(0.01)
            assert time.monotonic() < t_end, "the controller never started on `estimate`"
        d = next(d for d in w.diag if d[2].get("started") == "true")
        assert d[2]["measurement_topic"] == "/est/estimate"
        w.wait(lambda: len(w.errors) > 0, "a tracking error from the estimate")
