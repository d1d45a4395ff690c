"""A bank of actuators in one node, over ROS: topics, layout, commands, faults kept apart.

One twin process in an isolated domain runs ``actuators:=[left, mid, right]`` with a
parameter file that gives each its own set; a client here drives it through
``commands`` and ``left/voltage_cmd`` and checks each actuator against a single
twin integrated offline from the published applied inputs, bit for bit.
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
import rclpy
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger
from support.twin_graph import BANK_3, DT_NS, TIMEOUT, BankClient, state_step, twin_graph

from dea_twin.config import resolve_bank
from dea_twin.integrate import FixedStepDP5

pytestmark = pytest.mark.ros

NAMES = ("left", "mid", "right")
NS = "/b1"
BANK = BANK_3


@pytest.fixture(scope="module", params=[False, True], ids=["in_process", "engine_process"])
def bank(request, tmp_path_factory):
    """The bank node, with its integration in the node's process and in one of its own
    (``engine_process``): every test here holds for both."""
    f = tmp_path_factory.mktemp("bank") / "bank.toml"
    f.write_text(BANK)
    with twin_graph({NS: ("actuators:=[left, mid, right]", f"params_file:={f}",
                          f"engine_process:={str(request.param).lower()}")}) as (procs, clients):
        node = clients[NS].node
        yield {"proc": procs[NS], "c": BankClient(node, NS), "file": f}


def test_bank_layout_commands_and_bit_identity(bank):
    c = bank["c"]
    # the first configure may compile the bank kernel (numba caches it afterwards)
    c.wait(lambda: c.states and c.joints, "state and joint_states from the bank", timeout=120)
    m = c.states[-1]
    assert list(m.name) == [f"{n}/{j}" for n in NAMES for j in ("stretch", "xi_1", "xi_2", "xi_3")]
    assert len(m.position) == len(m.velocity) == len(m.effort) == 12
    assert list(c.joints[-1].name) == list(NAMES)
    d = c.next_diag(lambda d: "engine" in d and all(n in d for n in NAMES), "bank diagnostics")
    epoch = int(d["engine"][2]["epoch_ns"])
    c.until_applied(lambda: c.commands.publish(Float64MultiArray(data=[1000.0, 2000.0, 3000.0])),
                    {(0, 1000.0), (1, 2000.0), (2, 3000.0)}, "commands [1000, 2000, 3000]")
    c.until_applied(lambda: c.left.publish(Float64(data=500.0)), {(0, 500.0)}, "left 500 V")
    assert c.layouts[-1] == "step,actuator,voltage_V,cause"
    with c.cond:
        k_last = max(a[0] for a in c.applied)
    c.wait(lambda: c.states and state_step(c.states[-1], epoch) > k_last + 1000, "states after them")
    with c.cond:
        m = c.states[-1]
        applied = sorted(c.applied)
    k = state_step(m, epoch)
    params = [a.params for a in resolve_bank(None, bank["file"], NAMES).actuators]
    for i, p in enumerate(params):
        u = np.zeros(k)
        for step, a, v, _ in applied:
            if a == i and step < k:
                u[step:] = v
        ref = FixedStepDP5(p, DT_NS * 1e-9)
        ref.advance_held(u)
        got = np.array(m.position[4 * i:4 * i + 4])
        want = ref.y[[0, 2, 3, 4]]
        assert (got.view(np.uint64) == want.view(np.uint64)).all(), (NAMES[i], got, want)
        assert c.joints and list(c.joints[-1].name) == list(NAMES)
    # a commands message of the wrong length is refused whole and counted for every actuator
    c.commands.publish(Float64MultiArray(data=[1.0, 2.0]))
    d = c.next_diag(lambda d: all(int(d[n][2].get("rejected_length", 0)) >= 1 for n in NAMES),
                    "the wrong-length message counted")
    assert all(d[n][0] == 1 for n in NAMES)   # WARN for each actuator
    # each entry of one message is judged on its own and counted for its actuator
    before = {n: {k: int(d[n][2].get(k, 0)) for k in ("received", "rejected_nonfinite",
                                                      "rejected_negative", "clamped")}
              for n in NAMES}
    c.commands.publish(Float64MultiArray(data=[math.nan, -5.0, 1e9]))
    want = {"left": "rejected_nonfinite", "mid": "rejected_negative", "right": "clamped"}
    d = c.next_diag(lambda d: all(int(d[n][2].get(want[n], 0)) > before[n][want[n]]
                                  for n in NAMES), "the mixed message counted per actuator")
    for n in NAMES:
        got = {k: int(d[n][2].get(k, 0)) - v for k, v in before[n].items()}
        assert got == {k: int(k in ("received", want[n])) for k in before[n]}, (n, got)



def test_one_reliable_joint_command_holds_and_joint_states_follow_the_twin(bank):
    """As ros2_control's topic-based hardware drives it: one reliable (depth 1) JointState
    on ``joint_commands``, then silence. Names in another order, a subset, and a joint the
    twin does not have; the named actuators take their voltage, ``mid`` keeps its own, the
    unknown name is counted, and ``joint_states`` (λ, dλ/dt, held V) is the single twin's,
    bit for bit, well after the command (it holds)."""
    c = bank["c"]
    d = c.next_diag(lambda d: "engine" in d and "joint_commands" in d, "a joint_commands status")
    epoch = int(d["engine"][2]["epoch_ns"])
    assert d["joint_commands"][2]["joints"] == "left, mid, right"
    with c.cond:
        held_mid = max((a for a in c.applied if a[1] == 1), key=lambda a: a[0])[2]
        n0 = len(c.applied)
    # an endpoint of its own on a node nobody spins (endpoints must not come and go on a spun
    # node: ros2/rclpy#1284); rclcpp::QoS(1), the interface's publisher
    hw = rclpy.create_node("topic_based_hardware", context=c.node.context)
    pub = hw.create_publisher(JointState, f"{NS}/joint_commands", QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
    t_end = time.monotonic() + TIMEOUT
    while pub.get_subscription_count() == 0:   # the interface publishes to a matched reader
        assert time.monotonic() < t_end, "the twin's joint_commands subscription never matched"
        time.sleep(0.01)
    pub.publish(JointState(name=["right", "gripper", "left"], effort=[2500.0, 7.0, 1500.0]))
    c.wait(lambda: {(0, 1500.0), (2, 2500.0)} <= {(a[1], a[2]) for a in c.applied[n0:]
                                                   if a[3] == 1}, "the joint command applied")
    with c.cond:
        rows = [a for a in c.applied[n0:] if a[3] == 1]
    # (an applied row of the test before may still arrive after n0: the rows travel batched,
    # after the diagnostics that counted their command)
    mine = [a for a in rows if (a[1], a[2]) in {(0, 1500.0), (2, 2500.0)}]
    assert len({a[0] for a in mine}) == 1, rows   # one message, one step
    assert not [a for a in rows if a[1] == 1], rows   # mid keeps its own
    k_cmd = mine[0][0]
    c.wait(lambda: c.joints and state_step(c.joints[-1], epoch) > k_cmd + 2000, "joint_states later")
    with c.cond:
        m = c.joints[-1]
        applied = sorted(c.applied)
    k = state_step(m, epoch)
    assert all(a[0] <= k_cmd for a in applied if a[3] == 1 and a[0] < k), "a later command?"
    assert list(m.name) == list(NAMES)
    params = [a.params for a in resolve_bank(None, bank["file"], NAMES).actuators]
    for i, p in enumerate(params):
        u = np.zeros(k)
        held = 0.0
        for step, a, v, _ in applied:
            if a == i and step < k:
                u[step:] = v
            if a == i and step <= k:
                held = v
        ref = FixedStepDP5(p, DT_NS * 1e-9)
        ref.advance_held(u)
        got = np.array([m.position[i], m.velocity[i], m.effort[i]])
        want = np.array([ref.y[0], ref.y[1], held])
        assert (got.view(np.uint64) == want.view(np.uint64)).all(), (NAMES[i], got, want)
    assert [m.effort[i] for i in range(3)] == [1500.0, held_mid, 2500.0]
    # the first diagnostics message counting the unknown name covers the period it came in
    def counted():
        return next((x["joint_commands"] for x in c.diag if "joint_commands" in x
                     and int(x["joint_commands"][2]["unknown_names"]) >= 1), None)
    c.wait(lambda: counted() is not None, "the unknown joint name counted")
    with c.cond:
        level, _, jd = counted()
    assert jd["last_unknown_names"] == "gripper" and int(jd["applied"]) >= 1, jd
    assert int(jd["unknown_names_period"]) == 1 and level == 1, (level, jd)   # WARN
    hw.destroy_node()

def test_a_fault_freezes_one_actuator_and_its_reset_revives_it(bank):
    c = bank["c"]
    req = SetParameters.Request()
    req.parameters = [Parameter("gent_margin", value=0.83).to_parameter_msg()]
    assert c.call(c.set_params, req).results[0].successful
    c.until_applied(lambda: c.commands.publish(Float64MultiArray(data=[1000.0, 4000.0, 1000.0])),
                    {(1, 4000.0)}, "mid 4000 V")
    d = c.next_diag(lambda d: d.get("mid", (0,))[0] == 2, "an ERROR for mid")
    assert "Gent" in d["mid"][1]
    assert d["left"][0] != 2 and d["right"][0] != 2 and d["engine"][0] != 2
    # states stamped after the fault step (a lagging client may still take older ones after
    # the diagnostics message: the two topics are not ordered with each other)
    epoch, k_fault = int(d["engine"][2]["epoch_ns"]), int(d["mid"][2]["fault_step"])

    def frozen_states():
        return [s for s in c.states if state_step(s, epoch) > k_fault]
    c.wait(lambda: len(frozen_states()) > 20, "states while mid is frozen")
    with c.cond:
        later = frozen_states()
    assert len({s.position[4] for s in later}) == 1          # mid's stretch stands still
    assert len({s.header.stamp.nanosec for s in later}) > 1   # time goes on
    req.parameters = [Parameter("gent_margin", value=0.02).to_parameter_msg()]
    assert c.call(c.set_params, req).results[0].successful
    r = c.call(c.reset_mid, Trigger.Request())
    assert r.success and "actuator `mid`" in r.message
    c.next_diag(lambda d: d.get("mid", (2,))[0] != 2, "mid without fault after its reset")
    assert bank["proc"].poll() is None
