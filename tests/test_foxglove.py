"""Foxglove compatibility checked by Foxglove's own code (Node.js, from tests/foxglove/).

``@mcap/core`` (validating stream reader with CRCs, indexed reader over the summary),
``@foxglove/rosmsg`` (``parse`` with ``ros2: true``) and ``@foxglove/rosmsg2-serialization``
(``MessageReader``) decode every message of the sample bags, of a synthetic run and of a
node recording; each decoded value must equal what ROS's own typesupport
(``rclpy.serialization.deserialize_message``) makes of the same bytes. The live sink is
tested in the second half with a Foxglove WebSocket protocol client.

The npm packages are installed once per test session with ``npm ci`` from
``tests/foxglove/package-lock.json`` into a temporary folder (npm's cache makes repeats
quick); the tests skip, saying why, where ``node``/``npm`` are missing.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from support.foxglove_js import client_result, foxglove_decode, start_client

HERE = Path(__file__).parent
BAGS = sorted((HERE.parent / "bags").glob("*.mcap"))
#: Sample bags written offline by a script (bags/README.md), not by a live node.
OFFLINE_BAGS = {"plant_drift_200hz.mcap"}


# --- the ROS side: the same bytes through rclpy's typesupport --------------------------------
def ros_plain(v):
    """A message as nested dicts/lists, in the JS script's conventions (non-finite as text)."""
    if hasattr(v, "get_fields_and_field_types"):
        return {name: ros_plain(getattr(v, name)) for name in v.get_fields_and_field_types()}
    if isinstance(v, bytes):       # rclpy `byte` fields; Foxglove reads them as uint8
        return v[0] if len(v) == 1 else list(v)
    if isinstance(v, float):
        return v if math.isfinite(v) else repr(v).replace("inf", "Infinity").replace("nan", "NaN")
    if isinstance(v, (list, tuple)) or hasattr(v, "tolist"):
        return [ros_plain(x) for x in (v.tolist() if hasattr(v, "tolist") else v)]
    return v


def _message_class(type_name: str):
    import importlib
    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def ros_decode(path) -> list:
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    out = []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            value = deserialize_message(msg.data, _message_class(schema.name))
            out.append([channel.topic, str(msg.log_time), msg.sequence, ros_plain(value)])
    return out


def same(a, b) -> bool:
    """Equal as decoded values (ints and floats compare by value, as JSON numbers do)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) \
            and not isinstance(a, bool) and not isinstance(b, bool):
        return a == b
    return a == b


def check_file(result: dict, path) -> dict:
    """Every message decoded by Foxglove equals rclpy's decoding; CRCs and summary hold."""
    assert result["header"]["profile"] == "ros2"
    ch = result["checks"]
    assert ch["stream_complete"] and ch["summary_crc"] and ch["data_section_crc"]
    assert ch["chunk_crcs"] == result["records"]["Chunk"] > 0
    assert ch["indexed_messages"] == len(result["messages"]) == result["statistics"]["messageCount"]
    for c in result["channels"]:
        assert c["schemaEncoding"] == "ros2msg" and c["messageEncoding"] == "cdr", c
    ref = ros_decode(path)
    got = result["messages"]
    assert len(got) == len(ref)
    bad = [(i, g, r) for i, (g, r) in enumerate(zip(got, ref)) if not same(g, r)]
    assert not bad, f"{len(bad)} messages differ; first: {bad[0]}"
    return {c["topic"]: sum(m[0] == c["topic"] for m in got) for c in result["channels"]}


def by_type(result: dict, counts: dict) -> dict:
    """Messages per schema, summed over the channels of that schema (e.g. state and
    measurement are both JointState)."""
    out: dict = {}
    for c in result["channels"]:
        out[c["schema"]] = out.get(c["schema"], 0) + counts[c["topic"]]
    return out


# --- bags --------------------------------------------------------------------------------------
@pytest.mark.parametrize("bag", BAGS, ids=lambda p: p.name)
def test_sample_bags_decode_in_foxglove(foxglove_js, bag):
    (res,) = foxglove_decode(foxglove_js, [bag])
    counts = by_type(res, check_file(res, bag))
    assert counts["sensor_msgs/msg/JointState"] > 1000, counts
    if bag.name not in OFFLINE_BAGS:   # recorded by a live node: its /diagnostics too
        assert counts["diagnostic_msgs/msg/DiagnosticArray"] >= 3, counts
    assert counts["std_msgs/msg/Float64MultiArray"] >= 1, counts


