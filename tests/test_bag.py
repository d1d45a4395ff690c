"""MCAP bags: definitions, CDR, writer, readers, replay, truncation and faults (no ROS graph)."""
from __future__ import annotations

import io
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from dea_twin.bag import cdr, contract as C, msgdefs
from dea_twin.bag.reader import read_rosbag2_record, recover, scan
from dea_twin.bag.recorder import Recorder
from dea_twin.bag.replay import load_run, replay
from support.diagnostics import every_alignment
from support.synth import write_synthetic_run
from dea_twin.bag.writer import McapBagFile
from dea_twin.cli import main

TYPES = [C.COMMAND_TYPE, C.STATE_TYPE, C.DIAGNOSTICS_TYPE, C.APPLIED_TYPE, C.CLOCK_TYPE]
EXPECTED_DEPS = {  # rosbag2's names and order (see tests/test_bag_schemas.py for the exact texts)
    C.COMMAND_TYPE: [],
    C.STATE_TYPE: ["std_msgs/Header", "builtin_interfaces/Time"],
    C.DIAGNOSTICS_TYPE: ["diagnostic_msgs/DiagnosticStatus", "diagnostic_msgs/KeyValue",
                         "std_msgs/Header", "builtin_interfaces/Time"],
    C.APPLIED_TYPE: ["std_msgs/MultiArrayLayout", "std_msgs/MultiArrayDimension"],
    C.CLOCK_TYPE: ["builtin_interfaces/Time"],
}
COMMANDS = [(0, 0.0), (50, 2000.0), (700, 3000.0), (700, 3500.0), (1100, 1234.5678)]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory):
    """A synthetic 0.15 s run with command changes, a duplicate-step command and a reset."""
    path = tmp_path_factory.mktemp("bag") / "run.mcap"
    run = write_synthetic_run(path, n_steps=1500, commands=COMMANDS, resets=[900],
                              publish_every=20, diagnostics_every=500, chunk_size=4096)
    assert run.status.level == 0 and run.status.dropped == 0
    return path, run


def _blocks(text):
    parts = text.split(msgdefs.SEPARATOR + "\n")
    head, deps = parts[0], parts[1:]
    out = []
    for d in deps:
        first, body = d.split("\n", 1)
        assert first.startswith("MSG: ")
        out.append((first[5:], body))
    return head, out


# --- message definitions ------------------------------------------------------------------
@pytest.mark.parametrize("type_name", TYPES)
def test_schema_text_is_the_wheel_files(type_name):
    text = msgdefs.schema_text(type_name)
    head, deps = _blocks(text)
    # each block is the wheel file as it is; a newline precedes every separator
    blank = "\n" if deps else ""
    assert head == msgdefs.msg_file(type_name).read_text() + blank
    assert [d for d, _ in deps] == EXPECTED_DEPS[type_name]
    for i, (dep, body) in enumerate(deps):
        blank = "\n" if i + 1 < len(deps) else ""
        assert body == msgdefs.msg_file(dep).read_text() + blank
    wheel_json = json.loads(msgdefs.msg_file(type_name, ".json").read_text())
    assert msgdefs.type_hash(type_name) == wheel_json["type_hashes"][0]["hash_string"]
    assert msgdefs.type_hash(type_name).startswith("RIHS01_")


@pytest.mark.parametrize("type_name", TYPES)
def test_schema_parsed_by_rosbags_gives_the_wheel_hash(type_name):
    # rosbags parses our text and hashes the parsed types itself: equal to the wheel hash
    # only if every field of every dependency came through.
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.EMPTY)
    ts.register(get_types_from_msg(msgdefs.schema_text(type_name), type_name))
    assert ts.hash_rihs01(type_name) == msgdefs.type_hash(type_name)
    jazzy = get_typestore(Stores.ROS2_JAZZY)
    assert jazzy.hash_rihs01(type_name) == msgdefs.type_hash(type_name)


def test_unknown_type_is_a_clear_error():
    with pytest.raises(msgdefs.MessageDefinitionError, match="not found"):
        msgdefs.schema_text("std_msgs/msg/NoSuchType")
    with pytest.raises(msgdefs.MessageDefinitionError, match="no message files"):
        msgdefs.schema_text("no_such_pkg/msg/X")
    with pytest.raises(msgdefs.MessageDefinitionError, match="pkg/msg/Type"):
        msgdefs.schema_text("bad name")


