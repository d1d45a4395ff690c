"""Bags against rclpy: CDR byte equality, deserialization, ``dea-twin record`` and ``play``.

Graph tests use an isolated ROS_DOMAIN_ID and localhost-only discovery; the
recorder and player run in subprocesses like a user would run them.
"""
from __future__ import annotations

import array
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml
from support.domains import free_domain, isolated_context
from support.spin import spinning

import rclpy
from rclpy.serialization import deserialize_message, serialize_message

from dea_twin.bag import cdr, contract as C
from dea_twin.bag.reader import scan
from support.diagnostics import every_alignment
from support.synth import write_synthetic_run

pytestmark = pytest.mark.ros

DOMAIN = str(free_domain())
ENV = {**os.environ, "ROS_DOMAIN_ID": DOMAIN, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
       "PYTHONUNBUFFERED": "1"}
CLI = [sys.executable, "-m", "dea_twin"]


def _messages():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension
    js = JointState()
    js.header.stamp.sec, js.header.stamp.nanosec, js.header.frame_id = 17, 123, "dea0"
    js.name = list(C.STATE_NAMES)
    js.position, js.velocity, js.effort = [3.0, 3.1, 2.9, 3.2], [0.5, -1e-9, 2.0, 0.0], [1e3] * 4
    fa = Float64MultiArray()
    fa.layout.dim = [MultiArrayDimension(label="change", size=1, stride=3),
                     MultiArrayDimension(label=C.APPLIED_LABEL, size=3, stride=3)]
    fa.data = [42.0, 2000.5, float(C.EVENT_COMMAND)]
    da = DiagnosticArray()
    da.header.stamp.sec = 3
    da.status = [DiagnosticStatus(level=b"\x01", name="dea: integrator", message="lag",
                                  hardware_id="dea0",
                                  values=[KeyValue(key="lag_p99_ms", value="0.8")]),
                 DiagnosticStatus(level=b"\x00", name="x", message="", hardware_id="",
                                  values=[])]
    tricky = every_alignment()
    da_tricky = DiagnosticArray()
    da_tricky.header.stamp.sec, da_tricky.header.frame_id = 4, "f"
    da_tricky.status = [DiagnosticStatus(level=bytes([lv]), name=n, message=m, hardware_id=h,
                                         values=[KeyValue(key=k, value=v) for k, v in vals])
                        for lv, n, m, h, vals in tricky]
    bank_js = JointState()
    bank_js.header.stamp.sec, bank_js.header.stamp.nanosec, bank_js.header.frame_id = 5, 7, "f"
    bank_js.name = [f"{a}/{j}" for a in ("left", "mid", "right") for j in C.STATE_NAMES]
    bank_js.position, bank_js.velocity, bank_js.effort = (
        (np.arange(12.0) + k).tolist() for k in (0.5, 1.25, -3.0))
    clock = Clock()
    clock.clock.sec, clock.clock.nanosec = 9, 999_999_999
    return [
        (Float64(data=-2.5), lambda: cdr.encode_float64(-2.5)),
        (js, lambda: cdr.encode_joint_state(17 * 10 ** 9 + 123, C.STATE_NAMES,
                                            [3.0, 3.1, 2.9, 3.2], [0.5, -1e-9, 2.0, 0.0],
                                            [1e3] * 4, "dea0")),
        (fa, lambda: C.encode_applied(42, 2000.5, C.EVENT_COMMAND)),
        (da, lambda: cdr.encode_diagnostic_array(3 * 10 ** 9, [
            (1, "dea: integrator", "lag", "dea0", [("lag_p99_ms", "0.8")]),
            (0, "x", "", "", [])])),
        # strings of every length mod 4 in every place, empty and non-ASCII ones
        (da_tricky, lambda: cdr.encode_diagnostic_array(4 * 10 ** 9, tricky, "f")),
        (clock, lambda: cdr.encode_clock(9 * 10 ** 9 + 999_999_999)),
        # the node's encoder of fixed names: the single twin and a bank of three
        (js, lambda: cdr.JointStateEncoder(C.STATE_NAMES, "dea0").encode(
            17 * 10 ** 9 + 123, *(array.array("d", v) for v in (
                [3.0, 3.1, 2.9, 3.2], [0.5, -1e-9, 2.0, 0.0], [1e3] * 4)))),
        (bank_js, lambda: cdr.JointStateEncoder(bank_js.name, "f").encode(
            5 * 10 ** 9 + 7, *(np.arange(12.0) + k for k in (0.5, 1.25, -3.0)))),
    ]


