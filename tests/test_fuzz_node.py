"""Fuzzed command streams to the live twin node (a subprocess in an isolated domain).

Random mixes of valid values, NaN/±inf, negative and out-of-range values, bursts at
10-50 kHz, silences, a ``std_msgs/String`` publisher on ``voltage_cmd`` and publishers with
every QoS combination (reliability × durability × history). After each example the node must
still publish states; at the end its command counters must add up exactly (every received
input is accepted, clamped or counted as rejected), bad inputs sent until counted must be
counted exactly, and the recording must replay bit for bit.

Derandomized Hypothesis with a bounded number of examples (``DEA_TWIN_FUZZ=nightly`` scales).
"""
from __future__ import annotations

import itertools
import math
import signal
import time

import pytest

import rclpy
from hypothesis import given
from hypothesis import strategies as st
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, String
from support.domains import isolated_context
from support.fuzzing import fuzz
from support.twin_graph import DOMAIN, DT_NS, state_step, twin_graph

pytestmark = pytest.mark.ros

NS = "/fz"
QOS = [QoSProfile(reliability=r, durability=d, history=h, depth=depth)
       for r, d, (h, depth) in itertools.product(
           (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT),
           (DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL),
           ((HistoryPolicy.KEEP_LAST, 1), (HistoryPolicy.KEEP_LAST, 100),
            (HistoryPolicy.KEEP_ALL, 0)))]
COUNTERS = ("accepted", "clamped", "rejected_nonfinite", "rejected_negative", "undecodable",
            "ignored_inactive", "dropped_overflow")


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    bag = tmp_path_factory.mktemp("fzn") / "fuzz.mcap"
    with twin_graph({NS: ("publish_rate:=500", f"record_path:={bag}")}) as (procs, clients):
        c = clients[NS]
        pubs = [c.node.create_publisher(Float64, f"{NS}/voltage_cmd", q) for q in QOS]
        # another participant (DDS refuses two types for one topic in one participant)
        ctx2 = isolated_context(DOMAIN)
        other = rclpy.create_node("fuzz_wrong_type", context=ctx2)
        wrong = other.create_publisher(String, f"{NS}/voltage_cmd", 10)
        c.wait(lambda: len(c.states) > 0, "a first state")
        c.wait_matched()
        epoch = int(c.next_diag(lambda d: "integrator" in d and "epoch_ns" in d["integrator"][2],
                                "the epoch")["integrator"][2]["epoch_ns"])
        try:
            yield {"c": c, "p": procs[NS], "pubs": pubs, "wrong": wrong, "bag": bag,
                   "epoch": epoch, "sent": {"nonfinite": 0, "negative": 0}}
        finally:
            other.destroy_node()
            rclpy.try_shutdown(context=ctx2)


VALUE = st.one_of(st.floats(0.0, 5000.0), st.sampled_from([math.nan, math.inf, -math.inf]),
                  st.floats(-1e9, -1e-9), st.floats(5000.0, 1e300, exclude_min=True),
                  st.floats(allow_nan=True, allow_infinity=True))
OP = st.one_of(
    st.tuples(st.just("value"), VALUE, st.integers(0, len(QOS) - 1)),
    st.tuples(st.just("burst"), st.integers(10, 400), st.integers(10, 50),
              st.integers(0, len(QOS) - 1), VALUE),
    st.tuples(st.just("silence"), st.integers(1, 200)),
    st.tuples(st.just("wrong_type"), st.text(max_size=10)),
)


def _kind(v: float) -> str | None:
    if not math.isfinite(v):
        return "nonfinite"
    if v < 0:
        return "negative"
    return None


def _publish(live, op) -> None:
    kind = op[0]
    if kind == "value":
        _, v, i = op
        live["pubs"][i].publish(Float64(data=v))
        k = _kind(v)
        if k:
            live["sent"][k] += 1
    elif kind == "burst":      # n samples at `khz` kHz, busy-waiting between them
        _, n, khz, i, bad = op
        period = 1_000_000 // khz
        t0 = time.monotonic_ns()
        for j in range(n):
            while time.monotonic_ns() < t0 + j * period:
                pass
            v = bad if j % 17 == 0 else 500.0 + (j % 29) * 100.0
            live["pubs"][i].publish(Float64(data=v))
            k = _kind(v)
            if k:
                live["sent"][k] += 1
    elif kind == "silence":
        time.sleep(op[1] / 1000.0)
    else:
        live["wrong"].publish(String(data=op[1]))


@fuzz(8)
@given(st.lists(OP, min_size=1, max_size=12))
def test_fuzz_command_stream_node_keeps_publishing(live, ops):
    c = live["c"]
    for op in ops:
        _publish(live, op)
    with c.cond:
        k = state_step(c.states[-1], live["epoch"])
    c.state_after(k + 50, live["epoch"])          # still publishing, still stepping
    assert live["p"].poll() is None, "the node died"


def test_after_the_fuzz_every_input_is_counted_and_the_recording_replays(live):
    from dea_twin.bag.replay import replay
    c = live["c"]
    before = c.counters()
    # every input received is accounted for, exactly
    d = c.next_diag(lambda d: "command input" in d, "command-input counters")
    v = {k: int(x) for k, x in d["command input"][2].items() if k in COUNTERS + ("received",)}
    assert v["received"] == sum(v[k] for k in COUNTERS), v
    # rejected inputs were counted, at most once each (best effort may lose some)
    assert before["rejected_nonfinite"] <= live["sent"]["nonfinite"]
    assert before["rejected_negative"] <= live["sent"]["negative"]
    # and after the fuzz, counting is still exact
    got = c.send_until_counted({"rejected_nonfinite": [math.nan, -math.inf],
                                "rejected_negative": [-1.0], "clamped": [1e12]})
    assert got == {"rejected_nonfinite": 2, "rejected_negative": 1, "clamped": 1}
    applied = c.send_until_applied(1234.0)
    c.state_after(applied[0] + 100, live["epoch"])
    p = live["p"]
    p.send_signal(signal.SIGINT)
    assert p.wait(30) == 0
    err = p.stderr.read()
    assert "Traceback" not in err, err[-3000:]
    rep = replay(live["bag"], "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["messages_compared"] > 100 and rep["applied_inputs"] >= 2
    assert DT_NS == round(rep["dt_s"] * 1e9)