# --- CDR ----------------------------------------------------------------------------------
def _mcap_ros2_encode(type_name, msg):
    from mcap_ros2._dynamic import serialize_dynamic
    return serialize_dynamic(type_name, msgdefs.schema_text(type_name))[type_name](msg)


CDR_CASES = [
    (C.COMMAND_TYPE, lambda: cdr.encode_float64(-1234.5e-3), {"data": -1234.5e-3}),
    (C.STATE_TYPE,
     lambda: cdr.encode_joint_state(1_700_000_000_123_456_789, C.STATE_NAMES,
                                    [3.0, 3.1, 2.9, 3.0], [0.1, -0.2, 0.3, 1e-300],
                                    [1.0, 2.0, 3.0, 4.0], "dea"),
     {"header": {"stamp": {"sec": 1_700_000_000, "nanosec": 123_456_789}, "frame_id": "dea"},
      "name": list(C.STATE_NAMES), "position": [3.0, 3.1, 2.9, 3.0],
      "velocity": [0.1, -0.2, 0.3, 1e-300], "effort": [1.0, 2.0, 3.0, 4.0]}),
    (C.APPLIED_TYPE, lambda: C.encode_applied(123456789, 2000.000000001, C.EVENT_RESET),
     {"layout": {"dim": [{"label": "change", "size": 1, "stride": 3},
                         {"label": C.APPLIED_LABEL, "size": 3, "stride": 3}], "data_offset": 0},
      "data": [123456789.0, 2000.000000001, 3.0]}),
    (C.CLOCK_TYPE, lambda: cdr.encode_clock(42_000_000_005),
     {"clock": {"sec": 42, "nanosec": 5}}),
    (C.DIAGNOSTICS_TYPE,
     lambda: cdr.encode_diagnostic_array(5_000_000_001, [(2, "dea: integrator", "fault", "dea0",
                                                          [("k", "v"), ("lag_ms", "0.5")]),
                                                         (0, "dea: bag", "", "", [])]),
     {"header": {"stamp": {"sec": 5, "nanosec": 1}, "frame_id": ""},
      "status": [{"level": 2, "name": "dea: integrator", "message": "fault", "hardware_id": "dea0",
                  "values": [{"key": "k", "value": "v"}, {"key": "lag_ms", "value": "0.5"}]},
                 {"level": 0, "name": "dea: bag", "message": "", "hardware_id": "",
                  "values": []}]}),
]


@pytest.mark.parametrize("type_name,ours,as_dict", CDR_CASES, ids=[c[0] for c in CDR_CASES])
def test_cdr_equals_mcap_ros2_encoder(type_name, ours, as_dict):
    assert ours() == _mcap_ros2_encode(type_name, as_dict)


def _reference_diagnostic_array(stamp_ns, statuses, frame_id=""):
    """DiagnosticArray field by field through the generic writer, each primitive aligned as
    it comes: what :func:`cdr.encode_diagnostic_array` must give byte for byte."""
    w = cdr._W()
    w.header(stamp_ns, frame_id)
    w.u32(len(statuses))
    for level, name, message, hardware_id, values in statuses:
        w.u8(level)
        for text in (name, message, hardware_id):
            w.string(text)
        w.u32(len(values))
        for k, v in values:
            w.string(k)
            w.string(v)
    return bytes(w.b)


def test_diagnostic_array_is_the_reference_encoding_byte_for_byte(monkeypatch):
    """Strings of every length mod 4 in every place, empty, non-ASCII; the message ending
    after each status; the padding in the same places (switched to 0xff) as the reference's."""
    statuses = every_alignment()
    for k in range(len(statuses) + 1):
        case = statuses[:k]
        want = _reference_diagnostic_array(7_000_000_003, case, "fr€me")
        assert cdr.encode_diagnostic_array(7_000_000_003, case, "fr€me") == want, k
    as_dict = {"header": {"stamp": {"sec": 7, "nanosec": 3}, "frame_id": "fr€me"},
               "status": [{"level": lv, "name": n, "message": m, "hardware_id": h,
                           "values": [{"key": key, "value": v} for key, v in vals]}
                          for lv, n, m, h, vals in statuses]}
    assert (cdr.encode_diagnostic_array(7_000_000_003, statuses, "fr€me")
            == _mcap_ros2_encode(C.DIAGNOSTICS_TYPE, as_dict))
    monkeypatch.setattr(cdr, "_PAD", b"\xff")
    want = _reference_diagnostic_array(1, statuses)
    assert cdr.encode_diagnostic_array(1, statuses) == want and b"\xff" in want


