"""The twin's Rerun views from a recorded MCAP bag (no rclpy).

Topics used (a namespace prefix such as ``/dea1`` is allowed):

* ``NS/state`` — sensor_msgs/msg/JointState, names ``stretch, xi_1, xi_2, xi_3``:
  position = [λ, ξ1, ξ2, ξ3], velocity = [dλ/dt, dξ1/dt, …], effort = stresses (Pa),
  ``header.stamp`` = the time the state is valid. Required.
* ``NS/voltage_cmd`` — std_msgs/msg/Float64 (V). Optional; U at a state is the last
  command received before it (zero-order hold), 0 V before the first.
* ``/diagnostics`` or ``NS/diagnostics`` — diagnostic_msgs/msg/DiagnosticArray. Optional.
* the applied input — std_msgs/msg/Float64MultiArray rows ``[step, voltage_V, cause]``,
  the voltage the integrator held from step k on (see :mod:`dea_twin.bag.contract`):
  the topic named in the ``dea_twin`` metadata record (``topics``), or
  ``NS/applied_input``, with that record's ``epoch_ns`` and ``dt_ns``. Optional; when
  present it gives U exactly and ``sim_time = (stamp − epoch_ns)``, and
  ``voltage_cmd`` is not needed for U.

Time: ``sim_time`` is the state's header stamp. Commands and diagnostics are put on
the same clock through their MCAP log times (mapped onto the stamps of the state
messages logged around them), so the recorder's clock does not matter. Stamps that
look like wall-clock time (more than 10⁶ s) are taken relative to the first state.

Reading goes through the project's bag loader (:func:`dea_twin.bag.load.scan_bag`: the
scan, the metadata record, the applied inputs), so a bag cut short (a kill, a full
disk) shows what was written up to its last complete chunk, with a note, as
``replay`` does; messages are decoded by
:mod:`dea_twin.bag.cdr` and :mod:`dea_twin.bag.contract` (JointState messages with one
layout all at once, :func:`dea_twin.bag.cdr.decode_joint_states_bulk`). Names and the
state ↔ array mapping come from the output contract, :mod:`dea_twin.runtime.layout`;
every output topic of that contract found as ``NS/<topic>`` is read too
(:attr:`BagData.outputs`) and drawn as ``ROOT/series/<name>``.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cycles import PeriodEstimate, ViewState, detect_period
from ..bag.cdr import decode_joint_states_bulk
from ..bag.load import BagScan, scan_bag
from ..runtime.layout import JOINT_NAMES, held_voltages, output_topics, y_from_arrays
from .writer import Diagnostic

__all__ = ["BagData", "BagError", "read_bag", "read_bank", "log_bag", "bag_to_rrd", "STATE_NAMES",
           "drive_period"]

#: JointState names of the state topic, in the order of its arrays (the output contract's).
STATE_NAMES = JOINT_NAMES
#: Stamps above this many seconds are read as wall-clock time.
WALL_CLOCK_S = 1e6
_RTF_KEYS = {"real_time_factor", "realtimefactor", "rtf", "real-time factor", "real_time"}
_STATE_TYPE = "sensor_msgs/msg/JointState"
_FLOAT64 = "std_msgs/msg/Float64"
_MULTI = "std_msgs/msg/Float64MultiArray"
_DIAG = "diagnostic_msgs/msg/DiagnosticArray"
_TYPES = frozenset((_STATE_TYPE, _FLOAT64, _MULTI, _DIAG))
RECOVER_HINT = "`dea-twin bag recover IN OUT` rewrites the readable part into a complete bag"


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
    input_t_s, input_u_V : ndarray
        The recorded drive: the applied-input changes (each value holds from its time
        on), else the voltage commands; what the period is detected from.
    drive_spec : str or None
        The waveform spec of the drive when the bag records it (metadata).
    complete : bool
        False when the bag is cut short (the arrays hold its readable part).
    notes : list of str
        What the reader had to say (e.g. that the bag is cut short).
    actuator : str or None
        For a bank bag, the actuator whose arrays these are (None for a single twin).
    actuators : tuple of str
        For a bank bag, all the actuators' names in the bank's order (() for a single twin).
    bank_stretch : ndarray, shape (n, N), or None
        For a bank bag, λ of every actuator at each state time (columns in
        `actuators` order), for the summary view.
    outputs : ndarray, shape (n, k), or None
        The channels of the output topics of :mod:`dea_twin.runtime.layout` (in
        ``output_topics`` order) at each state time, NaN where the bag has no value;
        None when the bag has none of those topics.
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
    input_t_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    input_u_V: np.ndarray = field(default_factory=lambda: np.empty(0))
    drive_spec: str | None = None
    complete: bool = True
    notes: list[str] = field(default_factory=list)
    actuator: str | None = None
    actuators: tuple = ()
    bank_stretch: np.ndarray | None = None
    outputs: np.ndarray | None = None


# --- JointState: decoded by the project's CDR codec (bulk for a constant layout) ------------
_ORDER_CACHE: dict[tuple, list[int] | None] = {}


def _order(names: list[str], size: int) -> list[int] | None:
    """Indices that put a JointState array in STATE_NAMES order (None: by position)."""
    key = (tuple(names), size)
    if key not in _ORDER_CACHE:
        ok = names and len(names) == size and all(n in names for n in STATE_NAMES)
        _ORDER_CACHE[key] = [names.index(n) for n in STATE_NAMES] if ok else None
    return _ORDER_CACHE[key]


def _pick(names: list[str], arr, fallback_len: int) -> list[float]:
    """Values of `arr` in STATE_NAMES order (by name when the names are given), NaN-padded."""
    vals = list(arr)
    if not vals:
        return [math.nan] * fallback_len
    idx = _order(names, len(vals))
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


# --- a bank: one state topic holding N actuators ---------------------------------------------
_BANK_SHOWN = 20


def _bank_names(listed: list[str] | None, first: bytes) -> list[str] | None:
    """The actuators of a bank bag, in order: `listed` (the ``dea_twin`` record's
    ``actuators``) when every ``<name>/stretch`` is a joint of the first state message, else
    the ``<name>`` of its ``<name>/stretch`` joints; None for a single twin (joints
    ``stretch, xi_1..3``)."""
    from ..bag.cdr import CdrError, decode_joint_state
    try:
        joints = list(decode_joint_state(first).name)
    except (CdrError, struct.error, ValueError, UnicodeDecodeError):
        joints = []
    have = set(joints)
    if listed and all(f"{n}/stretch" in have for n in listed):
        return listed
    derived = [j[:-len("/stretch")] for j in joints if j.endswith("/stretch") and len(j) > 8]
    return derived or None


def _select_actuator(names: list[str], actuator: str | None, topic: str) -> int:
    """The index of `actuator` in the bank (the first when None), or a BagError naming them."""
    if actuator is None:
        return 0
    if actuator in names:
        return names.index(actuator)
    import difflib
    close = difflib.get_close_matches(actuator, names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    shown = ", ".join(names[:_BANK_SHOWN])
    if len(names) > _BANK_SHOWN:
        shown += f", … ({len(names)} in all)"
    raise BagError(f"`--actuator` {actuator!r} is not an actuator of the bank on {topic!r}{hint}; "
                   f"its actuators: {shown}")


def _bank_states(raw: list[bytes], names: list[str], sel: int):
    """As :func:`_states` for actuator `sel` of a bank, plus λ of all (n, N).

    With one layout throughout (the node's case) the columns are picked from the bulk
    arrays with numpy index arrays, so the values are the recorded float64s bit for bit;
    otherwise each message is decoded and its entries looked up by joint name (NaN where
    a joint is missing).
    """
    from ..bag.cdr import CdrError, decode_joint_state
    joints = [f"{names[sel]}/{j}" for j in STATE_NAMES]
    stretch = [f"{n}/stretch" for n in names]
    bulk = decode_joint_states_bulk(raw)
    if bulk is not None:
        stamp_ns, jn, pos, vel, eff = bulk
        index = {n: i for i, n in enumerate(jn)}
        width = len(jn)
        if (pos.shape[1] == width and vel.shape[1] == width
                and all(j in index for j in joints) and all(j in index for j in stretch)):
            idx = np.array([index[j] for j in joints])
            p4, v4 = pos[:, idx], vel[:, idx]
            y = y_from_arrays(p4, v4)
            eff4 = eff[:, idx] if eff.shape[1] == width else None
            lam = pos[:, np.array([index[j] for j in stretch])]
            return stamp_ns, y, eff4, np.arange(len(raw)), lam
    stamps, ys, effs, lams, good = [], [], [], [], []
    nan = math.nan
    for i, data in enumerate(raw):
        try:
            m = decode_joint_state(data)
        except (CdrError, struct.error, ValueError, UnicodeDecodeError):
            continue
        index = {n: k for k, n in enumerate(m.name)}

        def get(arr, j):
            k = index.get(j)
            return float(arr[k]) if k is not None and k < len(arr) else nan
        p4 = [get(m.position, j) for j in joints]
        v4 = [get(m.velocity, j) for j in joints]
        stamps.append(m.stamp_ns)
        ys.append(y_from_arrays(p4, v4)[0])
        effs.append([get(m.effort, j) for j in joints] if len(m.effort) else None)
        lams.append([get(m.position, j) for j in stretch])
        good.append(i)
    stresses = None
    if any(e is not None for e in effs):
        stresses = np.array([e if e is not None else [nan] * 4 for e in effs], dtype=float)
    return (np.array(stamps, dtype=np.int64), np.array(ys, dtype=float).reshape(-1, 5), stresses,
            np.array(good, dtype=np.int64), np.array(lams, dtype=float).reshape(-1, len(names)))


def _commands_matrix(cache: dict, topic: str, items, n: int):
    """(log times, volts (m, n)) of the ``commands`` messages with n values (decoded once)."""
    from ..bag import cdr
    key = ("commands", topic, n)
    if key not in cache:
        logs, rows = [], []
        for lt, data in items:
            try:
                _, _, vals = cdr.decode_float64_multi_array(data)
            except (cdr.CdrError, struct.error, ValueError, UnicodeDecodeError):
                continue
            if len(vals) == n:
                logs.append(lt)
                rows.append(vals)
        cache[key] = (logs, np.array(rows, dtype=float).reshape(-1, n))
    return cache[key]


def _bank_commands(msgs: dict, cache: dict, by_topic: dict, named: dict, ns: str,
                   names: list[str], sel: int):
    """The voltages commanded to actuator `sel`: entry `sel` of each ``commands`` message (N
    values) and its own ``<name>/voltage_cmd``, by log time. Returns (what, log times, volts)."""
    from ..bag import cdr
    name, n = names[sel], len(names)
    got: list[tuple[int, float]] = []
    used = []
    multi = named.get("commands") if by_topic.get(named.get("commands")) == _MULTI else None
    multi = multi or (f"{ns}/commands" if by_topic.get(f"{ns}/commands") == _MULTI else None)
    if multi:
        logs, volts = _commands_matrix(cache, multi, msgs.get(multi, []), n)
        got += list(zip(logs, volts[:, sel].tolist()))
        used.append(f"{multi}[{sel}]")
    own = named.get(f"{name}/voltage_cmd")
    own = own if by_topic.get(own) == _FLOAT64 else f"{ns}/{name}/voltage_cmd"
    if by_topic.get(own) == _FLOAT64:
        for lt, data in msgs.get(own, []):
            try:
                got.append((lt, cdr.decode_float64(data)))
            except (cdr.CdrError, struct.error, ValueError):
                continue
        used.append(own)
    got.sort(key=lambda r: r[0])
    return (" + ".join(used) or None, [g[0] for g in got], [g[1] for g in got])


def read_bag(path, *, namespace: str | None = None, actuator: str | None = None) -> BagData:
    """Read the state, voltage and diagnostics of one actuator from an MCAP bag.

    A bag cut short is read up to its last complete chunk; ``complete`` is then
    False and ``notes`` says where it stopped.

    Parameters
    ----------
    path : str or Path
    namespace : str, optional
        Which actuator, when the bag holds several ``…/state`` topics (e.g. ``/dea1``).
    actuator : str, optional
        Which actuator of a bank bag (one ``state`` topic with joints ``<name>/stretch``,
        ``<name>/xi_1..3`` per actuator); default the first. Its columns of the state
        messages, its own applied-input rows (U), its commands and its diagnostics (with
        the engine's) make the :class:`BagData`, as for a single twin; ``bank_stretch``
        holds every actuator's λ. An error for a single-twin bag or an unknown name.

    Raises
    ------
    BagError
        If the file cannot be read as MCAP, has no usable state topic (or no state
        message before it is cut short), or has several and `namespace` does not
        choose one, or `actuator` is given for a single-twin bag or names no actuator of
        the bank. The message is one line, with the ``bag recover`` hint for a bag cut
        short.
    """
    path = Path(path)
    return _read(path, scan_bag(path, types=_TYPES, error=BagError), namespace, actuator)


def read_bank(path, *, namespace: str | None = None, actuator: str | None = None) -> list[BagData]:
    """:func:`read_bag` for every actuator of a bank bag, in the bank's order, from one scan
    of the file (a list of one for a single-twin bag).

    `actuator`, when given, is checked as by :func:`read_bag` (a BagError for a
    single-twin bag or a name not in the bank)."""
    path = Path(path)
    scanned = scan_bag(path, types=_TYPES, error=BagError)
    first = _read(path, scanned, namespace, actuator)
    if not first.actuators:
        return [first]
    return [first if name == first.actuator else _read(path, scanned, namespace, name)
            for name in first.actuators]


def _read(path: Path, bag: BagScan, namespace: str | None, actuator: str | None) -> BagData:
    """:func:`read_bag` from one scan of the bag (messages of the types read here)."""
    from ..bag import cdr

    res, msgs, cache, by_topic, cut = bag.scan, bag.messages, bag.cache, bag.types, bag.cut
    states = {t: _namespace_of(t, "state") for t, ty in by_topic.items()
              if _namespace_of(t, "state") is not None and ty == _STATE_TYPE}
    if not states:
        if cut:
            raise BagError(f"{cut} and holds no state message before that point: nothing to show "
                           f"({RECOVER_HINT})")
        found = ", ".join(f"{t} ({ty})" for t, ty in sorted(by_topic.items())) or "none"
        raise BagError(f"{str(path)!r} has no {_STATE_TYPE} topic named `state` or `NS/state`; "
                       f"its topics: {found}")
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
    named = bag.topics
    recorded_for_ns = named.get("state") == state_topic
    cmd_topic = named.get("command") if recorded_for_ns else None
    if by_topic.get(cmd_topic) != _FLOAT64:
        cmd_topic = f"{ns}/voltage_cmd"
        if by_topic.get(cmd_topic) != _FLOAT64:
            cmd_topic = None
    applied_topic = named.get("applied_input") if recorded_for_ns else None
    if by_topic.get(applied_topic) != _MULTI:
        applied_topic = f"{ns}/applied_input"
        if by_topic.get(applied_topic) != _MULTI:
            applied_topic = None
    epoch_ns, dt_ns = bag.clock() or (None, None)
    if epoch_ns is None:
        applied_topic = None
    diag_topic = next((t for t in (f"{ns}/diagnostics", "/diagnostics", "diagnostics")
                       if by_topic.get(t) == _DIAG), None)

    state_msgs = msgs.get(state_topic, [])
    if not state_msgs:
        if cut:
            raise BagError(f"{cut} and holds no message on {state_topic!r} before that point: "
                           f"nothing to show ({RECOVER_HINT})")
        raise BagError(f"the state topic {state_topic!r} in {str(path)!r} has no messages")
    raw = [d for _, d in state_msgs]
    logs = [lt for lt, _ in state_msgs]
    notes = []
    if cut:
        notes.append(f"{cut}; showing the {len(raw)} states read before that point ({RECOVER_HINT})")
    bank_names = _bank_names(bag.actuators() if recorded_for_ns else None, raw[0])
    sel = bank_stretch = None
    if bank_names:
        sel = _select_actuator(bank_names, actuator, state_topic)
        stamp_ns, y, stresses, good, bank_stretch = _bank_states(raw, bank_names, sel)
    elif actuator is not None:
        raise BagError(f"`--actuator` {actuator!r}: {str(path)!r} holds a single twin on "
                       f"{state_topic!r} (joints {', '.join(STATE_NAMES)}), not a bank; "
                       "leave --actuator out")
    else:
        stamp_ns, y, stresses, good = _states(raw)
    if good.size < len(raw):
        notes.append(f"{len(raw) - good.size} of {len(raw)} state messages could not be decoded "
                     "and were left out")
    if stamp_ns.size == 0:
        raise BagError(f"none of the {len(raw)} messages on {state_topic!r} in {str(path)!r} "
                       "decodes as a sensor_msgs/msg/JointState")
    order = np.argsort(stamp_ns, kind="stable")
    stamp_ns, y = stamp_ns[order], y[order]
    log_ns = np.array(logs, dtype=np.int64)[good][order]
    stresses = None if stresses is None else stresses[order]
    bank_stretch = None if bank_stretch is None else bank_stretch[order]
    if bank_names:
        cmd_what, cmd_log, cmd_u = _bank_commands(
            msgs, cache, by_topic, named if recorded_for_ns else {}, ns, bank_names, sel)

    else:
        cmd_log, cmd_u = [], []
        for lt, data in msgs.get(cmd_topic, []) if cmd_topic else []:
            try:
                cmd_u.append(cdr.decode_float64(data))
                cmd_log.append(lt)
            except (cdr.CdrError, struct.error, ValueError):
                continue
    applied = bag.applied_rows(applied_topic, sel) if applied_topic else []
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
        u_V = held_voltages(steps, volts, k)
        input_t, input_u = steps * dt_ns / 1e9, volts
    elif cmd_t.size:
        i = np.searchsorted(cmd_t, t_s, side="right") - 1
        u_V = np.where(i >= 0, cmd_v[np.clip(i, 0, None)], 0.0)
        input_t, input_u = cmd_t, cmd_v
    else:
        u_V = np.zeros(t_s.size)
        input_t, input_u = np.empty(0), np.empty(0)

    outputs, out_topics = _outputs(msgs, by_topic, named if recorded_for_ns else {}, ns, stamp_ns,
                                   bank_names[sel] if bank_names else None)
    diags = []
    if diag_topic and msgs.get(diag_topic):
        others = frozenset(bank_names) - {bank_names[sel]} if bank_names else frozenset()
        diags = _diagnostics(res, diag_topic, msgs[diag_topic], to_sim, skip=others)
    return BagData(ns, t_s, stamp_ns, u_V, y, stresses, cmd_t, cmd_v, diags, origin,
                   {"state": state_topic,
                    "voltage_cmd": cmd_what if bank_names else cmd_topic,
                    "diagnostics": diag_topic, "applied_input": applied_topic, **out_topics},
                   input_t_s=np.asarray(input_t, float), input_u_V=np.asarray(input_u, float),
                   drive_spec=bag.drive_spec(), complete=res.complete, notes=notes,
                   actuator=bank_names[sel] if bank_names else None,
                   actuators=tuple(bank_names or ()), bank_stretch=bank_stretch, outputs=outputs)


def _outputs(msgs: dict, by_topic: dict, named: dict, ns: str, stamp_ns: np.ndarray,
             actuator: str | None):
    """The output-topic channels at the state stamps: (n, k) values or None, and the topics."""
    from ..bag.cdr import CdrError, decode_joint_state
    topics = output_topics()
    if not topics:
        return None, {}
    at = {int(s): i for i, s in enumerate(stamp_ns.tolist())}
    cols = [c for cs in topics.values() for c in cs]
    out = np.full((stamp_ns.size, len(cols)), np.nan)
    used = {}
    j0 = 0
    for role, chans in topics.items():
        topic = named.get(role)
        if by_topic.get(topic) != _STATE_TYPE:
            topic = f"{ns}/{role}"
        if by_topic.get(topic) == _STATE_TYPE and msgs.get(topic):
            used[role] = topic
            want = [c.name if actuator is None else f"{actuator}/{c.name}" for c in chans]
            for _, data in msgs[topic]:
                try:
                    m = decode_joint_state(data)
                except (CdrError, struct.error, ValueError, UnicodeDecodeError):
                    continue
                i = at.get(int(m.stamp_ns))
                if i is None:
                    continue
                index = {n: k for k, n in enumerate(m.name)}
                for j, w in enumerate(want):
                    k = index.get(w)
                    if k is not None and k < len(m.position):
                        out[i, j0 + j] = m.position[k]
        j0 += len(chans)
    return (out if used else None), used


def _diagnostics(res, topic: str, items, to_sim, skip=frozenset()) -> list[Diagnostic]:
    """DiagnosticArray messages, decoded by ``mcap_ros2`` from the schema in the bag.

    Statuses named ``…: <name>`` with a name in `skip` (the other actuators of a bank)
    are left out."""
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory
    ch = res.topic(topic)
    try:
        fn = DecoderFactory().decoder_for(ch.message_encoding or "cdr", Schema(
            id=ch.id, name=ch.type_name, encoding=ch.schema_encoding or "ros2msg",
            data=ch.schema_text.encode()))
    except Exception:  # noqa: BLE001 - a broken schema: no diagnostics, not an error
        return []
    if fn is None:
        return []
    decoded = []
    for lt, data in items:
        try:
            decoded.append((lt, fn(data)))
        except Exception:  # noqa: BLE001 - skip a damaged message
            continue
    out = []
    dts = to_sim([lt for lt, _ in decoded])
    for t_d, (_, msg) in zip(dts, decoded):
        statuses = list(getattr(msg, "status", []) or [])
        if skip:
            statuses = [s for s in statuses if str(s.name).rsplit(": ", 1)[-1] not in skip]
        if not statuses:
            continue
        levels = [s.level if isinstance(s.level, int) else int.from_bytes(bytes(s.level), "little")
                  for s in statuses]
        values = {}
        for s in statuses:
            for kv in s.values:
                values[str(kv.key)] = str(kv.value)
        text = "; ".join(f"{s.name}: {s.message}" if s.name else str(s.message) for s in statuses)
        out.append(Diagnostic(float(t_d), int(max(levels)), text, _rtf_of(values), values))
    return out


def _states(raw: list[bytes]):
    """stamp_ns (n,), y (n, 5), effort (n, 4) or None, and the indices of the messages decoded."""
    from ..bag.cdr import CdrError, decode_joint_state
    bulk = decode_joint_states_bulk(raw)
    if bulk is not None:
        stamp_ns, names, pos, vel, eff = bulk
        idx = _order(names, pos.shape[1])
        if idx is not None and vel.shape[1] == pos.shape[1]:
            p4, v4 = pos[:, idx], vel[:, idx]
            y = y_from_arrays(p4, v4)
            eff4 = eff[:, _order(names, eff.shape[1])] if eff.shape[1] == pos.shape[1] else None
            return stamp_ns, y, eff4, np.arange(len(raw))
    stamps, ys, effs, good = [], [], [], []
    for i, data in enumerate(raw):
        try:
            m = decode_joint_state(data)
        except (CdrError, struct.error, ValueError, UnicodeDecodeError):
            continue
        names = list(m.name)
        p4, v4 = _pick(names, m.position, 4), _pick(names, m.velocity, 4)
        stamps.append(m.stamp_ns)
        ys.append(y_from_arrays(p4, v4)[0])
        effs.append(_pick(names, m.effort, 4) if m.effort else None)
        good.append(i)
    stresses = None
    if any(e is not None for e in effs):
        stresses = np.array([e if e is not None else [math.nan] * 4 for e in effs], dtype=float)
    return (np.array(stamps, dtype=np.int64), np.array(ys, dtype=float).reshape(-1, 5), stresses,
            np.array(good, dtype=np.int64))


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


def drive_period(data: BagData) -> PeriodEstimate | None:
    """The period of the bag's drive: from its recorded waveform spec, else detected.

    A recorded spec (see :meth:`dea_twin.bag.load.BagScan.drive_spec`) with a period gives cycle starts from the
    first change of the recorded input on. Otherwise the period is detected
    (:func:`~dea_twin.viz.cycles.detect_period`) from the recorded input (the
    applied-input changes or the voltage commands), and from the held voltage at the
    states when that finds none.
    """
    t_in, u_in = data.input_t_s, data.input_u_V
    if data.drive_spec:
        try:
            from ..signals import parse_waveform
            T = parse_waveform(data.drive_spec).period_s
        except Exception:  # noqa: BLE001 - an unreadable spec: detect instead
            T = None
        if T and math.isfinite(T) and T > 0:
            changed = np.flatnonzero(np.diff(u_in) != 0) if u_in.size > 1 else np.empty(0, int)
            t0 = float(t_in[changed[0] + 1]) if changed.size else float(data.t_s[0])
            t1 = float(t_in[changed[-1] + 1]) if changed.size else float(data.t_s[-1])
            return PeriodEstimate(float(T), t0, 0, t0, max(t0, t1))
    est = detect_period(t_in, u_in) if t_in.size >= 4 else None
    return est if est is not None else detect_period(data.t_s, data.u_V)


def _extent(*arrays) -> tuple | None:
    a = np.concatenate([np.asarray(x, float).reshape(-1, 2) for x in arrays])
    a = a[np.isfinite(a).all(axis=1)]
    if a.size == 0:
        return None
    return tuple(a.min(axis=0)), tuple(a.max(axis=0))


def log_bag(writer, data: BagData, *, period: PeriodEstimate | None | str = "auto",
            trail_s: float | None = None, max_points: int = 500, frame_rate_hz: float = 30.0,
            max_frames: int = 20_000) -> dict:
    """Log a bag's arrays through a :class:`~dea_twin.viz.writer.ViewWriter`, in columns.

    Parameters
    ----------
    writer : ViewWriter
    data : BagData
    period : PeriodEstimate, None or "auto"
        The excitation period; ``"auto"`` takes it from the drive (:func:`drive_period`),
        ``None`` finds cycle starts online as the live sink does.
    trail_s : float, optional
        Length of the phase-portrait trail (s); default one period of the drive (so the
        trail is a closed orbit), at least 2 s, and 2 s without a period.
    max_points : as for :class:`~dea_twin.viz.cycles.ViewState`
    frame_rate_hz : float
        2-D frames per simulated second (time series keep every row).
    max_frames : int
        Cap on the number of frames (a long bag gets fewer per second).

    Returns
    -------
    dict
        ``rows``, ``frames``, ``cycles``, ``strobe_points``, ``period_s``, ``diagnostics``.

    The hysteresis and stroboscopic views get one data box each for the whole
    recording (all the states, all the stroboscopic points); the phase portrait's box
    follows its trail (it changes only when the trail leaves it or fills under a
    quarter of it). All have axes and tick labels.
    """
    if period == "auto":
        period = drive_period(data)
    if trail_s is None:
        trail_s = max(2.0, period.period_s) if period is not None else 2.0
    writer.log_styles()
    writer.log_series(data.t_s, data.u_V, data.y, data.stresses, data.outputs)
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
    extents = {"hysteresis": _extent(np.column_stack([u, lam]))}
    strobe = [b.point[2:4] for b in bounds if b.periodic]
    if strobe:
        extents["poincare"] = _extent(np.array(strobe))
    writer.set_boxes({k: v for k, v in extents.items() if v is not None})
    writer.log_boundaries(bounds)
    writer.log_frames(frames)
    writer.log_diagnostics(data.diagnostics)
    return {"rows": int(t.size), "frames": len(frames), "cycles": len(bounds),
            "strobe_points": sum(1 for b in bounds if b.periodic),
            "period_s": views.period_s, "diagnostics": len(data.diagnostics)}


def bag_to_rrd(bag, out=None, *, namespace: str | None = None, period="auto",
               actuator: str | None = None, **kwargs) -> tuple[Path, dict]:
    """Save the views of a bag to an ``.rrd`` file (default: beside the bag, BAG.rrd).

    For callers such as ``dea-twin demo``; the keywords are those of :func:`log_bag`.
    A bank bag gets the views of `actuator` (default the first) and the summary of all
    stretches (:mod:`dea_twin.viz.bank`); the summary's figures are then in the returned
    dict's ``summary``.

    Returns
    -------
    (Path, dict)
        The file written and the summary of :func:`log_bag`.

    Raises
    ------
    BagError
        If the bag cannot be read, or the file cannot be written.
    """
    from .bank import log_summary, view_layout
    from .sink import SinkOptions, open_recording
    from .writer import ViewWriter

    bag = Path(bag)
    out = bag.with_suffix(".rrd") if out is None else Path(out)
    if out.resolve() == bag.resolve():
        raise BagError(f"the .rrd path {str(out)!r} would overwrite the bag")
    data = read_bag(bag, namespace=namespace, actuator=actuator)
    paths, summary_root, blueprint = view_layout(data)
    problems: list[str] = []
    opened = open_recording(SinkOptions(save_path=out), report=problems.append,
                            blueprint=blueprint)
    if opened.rec is None:
        raise BagError("; ".join(problems) or f"cannot write {str(out)!r}")
    try:
        info = log_bag(ViewWriter(opened.rec, paths), data, period=period, **kwargs)
        if summary_root:
            info["summary"] = log_summary(opened.rec, data, summary_root)
        opened.rec.flush(timeout_sec=30.0)
    finally:
        opened.rec.disconnect()
    return out, info
