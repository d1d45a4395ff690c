"""The quality of service of every topic the twin serves, as one table (ROS-free).

The node builds each publisher's and subscription's ``QoSProfile`` from :func:`qos`;
``msgs_doc/node.md`` and ``msgs_doc/observer.md`` say why each is what it is.
"""
from __future__ import annotations

from typing import Mapping, NamedTuple

__all__ = ["QoS", "QOS", "qos"]


class QoS(NamedTuple):
    """History depth (KEEP_LAST), reliability and durability (None: the middleware's default)."""

    depth: int
    reliability: str
    durability: str | None


#: Topic role -> its QoS. A reliability in angle brackets is the value of that parameter.
QOS: dict[str, QoS] = {
    # state and every other output topic of the contract
    "state": QoS(10, "<state_reliability>", "volatile"),
    "joint_states": QoS(10, "<state_reliability>", "volatile"),
    # a late subscriber still gets the recent changes of the held voltage
    "applied_input": QoS(1000, "reliable", "transient_local"),
    # voltage_cmd, a bank's commands and <name>/voltage_cmd
    "voltage_cmd": QoS(10, "<cmd_reliability>", None),
    # ros2_control's topic-based hardware sends a command once and then holds it: none may be lost
    "joint_commands": QoS(10, "reliable", None),
    "measurement": QoS(1000, "<measurement_reliability>", None),
    # reliable KEEP_LAST overwrites what a slow reader has not acknowledged: 1000 is 10 s
    # of estimates at 100 Hz for a client that falls behind on a loaded machine
    "estimate": QoS(1000, "reliable", "volatile"),
}


def qos(role: str, parameters: Mapping[str, str]) -> QoS:
    """The QoS of `role`, a parameter's reliability looked up in `parameters` (name -> value)."""
    q = QOS[role]
    if q.reliability.startswith("<"):
        return q._replace(reliability=parameters[q.reliability[1:-1]])
    return q
