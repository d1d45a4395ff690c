"""``-p foxglove_port:=PORT``: the twin node serves itself to Foxglove's own client, live."""
from __future__ import annotations

import base64
import signal
import socket

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")
pytest.importorskip("foxglove", reason="foxglove-sdk is not installed")

from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from test_foxglove import client_result, foxglove_js, start_client  # noqa: E402,F401
from test_node import twin_graph  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_node_parameter_serves_its_topics_to_a_foxglove_client(foxglove_js):  # noqa: F811
    port = _free_port()
    with twin_graph({"/fx": (f"foxglove_port:={port}",)}) as (procs, clients):
        c = clients["/fx"]
        c.wait(lambda: len(c.states) > 0, "a first state from /fx", timeout=60)
        p = start_client(foxglove_js, f"ws://127.0.0.1:{port}", 3, ["/fx/state", "/diagnostics"])
        res = client_result(p, timeout_s=60)
        assert procs["/fx"].poll() is None
        procs["/fx"].send_signal(signal.SIGINT)
        _, err = procs["/fx"].communicate(timeout=30)
    # the node logs the address to give the Foxglove app
    assert f"Foxglove: serving on ws://127.0.0.1:{port}" in err, err
    states = res["messages"]["/fx/state"]
    assert len(states) == 3
    for m in states:
        ref = deserialize_message(base64.b64decode(m["data"]), JointState)
        assert m["value"]["name"] == list(ref.name) == ["stretch", "xi_1", "xi_2", "xi_3"]
        assert m["value"]["position"] == list(ref.position)
    schema = next(ch for ch in res["channels"] if ch["topic"] == "/fx/state")
    assert schema["schemaName"] == "sensor_msgs/msg/JointState"
