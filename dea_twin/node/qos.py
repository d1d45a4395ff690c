"""The QoS table (:mod:`dea_twin.runtime.qos`) as rclpy ``QoSProfile`` objects."""
from __future__ import annotations

from typing import Mapping

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..runtime.qos import qos

__all__ = ["qos_profile"]

_RELIABILITY = {"best_effort": ReliabilityPolicy.BEST_EFFORT, "reliable": ReliabilityPolicy.RELIABLE}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE,
               "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}


def qos_profile(role: str, parameters: Mapping[str, str]) -> QoSProfile:
    """The ``QoSProfile`` of topic `role`; `parameters` maps a reliability parameter's name
    to its value."""
    q = qos(role, parameters)
    kw = {} if q.durability is None else {"durability": _DURABILITY[q.durability]}
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=q.depth,
                      reliability=_RELIABILITY[q.reliability], **kw)