def test_synthetic_run_decodes_in_foxglove(foxglove_js, tmp_path):
    from support.synth import write_synthetic_run
    path = tmp_path / "syn.mcap"
    write_synthetic_run(path, n_steps=3000, commands=((100, 2000.0), (1500, 3000.0)),
                        resets=(2000,), diagnostics_every=500, chunk_size=4096)
    (res,) = foxglove_decode(foxglove_js, [path])
    counts = check_file(res, path)
    assert counts == {"/voltage_cmd": 2, "/state": 150, "/diagnostics": 7,
                      "/applied_input": 4}, counts


@pytest.mark.ros
def test_node_recording_decodes_in_foxglove(foxglove_js, lifecycle_recording):
    """Every channel the node records (incl. /clock), across its lifecycle files."""
    bag, _ = lifecycle_recording
    files = sorted(bag.parent.glob("*.mcap"))
    assert len(files) == 2
    results = foxglove_decode(foxglove_js, files)
    for res, path in zip(results, files):
        counts = check_file(res, path)
        assert set(counts) == {"/voltage_cmd", "/state", "/diagnostics",
                               "/seg/applied_input", "/clock", "/electrical"}, counts
        assert all(n > 0 for n in counts.values()), counts


# --- live: the Foxglove WebSocket sink ------------------------------------------------------------
LIVE_TOPICS = {"state": "/t/state", "voltage_cmd": "/t/voltage_cmd",
               "applied_input": "/t/dea_twin/applied_input", "diagnostics": "/diagnostics"}


def run_info(topics):
    from dea_twin.runtime.sinks import RunInfo
    return RunInfo(params={}, dt_ns=100_000, preset="vhb4910", version="0", epoch_ns=0,
                   start_wall_ns=0, node_name="dea_twin", namespace="/t", mode="lockstep",
                   publish_clock="clock" in topics, first_step=0, topics=dict(topics))


