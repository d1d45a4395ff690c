"""A live Foxglove WebSocket server for the twin node, without a ROS bridge.

:class:`FoxgloveSink` is a node sink (:class:`~dea_twin.runtime.sinks.Sink`
interface) built on ``foxglove-sdk``. It serves the Foxglove WebSocket protocol
on loopback and offers the node's topics, ``state``, ``voltage_cmd``,
``~/applied_input``, ``/diagnostics`` and ``/clock`` (when published), with the
same ``ros2msg`` schemas (:func:`dea_twin.bag.msgdefs.schema_text`, the texts
rosbag2 records) and the same CDR payloads as the bag, so the Foxglove app's ROS 2
panels decode them as they decode a recording. Open the app and connect to
``ws://localhost:PORT``.

It never slows the integration: its hooks run on the node's dispatcher thread,
the CDR comes from the dispatcher, and the high-rate topics are thinned to
`max_rate_hz` per topic (on the records' own times, so lockstep runs are thinned
the same way per wall second of publishing). A server that cannot start (port in
use) is reported once through `report` and the sink then does nothing; no hook
raises into the node. ROS-free: this module does not import rclpy.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from ..bag import contract as C
from ..bag.msgdefs import schema_text, type_hash
from ..runtime.layout import output_topics
from ..runtime.sinks import Sink

__all__ = ["FoxgloveSink", "FoxgloveStatus", "TOPIC_ROLES"]

#: role in ``RunInfo.topics`` -> message type
TOPIC_ROLES = {"state": C.STATE_TYPE, "voltage_cmd": C.COMMAND_TYPE,
               "applied_input": C.APPLIED_TYPE, "diagnostics": C.DIAGNOSTICS_TYPE,
               "clock": C.CLOCK_TYPE, "commands": C.APPLIED_TYPE}   # a bank's commands


def _role_type(role: str) -> str | None:
    """The message type of a topic role: TOPIC_ROLES, an output topic of the contract
    (:func:`dea_twin.runtime.layout.output_topics`, JointState), or a bank's
    ``<name>/voltage_cmd``."""
    if role in output_topics():
        return C.STATE_TYPE
    return TOPIC_ROLES.get(role) or (C.COMMAND_TYPE if role.endswith("/voltage_cmd") else None)


_UNTHROTTLED = frozenset({"diagnostics"})

_log = logging.getLogger("dea_twin.foxglove")


@dataclass(frozen=True)
class FoxgloveStatus:
    """For the node's diagnostics: ``level`` 0 OK / 1 WARN / 2 ERROR and a message."""

    level: int
    message: str


