"""Little-endian CDR (XCDR1, the ROS 2 default) for the few message types the bags use.

Written by hand rather than through a generic encoder because the recorder
encodes the applied-input channel on its writer thread and replay decodes every
``state`` message: both are hot loops. The byte layout follows the rules rmw
uses: a 4-byte encapsulation header ``00 01 00 00``, then every primitive
aligned to its own size counted from the end of that header, strings as a
uint32 length (including the terminating NUL) and the bytes, sequences as a
uint32 count and the elements. Tests check byte equality with rclpy's
``serialize_message``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from itertools import chain
from typing import Iterable, Sequence

import numpy as np

__all__ = ["CdrError", "encode_float64", "decode_float64", "encode_joint_state",
           "JointStateEncoder", "decode_joint_states_bulk", "joint_state_padding",
           "decode_joint_state", "JointStateMsg", "encode_float64_multi_array",
           "decode_float64_multi_array", "float64_multi_array_values", "encode_clock",
           "encode_diagnostic_array", "DiagnosticArrayEncoder",
           "split_ns", "ENCAPSULATION"]

ENCAPSULATION = b"\x00\x01\x00\x00"
_NS = 1_000_000_000
# Alignment padding is written as this byte (rmw leaves it uninitialised, so only
# the non-padding bytes are defined; tests switch it to locate the padding).
_PAD = b"\x00"


class CdrError(ValueError):
    """A payload is not valid CDR for the expected message type."""


def split_ns(t_ns: int) -> tuple[int, int]:
    """builtin_interfaces/Time (sec, nanosec) of an integer nanosecond time."""
    sec, nsec = divmod(int(t_ns), _NS)
    return sec, nsec


class _W:
    __slots__ = ("b",)

    def __init__(self) -> None:
        self.b = bytearray(ENCAPSULATION)

    def _align(self, n: int) -> None:
        pad = (-(len(self.b) - 4)) % n
        if pad:
            self.b += _PAD * pad

    def u8(self, v: int) -> None:
        self.b.append(v & 0xFF)

    def i32(self, v: int) -> None:
        self._align(4)
        self.b += struct.pack("<i", v)

    def u32(self, v: int) -> None:
        self._align(4)
        self.b += struct.pack("<I", v)

    def f64(self, v: float) -> None:
        self._align(8)
        self.b += struct.pack("<d", v)

    def string(self, s: str) -> None:
        raw = s.encode("utf-8")
        self.u32(len(raw) + 1)
        self.b += raw + b"\x00"

    def f64_seq(self, vals: Sequence[float]) -> None:
        n = len(vals)
        self.u32(n)
        if n:
            self._align(8)
            if isinstance(vals, np.ndarray):   # a float64 array: its bytes, little-endian
                self.b += np.ascontiguousarray(vals, dtype="<f8").tobytes()
            else:
                self.b += struct.pack(f"<{n}d", *vals)

    def string_seq(self, vals: Sequence[str]) -> None:
        self.u32(len(vals))
        for s in vals:
            self.string(s)

    def time(self, t_ns: int) -> None:
        sec, nsec = split_ns(t_ns)
        self.i32(sec)
        self.u32(nsec)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        self.time(stamp_ns)
        self.string(frame_id)


class _R:
    __slots__ = ("b", "p")

    def __init__(self, data: bytes) -> None:
        if len(data) < 4 or data[:2] != b"\x00\x01":
            raise CdrError("payload does not start with the little-endian CDR header 00 01")
        self.b = memoryview(data)
        self.p = 4

    def _align(self, n: int) -> None:
        self.p += (-(self.p - 4)) % n

    def _take(self, n: int) -> memoryview:
        if self.p + n > len(self.b):
            raise CdrError(f"payload truncated: needs {self.p + n} bytes, has {len(self.b)}")
        v = self.b[self.p:self.p + n]
        self.p += n
        return v

    def i32(self) -> int:
        self._align(4)
        return struct.unpack("<i", self._take(4))[0]

    def u32(self) -> int:
        self._align(4)
        return struct.unpack("<I", self._take(4))[0]

    def f64(self) -> float:
        self._align(8)
        return struct.unpack("<d", self._take(8))[0]

    def string(self) -> str:
        n = self.u32()
        if n == 0:
            return ""
        return bytes(self._take(n)[:-1]).decode("utf-8")

    def f64_seq(self) -> tuple[float, ...]:
        n = self.u32()
        if not n:
            return ()
        self._align(8)
        return struct.unpack(f"<{n}d", self._take(8 * n))

    def string_seq(self) -> list[str]:
        return [self.string() for _ in range(self.u32())]

    def time_ns(self) -> int:
        sec = self.i32()
        nsec = self.u32()
        return sec * _NS + nsec


# --- std_msgs/msg/Float64 -------------------------------------------------------------
def encode_float64(value: float) -> bytes:
    """CDR of std_msgs/msg/Float64."""
    return ENCAPSULATION + struct.pack("<d", value)


def decode_float64(data: bytes) -> float:
    r = _R(data)
    return r.f64()


# --- sensor_msgs/msg/JointState -------------------------------------------------------
@dataclass(frozen=True)
class JointStateMsg:
    """A decoded sensor_msgs/msg/JointState (stamp as integer ns)."""

    stamp_ns: int
    frame_id: str
    name: tuple[str, ...]
    position: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]


def encode_joint_state(stamp_ns: int, name: Sequence[str], position: Sequence[float],
                       velocity: Sequence[float], effort: Sequence[float],
                       frame_id: str = "") -> bytes:
    """CDR of sensor_msgs/msg/JointState."""
    w = _W()
    w.header(stamp_ns, frame_id)
    w.string_seq(name)
    w.f64_seq(position)
    w.f64_seq(velocity)
    w.f64_seq(effort)
    return bytes(w.b)


class JointStateEncoder:
    """CDR of JointState messages whose names and frame_id stay the same (a node's ``state``).

    The header's frame_id and the names are encoded once; each :meth:`encode`
    then writes the stamp and the three float64 arrays (any buffer of float64,
    e.g. numpy arrays, copied as bytes). The bytes equal :func:`encode_joint_state`
    (and rclpy's ``serialize_message``) of the same message; a bank of 1000
    actuators encodes in tens of microseconds instead of half a millisecond.
    """

    def __init__(self, name: Sequence[str], frame_id: str = "") -> None:
        w = _W()
        w.header(0, frame_id)
        w.string_seq(name)
        self._prefix = bytes(w.b)
        self._after_stamp = self._prefix[12:]   # frame_id and names
        self.n = len(name)

    def encode(self, stamp_ns: int, position, velocity, effort) -> bytes:
        # the pieces joined once: one copy of the names (tens of kB in a bank) per message
        parts = [ENCAPSULATION, struct.pack("<iI", *split_ns(stamp_ns)), self._after_stamp]
        body = len(self._prefix) - 4           # bytes after the encapsulation header
        for arr in (position, velocity, effort):
            raw = memoryview(arr).cast("B")
            n = len(raw) // 8
            for size, piece in ((4, struct.pack("<I", n)), (8, raw)):
                if size == 8 and not n:
                    break
                pad = -body % size
                if pad:
                    parts.append(_PAD * pad)
                parts.append(piece)
                body += pad + len(piece)
        return b"".join(parts)


def decode_joint_state(data: bytes) -> JointStateMsg:
    r = _R(data)
    stamp = r.time_ns()
    frame = r.string()
    return JointStateMsg(stamp, frame, tuple(r.string_seq()), r.f64_seq(), r.f64_seq(),
                         r.f64_seq())


_SENTINEL_SEC, _SENTINEL_NSEC = 0x12345678, 0x1ABCDEF0   # stamp of the layout probe


def joint_state_padding(data: bytes) -> list[int]:
    """Byte positions of the CDR alignment padding of one JointState message.

    rmw leaves padding uninitialised (the node's messages carry arbitrary bytes there),
    so it is left out of the layout checks of :func:`decode_joint_states_bulk`.
    """
    class _Pads(_R):
        __slots__ = ("pads",)

        def _align(self, n: int) -> None:
            p0 = self.p
            super()._align(n)
            self.pads.extend(range(p0, self.p))

    r = _Pads(data)
    r.pads = []
    r.time_ns()
    r.string()
    r.string_seq()
    for _ in range(3):
        r.f64_seq()
    return r.pads


def decode_joint_states_bulk(raw: Sequence[bytes]):
    """Decode many JointState messages at once when all have the first one's layout.

    Same names, frame_id and array lengths: then the stamps and the three float64
    arrays are read with numpy at fixed byte offsets, bit for bit the values
    :func:`decode_joint_state` gives, in a fraction of its time.

    The byte offsets of the stamp and of the three float64 arrays are found by encoding a
    message of that layout with distinct sentinel values through
    :func:`encode_joint_state`; the first message must re-encode to its
    own bytes, every message must have its size, and the bytes outside the stamp and the
    arrays must be the same in all (alignment padding, which rmw leaves uninitialised,
    excepted).

    Returns (stamp_ns (n,), names, position (n, p), velocity (n, v), effort (n, e)), or
    None when the messages do not share one layout (decode them one by one then).
    """
    if not raw:
        return None
    try:
        m = decode_joint_state(raw[0])
        pads = joint_state_padding(raw[0])
    except (CdrError, struct.error, ValueError, UnicodeDecodeError):
        return None
    again = encode_joint_state(m.stamp_ns, m.name, m.position, m.velocity, m.effort, m.frame_id)
    if len(again) != len(raw[0]):
        return None
    if again != bytes(raw[0]):
        a = np.frombuffer(again, dtype=np.uint8).copy()
        b = np.frombuffer(bytes(raw[0]), dtype=np.uint8).copy()
        a[pads] = b[pads] = 0
        if not np.array_equal(a, b):
            return None
    counts = (len(m.position), len(m.velocity), len(m.effort))
    probes = [1e300 * (j + 1) + np.arange(k) * 1e290 for j, k in enumerate(counts)]
    probe = encode_joint_state(_SENTINEL_SEC * 1_000_000_000 + _SENTINEL_NSEC, m.name,
                               *[p.tolist() for p in probes], m.frame_id)
    size = len(raw[0])
    if len(probe) != size:
        return None
    t_off = probe.find(struct.pack("<iI", _SENTINEL_SEC, _SENTINEL_NSEC))
    offsets = []
    for p in probes:
        packed = np.asarray(p, "<f8").tobytes()
        offsets.append(probe.find(packed) if p.size else 0)
    if t_off < 0 or any(o < 0 for o in offsets):
        return None
    if any(len(d) != size for d in raw):
        return None
    buf = np.frombuffer(b"".join(raw), dtype=np.uint8).reshape(len(raw), size)
    fixed = np.ones(size, dtype=bool)
    fixed[pads] = False
    fixed[t_off:t_off + 8] = False
    for off, n in zip(offsets, counts):
        fixed[off:off + 8 * n] = False
    if not (buf[:, fixed] == buf[0, fixed]).all():
        return None
    sec = np.ascontiguousarray(buf[:, t_off:t_off + 4]).view("<i4")[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(buf[:, t_off + 4:t_off + 8]).view("<u4")[:, 0].astype(np.int64)
    cols = [np.ascontiguousarray(buf[:, off:off + 8 * n]).view("<f8").astype(float).reshape(len(raw), n)
            for off, n in zip(offsets, counts)]
    return sec * 1_000_000_000 + nsec, list(m.name), cols[0], cols[1], cols[2]


# --- std_msgs/msg/Float64MultiArray ---------------------------------------------------
def encode_float64_multi_array(data: Sequence[float],
                               dims: Sequence[tuple[str, int, int]] = (),
                               data_offset: int = 0) -> bytes:
    """CDR of std_msgs/msg/Float64MultiArray; `dims` are (label, size, stride)."""
    w = _W()
    w.u32(len(dims))
    for label, size, stride in dims:
        w.string(label)
        w.u32(size)
        w.u32(stride)
    w.u32(data_offset)
    w.f64_seq(data)
    return bytes(w.b)


def decode_float64_multi_array(data: bytes) -> tuple[list[tuple[str, int, int]], int,
                                                     tuple[float, ...]]:
    r = _R(data)
    dims = [(r.string(), r.u32(), r.u32()) for _ in range(r.u32())]
    offset = r.u32()
    return dims, offset, r.f64_seq()


def float64_multi_array_values(data: bytes) -> np.ndarray | None:
    """The ``data`` of a Float64MultiArray with an empty layout (what a ``commands`` message
    is) as a new float64 array, read straight from the bytes; None for any other payload
    (a layout, no values, another encapsulation, bytes left over or missing), which the
    caller decodes in full. The header's 4 bytes, dims count 0, data_offset, the count, and
    from byte 20 the values."""
    n_bytes = len(data)
    if n_bytes < 16 or data[:2] != b"\x00\x01":
        return None
    n_dims, _offset, n = struct.unpack_from("<III", data, 4)
    if n_dims or not n or n_bytes != 20 + 8 * n:   # (an empty one: rmw pads it, either way)
        return None
    return np.frombuffer(data, dtype="<f8", count=n, offset=20).astype(np.float64)


# --- rosgraph_msgs/msg/Clock ----------------------------------------------------------
def encode_clock(t_ns: int) -> bytes:
    """CDR of rosgraph_msgs/msg/Clock."""
    w = _W()
    w.time(t_ns)
    return bytes(w.b)


# --- diagnostic_msgs/msg/DiagnosticArray ----------------------------------------------
def _cdr_string(text: str) -> bytes:
    """A CDR string, unpadded: uint32 length (the UTF-8 bytes and the NUL), bytes, NUL."""
    data = text.encode("utf-8")
    return (len(data) + 1).to_bytes(4, "little") + data + b"\x00"


class _PaddedStrings(dict):
    """text -> :func:`_cdr_string` of it followed by the padding to the next 4 bytes.

    In a DiagnosticArray every string's uint32 length is 4-aligned, so the padding after a
    string depends on its own length only and can go with its bytes, once per distinct
    text: what follows a string is 4-aligned (another string's length, a values count)
    but for the level byte of the next status, which the encoder handles. Filled on
    demand (``__missing__``), looked up from C (``map(strings.__getitem__, ...)``).
    """

    __slots__ = ("_pads",)

    def __init__(self, pad: bytes) -> None:
        super().__init__()
        # the padding after a string of r bytes modulo 4 (its length field included)
        self._pads = [pad * ((-r) % 4) for r in range(4)]

    def __missing__(self, text: str) -> bytes:
        raw = _cdr_string(text)
        chunk = self[text] = raw + self._pads[len(raw) % 4]
        return chunk


class DiagnosticArrayEncoder:
    """CDR of a diagnostic_msgs/msg/DiagnosticArray of `count` statuses, added a few at a time.

    A bank of a thousand actuators publishes a thousand statuses of 36 keys each, once a
    second; the node encodes them a slice at a time (:meth:`add`) between its other work,
    and :meth:`finish` joins them under the header. The message is one ``bytes.join`` of
    chunks, each distinct text encoded once per message with its padding
    (:class:`_PaddedStrings`; keys, names and most values repeat), the values of a status
    looked up from C. The one alignment that is not a string's own is a status's start: its
    level byte comes right after the previous status's last value (unpadded) and the padding
    after the level byte depends on where that value ended. The header and the count end
    4-aligned whatever the stamp and frame_id, so the chunks do not depend on them.
    """

    def __init__(self, count: int) -> None:
        self.count = int(count)
        self.added = 0
        self._parts: list[bytes] = []
        self._end = 0                 # where the last part ends, modulo 4 (from the count's end)
        self._padded = _PaddedStrings(_PAD)

    def add(self, statuses: Iterable[tuple[int, str, str, str, Sequence[tuple[str, str]]]]) -> None:
        """Encode the next statuses, each ``(level, name, message, hardware_id, [(key, value), ...])``."""
        pad = _PAD
        lookup = self._padded.__getitem__
        flat = chain.from_iterable
        parts = self._parts
        append, extend = parts.append, parts.extend
        end = self._end
        n = 0
        for level, name, message, hardware_id, values in statuses:
            append(bytes((level & 0xFF,)) + pad * ((-(end + 1)) % 4))
            append(lookup(name))
            append(lookup(message))
            append(lookup(hardware_id))
            append(len(values).to_bytes(4, "little"))
            if values:
                extend(map(lookup, flat(values)))
                parts[-1] = last = _cdr_string(values[-1][1])   # the next level byte follows it
                end = len(last) % 4
            else:
                end = 0
            n += 1
        self._end = end
        self.added += n
        if self.added > self.count:
            raise ValueError(f"{self.added} statuses added to an array of `count` = {self.count}")

    def finish(self, stamp_ns: int, frame_id: str = "") -> bytes:
        """The message: header (`stamp_ns`, `frame_id`), the count and every status added."""
        if self.added != self.count:
            raise ValueError(f"{self.added} statuses added to an array of `count` = {self.count}")
        w = _W()
        w.header(stamp_ns, frame_id)
        w.u32(self.count)
        return b"".join([bytes(w.b), *self._parts])


def encode_diagnostic_array(stamp_ns: int,
                            statuses: Sequence[tuple[int, str, str, str,
                                                     Sequence[tuple[str, str]]]],
                            frame_id: str = "") -> bytes:
    """CDR of diagnostic_msgs/msg/DiagnosticArray, all at once (:class:`DiagnosticArrayEncoder`).

    Each status is ``(level, name, message, hardware_id, [(key, value), ...])``.
    """
    enc = DiagnosticArrayEncoder(len(statuses))
    enc.add(statuses)
    return enc.finish(stamp_ns, frame_id)
