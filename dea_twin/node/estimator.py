"""The observer's ROS side: the ``measurement`` subscription, the estimate publishers, diagnostics.

The filtering itself is ROS-free (:class:`dea_twin.observer.live.ObserverSink`,
a sink of the node's dispatcher, fed the engine's applied-input records); this
module only converts messages. The subscription callback parses and queues
(no filtering on the executor thread); the sink's own thread publishes
``estimate``, ``estimate_covariance`` and ``innovation`` after each batch.
Layouts and diagnostics keys: ``msgs_doc/observer.md``.
"""
from __future__ import annotations

import array
import time

from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ..observer.filter import ObserverConfig, ObserverError
from ..observer.live import Batch, ObserverSink, covariance_array, estimate_arrays, innovation_array
from ..runtime import diagnostics as diag
from ..runtime import parameters as node_params
from ..runtime.sinks import PublishedMessage
from .qos import qos_profile

__all__ = ["Estimator"]

JOINT_STATE = "sensor_msgs/msg/JointState"
MULTI_ARRAY = "std_msgs/msg/Float64MultiArray"


def _dims(dims):
    return [MultiArrayDimension(label=l, size=n, stride=s) for l, n, s in dims]


class Estimator:
    """The observer of a :class:`~dea_twin.node.twin_node.DeaTwinNode` (``estimator:=true``).

    Built with the node (the settings are read-only parameters: a bad one is a
    :class:`~dea_twin.runtime.parameters.ParameterValueError` at start);
    :meth:`configure` after the engine exists, :meth:`teardown` with it.
    """

    def __init__(self, node) -> None:
        self.node = node
        try:
            self.config = ObserverConfig.from_mapping(node_params.observer_settings(node._p))
        except ObserverError as exc:
            raise node_params.ParameterValueError(f"estimator: {exc}") from None
        self.sink = ObserverSink(self.config, publish=self._publish,
                                 log=lambda t: node.get_logger().error(t))
        node.dispatcher.add(self.sink)
        self._sub = self._est_pub = self._cov_pub = self._inn_pub = None
        self._topics: dict[str, str] = {}
        self._previous: list = []
        self.frame_id = ""

    # -- lifecycle ---------------------------------------------------------------
    def configure(self) -> None:
        node = self.node
        eng = node.engine
        self.sink.configure([a.params for a in node.plan.actuators], eng.dt_ns * 1e-9, eng.dt_ns,
                            tuple(node.names))
        self.frame_id = node.frame_id
        self._sub = node.create_subscription(
            JointState, "measurement", self._on_measurement,
            qos_profile("measurement", {"measurement_reliability":
                                        node._p("measurement_reliability")}), raw=True)
        out = qos_profile("estimate", {})
        self._est_pub = node.create_publisher(JointState, "estimate", out)
        self._cov_pub = node.create_publisher(Float64MultiArray, "estimate_covariance", out)
        self._inn_pub = node.create_publisher(Float64MultiArray, "innovation", out)
        self._topics = {"measurement": self._sub.topic_name, "estimate": self._est_pub.topic_name,
                        "estimate_covariance": self._cov_pub.topic_name,
                        "innovation": self._inn_pub.topic_name}
        self._previous = []
        self.sink.start()

    def teardown(self) -> None:
        self.sink.stop()
        self.sink.unconfigure()
        node = self.node
        if self._sub is not None:
            node.destroy_subscription(self._sub)
        for p in (self._est_pub, self._cov_pub, self._inn_pub):
            if p is not None:
                node.destroy_publisher(p)
        self._sub = self._est_pub = self._cov_pub = self._inn_pub = None

    def close(self) -> None:
        self.sink.stop()

    @property
    def topics(self) -> dict[str, str]:
        return dict(self._topics)

    # -- measurement in (executor thread) ------------------------------------------
    def _on_measurement(self, raw: bytes) -> None:
        recv_ns = time.time_ns()
        try:
            m = deserialize_message(raw, JointState)
        except Exception:
            self.sink.refuse("undecodable")
            return
        st = m.header.stamp
        self.sink.submit(list(m.name), list(m.position), st.sec * 1_000_000_000 + st.nanosec)
        disp = self.node.dispatcher
        if disp.active:   # a recorder keeps the measurements with the run (arrival order)
            disp.emit(PublishedMessage(self._topics["measurement"], JOINT_STATE, m, recv_ns,
                                       bytes(raw)))

    # -- outputs (observer thread) ----------------------------------------------------
    def _publish(self, b: Batch) -> None:
        pubs = (self._est_pub, self._cov_pub, self._inn_pub)
        if any(p is None for p in pubs):
            return
        bank = bool(self.sink.actuators)
        stamp, names, pos, vel, eff = estimate_arrays(b.estimates, self.sink.actuators,
                                                      self.config.estimate_params)
        js = JointState()
        js.header.stamp.sec, js.header.stamp.nanosec = divmod(int(stamp), 1_000_000_000)
        js.header.frame_id = self.frame_id
        js.name = names
        js.position = array.array("d", pos)
        js.velocity = array.array("d", vel)
        js.effort = array.array("d", eff)
        dims, data = covariance_array(b.estimates, bank)
        cov = Float64MultiArray()
        cov.layout.dim = _dims(dims)
        cov.data = array.array("d", data)
        dims, data = innovation_array(b.rows, bank)
        inn = Float64MultiArray()
        inn.layout.dim = _dims(dims)
        inn.data = array.array("d", data)
        now = time.time_ns()
        disp = self.node.dispatcher
        for pub, msg, key, typ in ((self._inn_pub, inn, "innovation", MULTI_ARRAY),
                                   (self._est_pub, js, "estimate", JOINT_STATE),
                                   (self._cov_pub, cov, "estimate_covariance", MULTI_ARRAY)):
            pub.publish(msg)
            if disp.active:
                disp.emit(PublishedMessage(self._topics[key], typ, msg, now))

    # -- diagnostics (executor thread) -------------------------------------------------
    def statuses(self, fqn: str, hw: str, now_ns: int | None, epoch_ns: int = 0) -> list:
        health = self.sink.health(now_ns)
        names = self.sink.actuators
        n = max(1, len(names))
        if health is None:
            health = [None] * n
        if len(self._previous) != n:
            self._previous = [None] * n
        out = []
        for i in range(n):
            suffix = f" {names[i]}" if names else ""
            out.append(diag.observer_status(f"{fqn}: estimator{suffix}",
                                            f"{hw}/{names[i]}" if names else hw, health[i],
                                            previous=self._previous[i], epoch_ns=epoch_ns))
            self._previous[i] = health[i]
        return out