class FoxgloveSink(Sink):
    """Serve the node's topics live to Foxglove (WebSocket, ``ros2msg`` + CDR).

    Parameters
    ----------
    port : int
        TCP port of the server (8765 is Foxglove's default; 0 lets the system pick one,
        see :attr:`port`).
    host : str
        Address to bind; loopback by default. Use "0.0.0.0" only on a trusted network:
        the protocol has no authentication.
    max_rate_hz : float
        Most messages per second sent per topic, for every topic but ``/diagnostics``
        (0 = no thinning). Default 30: enough for plots, little load.
    name : str
        Server name shown by Foxglove.
    report : callable, optional
        ``report(text)`` for problems (called once per kind); default: a logging warning.

    The server starts in the constructor, so a client can connect before the node
    activates; channels are advertised on the first activation.
    """

    wants_cdr = True
    sample_period_s = None

    def __init__(self, port: int = 8765, *, host: str = "127.0.0.1", max_rate_hz: float = 30.0,
                 name: str = "dea_twin", report: Callable[[str], None] | None = None) -> None:
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise ValueError(f"`port` must be an integer in 0..65535, got {port!r}")
        if not (isinstance(max_rate_hz, (int, float)) and math.isfinite(max_rate_hz)
                and max_rate_hz >= 0):
            raise ValueError(f"`max_rate_hz` must be a finite number >= 0, got {max_rate_hz!r}")
        self.host = host
        self.requested_port = port
        self.max_rate_hz = float(max_rate_hz)
        self._min_gap_ns = int(round(1e9 / max_rate_hz)) if max_rate_hz > 0 else 0
        self._report = report or _log.warning
        self._reported: set[str] = set()
        self._lock = threading.Lock()
        self._channels: dict[str, Any] = {}      # topic -> foxglove.Channel
        self._role_of: dict[str, str] = {}       # topic -> role
        self._topic_of: dict[str, str] = {}      # role -> topic
        self._bank = False                        # a bank: 4-column applied rows
        self._last_ns: dict[str, int] = {}       # topic -> time of the last message sent
        self.logged = 0
        self.thinned = 0
        self.subscriptions = 0
        self.error: str | None = None
        self.server = None
        self.port: int | None = None
        self._ctx = None
        self._fg = None
        try:
            import foxglove
            self._fg = foxglove
            self._ctx = foxglove.Context()
            self.server = foxglove.start_server(
                name=name, host=host, port=port, context=self._ctx,
                server_listener=_Listener(self))
            self.port = int(self.server.port)
        except Exception as exc:  # port in use, no SDK, ...: report and do nothing after
            self.error = f"cannot serve Foxglove on {host}:{port}: {exc}"
            self._once("start", self.error + " (live Foxglove view off; choose another "
                                             "`foxglove_port`, or free the port)")

    # -- helpers ----------------------------------------------------------------------------------
    @property
    def url(self) -> str | None:
        """``ws://host:port`` to give the Foxglove app, or None when not serving."""
        return None if self.port is None else f"ws://{self.host}:{self.port}"

    def _once(self, key: str, text: str) -> None:
        if key not in self._reported:
            self._reported.add(key)
            try:
                self._report(text)
            except Exception:
                pass

    def _channel(self, topic: str, type_name: str):
        ch = self._channels.get(topic)
        if ch is None and self.server is not None:
            fg = self._fg
            ch = fg.Channel(topic, message_encoding="cdr", context=self._ctx,
                            schema=fg.Schema(name=type_name, encoding="ros2msg",
                                             data=schema_text(type_name).encode("utf-8")),
                            metadata={"topic_type_hash": type_hash(type_name)})
            self._channels[topic] = ch
        return ch

    def _send(self, topic: str, data: bytes | None, log_ns: int) -> None:
        if data is None or self.server is None:
            return
        role = self._role_of.get(topic)
        if role is None:
            return
        if self._min_gap_ns and role not in _UNTHROTTLED:
            last = self._last_ns.get(topic)
            if last is not None and log_ns - last < self._min_gap_ns:
                self.thinned += 1
                return
            self._last_ns[topic] = log_ns
        try:
            self._channels[topic].log(bytes(data), log_time=int(log_ns))
            self.logged += 1
        except Exception as exc:
            self._once("log", f"Foxglove: cannot send on {topic}: {exc!r} (further errors "
                              "are not reported)")

    # -- hooks (dispatcher thread) -------------------------------------------------------------------
    def on_start(self, info) -> None:
        if self.server is None:
            return
        topics = dict(getattr(info, "topics", None) or {})
        self._bank = bool(getattr(info, "actuators", ()))
        for role, topic in topics.items():
            type_name = _role_type(role)
            if type_name and topic and topic not in self._channels:
                try:
                    self._channel(topic, type_name)
                except Exception as exc:
                    self._once(f"channel {topic}", f"Foxglove: cannot offer {topic}: {exc!r}")
                    continue
                self._role_of[topic] = role
                self._topic_of[role] = topic

    def on_command(self, rec) -> None:
        topic = rec.topic or self._topic_of.get("voltage_cmd", "")
        self._send(topic, rec.cdr, rec.recv_ns)

    def on_applied(self, rec) -> None:
        topic = self._topic_of.get("applied_input")
        if topic is None:
            return
        try:
            if self._bank:
                data = C.encode_bank_applied_rows([(int(rec.step), int(rec.actuator),
                                                    float(rec.voltage_V), C.CAUSES[rec.cause])])
            else:
                data = C.encode_applied(int(rec.step), float(rec.voltage_V), C.CAUSES[rec.cause])
        except (KeyError, ValueError):
            return
        self._send(topic, data, time.time_ns())

    def on_published(self, rec) -> None:
        self._send(rec.topic, rec.cdr, rec.publish_ns)

    def close(self) -> None:
        """Stop the server (idempotent)."""
        srv, self.server = self.server, None
        if srv is not None:
            try:
                srv.stop()
            except Exception:
                pass
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass
        self._channels.clear()

    # -- for the node's diagnostics (any thread) -----------------------------------------------------
    @property
    def status(self) -> FoxgloveStatus:
        if self.error:
            return FoxgloveStatus(1, self.error)
        if self.server is None:
            return FoxgloveStatus(0, "stopped")
        return FoxgloveStatus(0, f"serving {self.url} ({self.subscriptions} subscription(s))")

    def diagnostic_values(self) -> list[tuple[str, str]]:
        return [("foxglove_url", self.url or ""), ("foxglove_subscriptions", str(self.subscriptions)),
                ("foxglove_logged", str(self.logged)), ("foxglove_thinned", str(self.thinned)),
                ("foxglove_max_rate_hz", f"{self.max_rate_hz:g}")]


class _Listener:
    """Counts subscriptions (called on the SDK's threads)."""

    def __init__(self, sink: FoxgloveSink) -> None:
        self.sink = sink

    def on_subscribe(self, client, channel) -> None:
        with self.sink._lock:
            self.sink.subscriptions += 1

    def on_unsubscribe(self, client, channel) -> None:
        with self.sink._lock:
            self.sink.subscriptions = max(0, self.sink.subscriptions - 1)
