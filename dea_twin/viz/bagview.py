"""The twin's Rerun views from a recorded MCAP bag (no rclpy: ``mcap`` + ``mcap_ros2``).

Topics used (a namespace prefix such as ``/dea1`` is allowed):

* ``NS/state`` — sensor_msgs/msg/JointState, names ``stretch, xi_1, xi_2, xi_3``:
  position = [λ, ξ1, ξ2, ξ3], velocity = [dλ/dt, dξ1/dt, …], effort = stresses (Pa),
  ``header.stamp`` = the time the state is valid. Required.
* ``NS/voltage_cmd`` — std_msgs/msg/Float64 (V). Optional; U at a state is the last
  command received before it (zero-order hold), 0 V before the first.
* ``/diagnostics`` or ``NS/diagnostics`` — diagnostic_msgs/msg/DiagnosticArray. Optional.
* ``NS/applied_input`` — std_msgs/msg/Float64MultiArray ``[step, voltage_V, event]``, the
  voltage the integrator held from step k on (see :mod:`dea_twin.bag.contract`), with
  the ``dea_twin`` metadata record (``epoch_ns``, ``dt_ns``). Optional; when present
  it gives U exactly and ``sim_time = (stamp − epoch_ns)``, and ``voltage_cmd`` is
  not needed for U.

Time: ``sim_time`` is the state's header stamp. Commands and diagnostics are put on
the same clock through their MCAP log times (mapped onto the stamps of the state
messages logged around them), so the recorder's clock does not matter. Stamps that
look like wall-clock time (more than 10⁶ s) are taken relative to the first state.

JointState messages are parsed straight from their CDR bytes (a few µs each); any
message that does not fit that fast path goes through ``mcap_ros2``'s decoder.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cycles import PeriodEstimate, ViewState, detect_period
from .writer import Diagnostic

__all__ = ["BagData", "BagError", "read_bag", "log_bag", "bag_to_rrd", "STATE_NAMES"]

#: JointState names of the state topic, in the order of the state vector.
STATE_NAMES = ("stretch", "xi_1", "xi_2", "xi_3")
#: Stamps above this many seconds are read as wall-clock time.
WALL_CLOCK_S = 1e6
_RTF_KEYS = {"real_time_factor", "realtimefactor", "rtf", "real-time factor", "real_time"}


class BagError(ValueError):
    """The bag cannot be shown (unreadable, no state topic, ambiguous namespace)."""


@dataclass
class BagData:
    """Arrays read from a bag for one actuator.

    Attributes
    ----------
    namespace : str
        Topic prefix of the actuator ("" for none).
    t_s : ndarray, shape (n,)
        State times on the sim-time timeline (s).
    stamp_ns : ndarray of int64, shape (n,)
        The header stamps as recorded (ns).
    u_V : ndarray, shape (n,)
        Voltage held at each state time (V).
    y : ndarray, shape (n, 5)
        [λ, dλ/dt, ξ1, ξ2, ξ3].
    stresses : ndarray, shape (n, 4) or None
        JointState effort (Pa), when present.
    cmd_t_s, cmd_u_V : ndarray
        The voltage commands on the sim-time timeline.
    diagnostics : list of Diagnostic
    time_origin_ns : int
        What was subtracted from the stamps (0 for sim-time stamps).
    topics : dict
        Topic used for each role.
    """

    namespace: str
    t_s: np.ndarray
    stamp_ns: np.ndarray
    u_V: np.ndarray
    y: np.ndarray
    stresses: np.ndarray | None
    cmd_t_s: np.ndarray
    cmd_u_V: np.ndarray
    diagnostics: list[Diagnostic] = field(default_factory=list)
    time_origin_ns: int = 0
    topics: dict = field(default_factory=dict)


# --- CDR fast path for JointState ----------------------------------------------------------
_U32 = struct.Struct("<I")
_HDR = struct.Struct("<iI")


def _joint_state_layout(data: bytes):
    """Parse one little-endian CDR JointState; None if it is not one.

    Returns (stamp_ns, names, [position, velocity, effort], offsets, counts), the offsets
    being byte positions of the three float64 arrays in `data`.
    """
    if len(data) < 16 or data[0:2] != b"\x00\x01":  # encapsulation: plain CDR, little endian
        return None
    b = memoryview(data)[4:]
    sec, nsec = _HDR.unpack_from(b, 0)
    o = 8
    (n,) = _U32.unpack_from(b, o)
    o += 4 + n  # frame_id
    o = (o + 3) & ~3
    (count,) = _U32.unpack_from(b, o)
    o += 4
    names = []
    for _ in range(count):
        o = (o + 3) & ~3
        (n,) = _U32.unpack_from(b, o)
        names.append(bytes(b[o + 4:o + 3 + n]).decode("utf-8"))
        o += 4 + n
    arrays, offsets, counts = [], [], []
    for _ in range(3):
        o = (o + 3) & ~3
        (n,) = _U32.unpack_from(b, o)
        o += 4
        if n:
            o = (o + 7) & ~7
        if o + 8 * n > len(b):
            return None
        arrays.append(np.frombuffer(b, dtype="<f8", count=n, offset=o))
        offsets.append(4 + o)
        counts.append(n)
        o += 8 * n
    if 4 + o != len(data):
        return None
    return sec * 1_000_000_000 + nsec, names, arrays, offsets, counts


def _parse_joint_state(data: bytes):
    """(stamp_ns, names, position, velocity, effort) from little-endian CDR, or None."""
    r = _joint_state_layout(data)
    return None if r is None else (r[0], r[1], *r[2])


def _bulk_joint_states(raw: list[bytes]):
    """All states at once when every message has the first one's layout (same names, frame).

    Returns (stamp_ns (n,), names, position (n, p), velocity (n, v), effort (n, e)) or None.
    """
    first = _joint_state_layout(raw[0])
    if first is None:
        return None
    _, names, _, offsets, counts = first
    size = len(raw[0])
    if any(len(d) != size for d in raw):
        return None
    buf = np.frombuffer(b"".join(raw), dtype=np.uint8).reshape(len(raw), size)
    fixed = np.ones(size, dtype=bool)
    fixed[4:12] = False  # the stamp
    for off, n in zip(offsets, counts):
        fixed[off:off + 8 * n] = False
    if not (buf[:, fixed] == buf[0, fixed]).all():
        return None
    sec = np.ascontiguousarray(buf[:, 4:8]).view("<i4")[:, 0].astype(np.int64)
    nsec = np.ascontiguousarray(buf[:, 8:12]).view("<u4")[:, 0].astype(np.int64)
    cols = [np.ascontiguousarray(buf[:, off:off + 8 * n]).view("<f8").astype(float)
            for off, n in zip(offsets, counts)]
    return sec * 1_000_000_000 + nsec, names, cols[0], cols[1], cols[2]


def _decoded_joint_state(msg):
    st = msg.header.stamp
    return (int(st.sec) * 1_000_000_000 + int(st.nanosec), list(msg.name),
            np.asarray(msg.position, float), np.asarray(msg.velocity, float),
            np.asarray(msg.effort, float))


_ORDER_CACHE: dict[tuple, list[int] | None] = {}


def _order(names: list[str], size: int) -> list[int] | None:
    """Indices that put a JointState array in STATE_NAMES order (None: by position)."""
    key = (tuple(names), size)
    if key not in _ORDER_CACHE:
        ok = names and len(names) == size and all(n in names for n in STATE_NAMES)
        _ORDER_CACHE[key] = [names.index(n) for n in STATE_NAMES] if ok else None
    return _ORDER_CACHE[key]


def _pick(names: list[str], arr: np.ndarray, fallback_len: int) -> list[float]:
    """Values of `arr` in STATE_NAMES order (by name when the names are given), NaN-padded."""
    if arr.size == 0:
        return [math.nan] * fallback_len
    idx = _order(names, arr.size)
    vals = arr.tolist()
    if idx is not None:
        return [vals[i] for i in idx]
    vals = vals[:fallback_len]
    return vals + [math.nan] * (fallback_len - len(vals))


def _namespace_of(topic: str, leaf: str) -> str:
    return topic[:-len(leaf) - 1] if topic.endswith("/" + leaf) or topic == leaf else None


def _rtf_of(values: dict) -> float | None:
    for k, v in values.items():
        if k.strip().lower().replace(" ", "_") in _RTF_KEYS or k.strip().lower() in _RTF_KEYS:
            try:
                x = float(v)
            except ValueError:
                continue
            if math.isfinite(x):
                return x
    return None


def read_bag(path, *, namespace: str | None = None) -> BagData:
    """Read the state, voltage and diagnostics of one actuator from an MCAP bag.

    Parameters
    ----------
    path : str or Path
    namespace : str, optional
        Which actuator, when the bag holds several ``…/state`` topics (e.g. ``/dea1``).

    Raises
    ------
    BagError
        If the file cannot be read as MCAP, has no usable state topic, or has several
        and `namespace` does not choose one.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = Path(path)
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise BagError(f"cannot open bag {str(path)!r}: {exc.strerror}") from None
    with f:
        try:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
        except (McapError, struct.error, ValueError, EOFError) as exc:
            raise BagError(f"{str(path)!r} is not a readable MCAP file: {exc}") from None
        if summary is None:
            raise BagError(f"{str(path)!r} has no MCAP summary; it may be truncated "
                           "(re-record it, or run `mcap recover`)")
        schemas = summary.schemas
        by_topic = {ch.topic: (schemas[ch.schema_id].name if ch.schema_id in schemas else "")
                    for ch in summary.channels.values()}
        states = {t: _namespace_of(t, "state") for t, ty in by_topic.items()
                  if _namespace_of(t, "state") is not None and ty == "sensor_msgs/msg/JointState"}
        if not states:
            found = ", ".join(f"{t} ({ty})" for t, ty in sorted(by_topic.items())) or "none"
            raise BagError(f"{str(path)!r} has no sensor_msgs/msg/JointState topic named "
                           f"`state` or `NS/state`; its topics: {found}")
        if namespace is not None:
            ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
            chosen = [t for t, n in states.items() if n.rstrip("/") == ns]
            if not chosen:
                raise BagError(f"`namespace` {namespace!r} matches none of the state topics "
                               f"{sorted(states)}")
        elif len(states) > 1:
            raise BagError(f"{str(path)!r} holds several state topics {sorted(states)}; choose one "
                           "with --namespace")
        else:
            chosen = list(states)
        state_topic = chosen[0]
        ns = states[state_topic]
        cmd_topic = f"{ns}/voltage_cmd"
        if by_topic.get(cmd_topic) != "std_msgs/msg/Float64":
            cmd_topic = None
        applied_topic = f"{ns}/applied_input"
        if by_topic.get(applied_topic) != "std_msgs/msg/Float64MultiArray":
            applied_topic = None
        epoch_ns = dt_ns = None
        if applied_topic:
            try:
                for md in reader.iter_metadata():
                    if md.name == "dea_twin" and "epoch_ns" in md.metadata and "dt_ns" in md.metadata:
                        epoch_ns, dt_ns = int(md.metadata["epoch_ns"]), int(md.metadata["dt_ns"])
            except (McapError, ValueError, KeyError, struct.error):
                epoch_ns = dt_ns = None
            if epoch_ns is None or not dt_ns or dt_ns <= 0:
                applied_topic = None
        diag_topic = next((t for t in (f"{ns}/diagnostics", "/diagnostics", "diagnostics")
                           if by_topic.get(t) == "diagnostic_msgs/msg/DiagnosticArray"), None)

        raw, logs, state_schema = [], [], None
        cmd_log, cmd_u = [], []
        diag_raw = []
        decoder = DecoderFactory()
        dec_cache = {}
        applied = []
        wanted = [t for t in (state_topic, cmd_topic, diag_topic, applied_topic) if t]
        try:
            for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=False):
                topic = channel.topic
                if topic == state_topic:
                    raw.append(message.data)
                    logs.append(message.log_time)
                    state_schema = schema
                elif topic == cmd_topic:
                    data = message.data
                    if len(data) >= 12 and data[0:2] == b"\x00\x01":
                        (u,) = struct.unpack_from("<d", data, 4)  # float64 at payload offset 0
                    else:
                        fn = dec_cache.get(schema.id) or decoder.decoder_for("cdr", schema)
                        dec_cache[schema.id] = fn
                        u = float(fn(data).data)
                    cmd_log.append(message.log_time)
                    cmd_u.append(u)
                elif topic == applied_topic:
                    fn = dec_cache.get(schema.id) or decoder.decoder_for("cdr", schema)
                    dec_cache[schema.id] = fn
                    vals = list(fn(message.data).data)
                    if len(vals) >= 2 and math.isfinite(vals[0]):
                        applied.append((int(vals[0]), float(vals[1])))
                else:
                    fn = dec_cache.get(schema.id) or decoder.decoder_for("cdr", schema)
                    dec_cache[schema.id] = fn
                    diag_raw.append((message.log_time, fn(message.data)))
        except (McapError, struct.error, EOFError) as exc:
            if not raw:
                raise BagError(f"cannot read messages from {str(path)!r}: {exc}") from None
            # a truncated tail: keep what was read

    if not raw:
        raise BagError(f"the state topic {state_topic!r} in {str(path)!r} has no messages")
    stamp_ns, y, stresses = _states(raw, state_schema, decoder)
    order = np.argsort(stamp_ns, kind="stable")
    stamp_ns, y = stamp_ns[order], y[order]
    log_ns = np.array(logs, dtype=np.int64)[order]
    stresses = None if stresses is None else stresses[order]
    if applied_topic and applied:
        origin = epoch_ns
    else:
        applied_topic = None
        origin = int(stamp_ns[0]) if stamp_ns[0] > WALL_CLOCK_S * 1e9 else 0
    t_s = (stamp_ns - origin) / 1e9

    def to_sim(log_times) -> np.ndarray:
        lt = np.asarray(log_times, dtype=np.int64)
        if lt.size == 0:
            return np.empty(0)
        # piecewise-linear map of log time -> stamp through the state messages; beyond them,
        # constant offset
        xs = (log_ns - log_ns[0]).astype(float)
        ys_ = (stamp_ns - origin).astype(float)
        x = (lt - log_ns[0]).astype(float)
        if np.all(np.diff(xs) >= 0) and xs[-1] > xs[0]:
            out = np.interp(x, xs, ys_)
            out = np.where(x < xs[0], ys_[0] + (x - xs[0]), out)
            out = np.where(x > xs[-1], ys_[-1] + (x - xs[-1]), out)
        else:
            out = x + float(np.median(ys_ - xs))
        return out / 1e9

    cmd_t = to_sim(cmd_log)
    cmd_v = np.array(cmd_u, dtype=float)
    if cmd_t.size:
        o = np.argsort(cmd_t, kind="stable")
        cmd_t, cmd_v = cmd_t[o], cmd_v[o]
    if applied_topic:
        steps = np.array([a[0] for a in applied], dtype=np.int64)
        volts = np.array([a[1] for a in applied], dtype=float)
        o = np.argsort(steps, kind="stable")
        steps, volts = steps[o], volts[o]
        k = (stamp_ns - epoch_ns + dt_ns // 2) // dt_ns  # step index of each state
        i = np.searchsorted(steps, k, side="right") - 1
        u_V = np.where(i >= 0, volts[np.clip(i, 0, None)], 0.0)
    elif cmd_t.size:
        i = np.searchsorted(cmd_t, t_s, side="right") - 1
        u_V = np.where(i >= 0, cmd_v[np.clip(i, 0, None)], 0.0)
    else:
        u_V = np.zeros(t_s.size)

    diags = []
    if diag_raw:
        dts = to_sim([lt for lt, _ in diag_raw])
        for t_d, (_, msg) in zip(dts, diag_raw):
            statuses = list(getattr(msg, "status", []) or [])
            if not statuses:
                continue
            levels = [s.level if isinstance(s.level, int) else int.from_bytes(bytes(s.level), "little")
                      for s in statuses]
            values = {}
            for s in statuses:
                for kv in s.values:
                    values[str(kv.key)] = str(kv.value)
            text = "; ".join(f"{s.name}: {s.message}" if s.name else str(s.message) for s in statuses)
            diags.append(Diagnostic(float(t_d), int(max(levels)), text, _rtf_of(values), values))
    return BagData(ns, t_s, stamp_ns, u_V, y, stresses, cmd_t, cmd_v, diags, origin,
                   {"state": state_topic, "voltage_cmd": cmd_topic, "diagnostics": diag_topic,
                    "applied_input": applied_topic})


def _states(raw: list[bytes], schema, decoder):
    """stamp_ns (n,), y (n, 5) and effort (n, 4) or None from the state payloads."""
    bulk = None
    try:
        bulk = _bulk_joint_states(raw)
    except (struct.error, ValueError, UnicodeDecodeError):
        bulk = None
    if bulk is not None:
        stamp_ns, names, pos, vel, eff = bulk
        idx = _order(names, pos.shape[1])
        if idx is not None and vel.shape[1] == pos.shape[1]:
            p4, v4 = pos[:, idx], vel[:, idx]
            y = np.column_stack([p4[:, 0], v4[:, 0], p4[:, 1], p4[:, 2], p4[:, 3]])
            eff4 = eff[:, _order(names, eff.shape[1])] if eff.shape[1] == pos.shape[1] else None
            return stamp_ns, y, eff4
    fn = decoder.decoder_for("cdr", schema)
    stamps, ys, effs = [], [], []
    for data in raw:
        try:
            parsed = _parse_joint_state(data)
        except (struct.error, ValueError, UnicodeDecodeError):
            parsed = None
        if parsed is None:
            parsed = _decoded_joint_state(fn(data))
        stamp, names, pos, vel, eff = parsed
        p4, v4 = _pick(names, pos, 4), _pick(names, vel, 4)
        stamps.append(stamp)
        ys.append((p4[0], v4[0], p4[1], p4[2], p4[3]))
        effs.append(_pick(names, eff, 4) if eff.size else None)
    stresses = None
    if any(e is not None for e in effs):
        stresses = np.array([e if e is not None else [math.nan] * 4 for e in effs], dtype=float)
    return np.array(stamps, dtype=np.int64), np.array(ys, dtype=float), stresses


def frame_times(t_s: np.ndarray, frame_rate_hz: float, max_frames: int) -> np.ndarray:
    """Indices of the samples that get a 2-D frame: about `frame_rate_hz` per simulated second."""
    n = t_s.size
    if n == 0:
        return np.empty(0, dtype=np.int64)
    span = float(t_s[-1] - t_s[0])
    k = max(1, min(int(max_frames), int(math.ceil(span * frame_rate_hz)) + 1))
    edges = t_s[0] + np.arange(1, k + 1) * (span / k if k > 0 and span > 0 else 0.0)
    idx = np.searchsorted(t_s, edges, side="right") - 1
    idx = np.unique(np.clip(idx, 0, n - 1))
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def log_bag(writer, data: BagData, *, period: PeriodEstimate | None | str = "auto",
            trail_s: float = 2.0, max_points: int = 500, frame_rate_hz: float = 30.0,
            max_frames: int = 20_000) -> dict:
    """Log a bag's arrays through a :class:`~dea_twin.viz.writer.ViewWriter`, in columns.

    Parameters
    ----------
    writer : ViewWriter
    data : BagData
    period : PeriodEstimate, None or "auto"
        The excitation period; ``"auto"`` detects it from the held voltage, ``None``
        finds cycle starts online as the live sink does.
    trail_s, max_points : as for :class:`~dea_twin.viz.cycles.ViewState`
    frame_rate_hz : float
        2-D frames per simulated second (time series keep every row).
    max_frames : int
        Cap on the number of frames (a long bag gets fewer per second).

    Returns
    -------
    dict
        ``rows``, ``frames``, ``cycles``, ``strobe_points``, ``period_s``, ``diagnostics``.
    """
    if period == "auto":
        period = detect_period(data.t_s, data.u_V)
    writer.log_styles()
    writer.log_series(data.t_s, data.u_V, data.y, data.stresses)
    views = ViewState(period, trail_s=trail_s, max_points=max_points,
                      max_rows=max(200_000, 2 * max_points))
    frames, bounds = [], []
    idx = frame_times(data.t_s, frame_rate_hz, max_frames)
    lo = 0
    t, u, lam, dlam = data.t_s, data.u_V, data.y[:, 0], data.y[:, 1]
    for hi in (idx + 1).tolist():
        bounds += views.push(t[lo:hi], u[lo:hi], lam[lo:hi], dlam[lo:hi])
        frames.append(views.frame())
        lo = hi
    writer.log_boundaries(bounds)
    writer.log_frames(frames)
    writer.log_diagnostics(data.diagnostics)
    return {"rows": int(t.size), "frames": len(frames), "cycles": len(bounds),
            "strobe_points": sum(1 for b in bounds if b.periodic),
            "period_s": views.period_s, "diagnostics": len(data.diagnostics)}


def bag_to_rrd(bag, out=None, *, namespace: str | None = None, period="auto", **kwargs) -> tuple[Path, dict]:
    """Save the views of a bag to an ``.rrd`` file (default: beside the bag, BAG.rrd).

    For callers such as ``dea-twin demo``; the keywords are those of :func:`log_bag`.

    Returns
    -------
    (Path, dict)
        The file written and the summary of :func:`log_bag`.

    Raises
    ------
    BagError
        If the bag cannot be read, or the file cannot be written.
    """
    from .layout import EntityPaths, default_blueprint
    from .sink import SinkOptions, open_recording
    from .writer import ViewWriter

    bag = Path(bag)
    out = bag.with_suffix(".rrd") if out is None else Path(out)
    if out.resolve() == bag.resolve():
        raise BagError(f"the .rrd path {str(out)!r} would overwrite the bag")
    data = read_bag(bag, namespace=namespace)
    paths = EntityPaths(data.namespace or "/dea")
    problems: list[str] = []
    opened = open_recording(SinkOptions(save_path=out), report=problems.append,
                            blueprint=default_blueprint(paths, with_stresses=data.stresses is not None))
    if opened.rec is None:
        raise BagError("; ".join(problems) or f"cannot write {str(out)!r}")
    try:
        info = log_bag(ViewWriter(opened.rec, paths), data, period=period, **kwargs)
        opened.rec.flush(timeout_sec=30.0)
    finally:
        opened.rec.disconnect()
    return out, info
