"""The twin's outputs on ROS: engine states and applied inputs into messages.

``state``, every other output topic of the contract (one ``JointState`` each, values
in ``position``), ``joint_states``, ``/clock`` and ``~/applied_input``
(``msgs_doc/node.md``). :meth:`StateOutput.on_state` is the engine's publish callback
and runs on its integration thread; each state is serialised once, published as bytes
and handed to the sinks.
"""
from __future__ import annotations

import array
import time
from typing import Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..bag.cdr import JointStateEncoder, encode_float64_multi_array
from ..runtime.engine import StateOut
from ..runtime.layout import JOINT_NAMES, joint_names, output_names, output_topics
from ..runtime.sinks import PublishedMessage
from .qos import qos_profile

__all__ = ["StateOutput"]

_NO_VALUES = np.empty(0)


def _stamp(ns: int) -> TimeMsg:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TimeMsg(sec=sec, nanosec=nsec)


class _StateEncoders:
    """CDR encoders of ``state``, ``joint_states`` and the other output topics for fixed
    names and frame_id."""

    def __init__(self, joint_names: Sequence[str], actuators: Sequence[str], frame_id: str,
                 bank: Sequence[str] = ()) -> None:
        self.frame_id = frame_id
        self.state = JointStateEncoder(joint_names, frame_id)
        self.joints = JointStateEncoder(actuators, frame_id)   # joint_states
        self.outputs = {t: JointStateEncoder(output_names(t, bank), frame_id)   # other topics
                        for t in output_topics()}


class StateOutput:
    """The output publishers of a :class:`~dea_twin.node.twin_node.DeaTwinNode`.

    :meth:`configure` creates them with the node's QoS (:mod:`dea_twin.runtime.qos`),
    :meth:`teardown` destroys them.
    """

    def __init__(self, node) -> None:
        self.node = node
        self.dispatcher = node.dispatcher
        self._state_pub = self._clock_pub = self._applied_pub = self._joint_pub = None
        self._output_pubs: dict = {}            # output topic role -> its publisher
        self._topics: dict[str, str] = {}
        self._state_enc: _StateEncoders | None = None
        self.names: tuple[str, ...] = ()
        self._joint_names: list[str] = []
        self._joints: tuple[str, ...] = ()
        self.frame_id = ""

    def configure(self, names: Sequence[str], joints: Sequence[str], frame_id: str,
                  reliability: Mapping[str, str], publish_clock: bool) -> dict[str, str]:
        """Create the publishers; returns their roles -> resolved topic names."""
        node = self.node
        self.names, self._joints, self.frame_id = tuple(names), tuple(joints), frame_id
        self._joint_names = list(joint_names(self.names))
        self._state_enc = None
        state_qos = qos_profile("state", reliability)
        self._state_pub = node.create_publisher(JointState, "state", state_qos)
        self._output_pubs = {topic: node.create_publisher(JointState, topic, state_qos)
                             for topic in output_topics()}
        self._applied_pub = node.create_publisher(Float64MultiArray, "~/applied_input",
                                                  qos_profile("applied_input", reliability))
        if publish_clock:
            self._clock_pub = node.create_publisher(ClockMsg, "/clock", 10)
        self._joint_pub = node.create_publisher(JointState, "joint_states",
                                                qos_profile("joint_states", reliability))
        self._topics = {"state": self._state_pub.topic_name,
                        "applied_input": self._applied_pub.topic_name,
                        **{t: pub.topic_name for t, pub in self._output_pubs.items()},
                        "joint_states": self._joint_pub.topic_name}
        if self._clock_pub:
            self._topics["clock"] = "/clock"
        return dict(self._topics)

    def teardown(self) -> None:
        for pub in (self._state_pub, self._applied_pub, self._clock_pub, self._joint_pub,
                    *self._output_pubs.values()):
            if pub is not None:
                self.node.destroy_publisher(pub)
        self._state_pub = self._applied_pub = self._clock_pub = self._joint_pub = None
        self._output_pubs = {}

    def publish_applied(self, dims, data: np.ndarray) -> bool:
        pub = self._applied_pub
        if pub is None:
            return False
        # serialised here (a bank's batch is a thousand values: no message object)
        pub.publish(encode_float64_multi_array(data, dims))
        return True

    # -- state output (engine thread) -----------------------------------------------
    def on_state(self, s: StateOut) -> None:
        pub = self._state_pub
        if pub is None:
            return
        enc = self._state_enc
        if enc is None or enc.frame_id != self.frame_id:   # frame_id is a live parameter
            enc = self._state_enc = _StateEncoders(self._joint_names, self._joints, self.frame_id,
                                                   self.names)
        # serialised once, here: published as bytes and handed to the sinks (the recorder, the
        # live views) as bytes only: no message object is built (every sink reads the CDR)
        if self.names:
            data = enc.state.encode(s.stamp_ns, s.position, s.velocity, s.effort)
        else:
            data = enc.state.encode(s.stamp_ns, *(array.array("d", v) for v in
                                                  (s.position, s.velocity, s.effort)))
        now = time.time_ns()
        pub.publish(data)
        if self._joint_pub is not None:
            self._publish_joint_states(enc, s)
        if self.dispatcher.active:
            self.dispatcher.emit(PublishedMessage(self._topics["state"], "sensor_msgs/msg/JointState",
                                                  None, now, data))
        for topic, values in s.outputs.items():
            data = enc.outputs[topic].encode(s.stamp_ns,
                                             np.ascontiguousarray(values, dtype=np.float64),
                                             _NO_VALUES, _NO_VALUES)
            opub = self._output_pubs[topic]
            opub.publish(data)
            if self.dispatcher.active:
                self.dispatcher.emit(PublishedMessage(opub.topic_name, "sensor_msgs/msg/JointState",
                                                      None, now, data))
        if self._clock_pub is not None and s.fresh:
            cm = ClockMsg(clock=_stamp(s.stamp_ns))
            self._clock_pub.publish(cm)
            self.dispatcher.emit(PublishedMessage("/clock", "rosgraph_msgs/msg/Clock", cm, now))

    def _publish_joint_states(self, enc: "_StateEncoders", s: StateOut) -> None:
        # per actuator: position λ, velocity dλ/dt, effort the voltage held from this step on
        self._joint_pub.publish(enc.joints.encode(
            s.stamp_ns, np.ascontiguousarray(s.position[0::len(JOINT_NAMES)], dtype=np.float64),
            np.ascontiguousarray(s.velocity[0::len(JOINT_NAMES)], dtype=np.float64),
            np.ascontiguousarray(s.u, dtype=np.float64)))
