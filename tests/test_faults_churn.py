"""ROS graph churn around a recording twin node.

Subscribers (every QoS) and publishers appear and vanish, parameter updates race with a
command stream from another thread, and a second node with the same name and namespace comes
and goes. The first node must keep serving (its services answer, its commands are applied),
exit cleanly, and its recording must replay bit for bit.
"""
from __future__ import annotations

import itertools
import signal
import threading

import pytest
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool
from support.twin_graph import start_node, twin_graph

pytestmark = pytest.mark.ros

NS = "/churn"


def test_graph_churn_duplicate_node_and_parameter_races(tmp_path):
    from dea_twin.bag.replay import replay
    bag = tmp_path / "churn.mcap"
    with twin_graph({NS: ("publish_rate:=500", f"record_path:={bag}")}) as (procs, clients):
        c, p = clients[NS], procs[NS]
        c.wait(lambda: len(c.states) > 0, "a first state")
        c.wait_matched()
        c.send_until_applied(1000.0)
        qos = [QoSProfile(depth=d, reliability=r, durability=u) for d, r, u in itertools.product(
            (1, 50), (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT),
            (DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL))]
        # commands from another thread while parameters change and endpoints churn
        stop = threading.Event()

        def commands():
            v = 0
            while not stop.is_set():
                c.pub.publish(Float64(data=500.0 + (v % 30) * 100.0))
                v += 1
                stop.wait(0.002)
        th = threading.Thread(target=commands, daemon=True)
        th.start()
        # the endpoints that come and go live on a node that no executor spins: destroying
        # a spun node's subscription from this thread can kill the executor's thread
        # (ros2/rclpy#1284), and with it every service reply of the client
        churn = rclpy.create_node("churn_endpoints", context=c.node.context)
        try:
            for i in range(12):
                sub = churn.create_subscription(JointState, f"{NS}/state", lambda m: None,
                                                qos[i % len(qos)])
                pub = churn.create_publisher(Float64, f"{NS}/voltage_cmd", qos[(i + 3) % len(qos)])
                pub.publish(Float64(data=2000.0))
                if i % 4 == 0:
                    res = c.set_params(publish_rate=250.0 if i % 8 == 0 else 500.0,
                                       command_timeout=0.5 if i % 8 == 0 else 0.0)
                    assert all(r.successful for r in res), [r.reason for r in res]
                churn.destroy_publisher(pub)
                churn.destroy_subscription(sub)
            # a second node with the same name in the same namespace comes and goes
            dup = start_node(NS, "publish_rate:=100")
            try:
                n0 = len(c.states)
                c.wait(lambda: len(c.states) > n0 + 100, "states while the duplicate runs")
                assert c.call("pause", SetBool.Request(data=False)).success
            finally:
                dup.kill()
                dup.wait(10)
        finally:
            stop.set()
            th.join(5)
            churn.destroy_node()
        assert c.set_params(publish_rate=500.0, command_timeout=0.0)[0].successful
        # a value the command thread never sent (500..3400 V in steps of 100): its last one is
        # still held when the timeout is switched off within 0.5 s, and holding it again
        # applies nothing (a CI run failed so when the thread had last sent 3300 V)
        c.send_until_applied(3350.0)
        assert p.poll() is None, "the node died"
        p.send_signal(signal.SIGINT)
        assert p.wait(30) == 0
        err = p.stderr.read()
        assert "Traceback" not in err, err[-3000:]
    rep = replay(bag, "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["applied_inputs"] >= 3