@pytest.mark.parametrize("i", range(8))
def test_cdr_bytes_equal_rclpy_except_padding(i, monkeypatch):
    msg, ours = _messages()[i]
    theirs = serialize_message(msg)
    a = ours()
    monkeypatch.setattr(cdr, "_PAD", b"\xff")
    b = ours()
    padding = {j for j in range(len(a)) if a[j] != b[j]}   # where our encoder pads
    assert len(a) == len(theirs)
    # rmw leaves alignment padding uninitialised: every other byte must be equal
    assert [j for j in range(len(a)) if j not in padding and a[j] != theirs[j]] == []
    assert deserialize_message(a, type(msg)) == msg


def test_a_commands_payload_read_straight_from_its_bytes_is_what_rclpy_decodes():
    """The node reads a ``commands`` message's values from its bytes; any payload it does not
    recognise exactly (None) goes through rclpy, so a message never gets another verdict."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension
    for values in ([2.5], [1.0, -0.0, math.inf, math.nan, 1e300], list(np.linspace(0, 5e3, 1000))):
        raw = serialize_message(Float64MultiArray(data=values))
        got = cdr.float64_multi_array_values(raw)
        want = np.array(deserialize_message(raw, Float64MultiArray).data, dtype=np.float64)
        assert got.dtype == np.float64 and got.flags.writeable
        assert got.tobytes() == want.tobytes()
    with_layout = Float64MultiArray(data=[1.0, 2.0])
    with_layout.layout.dim = [MultiArrayDimension(label="x", size=2, stride=2)]
    raw = serialize_message(Float64MultiArray(data=[1.0, 2.0]))
    assert cdr.float64_multi_array_values(serialize_message(with_layout)) is None
    assert cdr.float64_multi_array_values(raw[:-1]) is None        # truncated
    assert cdr.float64_multi_array_values(raw + b"\0" * 8) is None  # bytes left over
    assert cdr.float64_multi_array_values(b"\x00\x00" + raw[2:]) is None   # big-endian CDR
    assert cdr.float64_multi_array_values(serialize_message(Float64MultiArray())) is None
    assert cdr.float64_multi_array_values(b"") is None


def test_rclpy_deserializes_every_recorded_message(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64, Float64MultiArray
    run = write_synthetic_run(tmp_path / "r.mcap", n_steps=600, resets=[300],
                              commands=[(100, 2000.0), (400, 1000.0)], diagnostics_every=200)
    res = scan(tmp_path / "r.mcap", keep_all=True)
    types = {C.COMMAND_TOPIC: Float64, C.STATE_TOPIC: JointState,
             C.DIAGNOSTICS_TOPIC: DiagnosticArray, C.APPLIED_TOPIC: Float64MultiArray}
    for topic, msgs in res.messages.items():
        for _, _, data in msgs:
            deserialize_message(data, types[topic])
    states = [deserialize_message(d, JointState) for _, _, d in res.messages[C.STATE_TOPIC]]
    assert [s.position[0] for s in states] == [y[0] for y in run.states]


# --- the ROS graph ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ros_node():
    ctx = isolated_context(int(DOMAIN))
    node = rclpy.create_node("bag_test_client", context=ctx)
    with spinning(ctx, node):
        yield node
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def _wait(pred, timeout_s=30.0, what=""):
    ev = threading.Event()
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        ev.wait(0.02)


def _reader(proc, lines):
    for line in proc.stderr:
        lines.append(line)


def test_record_then_play(ros_node, tmp_path):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64
    topic = "/bagtest/voltage_cmd"
    pub = ros_node.create_publisher(Float64, topic, QoSProfile(
        depth=100, reliability=ReliabilityPolicy.RELIABLE))
    out = tmp_path / "rec.mcap"
    n = 40
    p = subprocess.Popen(CLI + ["record", "-o", str(out), topic, "--max-messages", str(n)],
                         env=ENV, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    threading.Thread(target=_reader, args=(p, lines), daemon=True).start()
    try:
        _wait(lambda: any("subscribed to" in ln for ln in lines) and
              pub.get_subscription_count() > 0, what="the recorder's subscription")
        values = [1000.0 + 0.25 * i for i in range(n)]
        for v in values:
            pub.publish(Float64(data=v))
            time.sleep(0.002)  # pacing of the stream, not synchronisation
        assert p.wait(timeout=30) == 0, "".join(lines)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert any(f"wrote {n} messages" in ln for ln in lines), "".join(lines)
    res = scan(out, keep_all=True)
    assert res.complete
    ch = res.topic(topic)
    assert ch.type_name == "std_msgs/msg/Float64" and ch.count == n
    assert yaml.safe_load(ch.metadata["offered_qos_profiles"])[0]["reliability"] == "reliable"
    assert [cdr.decode_float64(d) for _, _, d in res.messages[topic]] == values
    times = [t for t, _, _ in res.messages[topic]]

    # play it back onto another topic and receive it here
    got: list[float] = []
    ros_node.create_subscription(Float64, "/bagtest/replayed", lambda m: got.append(m.data),
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    t0 = time.monotonic()
    r = subprocess.run(CLI + ["play", str(out), "--topic", topic, "--to", "/bagtest/replayed",
                              "--rate", "2"], env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "sent 40 of 40" in r.stderr
    _wait(lambda: len(got) == n, 10, "the replayed messages")
    assert got == values
    assert time.monotonic() - t0 >= (times[-1] - times[0]) * 1e-9 / 2 * 0.9

    # with a namespace and no --to, the recorded topic's name moves into that namespace
    moved: list[float] = []
    ros_node.create_subscription(Float64, "/bagtest2/voltage_cmd", lambda m: moved.append(m.data),
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    r = subprocess.run(CLI + ["play", str(out), "--topic", topic, "--rate", "4",
                              "--ros-args", "-r", "__ns:=/bagtest2"],
                       env=ENV, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "on /bagtest2/voltage_cmd" in r.stderr
    _wait(lambda: len(moved) == n, 10, "the messages played into /bagtest2")
    assert moved == values


def test_play_topic_rule():
    from dea_twin.node.bag_tools import _play_topic
    assert _play_topic("/dea1/voltage_cmd", None, "/") == "/dea1/voltage_cmd"
    assert _play_topic("/dea1/voltage_cmd", None, "/dea2") == "voltage_cmd"
    assert _play_topic("/dea1/voltage_cmd", "cmd", "/dea2") == "cmd"
    assert _play_topic("/dea1/voltage_cmd", "/abs/cmd", "/dea2") == "/abs/cmd"


def test_record_stops_cleanly_on_sigint(ros_node, tmp_path):
    from std_msgs.msg import Float64
    topic = "/bagtest/sigint"
    pub = ros_node.create_publisher(Float64, topic, 10)
    out = tmp_path / "sigint.mcap"
    p = subprocess.Popen(CLI + ["record", "-o", str(out), topic], env=ENV,
                         stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    threading.Thread(target=_reader, args=(p, lines), daemon=True).start()
    try:
        _wait(lambda: pub.get_subscription_count() > 0, what="the recorder")
        pub.publish(Float64(data=1.0))
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=30) == 0, "".join(lines)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert "Traceback" not in "".join(lines)
    res = scan(out)
    assert res.complete and res.metadata_record("rosbag2") is not None
    assert res.topic(topic) is not None


def test_play_errors_are_clear(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_text("nope")
    r = subprocess.run(CLI + ["play", str(bad)], env=ENV, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "not an MCAP file" in r.stderr and "Traceback" not in r.stderr
    run = write_synthetic_run(tmp_path / "ok.mcap", n_steps=100)
    assert run.status.level == 0
    r = subprocess.run(CLI + ["play", str(tmp_path / "ok.mcap"), "--topic", "/nope"], env=ENV,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "is not in the bag" in r.stderr
    (tmp_path / "afile").write_text("")
    r = subprocess.run(CLI + ["record", "-o", str(tmp_path / "afile" / "x.mcap"), "/a"], env=ENV,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot create the folder" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_record_of_a_topic_that_never_appears_fails(tmp_path):
    """Exit 1 with one error line naming the topic; the missing folder is created and the
    (empty) bag is still a complete file."""
    out = tmp_path / "new" / "dir" / "x.mcap"
    r = subprocess.run(CLI + ["record", "-o", str(out), "/bagtest/never_published",
                              "--duration", "1"], env=ENV, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ": error:" in ln]
    assert len(errors) == 1 and "never saw /bagtest/never_published" in errors[0], r.stderr
    assert "wrote 0 messages" in errors[0] and "Traceback" not in r.stderr
    assert scan(out).complete


def test_node_demo_bag_replays_bit_for_bit(tmp_path):
    """The real node via `dea-twin demo`'s runner, which always records run.mcap."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from dea_twin.bag.replay import replay
    out = tmp_path / "demo"
    code = ("import sys; from dea_twin.node import demo; "
            f"sys.exit(demo.run_demo(duration_s=2.0, out_dir={str(out)!r}, "
            "waveform_spec='sine:offset=2000,amplitude=2000,freq=1'))")
    r = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    bag = out / "run.mcap"
    rep = replay(bag, "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["messages_compared"] > 500 and rep["applied_inputs"] > 100
    ref = replay(bag, "reference")
    assert ref["passed"], ref["states"]
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        for c, _, raw in reader.messages():
            reader.deserialize(raw, c.msgtype)
    assert counts["/dea_demo/state"] == rep["messages_compared"]
