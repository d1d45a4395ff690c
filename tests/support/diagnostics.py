"""Reading ``diagnostic_msgs/DiagnosticArray`` messages as the tests look at them."""
from __future__ import annotations

__all__ = ["level_of", "statuses"]


def level_of(status) -> int:
    """A status's level as an int (rclpy gives ``byte`` fields as one-byte ``bytes``)."""
    lv = status.level
    return int.from_bytes(bytes(lv), "little") if isinstance(lv, (bytes, bytearray)) else int(lv)


def statuses(msg, node: str | None = None) -> dict[str, tuple[int, str, dict[str, str]]]:
    """``{part: (level, message, {key: value})}`` of the statuses in `msg`.

    Status names read ``"<node>: <part>"`` (e.g. ``"/t1/dea_twin: integrator"``). With
    `node`, only that node's statuses are taken; without, every status named so.
    """
    out = {}
    for s in msg.status:
        if node is not None and not s.name.startswith(f"{node}:"):
            continue
        if ": " not in s.name:
            continue
        out[s.name.split(": ", 1)[1]] = (level_of(s), s.message,
                                         {kv.key: kv.value for kv in s.values})
    return out
