"""The node records itself and streams Rerun views when its parameters say so.

Two instances in an isolated domain: ``/r1`` records to a bag and saves live Rerun views to an
``.rrd``; ``/r2`` is given an unwritable bag path and a viewer it cannot spawn (no display):
it must say so in /diagnostics and keep serving.
"""
from __future__ import annotations

import os
import signal

import pytest
from support.twin_graph import twin_graph

pytestmark = pytest.mark.ros


@pytest.fixture(scope="module")
def nodes(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    bag, rrd = tmp / "r1.mcap", tmp / "r1.rrd"
    display = os.environ.pop("DISPLAY", None)  # /r2 must find no display
    try:
        with twin_graph({"/r1": (f"record_path:={bag}", f"rerun_save:={rrd}"),
                         "/r2": (f"record_path:={tmp / 'missing' / 'dir' / 'r2.mcap'}",
                                 "rerun_spawn:=true")}) as (procs, clients):
            yield {"p1": procs["/r1"], "p2": procs["/r2"], "c1": clients["/r1"],
                   "c2": clients["/r2"], "bag": bag, "rrd": rrd}
    finally:
        if display is not None:
            os.environ["DISPLAY"] = display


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
