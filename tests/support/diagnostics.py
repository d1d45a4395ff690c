"""Reading ``diagnostic_msgs/DiagnosticArray`` messages as the tests look at them."""
from __future__ import annotations

__all__ = ["level_of", "statuses", "every_alignment"]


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


#: Texts of every UTF-8 length mod 4 (0 to 3, empty, multi-byte characters of 2, 3, 4 bytes).
_TEXTS = ("", "a", "ab", "abc", "abcd", "ü", "üa", "€", "😀", "ñandú ±", "fault: x")


def every_alignment() -> list[tuple[int, str, str, str, list[tuple[str, str]]]]:
    """Statuses ``(level, name, message, hardware_id, [(key, value), ...])`` for the CDR tests.

    Each name, message, hardware id, key and value takes every byte length mod 4, after
    strings of every length mod 4; statuses without values come first, in the middle and
    last, and a status ends on a value of every length mod 4 (the next level byte follows
    it unaligned). Any prefix ``[:k]`` is a case too (the message ends on each of them).
    """
    T, n = _TEXTS, len(_TEXTS)
    out = [(0, "first, no values", "", "", [])]
    for i in range(3 * n):
        out.append((i % 4, T[i % n], T[(i + 1) % n], T[(i + 2) % n],
                     [(T[(i + j) % n], T[(3 * i + j) % n]) for j in range(i % 5)]))
        if i == n:
            out.append((1, "middle, no values", "ü", "x", []))
    out += [(2, "k", "m", "h", [("key", t)]) for t in T]
    return out + [(3, "last, no values", "€", "", [])]