def test_cdr_decoders_invert_encoders():
    b = cdr.encode_joint_state(-1, ["a"], [1.0], [2.0], [3.0], "f")
    js = cdr.decode_joint_state(b)
    assert (js.stamp_ns, js.frame_id, js.name, js.position, js.velocity, js.effort) == \
        (-1, "f", ("a",), (1.0,), (2.0,), (3.0,))
    assert C.decode_applied(C.encode_applied(2 ** 53 - 1, -0.0, C.EVENT_TIMEOUT)) == \
        [C.AppliedRecord(2 ** 53 - 1, -0.0, C.EVENT_TIMEOUT)]
    rows = [(0, 0.0, C.EVENT_START), (5, 1.5, C.EVENT_COMMAND), (9, 0.0, C.EVENT_RESET)]
    assert C.decode_applied(C.encode_applied_rows(rows)) == [C.AppliedRecord(*r) for r in rows]
    with pytest.raises(cdr.CdrError, match="truncated"):
        cdr.decode_joint_state(b[:-3])
    with pytest.raises(cdr.CdrError, match="not an applied-input"):
        C.decode_applied(cdr.encode_float64_multi_array([1.0, 2.0, 3.0]))


# --- writer, in memory ----------------------------------------------------------------------
def test_round_trip_in_memory():
    buf = io.BytesIO()
    w = McapBagFile(buf, chunk_size=64)
    w.add_channel("/dea/voltage_cmd", C.COMMAND_TYPE)
    w.add_channel("/dea/applied_input", C.APPLIED_TYPE)
    values = [0.0, 1.5, -2.25, 4000.0, 5e-324]
    for i, v in enumerate(values):
        w.write("/dea/voltage_cmd", cdr.encode_float64(v), 10 + i, 5 + i)
        w.write("/dea/applied_input", C.encode_applied(i * 7, v), 20 + i)
    w.add_metadata("extra", {"a": "1"})
    w.finish()
    w.finish()  # idempotent
    buf.seek(0)
    res = scan(buf, keep_all=True)
    assert res.complete and res.profile == "ros2" and res.error is None
    cmds = res.messages["/dea/voltage_cmd"]
    assert [cdr.decode_float64(d) for _, _, d in cmds] == values
    assert [(t, p) for t, p, _ in cmds] == [(10 + i, 5 + i) for i in range(5)]
    assert [C.decode_applied(d)[0] for _, _, d in res.messages["/dea/applied_input"]] == \
        [C.AppliedRecord(i * 7, v) for i, v in enumerate(values)]
    assert res.metadata_record("extra") == {"a": "1"}
    meta = read_rosbag2_record(res)["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["message_count"] == 10
    assert {t["topic_metadata"]["name"]: t["message_count"]
            for t in meta["topics_with_message_count"]} == {"/dea/voltage_cmd": 5,
                                                             "/dea/applied_input": 5}


# --- a synthetic run on disk, two independent readers ----------------------------------------
def _expected_counts(run):
    return {C.COMMAND_TOPIC: run.n_commands, C.STATE_TOPIC: len(run.state_steps),
            C.DIAGNOSTICS_TOPIC: run.n_diagnostics, C.APPLIED_TOPIC: len(run.applied)}


def test_rosbags_anyreader_reads_the_bare_mcap(run_bag):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    path, run = run_bag
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        conns = {c.topic: c for c in r.connections}
        assert {t: c.msgtype for t, c in conns.items()} == {
            C.COMMAND_TOPIC: C.COMMAND_TYPE, C.STATE_TOPIC: C.STATE_TYPE,
            C.DIAGNOSTICS_TOPIC: C.DIAGNOSTICS_TYPE, C.APPLIED_TOPIC: C.APPLIED_TYPE}
        assert {t: c.msgcount for t, c in conns.items()} == _expected_counts(run)
        states = [r.deserialize(raw, c.msgtype) for c, _, raw in
                  r.messages(connections=[conns[C.STATE_TOPIC]])]
        applied = [r.deserialize(raw, c.msgtype) for c, _, raw in
                   r.messages(connections=[conns[C.APPLIED_TOPIC]])]
    got = np.array([[m.position[0], m.velocity[0], *m.position[1:]] for m in states])
    assert np.array_equal(got, np.array(run.states))
    assert [list(m.name) for m in states[:1]] == [list(C.STATE_NAMES)]
    assert [(int(a.data[0]), a.data[1], int(a.data[2])) for a in applied] == \
        [(r.step, r.voltage_V, r.event) for r in run.applied]


def test_mcap_ros2_decoder_reads_the_file(run_bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    path, run = run_bag
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        for s in summary.schemas.values():
            assert s.encoding == "ros2msg"
            assert s.data.decode() == msgdefs.schema_text(s.name)
        for ch in summary.channels.values():
            assert ch.message_encoding == "cdr"
            schema = summary.schemas[ch.schema_id].name
            assert ch.metadata["topic_type_hash"] == msgdefs.type_hash(schema)
            qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])
            assert qos[0]["history"] == "keep_last" and qos[0]["reliability"] in (
                "reliable", "best_effort")
        assert summary.statistics.chunk_count > 1
        counts = {}
        stamps = []
        for _, ch, _, msg in reader.iter_decoded_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            if ch.topic == C.STATE_TOPIC:
                stamps.append(msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec)
        assert counts == _expected_counts(run)
        assert stamps == [run.epoch_ns + k * run.dt_ns for k in run.state_steps]
        names = [m.name for m in reader.iter_metadata()]
    assert names == ["dea_twin", "rosbag2"]


