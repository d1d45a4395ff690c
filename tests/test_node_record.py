"""The node records itself and streams Rerun views when its parameters say so.

Two instances in an isolated domain: ``/r1`` records to a bag and saves live Rerun views to an
``.rrd``; ``/r2`` is given an unwritable bag path and a viewer it cannot spawn (no display):
it must say so in /diagnostics and keep serving.
"""
from __future__ import annotations

import signal
import threading

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from test_node import DOMAIN, Client, _start  # noqa: E402


@pytest.fixture(scope="module")
def nodes(tmp_path_factory):
    import os
    os.environ["ROS_DOMAIN_ID"] = str(DOMAIN)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    tmp = tmp_path_factory.mktemp("rec")
    bag, rrd = tmp / "r1.mcap", tmp / "r1.rrd"
    env_display = os.environ.pop("DISPLAY", None)  # /r2 must find no display
    p1 = _start("/r1", f"record_path:={bag}", f"rerun_save:={rrd}")
    p2 = _start("/r2", f"record_path:={tmp / 'missing' / 'dir' / 'r2.mcap'}", "rerun_spawn:=true")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN)
    ex = SingleThreadedExecutor(context=ctx)
    c1, c2 = Client("/r1", ctx), Client("/r2", ctx)
    ex.add_node(c1.node)
    ex.add_node(c2.node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        yield {"p1": p1, "p2": p2, "c1": c1, "c2": c2, "bag": bag, "rrd": rrd}
    finally:
        for p in (p1, p2):
            if p.poll() is None:
                p.kill()
                p.wait(5)
        ex.shutdown(timeout_sec=1.0)
        th.join(2.0)
        rclpy.try_shutdown(context=ctx)
        if env_display is not None:
            os.environ["DISPLAY"] = env_display


def test_unwritable_bag_and_missing_viewer_are_reported_and_the_node_keeps_serving(nodes):
    c = nodes["c2"]
    d = c.next_diag(lambda d: "recorder" in d and d["recorder"][0] == 2,
                    "an ERROR recorder status from /r2")
    assert "integrator" in d and d["integrator"][0] in (0, 1)  # still integrating
    n0 = len(c.states)
    c.wait(lambda: len(c.states) > n0 + 50, "states from /r2 after the recorder failed")
    c.wait_matched()
    c.send_until_applied(1500.0)
    assert nodes["p2"].poll() is None


def test_recorded_bag_replays_bit_for_bit_and_the_rrd_holds_the_views(nodes):
    from rerun.chunk import RrdReader

    from dea_twin.bag.replay import replay

    c = nodes["c1"]
    c.wait(lambda: len(c.states) > 0, "a first state from /r1")
    d = c.next_diag(lambda d: "recorder" in d, "a recorder status from /r1")
    assert d["recorder"][0] == 0, d["recorder"]
    c.wait_matched()
    for v in (2500.0, 3200.0, 1000.0):
        c.send_until_applied(v)
    n0 = len(c.states)
    c.wait(lambda: len(c.states) > n0 + 100, "states after the last command")
    p = nodes["p1"]
    p.send_signal(signal.SIGINT)
    assert p.wait(10) == 0
    err = p.stderr.read()
    assert "Traceback" not in err, err
    rep = replay(nodes["bag"], "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["messages_compared"] > 100 and rep["applied_inputs"] >= 4
    entities = {ch.entity_path for ch in RrdReader(str(nodes["rrd"])).stream().to_chunks()}
    assert any(e.startswith("/r1/series/stretch") for e in entities), sorted(entities)[:20]
    assert any(e.startswith("/r1/phase") for e in entities), sorted(entities)[:20]
