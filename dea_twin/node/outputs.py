"""The twin's outputs on ROS: engine states and applied inputs into messages.

``state``, every other output topic of the contract (one ``JointState`` each, values
in ``position``), ``joint_states``, ``/clock`` and ``~/applied_input``
(``msgs_doc/node.md``). :meth:`StateOutput.on_state` is the engine's publish callback
and runs on its integration thread; each state is serialised once, published as bytes
and handed to the sinks. With ``engine_process`` the engine's process publishes the states
(:meth:`StateOutput.publisher_spec` says how) and hands their bytes back for the sinks
(:meth:`StateOutput.to_sinks`); this node publishes ``~/applied_input`` only.
"""
from __future__ import annotations

import time
from typing import Mapping, Sequence

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..bag.cdr import encode_float64_multi_array
from ..runtime.engine import StateOut
from ..runtime.layout import joint_names, output_topics
from ..runtime.sinks import PublishedMessage
from ..runtime.state_cdr import StateEncoders, state_frames, state_roles
from .qos import qos_profile

__all__ = ["StateOutput"]


def _stamp(ns: int) -> TimeMsg:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TimeMsg(sec=sec, nanosec=nsec)


class StateOutput:
    """The output publishers of a :class:`~dea_twin.node.twin_node.DeaTwinNode`.

    :meth:`configure` creates them with the node's QoS (:mod:`dea_twin.runtime.qos`),
    :meth:`teardown` destroys them.
    """

    def __init__(self, node) -> None:
        self.node = node
        self.dispatcher = node.dispatcher
        self._applied_pub = self._clock_pub = None
        self._by_role: dict = {}                # every state message's role -> its publisher
        self._topics: dict[str, str] = {}
        self._state_enc: StateEncoders | None = None
        self._reliability: dict[str, str] = {}
        self.names: tuple[str, ...] = ()
        self._joint_names: list[str] = []
        self._joints: tuple[str, ...] = ()
        self.frame_id = ""

    def configure(self, names: Sequence[str], joints: Sequence[str], frame_id: str,
                  reliability: Mapping[str, str], publish_clock: bool, *,
                  remote: bool = False) -> dict[str, str]:
        """Create the publishers; returns their roles -> resolved topic names. With `remote`
        the states' publishers are left to an engine in a process of its own
        (:meth:`publisher_spec`); this node publishes ``~/applied_input`` only."""
        node = self.node
        self.names, self._joints, self.frame_id = tuple(names), tuple(joints), frame_id
        self._joint_names = list(joint_names(self.names))
        self._state_enc = None
        self._reliability = dict(reliability)
        topics = {}
        for role, (topic, qos_role) in state_roles().items():
            if remote:
                topics[role] = node.resolve_topic_name(topic)
            else:
                pub = node.create_publisher(JointState, topic, qos_profile(qos_role, reliability))
                self._by_role[role] = pub
                topics[role] = pub.topic_name
        self._applied_pub = node.create_publisher(Float64MultiArray, "~/applied_input",
                                                  qos_profile("applied_input", reliability))
        if publish_clock and not remote:
            self._clock_pub = node.create_publisher(ClockMsg, "/clock", 10)
        self._topics = {"state": topics["state"], "applied_input": self._applied_pub.topic_name,
                        **{t: topics[t] for t in output_topics()},
                        "joint_states": topics["joint_states"]}
        if publish_clock:
            self._topics["clock"] = "/clock"
        return dict(self._topics)

    def publisher_spec(self) -> dict:
        """What an engine in a process of its own needs to publish and encode the states as
        this node would: each role's resolved topic and QoS, ``/clock`` or not, the encoders'
        names and frame_id."""
        return {"topics": {role: (self._topics[role], qos_role)
                           for role, (_, qos_role) in state_roles().items()},
                "reliability": dict(self._reliability), "clock": "clock" in self._topics,
                "joint_names": list(self._joint_names), "actuators": list(self._joints),
                "frame_id": self.frame_id, "bank": list(self.names)}

    def teardown(self) -> None:
        for pub in (self._applied_pub, self._clock_pub, *self._by_role.values()):
            if pub is not None:
                self.node.destroy_publisher(pub)
        self._applied_pub = self._clock_pub = None
        self._by_role = {}

    def publish_applied(self, dims, data: np.ndarray) -> bool:
        pub = self._applied_pub
        if pub is None:
            return False
        # serialised here (a bank's batch is a thousand values: no message object)
        pub.publish(encode_float64_multi_array(data, dims))
        return True

    # -- state output (engine thread) -----------------------------------------------
    def on_state(self, s: StateOut) -> None:
        pubs = self._by_role
        if not pubs:
            return
        enc = self._state_enc
        if enc is None or enc.frame_id != self.frame_id:   # frame_id is a live parameter
            enc = self._state_enc = StateEncoders(self._joint_names, self._joints, self.frame_id,
                                                  self.names)
        # serialised once, here: published as bytes and handed to the sinks (the recorder, the
        # live views) as bytes only: no message object is built (every sink reads the CDR)
        frames = state_frames(enc, s)
        now = time.time_ns()
        for role, data in frames:
            pubs[role].publish(data)
        clock = None
        if self._clock_pub is not None and s.fresh:
            clock = ClockMsg(clock=_stamp(s.stamp_ns))
            self._clock_pub.publish(clock)
        self.to_sinks(s.stamp_ns, s.fresh, now, frames, clock)

    def to_sinks(self, stamp_ns: int, fresh: bool, now_ns: int, frames, clock=None) -> None:
        """Hand one published state's messages, ``(role, CDR bytes)``
        (:func:`~dea_twin.runtime.state_cdr.state_frames`), and its ``/clock`` message (built
        here from the stamp when `clock` is None and the node has the topic) to the sinks, as
        published at `now_ns`."""
        if not self.dispatcher.active:
            return
        for role, data in frames:
            if role != "joint_states":
                self.dispatcher.emit(PublishedMessage(self._topics[role],
                                                      "sensor_msgs/msg/JointState", None, now_ns,
                                                      data))
        if fresh and "clock" in self._topics:
            cm = clock if clock is not None else ClockMsg(clock=_stamp(stamp_ns))
            self.dispatcher.emit(PublishedMessage("/clock", "rosgraph_msgs/msg/Clock", cm, now_ns))
