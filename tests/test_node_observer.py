"""The observer in the live node (``estimator:=true``): measurement in over ROS, estimate out.

A twin node runs in this process (lockstep at real time, so stamps are sim time and
the run is short); a "plant" (a twin with other parameters) integrates under the
inputs the twin applied and publishes noisy stretches on ``measurement`` over ROS,
always a little behind the twin. Every wait is an event with a deadline; the
measurement publisher and the node's subscription are reliable, so nothing is lost.
"""
from __future__ import annotations

import contextlib
import math
import os
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from support.diagnostics import statuses
from support.domains import free_domain, isolated_context
from support.events import Events
from support.spin import in_spin_thread, spinning

from dea_twin.config import resolve
from dea_twin.observer.filter import STATUSES, Observer, ObserverConfig, published_names
from dea_twin.observer.live import MESSAGE_REFUSALS
from dea_twin.observer.plant import LivePlant
from dea_twin.runtime import parameters as P
from dea_twin.runtime.sinks import CallbackSink

pytestmark = pytest.mark.ros

DOMAIN = free_domain()
TIMEOUT = 30.0
RP = resolve("vhb4910")
NOM = RP.params
SIGMA = 1e-3
EVERY = 50   # a measurement every 50 steps: 200 Hz (the in-process executor keeps up)


def mismatched_plant(params=NOM):
    return params.replace(eta_alpha_Ns_m=1.3, mu_beta_Pa=[m * 0.97 for m in params.mu_beta_Pa],
                          tau_beta_s=[t * 1.05 for t in params.tau_beta_s])


class Watch(Events):
    """What the twin's dispatcher delivers (applied inputs, newest state step) and the client gets."""

    timeout_s = TIMEOUT

    def __init__(self) -> None:
        super().__init__()
        self.applied: list = []
        self.state_step = -1
        self.innovations: list[Float64MultiArray] = []
        self.estimates: list[JointState] = []
        self.covs: list[Float64MultiArray] = []
        self.diag: list[dict] = []

    def sink(self):
        def on_sample(rec):
            with self.cond:
                self.state_step = max(self.state_step, rec.step)
                self.cond.notify_all()

        def on_start(info):
            self.info = info
        return CallbackSink(on_applied=self.collector(self.applied), on_sample=on_sample,
                            on_start=on_start, sample_period_s=0.0)

    def on_diag(self, m):
        with self.cond:
            self.diag.append(statuses(m))
            self.cond.notify_all()


@contextlib.contextmanager
def rig(**params):
    """An in-process twin with the estimator, a client node (measurement out, outputs in)."""
    from rclpy.parameter import Parameter

    from dea_twin.node.twin_node import DeaTwinNode

    import sys
    sys.setswitchinterval(5e-4)   # as the node's main(): punctual wake-ups of every thread
    ctx = isolated_context(DOMAIN)
    w = Watch()
    values = {"estimator": True, "measurement_reliability": "reliable", "lockstep": True,
              "real_time_factor": 1.0, "autostart": False, "diagnostics_period": 0.2,
              "measurement_noise": SIGMA}
    values.update(params)
    ns = f"/obs{os.getpid() % 1000}"
    node = DeaTwinNode("dea_twin", namespace=ns, sinks=[w.sink()], context=ctx,
                       parameter_overrides=[Parameter(k, value=v) for k, v in values.items()])
    client = rclpy.create_node("obs_client", namespace=ns, context=ctx)
    rel = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    w.pub = client.create_publisher(JointState, f"{ns}/measurement", rel)
    client.create_subscription(Float64MultiArray, f"{ns}/innovation", w.collector(w.innovations), rel)
    client.create_subscription(JointState, f"{ns}/estimate", w.collector(w.estimates), rel)
    client.create_subscription(Float64MultiArray, f"{ns}/estimate_covariance", w.collector(w.covs), rel)
    client.create_subscription(DiagnosticArray, "/diagnostics", w.on_diag, 50)
    node.trigger_configure()
    assert node.lifecycle_label == "inactive", node.config_error
    try:
        with spinning(ctx, node, client) as ex:
            try:
                t_end = time.monotonic() + TIMEOUT
                while w.pub.get_subscription_count() == 0:
                    assert time.monotonic() < t_end, \
                        "the node's measurement subscription never matched"
                    w.pause(0.05)
                # both ends matched: the node counts a probe (ignored while inactive) before the run
                sink = node._estimator.sink
                while sink.messages == 0:
                    assert time.monotonic() < t_end, "the node never received a probe measurement"
                    w.pub.publish(measurement(1, ["stretch"], [3.0]))
                    w.pause(0.05)
                in_spin_thread(ex, node.trigger_activate)
                yield node, w
            finally:
                in_spin_thread(ex, node.shutdown)
    finally:
        client.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def command(node, w: Watch, volts: float, actuator: int | None = None) -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64
    with w.cond:
        n0 = len(w.applied)
    raw = serialize_message(Float64(data=float(volts)))
    node._on_cmd(raw) if actuator is None else node._on_cmd(raw, actuator)
    w.wait(lambda: any(a.voltage_V == volts and a.cause == "command" for a in w.applied[n0:]),
           f"{volts} V applied")