def test_live_sink_offers_the_bag_schemas_and_cdr(foxglove_js):
    import base64

    from dea_twin.bag import cdr, contract as C, msgdefs
    from dea_twin.config import resolve
    from dea_twin.foxglove import FoxgloveSink
    from dea_twin.model import pack
    from dea_twin.runtime.sinks import (AppliedInput, CommandRecord, PublishedMessage,
                                     SinkDispatcher)

    sink = FoxgloveSink(port=0, max_rate_hz=20.0)
    assert sink.error is None and sink.url.startswith("ws://127.0.0.1:")
    disp = SinkDispatcher([sink])
    disp.start()
    P = pack(resolve("vhb4910").params)
    fed: dict[tuple[str, int], bytes] = {}
    try:
        disp.emit(run_info(LIVE_TOPICS))
        p = start_client(foxglove_js, sink.url, 4, list(LIVE_TOPICS.values()))
        deadline = time.monotonic() + 30.0
        i = 0
        while p.poll() is None and time.monotonic() < deadline:
            t = 1_000_000_000 + i * 1_000_000          # 1 kHz of records, on their own clock
            y = [3.0 + 1e-6 * i, 0.5, 3.0, 3.0, 3.0]
            st = C.encode_state(t, y, [0.1] * 5, 1000.0 + i, P)
            cmd = cdr.encode_float64(1000.0 + i)
            fed[(LIVE_TOPICS["state"], t)] = st
            fed[(LIVE_TOPICS["voltage_cmd"], t)] = cmd
            disp.emit(PublishedMessage(LIVE_TOPICS["state"], C.STATE_TYPE, None, t, st))
            disp.emit(CommandRecord(t, cmd, 1000.0 + i, "accepted", 1000.0 + i,
                                    LIVE_TOPICS["voltage_cmd"]))
            if i % 10 == 0:                               # 100 Hz: above max_rate_hz, not thinned
                diag = cdr.encode_diagnostic_array(t, [(0, "dea_twin", "ok", "hw", [("i", str(i))])])
                fed[("/diagnostics", t)] = diag
                disp.emit(PublishedMessage("/diagnostics", C.DIAGNOSTICS_TYPE, None, t, diag))
                disp.emit(AppliedInput(i, 1000.0 + i, "command"))
            i += 1
            time.sleep(0.0002)
        res = client_result(p)
    finally:
        disp.stop()
    assert res["subprotocol"] == "foxglove.sdk.v1"
    types = {v: C.__dict__[k] for k, v in (("STATE_TYPE", LIVE_TOPICS["state"]),
                                            ("COMMAND_TYPE", LIVE_TOPICS["voltage_cmd"]),
                                            ("APPLIED_TYPE", LIVE_TOPICS["applied_input"]),
                                            ("DIAGNOSTICS_TYPE", "/diagnostics"))}
    adv = {c["topic"]: c for c in res["channels"]}
    for topic, type_name in types.items():
        c = adv[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == \
            ("cdr", type_name, "ros2msg"), c
        assert c["schema"] == msgdefs.schema_text(type_name)   # the bag's (rosbag2's) text
    from rclpy.serialization import deserialize_message
    for topic, msgs in res["messages"].items():
        assert len(msgs) == 4, topic
        for m in msgs:
            data = base64.b64decode(m["data"])
            if topic != LIVE_TOPICS["applied_input"]:
                assert data == fed[(topic, int(m["timestamp"]))]      # the very CDR bytes
            ref = ros_plain(deserialize_message(data, _message_class(types[topic])))
            assert same(m["value"], ref), (topic, m["value"], ref)
    gaps = lambda topic: {int(b["timestamp"]) - int(a["timestamp"])  # noqa: E731
                          for a, b in zip(res["messages"][topic], res["messages"][topic][1:])}
    assert min(gaps(LIVE_TOPICS["state"])) >= 50_000_000               # 20 Hz at most
    assert min(gaps(LIVE_TOPICS["voltage_cmd"])) >= 50_000_000
    assert gaps("/diagnostics") == {10_000_000}                         # never thinned
    assert sink.thinned > 0 and sink.logged > 0
    assert sink.server is None                                          # closed by stop()


def test_port_in_use_is_reported_once_and_the_sink_stays_quiet():
    import socket

    from dea_twin.bag import cdr, contract as C
    from dea_twin.foxglove import FoxgloveSink
    from dea_twin.runtime.sinks import CommandRecord, PublishedMessage, SinkDispatcher

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        reports = []
        sink = FoxgloveSink(port=port, report=reports.append)
    assert sink.server is None and sink.url is None
    assert len(reports) == 1 and str(port) in reports[0] and "foxglove_port" in reports[0]
    assert sink.status.level == 1 and "in use" in sink.status.message.lower()
    disp = SinkDispatcher([sink])
    disp.start()
    disp.emit(run_info(LIVE_TOPICS))
    for i in range(50):
        disp.emit(PublishedMessage(LIVE_TOPICS["state"], C.STATE_TYPE, None, i, b"\0\1\0\0"))
        disp.emit(CommandRecord(i, cdr.encode_float64(1.0), 1.0, "accepted", 1.0,
                                LIVE_TOPICS["voltage_cmd"]))
    assert disp.flush(5.0)
    disp.stop()
    assert disp.errors == 0 and len(reports) == 1 and sink.logged == 0


@pytest.mark.parametrize("bad", [{"port": -1}, {"port": 70000}, {"max_rate_hz": -1.0},
                                 {"max_rate_hz": float("nan")}])
def test_bad_arguments_name_the_argument(bad):
    from dea_twin.foxglove import FoxgloveSink
    with pytest.raises(ValueError, match=f"`{next(iter(bad))}`"):
        FoxgloveSink(**({"port": 0} | bad))


@pytest.mark.ros
def test_live_twin_from_an_in_process_node(foxglove_js, tmp_path):
    """A DeaTwinNode with the sink: Foxglove's client decodes its states, clock, diagnostics."""
    from support import inproc as seg

    from dea_twin.bag import contract as C
    from dea_twin.foxglove import FoxgloveSink
    from rclpy.serialization import deserialize_message

    import base64

    sink = FoxgloveSink(port=0, max_rate_hz=50.0)
    with seg.inproc_twin(tmp_path, publish_clock=True, extra_sinks=[sink]) as (node, w):
        seg.transition(node, "configure", "inactive")
        seg.transition(node, "activate", "active")
        topics = ["/state", "/clock", "/diagnostics", "/seg/applied_input", "/voltage_cmd",
                  "/electrical"]
        p = start_client(foxglove_js, sink.url, 2, topics)
        deadline = time.monotonic() + 30.0
        n = 0
        while p.poll() is None and time.monotonic() < deadline:
            # commands (and applied inputs) keep coming: 1000..4000 V, each unlike the last
            seg.command(node, w, 1000.0 + 100.0 * (n % 31))
            n += 1
            w.more_states(5)
        res = client_result(p)
    for topic in topics:
        msgs = res["messages"][topic]
        assert len(msgs) == 2, topic
        for m in msgs:
            type_name = next(c["schemaName"] for c in res["channels"] if c["topic"] == topic)
            ref = ros_plain(deserialize_message(base64.b64decode(m["data"]),
                                                _message_class(type_name)))
            assert same(m["value"], ref), topic
    assert res["messages"]["/state"][0]["value"]["name"] == list(C.STATE_NAMES)
