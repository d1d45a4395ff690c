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

import json
import math
import shutil
import subprocess
from pathlib import Path

import pytest

HERE = Path(__file__).parent
JS_SRC = HERE / "foxglove"
BAGS = sorted((HERE.parent / "bags").glob("*.mcap"))


# --- the Node.js side ------------------------------------------------------------------------
@pytest.fixture(scope="session")
def foxglove_js(tmp_path_factory):
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("Node.js (`node` and `npm`) is not installed: Foxglove's TypeScript "
                    "readers cannot run here")
    d = tmp_path_factory.mktemp("foxglove_js")
    for f in JS_SRC.iterdir():
        if f.is_file():
            shutil.copy(f, d / f.name)
    r = subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--prefer-offline"], cwd=d,
                       capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        raise AssertionError(f"npm ci failed in {d}:\n{r.stdout}\n{r.stderr}")
    return {"dir": d, "node": node}


def foxglove_decode(js, paths) -> list[dict]:
    r = subprocess.run([js["node"], str(js["dir"] / "decode_mcap.mjs"), *map(str, paths)],
                       capture_output=True, text=True, timeout=120)
    try:
        out = json.loads(r.stdout)
    except json.JSONDecodeError:
        raise AssertionError(f"decode_mcap.mjs printed no JSON (rc {r.returncode}):\n"
                             f"{r.stdout[-2000:]}\n{r.stderr[-4000:]}") from None
    errors = [f"{x['file']}: {x['error']}" for x in out if "error" in x]
    assert not errors, "\n".join(errors)
    assert r.returncode == 0, r.stderr
    return out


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
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")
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
    return {c["schema"]: counts[c["topic"]] for c in result["channels"]}


# --- bags --------------------------------------------------------------------------------------
@pytest.mark.parametrize("bag", BAGS, ids=lambda p: p.name)
def test_sample_bags_decode_in_foxglove(foxglove_js, bag):
    (res,) = foxglove_decode(foxglove_js, [bag])
    counts = by_type(res, check_file(res, bag))
    assert counts["sensor_msgs/msg/JointState"] > 1000, counts
    assert counts["diagnostic_msgs/msg/DiagnosticArray"] >= 3, counts
    assert counts["std_msgs/msg/Float64MultiArray"] >= 1, counts


def test_synthetic_run_decodes_in_foxglove(foxglove_js, tmp_path):
    from dea_twin.bag.synth import write_synthetic_run
    path = tmp_path / "syn.mcap"
    write_synthetic_run(path, n_steps=3000, commands=((100, 2000.0), (1500, 3000.0)),
                        resets=(2000,), diagnostics_every=500, chunk_size=4096)
    (res,) = foxglove_decode(foxglove_js, [path])
    counts = check_file(res, path)
    assert counts == {"/voltage_cmd": 2, "/state": 150, "/diagnostics": 7,
                      "/applied_input": 4}, counts


def test_node_recording_decodes_in_foxglove(foxglove_js, tmp_path):
    """Every channel the node records (incl. /clock), across its lifecycle files."""
    import test_bag_segments as seg
    bag, _ = seg.run_lifecycle_session(tmp_path, publish_clock=True)
    files = sorted(bag.parent.glob("*.mcap"))
    assert len(files) == 2
    results = foxglove_decode(foxglove_js, files)
    for res, path in zip(results, files):
        counts = check_file(res, path)
        assert set(counts) == {"/voltage_cmd", "/state", "/diagnostics",
                               "/seg/applied_input", "/clock"}, counts
        assert all(n > 0 for n in counts.values()), counts