def measurement(stamp_ns: int, names, values) -> JointState:
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    m.name = list(names)
    m.position = [float(v) for v in values]
    return m


def feed(node, w: Watch, plants, until_step: int, *, lag_steps: int = 200, schedule=(),
         names=None):
    """Run the plants behind the twin up to `until_step`, publishing their measurements.

    `schedule`: ``[(step, volts)]`` commands sent once the twin passes `step`.
    Returns ``[(stamp_ns, [values], [truth y])]`` in publish order.
    """
    eng = node.engine
    epoch, dt_ns = eng.epoch_ns, eng.dt_ns
    names = names or ["stretch"]
    sent, seen, todo = [], 0, list(schedule)
    t_end = time.monotonic() + 4 * TIMEOUT
    k = plants[0].integ.k
    while k < until_step:
        w.wait(lambda: w.state_step >= k + lag_steps + 1, f"the twin past step {k + lag_steps}")
        while todo and w.state_step >= todo[0][0]:
            command(node, w, todo.pop(0)[1])
        with w.cond:
            known = w.state_step
            new = w.applied[seen:]
            seen = len(w.applied)
        for a in new:
            plants[a.actuator].add_input(a.step, a.voltage_V)
        target = min(until_step, known - lag_steps)
        outs = [p.advance_to(target) for p in plants]
        for rows in zip(*outs):
            k_m = rows[0][0]
            stamp = epoch + k_m * dt_ns
            vals = [r[1] for r in rows] + [0.0] * (len(names) - len(rows))   # other joints
            w.pub.publish(measurement(stamp, names, vals))
            sent.append((stamp, [r[1] for r in rows], [r[2] for r in rows]))
        k = plants[0].integ.k
        assert time.monotonic() < t_end, "the feed loop did not finish in time"
    return sent


def rows_of(msgs, width):
    out = []
    for m in msgs:
        assert m.layout.dim[1].size == width and m.layout.dim[0].size * width == len(m.data)
        d = np.asarray(m.data, dtype=np.float64)
        out += [d[i:i + width] for i in range(0, len(d), width)]
    return out


#: A 0.5 Hz sine 2000 ± 1000 V as a command every 0.05 s (steps of at most 160 V).
SCHEDULE = [(k, float(round(2000.0 + 1000.0 * math.sin(2 * math.pi * 0.5 * k * 1e-4))))
            for k in range(0, 40000, 500)]


def test_parameter_table_matches_the_observer_defaults():
    d = ObserverConfig()
    for name, key in P.OBSERVER_SETTINGS.items():
        want = getattr(d, key)
        assert tuple(P.BY_NAME[name].default) == want if isinstance(want, tuple) else \
            P.BY_NAME[name].default == want, name