def test_metadata_records(run_bag):
    path, run = run_bag
    res = scan(path)
    meta = C.parse_run_metadata(res.metadata_record("dea_twin"))
    assert meta.dt_s == run.dt_s and meta.dt_ns == run.dt_ns and meta.epoch_ns == run.epoch_ns
    assert meta.preset == "vhb4910"
    from dea_twin import __version__
    from dea_twin.config import resolve
    assert meta.package_version == __version__
    assert meta.params == resolve("vhb4910").params
    info = read_rosbag2_record(res)["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == sum(_expected_counts(run).values())
    assert info["ros_distro"] == "jazzy"


def test_metadata_yaml_beside_the_file_passes_rosbags_hash_check(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    d = tmp_path / "run"
    d.mkdir()
    run = write_synthetic_run(d / "run.mcap", n_steps=200, metadata_yaml=True)
    assert (d / "metadata.yaml").is_file()
    # Opening the folder makes rosbags read metadata.yaml, including our QoS and type
    # hashes, and compare every hash with its own.
    with AnyReader([d], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        conns = {c.topic: c for c in r.connections}
        assert conns[C.STATE_TOPIC].digest == msgdefs.type_hash(C.STATE_TYPE)
        assert conns[C.STATE_TOPIC].ext.offered_qos_profiles[0].depth == 5
        assert sum(c.msgcount for c in r.connections) == sum(_expected_counts(run).values())


def test_bag_info_cli(run_bag, capsys):
    path, run = run_bag
    assert main(["bag", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "Topic: /state" in out and f"Count: {len(run.state_steps)}" in out
    assert "Complete:          yes" in out and "mu_alpha_Pa" in out
    assert main(["bag", "info", "--json", str(path)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert {t["topic"]: t["count"] for t in d["topics"]} == _expected_counts(run)
    assert d["run"]["preset"] == "vhb4910"
    assert d["duration_ns"] == max(run.state_steps) * run.dt_ns + 1000  # first cmd 1 µs early


# --- replay ---------------------------------------------------------------------------------
def test_replay_twin_bit_for_bit(run_bag, capsys):
    path, run = run_bag
    rep = replay(path, "twin")
    assert rep["bitwise_equal"] and rep["passed"]
    assert rep["messages_compared"] == len(run.state_steps)
    assert rep["applied_inputs"] == len(run.applied) == 6
    assert main(["replay", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bitwise_equal"] is True
    r = load_run(path)
    assert np.array_equal(r.state_y, np.array(run.states))


def test_replay_reference(run_bag, capsys):
    path, _ = run_bag
    assert main(["replay", str(path), "--against", "reference", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["passed"] and 0 < rep["max_abs_error"] < 1e-6
    assert set(rep["states"]) == {"stretch", "stretch_rate", "xi_1", "xi_2", "xi_3"}
    assert main(["replay", str(path), "--against", "reference", "--tolerance", "1e-12"]) == 1
    out = capsys.readouterr().out
    assert "FAIL" in out and "stretch_rate" in out


def test_replay_detects_a_one_ulp_change(tmp_path, capsys):
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    rp = resolve("vhb4910")
    path = tmp_path / "tampered.mcap"
    with Recorder(path) as rec:
        rec.record_metadata(rp, dt_s=1e-4, epoch_ns=0, start_wall_ns=0)
        rec.record_applied(0, 2500.0, "start")
        integ = FixedStepDP5(rp.params, 1e-4)
        for k in range(1, 6):
            integ.advance_held(2500.0, 10)
            y = integ.y
            if k == 4:
                y[2] = np.nextafter(y[2], 10.0)
            rec.record_state(C.encode_state(k * 10 * 100_000, y, integ.f, 2500.0, rp.params), k)
    assert main(["replay", str(path)]) == 1
    out = capsys.readouterr().out
    assert "MISMATCH: 1 messages differ; first at step 40" in out and "position[1]" in out
    assert "kernel arithmetic" not in out   # recorded with this twin's arithmetic


def test_replay_names_a_bag_of_another_kernel_arithmetic(tmp_path, monkeypatch, capsys):
    """A bag recorded by a twin whose operations differ (an older arithmetic revision) differs
    in the last bits: the replay says why, and still reports the mismatch."""
    import dea_twin.kernel as K
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    rp = resolve("vhb4910")
    path = tmp_path / "older.mcap"
    monkeypatch.setattr(K, "ARITHMETIC", K.ARITHMETIC - 1)
    with Recorder(path) as rec:
        rec.record_metadata(rp, dt_s=1e-4, epoch_ns=0, start_wall_ns=0)
        rec.record_applied(0, 2500.0, "start")
        integ = FixedStepDP5(rp.params, 1e-4)
        integ.advance_held(2500.0, 10)
        y = integ.y
        y[0] = np.nextafter(y[0], 10.0)   # what the other arithmetic computed
        rec.record_state(C.encode_state(10 * 100_000, y, integ.f, 2500.0, rp.params), 1)
    monkeypatch.undo()
    assert load_run(path).meta.kernel_arithmetic == K.ARITHMETIC - 1
    assert main(["replay", str(path)]) == 1
    out = capsys.readouterr().out
    assert (f"note: recorded with kernel arithmetic {K.ARITHMETIC - 1}, replayed with "
            f"{K.ARITHMETIC}") in out and "MISMATCH" in out and "FAIL" in out
    rec = C.run_metadata_record(rp, dt_s=1e-4, epoch_ns=0, start_wall_ns=0)
    assert rec["kernel_arithmetic"] == str(K.ARITHMETIC)
    del rec["kernel_arithmetic"]   # a bag from before the key
    assert C.parse_run_metadata(rec).kernel_arithmetic == 1


# --- truncation and recovery ----------------------------------------------------------------
def test_truncated_files_read_to_the_cut_and_recover(run_bag, tmp_path):
    path, run = run_bag
    data = path.read_bytes()
    full = scan(path, keep_all=True)
    rng = random.Random(4)
    cuts = sorted(rng.sample(range(8, len(data)), 6)) + [len(data) - 1]
    seen_partial = False
    for cut in cuts:
        src = tmp_path / f"cut{cut}.mcap"
        src.write_bytes(data[:cut])
        part = scan(src, keep_all=True)
        assert not part.complete and part.error
        for topic, msgs in part.messages.items():
            assert msgs == full.messages[topic][:len(msgs)]  # a prefix, nothing invented
        seen_partial |= 0 < part.message_count < full.message_count
        dst = tmp_path / f"rec{cut}.mcap"
        assert main(["bag", "recover", str(src), str(dst)]) == 0
        rec = scan(dst, keep_all=True)
        assert rec.complete and rec.error is None
        assert rec.messages == part.messages
        if part.metadata_record("dea_twin") and part.messages.get(C.APPLIED_TOPIC) \
                and part.messages.get(C.STATE_TOPIC):
            assert replay(dst, "twin")["bitwise_equal"]
    assert seen_partial


def test_replay_of_a_bag_without_twin_metadata_is_a_clear_error(tmp_path, capsys):
    from dea_twin.bag.recorder import TopicRecorder
    path = tmp_path / "plain.mcap"
    with TopicRecorder(path) as rec:
        rec.record_message("/x", C.COMMAND_TYPE, cdr.encode_float64(1.0), 5)
        rec.record_message("/y", "no_pkg/msg/Nothing", b"", 6)   # unknown type: skipped
    assert rec.status.extra.get("bad_items") == 1 and rec.status.level == 1
    assert main(["replay", str(path)]) == 2
    assert "no `dea_twin` metadata record" in capsys.readouterr().err
    assert scan(path).topic("/x").count == 1


def test_recover_refuses_to_overwrite_its_input(run_bag, capsys):
    path, _ = run_bag
    assert main(["bag", "recover", str(path), str(path)]) == 2
    assert "must differ" in capsys.readouterr().err


# --- bad input ------------------------------------------------------------------------------
def _bad_files(tmp_path, good: Path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("not a bag\n" * 50)
    (tmp_path / "random.mcap").write_bytes(random.Random(1).randbytes(5000))
    (tmp_path / "magic_only.mcap").write_bytes(good.read_bytes()[:8])
    return ["empty.mcap", "text.mcap", "random.mcap", "magic_only.mcap", "missing.mcap", "."]


@pytest.mark.parametrize("argv", [["bag", "info"], ["replay"], ["replay", "--against",
                                                                 "reference"]])
def test_non_mcap_input_is_a_clear_error(tmp_path, run_bag, argv, capsys):
    for name in _bad_files(tmp_path, run_bag[0]):
        code = main(argv + [str(tmp_path / name)])
        err = capsys.readouterr().err
        assert code == 2, (name, err)
        assert err.startswith(f"dea-twin {argv[0]}") and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1


def test_damaged_chunk_is_reported_and_the_rest_kept(run_bag, tmp_path):
    path, _ = run_bag
    data = bytearray(path.read_bytes())
    full = scan(path, keep_all=True)
    from mcap.stream_reader import StreamReader
    offsets = []
    with open(path, "rb") as f:
        pos_reader = StreamReader(f, emit_chunks=True)
        for rec in pos_reader.records:
            if type(rec).__name__ == "Chunk":
                offsets.append(f.tell())
    third = offsets[2]
    data[third - 40:third - 30] = bytes(10)  # zero bytes inside the third chunk's data
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    res = scan(bad, keep_all=True)
    assert not res.complete and "damaged" in res.error
    assert 0 < res.message_count < full.message_count
    assert main(["bag", "info", str(bad)]) == 0


# --- faults while recording -----------------------------------------------------------------
def test_unwritable_path_gives_status_not_exception(tmp_path):
    rec = Recorder(tmp_path / "no" / "such" / "dir.mcap")
    rec.record_applied(0, 1.0, "start")
    rec.record_state(b"\x00\x01\x00\x00", 0)
    s = rec.close()
    assert s.level == 2 and "does not exist" in s.message and s.dropped == 2
    assert ("bag_state", s.message) in rec.diagnostic_values()


def test_disk_full_gives_status_not_exception():
    if not os.path.exists("/dev/full"):
        pytest.skip("/dev/full not available")
    rec = Recorder("/dev/full", flush_interval_s=0.01, fsync=False)
    big = cdr.encode_joint_state(0, ["x"] * 1000, [1.0] * 1000, [], [])
    for k in range(200):
        rec.record_state(big, k)
    s = rec.close()
    assert s.level == 2 and "disk full" in s.message and s.finished


def test_invalid_applied_records_are_counted_not_raised(tmp_path):
    from dea_twin.config import resolve
    path = tmp_path / "inv.mcap"
    with Recorder(path) as rec:
        rec.record_metadata(resolve("vhb4910"), dt_s=1e-4, epoch_ns=0)
        rec.record_applied(0, float("nan"), "start")
        rec.record_applied(-1, 1.0)
        rec.record_applied(2, 1.0, "no-such-cause")
        rec.record_applied(3, 1.0)
    assert rec.status.extra["rejected_applied"] == 3
    assert len(scan(path, keep_all=True).messages[C.APPLIED_TOPIC]) == 1
    with pytest.raises(ValueError, match="`dt_s`"):
        rec.record_metadata(resolve("vhb4910"), dt_s=-1.0, epoch_ns=0)


def test_flood_of_applied_inputs_loses_none(tmp_path):
    from dea_twin.config import resolve
    path = tmp_path / "flood.mcap"
    n = 100_000
    rec = Recorder(path)
    rec.record_metadata(resolve("vhb4910"), dt_s=1e-5, epoch_ns=0)
    volts = np.random.default_rng(0).uniform(0, 4000, n)
    for k in range(n):
        rec.record_applied(k, float(volts[k]), "start" if k == 0 else "command")
    s = rec.close()
    assert s.level == 0 and s.dropped == 0
    res = scan(path, keep_all=True)
    got = [r for _, _, d in res.messages[C.APPLIED_TOPIC] for r in C.decode_applied(d)]
    assert [r.step for r in got] == list(range(n))
    assert np.array_equal(np.array([r.voltage_V for r in got]), volts)
    assert [t for t, _, _ in res.messages[C.APPLIED_TOPIC]][:3] == [0, 10_000, 20_000]


_CHILD = textwrap.dedent("""
    import signal, sys, time
    from dea_twin.bag.recorder import Recorder
    from dea_twin.bag import contract as C
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    if sys.argv[2] == "term":
        signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))   # what the node does
    if sys.argv[2] == "int":
        # Ctrl-C as in a terminal; a background job of a shell starts with SIGINT ignored
        signal.signal(signal.SIGINT, signal.default_int_handler)
    rp = resolve("vhb4910")
    rec = Recorder(sys.argv[1], flush_interval_s=0.05, chunk_size=2048)
    rec.record_metadata(rp, dt_s=1e-4, epoch_ns=0, start_wall_ns=0)
    integ = FixedStepDP5(rp.params, 1e-4)
    rec.record_applied(0, 2000.0, "start")
    k, told = 0, False
    while True:
        integ.advance_held(2000.0, 10)
        k += 10
        rec.record_state(C.encode_state(k * 100_000, integ.y, integ.f, 2000.0, rp.params), k)
        if not told and rec.status.flushed_messages >= 50:
            print("flushed", rec.status.flushed_messages, flush=True)
            told = True
        time.sleep(0.0005)
""")


@pytest.mark.parametrize("how", ["term", "int", "kill"])
def test_signals_while_recording(tmp_path, how):
    path = tmp_path / f"{how}.mcap"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    p = subprocess.Popen([sys.executable, str(script), str(path), how], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        line = p.stdout.readline()  # blocks until the child has flushed 50 messages
        assert line.startswith("flushed"), p.stderr.read()
        flushed = int(line.split()[1])
        p.send_signal({"term": signal.SIGTERM, "int": signal.SIGINT,
                       "kill": signal.SIGKILL}[how])
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    res = scan(path, keep_all=True)
    n_states = len(res.messages[C.STATE_TOPIC])
    assert n_states >= flushed - 1
    if how == "kill":
        assert not res.complete
        out = tmp_path / "recovered.mcap"
        recover(path, out)
        assert scan(out).complete
        assert replay(out, "twin")["bitwise_equal"]
    else:
        assert res.complete, res.error
        assert res.metadata_record("rosbag2") is not None
        assert replay(path, "twin")["bitwise_equal"]


def test_bag_package_never_imports_rclpy():
    code = ("import sys, dea_twin.bag.msgdefs, dea_twin.bag.cdr, dea_twin.bag.contract, "
            "dea_twin.bag.writer, dea_twin.bag.recorder, dea_twin.bag.reader, "
            "dea_twin.bag.replay, dea_twin.bag.commands, dea_twin.bag.sink, "
            "dea_twin.cli; "
            "dea_twin.cli.build_parser(); assert 'rclpy' not in sys.modules, 'rclpy imported'")
    subprocess.run([sys.executable, "-c", code], check=True, env=ENV, timeout=120)