def test_node_md_parameter_table_lists_every_parameter_with_its_type():
    import re
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "msgs_doc" / "node.md").read_text()
    rows = dict(re.findall(r"(?m)^\| `([a-z_]+)` \| (bool|double|string|integer|string array) \|",
                           text))
    assert rows == {p.name: p.kind.replace("_", " ") for p in P.PARAMETERS}


def test_live_estimate_follows_a_mismatched_plant_and_equals_the_offline_filter(tmp_path):
    dt_s = RP.recommended_dt_s
    n_end = int(4.0 / dt_s)
    bag = tmp_path / "run.mcap"
    with rig(record_path=str(bag)) as (node, w):
        plant = LivePlant(mismatched_plant(), dt_s, measure_every=EVERY, noise_std=SIGMA, seed=3)
        sent = feed(node, w, [plant], n_end, schedule=SCHEDULE)
        w.wait(lambda: sum(len(m.data) for m in w.innovations) >= 3 * len(sent),
               f"{len(sent)} innovation rows")
        w.wait(lambda: w.estimates and w.estimates[-1].header.stamp.sec * 10**9
               + w.estimates[-1].header.stamp.nanosec == sent[-1][0], "the last estimate")
        w.wait(lambda: len(w.covs) >= len(w.estimates), "its covariance")
        def counted(x):
            return "estimator" in x and int(x["estimator"][2].get("accepted", 0)) >= len(sent) - 5
        w.wait(lambda: any(counted(x) for x in w.diag), "diagnostics counting the measurements")
        with w.cond:
            d = next(x for x in w.diag if counted(x))   # the first: the nearest the feed's end
            applied = list(w.applied)
            est, cov = w.estimates[-1], w.covs[-1]
        epoch, dt_ns = node.engine.epoch_ns, node.engine.dt_ns
        cfg = node._estimator.config
        live_counts = node._estimator.sink.health(None)[0]["counts"]
    assert w.info.observer == cfg.as_dict()   # for the recorder's metadata extra `observer`
    rows = rows_of(w.innovations, 3)
    assert len(rows) == len(sent)
    # the live rows are the offline filter's, bit for bit (same inputs, same arrival order)
    obs = Observer(NOM, dt_s, dt_ns=dt_ns, epoch_ns=epoch, config=cfg)
    for a in applied:
        obs.add_input(a.step, a.voltage_V, a.cause)
    for (stamp, vals, _), row in zip(sent, rows):
        want = np.array(obs.process(stamp, vals[0]).innovation_row())
        assert (want.view(np.int64) == row.view(np.int64)).all(), (stamp, row, want)
    # the recording holds the measurements as received: `dea-twin estimate` gives the same rows
    from dea_twin.observer.offline import estimate_bag
    from dea_twin.bag.replay import load_run
    import json
    # the recording names the live settings (metadata extra `observer`), which estimate uses
    assert json.loads(load_run(bag).meta.extra["observer"]) == json.loads(json.dumps(cfg.as_dict()))
    rec, res = estimate_bag(bag)
    assert rec.measurements == [(stamp, vals[0]) for stamp, vals, _ in sent]
    got = np.array([u.innovation_row() for u in res.updates])
    assert (got.view(np.int64) == np.array(rows).view(np.int64)).all()
    # λ within 3σ of the plant's, ξ1 within its 3σ; the NIS mean consistent (χ²)
    m = len(published_names(cfg.estimate_params))
    C = np.asarray(cov.data).reshape(m, m)
    sd = np.sqrt(np.diag(C))
    truth = sent[-1][2][0]
    # one sample each, and the live run's timing is not fixed: an honest σ puts a sample
    # beyond 3σ in 0.27 % of runs (seen once in the 20-run loop: 3.03σ), beyond 4σ in 0.006 %
    assert abs(est.position[0] - truth[0]) < 4 * sd[0], (est.position[0], truth[0], sd[0])
    assert abs(est.position[1] - truth[2]) < 4 * sd[1], (est.position[1], truth[2], sd[1])
    assert list(est.name) == ["stretch", "xi_1", "xi_2", "xi_3"]
    nis = np.array([r[2] for r in rows[len(rows) // 4:]])
    assert 0.8 < nis.mean() < 1.25, nis.mean()
    st = d["estimator"]
    # the feed has ended by then: on a loaded machine that diagnostic can come after the
    # staleness bound, and "no measurement for X s" is then the right WARN
    stale = st[0] == 1 and st[1].startswith("no measurement for ")
    assert (st[0] == 0 and st[1] == "tracking") or stale, st
    assert st[2]["mismatch"] == "OK", st
    # no message was refused; what the filter itself refused (its gate: the first 2000 V step
    # against this mismatched plant reaches NIS 15-25, and the gate is 25, depending on the step
    # the command lands on) is exactly what the offline filter refused over the same messages
    assert {k: int(st[2][k]) for k in MESSAGE_REFUSALS if k != "ignored_inactive"} == \
        dict.fromkeys((k for k in MESSAGE_REFUSALS if k != "ignored_inactive"), 0), st
    assert int(st[2]["refused"]) == sum(int(st[2][k]) for k in STATUSES
                                        if k not in ("accepted", "recovered", "reinitialized"))
    assert live_counts == obs.counts and sum(obs.counts.values()) == len(sent), \
        (live_counts, obs.counts)


@pytest.mark.parametrize("engine_process", [False, True], ids=["in_process", "engine_process"])
def test_bank_of_two_with_per_actuator_measurements(engine_process):
    """Also with the twin's integration in a process of its own: the observer in the node
    gets the applied inputs and the states' samples over the socket."""
    dt_s = RP.recommended_dt_s
    n_end = int(2.0 / dt_s)
    with rig(actuators=["a", "b"], engine_process=engine_process) as (node, w):
        plants = [LivePlant(mismatched_plant(), dt_s, measure_every=EVERY, noise_std=SIGMA, seed=5),
                  LivePlant(NOM, dt_s, measure_every=EVERY, noise_std=SIGMA, seed=6)]
        command(node, w, 3000.0, 0)
        command(node, w, 1500.0, 1)
        sent = feed(node, w, plants, n_end, names=["a/stretch", "b/stretch", "other"])
        w.wait(lambda: sum(len(m.data) for m in w.innovations) >= 4 * 2 * len(sent),
               "the bank's innovation rows")
        w.wait(lambda: w.estimates and w.estimates[-1].header.stamp.sec * 10**9
               + w.estimates[-1].header.stamp.nanosec == sent[-1][0], "the last estimate")
        w.wait(lambda: any("estimator a" in x and "estimator b" in x for x in w.diag),
               "both actuators' estimator statuses")
        with w.cond:
            est, cov = w.estimates[-1], w.covs[-1]
    rows = rows_of(w.innovations, 4)
    assert [int(r[0]) for r in rows] == [0, 1] * len(sent)
    assert w.innovations[-1].layout.dim[1].label == "actuator,innovation,variance,nis"
    assert list(est.name) == [f"{a}/{j}" for a in "ab" for j in ("stretch", "xi_1", "xi_2", "xi_3")]
    assert [d.label for d in cov.layout.dim] == ["actuator", "state", "state"]
    C = np.asarray(cov.data).reshape(2, 8, 8)
    for i in range(2):
        truth = sent[-1][2][i]
        sd = math.sqrt(C[i, 0, 0])
        assert abs(est.position[4 * i] - truth[0]) < 3 * sd, (i, est.position[4 * i], truth[0], sd)
    # the two actuators got different voltages: their stretches differ
    assert abs(est.position[0] - est.position[4]) > 0.05


def test_bad_measurement_streams_are_counted_and_the_node_keeps_publishing():
    dt_s = RP.recommended_dt_s
    with rig(estimate_params=["mu_alpha_scale"]) as (node, w):
        plant = LivePlant(NOM, dt_s, measure_every=EVERY, noise_std=SIGMA, seed=7)
        command(node, w, 2000.0)
        sent = feed(node, w, [plant], int(0.5 / dt_s))
        epoch, dt_ns = node.engine.epoch_ns, node.engine.dt_ns
        k = plant.integ.k
        bad = [measurement(epoch + k * dt_ns, ["position"], [3.0]),          # no stretch
               measurement(epoch + k * dt_ns, ["stretch", "x"], [3.0]),       # lengths differ
               measurement(0, ["stretch"], [3.0]),                             # no stamp
               measurement(epoch + (k + 1) * dt_ns, ["stretch"], [math.nan]),  # NaN
               measurement(epoch + (k + 2) * dt_ns, ["stretch"], [50.0]),      # wild: gated
               measurement(epoch + (k + 10**8) * dt_ns, ["stretch"], [3.0])]   # a wrong clock
        for m in bad:
            w.pub.publish(m)
        more = feed(node, w, [plant], int(1.0 / dt_s))

        def counted(x):
            v = x.get("estimator", (0, "", {}))[2]
            return all(int(v.get(key, 0)) >= 1 for key in
                       ("no_stretch", "bad_length", "no_stamp", "nan", "gated", "future_stamp"))
        w.wait(lambda: any(counted(x) for x in w.diag), "every bad message counted")
        w.wait(lambda: w.estimates and w.estimates[-1].header.stamp.sec * 10**9
               + w.estimates[-1].header.stamp.nanosec == more[-1][0], "estimates after them")
        with w.cond:
            d = next(x for x in reversed(w.diag) if counted(x))
            est = w.estimates[-1]
    st = d["estimator"]
    assert int(st[2]["refused"]) >= 6
    assert list(est.name)[-1] == "mu_alpha_scale"
    assert abs(est.position[0] - more[-1][2][0][0]) < 5 * SIGMA
    assert len(sent) > 10 and node.lifecycle_label == "active"


def test_observe_demo_shows_the_drift_detected_and_tracked(tmp_path):
    import json
    import subprocess
    import sys
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = tmp_path / "obs"
    r = subprocess.run([sys.executable, "-m", "dea_twin", "demo", "--observe", "--duration", "4",
                        "--drift-at", "2", "--out", str(out)], env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    mm = s["mismatch"]
    assert not mm["false_alarm_before_drift"]
    assert mm["first_non_ok_since_s"] is not None and 0 <= mm["detection_delay_s"] < 0.5, mm
    before, after = s["figures"]["before_drift"], s["figures"]["after_drift"]
    # a handful of samples per window (8 of 9 = 0.89 was seen): an honest 2σ band holds 95 %, so 8 of 9
    # is common; with nine, fewer than 2/3 happens in 0.05 % of honest runs (fewer with more)
    assert before["within_2sigma"]["lambda"] >= 2 / 3 and after["within_2sigma"]["lambda"] >= 2 / 3
    assert after["open_loop_lambda_rms_error"] > 20 * after["lambda_rms_error"]
    q = after["mu_alpha_scale"]
    assert abs(q["final"] - 0.8) < 3 * q["final_sigma"], q
    assert (out / "observe.rrd").stat().st_size > 10_000 and "left OK at t = 2." in r.stdout
    assert s["outputs"] == {"estimate": "estimate.csv", "summary": "summary.json",
                            "rerun": "observe.rrd"}, s["outputs"]   # relative to the folder
    # a bad flag: one line, exit 2
    r = subprocess.run([sys.executable, "-m", "dea_twin", "demo", "--observe", "--duration", "4",
                        "--drift-at", "9"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "`--drift-at`" in r.stderr and "Traceback" not in r.stderr


def test_self_sensing_observe_demo_measures_the_capacitance(tmp_path):
    """`demo --observe --self-sensing`: the plant's capacitance (0.1 % of C at rest) is what the
    node's observer gets, and the estimate still follows the plant through the drift."""
    import json
    import subprocess
    import sys
    from dea_twin import electrical
    from dea_twin.model import pack
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = tmp_path / "selfsense"
    r = subprocess.run([sys.executable, "-m", "dea_twin", "demo", "--observe", "--self-sensing",
                        "--duration", "4", "--drift-at", "2", "--out", str(out)], env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    sigma_c = 1e-3 * float(electrical.capacitance(NOM.lambda0, pack(NOM)))
    first = r.stdout.splitlines()[0]
    assert "self-sensing: the capacitance measured at" in first, first
    assert f"σ = {sigma_c:.3g} F (0.1 % of C at rest)" in first, first
    s = json.loads((out / "summary.json").read_text())
    assert s["measured"] == "capacitance" and s["capacitance_noise_rel"] == 1e-3
    assert s["counts"]["accepted"] >= s["measurements_sent"] // 2, s["counts"]
    assert s["counts"].get("reinitialized", 0) == 0
    before, after = s["figures"]["before_drift"], s["figures"]["after_drift"]
    # as in the stretch-measured demo: a handful of estimates per window, an honest 2σ band
    assert before["within_2sigma"]["lambda"] >= 2 / 3 and after["within_2sigma"]["lambda"] >= 2 / 3
    assert after["open_loop_lambda_rms_error"] > 20 * after["lambda_rms_error"]
    q = after["mu_alpha_scale"]
    assert abs(q["final"] - 0.8) < 3 * q["final_sigma"], q
    # one row per estimate compared with the plant: about 200 on a quiet machine, a few dozen
    # on a loaded one, where the estimator, behind the plant, publishes one estimate per pass
    # (16 and 46 were seen in CI runs): the windows above need a few each
    rows = (out / "estimate.csv").read_text().splitlines()
    assert rows[0].startswith("stamp_ns,") and len(rows) - 1 == s["figures"]["estimates_compared"]
    assert before["n"] >= 3 and after["n"] >= 3, (before["n"], after["n"])
    assert (out / "observe.rrd").stat().st_size > 10_000
    assert f"output: {out}" in r.stdout and "Traceback" not in r.stderr


def test_the_sink_reads_the_state_step_from_the_message_or_its_cdr():
    from rclpy.serialization import serialize_message

    from dea_twin.observer.live import ObserverSink
    from dea_twin.runtime.sinks import PublishedMessage, RunInfo
    s = ObserverSink(ObserverConfig())
    s.configure([NOM], 1e-4, 100_000)
    s.on_start(RunInfo({}, 100_000, None, "", 0, 0, "n", "/", "lockstep", False, 0,
                       {"state": "/s"}))
    m = measurement(12 * 10**9 + 3_400_000, [], [])
    s.on_published(PublishedMessage("/s", "sensor_msgs/msg/JointState", None, 0,
                                    serialize_message(m)))
    assert s._known_step == 120_034
    m = measurement(13 * 10**9, [], [])
    s.on_published(PublishedMessage("/s", "sensor_msgs/msg/JointState", m, 0))
    assert s._known_step == 130_000


def test_a_bad_observer_setting_is_one_line_and_exit_2():
    import subprocess
    import sys
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    for p, text in (("estimate_params:=[bogus]", "unknown parameter 'bogus'"),
                    ("measurement_noise:=0.0", "`measurement_noise` must be finite and positive")):
        r = subprocess.run([sys.executable, "-m", "dea_twin.node", "--ros-args", "-p",
                            "estimator:=true", "-p", p], env=env, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2 and text in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
