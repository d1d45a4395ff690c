"""What a twin bag contains: topics, message layouts and the ``dea_twin`` metadata record.

This module is the single definition shared by the recorder (what the node
writes), the synthetic runs of the tests, and replay (what is read back). The
layouts are documented in ``msgs_doc/bag.md``.

Applied-input channel
    ``std_msgs/msg/Float64MultiArray``, the layout of the node's live
    ``~/applied_input`` topic: n rows ``[step, voltage_V, cause]`` in ``data``,
    ``layout.dim = [("change", n, 3n), ("step,voltage_V,cause", 3, 3)]`` (the
    recorder writes one row per message). ``step`` is the index k of
    the first step that uses ``voltage_V`` (an integer stored exactly as a
    float64, k < 2**53); ``voltage_V`` is the float64 the integrator used, bit
    for bit; ``cause`` says why: :data:`EVENT_START` (0, start of the
    recording: the state at step k is the start state of the metadata record),
    :data:`EVENT_COMMAND` (1, a command), :data:`EVENT_TIMEOUT` (2, the command
    timed out) or :data:`EVENT_RESET` (3, a reset: the state at step k is the
    initial state). The voltage holds for every step from k up to the next
    record's step; of several records at one step the last one holds.

State messages
    ``sensor_msgs/msg/JointState`` with the stamp ``epoch_ns + k·dt_ns``,
    names :data:`STATE_NAMES`, and the arrays given by :func:`state_arrays`
    (what the node publishes: the integrator's state and FSAL derivative at k,
    the stresses at the voltage held from k on).

Output topics
    One ``sensor_msgs/msg/JointState`` per output topic of
    :mod:`dea_twin.runtime.layout` (none today), with the stamp of the state message,
    one name per channel, the values in ``position`` (:func:`encode_outputs`).
"""
from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ..runtime.layout import (APPLIED_LABEL, APPLIED_ROWS_LABEL, BANK_APPLIED_LABEL, CAUSES,
                              JOINT_NAMES, applied_dims, bank_applied_dims, output_names,
                              state_arrays)
from . import cdr

__all__ = ["STATE_NAMES", "COMMAND_TOPIC", "STATE_TOPIC", "DIAGNOSTICS_TOPIC", "APPLIED_TOPIC",
           "CLOCK_TOPIC", "COMMAND_TYPE", "STATE_TYPE", "DIAGNOSTICS_TYPE", "APPLIED_TYPE",
           "CLOCK_TYPE", "EVENT_COMMAND", "EVENT_START", "EVENT_RESET",
           "EVENT_TIMEOUT", "CAUSES", "RESTARTS", "APPLIED_LABEL", "APPLIED_ROWS_LABEL",
           "encode_applied_rows", "encode_bank_applied_rows", "BANK_APPLIED_LABEL",
           "METADATA_NAME", "BankMember",
           "FORMAT_VERSION", "state_arrays", "encode_state", "encode_outputs", "encode_applied",
           "decode_applied",
           "AppliedRecord", "RunMetadata", "run_metadata_record", "parse_run_metadata",
           "float_hex", "hex_float"]

STATE_NAMES = JOINT_NAMES

COMMAND_TOPIC = "/voltage_cmd"
STATE_TOPIC = "/state"
DIAGNOSTICS_TOPIC = "/diagnostics"
APPLIED_TOPIC = "/applied_input"
CLOCK_TOPIC = "/clock"

COMMAND_TYPE = "std_msgs/msg/Float64"
STATE_TYPE = "sensor_msgs/msg/JointState"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
APPLIED_TYPE = "std_msgs/msg/Float64MultiArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"

# Cause codes, the same as the node's live ``~/applied_input`` topic (runtime.layout).
EVENT_START = CAUSES["start"]      # start of the recording: the state at this step is the start state
EVENT_COMMAND = CAUSES["command"]  # a new held value from a command
EVENT_TIMEOUT = CAUSES["timeout"]  # the command timed out and the node fell back to 0 V
EVENT_RESET = CAUSES["reset"]      # reset: the state at this step is the initial state
RESTARTS = (EVENT_START, EVENT_RESET)
_MAX_EXACT_STEP = 2 ** 53

METADATA_NAME = "dea_twin"
FORMAT_VERSION = "1"


def float_hex(x: float) -> str:
    """Exact text form of a float64 (``float.hex``)."""
    return float(x).hex()


def hex_float(s: str) -> float:
    return float.fromhex(s)


# --- state ------------------------------------------------------------------------------
def encode_state(stamp_ns: int, y: Sequence[float], f: Sequence[float], voltage_V: float,
                 params, frame_id: str = "") -> bytes:
    """CDR of the ``state`` JointState (see :func:`state_arrays`)."""
    pos, vel, eff = state_arrays(y, f, voltage_V, params)
    return cdr.encode_joint_state(stamp_ns, STATE_NAMES, pos, vel, eff, frame_id)


def encode_outputs(stamp_ns: int, outputs: Mapping[str, Sequence[float]],
                   actuators: Sequence[str] = (), frame_id: str = "") -> list[tuple[str, bytes]]:
    """(topic role, CDR) of the JointState of every output topic of a state message.

    `outputs` is :attr:`dea_twin.runtime.engine.StateOut.outputs` (topic role -> the
    values of its channels, actuator after actuator); the names are
    :func:`~dea_twin.runtime.layout.output_names`, the values go in ``position``.
    """
    return [(topic, cdr.encode_joint_state(stamp_ns, output_names(topic, actuators),
                                           np.asarray(values, dtype=np.float64).tolist(), (), (),
                                           frame_id))
            for topic, values in outputs.items()]


# --- applied input ----------------------------------------------------------------------
@dataclass(frozen=True)
class AppliedRecord:
    """One applied-input record: `voltage_V` holds from step `step` on."""

    step: int
    voltage_V: float
    event: int = EVENT_COMMAND
    actuator: int = 0          # index in the bank's `actuators` (0 for the single twin)


def encode_applied(step: int, voltage_V: float, event: int = EVENT_COMMAND) -> bytes:
    """CDR of one applied-input message with one row."""
    return encode_applied_rows([(step, voltage_V, event)])


def encode_applied_rows(rows: Sequence[tuple[int, float, int]]) -> bytes:
    """CDR of one applied-input message with several rows (step, voltage_V, cause)."""
    n = len(rows)
    data = [float(v) for r in rows for v in (r[0], r[1], r[2])]
    return cdr.encode_float64_multi_array(data, applied_dims(n))


def encode_bank_applied_rows(rows: Sequence[tuple[int, int, float, int]]) -> bytes:
    """CDR of one bank applied-input message: rows (step, actuator, voltage_V, cause)."""
    data = [float(v) for r in rows for v in (r[0], r[1], r[2], r[3])]
    return cdr.encode_float64_multi_array(data, bank_applied_dims(len(rows)))


def encode_bank_applied_block(block) -> bytes:
    """:func:`encode_bank_applied_rows` of rows given as a float array (m, 4), the same bytes."""
    block = np.ascontiguousarray(block, dtype=np.float64)
    return cdr.encode_float64_multi_array(block.reshape(-1), bank_applied_dims(block.shape[0]))


def check_applied(step: int, voltage_V: float, event: int) -> None:
    if not (0 <= step < _MAX_EXACT_STEP):
        raise ValueError(f"`step` must be in [0, 2**53), got {step!r}")
    if not math.isfinite(voltage_V):
        raise ValueError(f"`voltage_V` must be finite, got {voltage_V!r}")
    if event not in CAUSES.values():
        raise ValueError(f"`event` must be one of {sorted(CAUSES.values())}, got {event!r}")


def decode_applied(data: bytes) -> list[AppliedRecord]:
    """Decode an applied-input message into its records (``CdrError`` on a wrong layout).

    Rows of 3 (``step,voltage_V,cause``, the single twin) or of 4
    (``step,actuator,voltage_V,cause``, a bank).
    """
    dims, _, values = cdr.decode_float64_multi_array(data)
    width = {APPLIED_LABEL: 3, BANK_APPLIED_LABEL: 4}.get(dims[1][0]) if len(dims) == 2 else None
    if width is None or dims[1][1] != width or len(values) != width * dims[0][1]:
        raise cdr.CdrError(f"not an applied-input message (layout {dims}, "
                           f"{len(values)} values)")
    out = []
    for i in range(0, len(values), width):
        row = values[i:i + width]
        step, cause = row[0], row[-1]
        actuator = row[1] if width == 4 else 0.0
        if step != math.floor(step) or step < 0 or cause not in _CAUSE_VALUES \
                or actuator != math.floor(actuator) or actuator < 0:
            raise cdr.CdrError(f"bad applied-input row {row!r}")
        out.append(AppliedRecord(int(step), row[-2], int(cause), int(actuator)))
    return out


_CAUSE_VALUES = frozenset(float(v) for v in CAUSES.values())


# --- the dea_twin metadata record --------------------------------------------------------
@dataclass(frozen=True)
class RunMetadata:
    """Everything replay needs besides the applied inputs."""

    params: Any                 # dea_twin.model.Params
    dt_s: float
    dt_ns: int
    epoch_ns: int               # sim time of step 0 (stamp of state k = epoch_ns + k·dt_ns)
    y0: tuple                   # initial state: the state after every reset
    first_step: int             # step at which the recording starts
    start_full_state: tuple | None   # FixedStepDP5.get_full_state() at first_step, if not y0
    preset: str | None
    package_version: str
    start_wall_ns: int
    topics: dict
    resolved: dict              # ResolvedParams.as_dict() as recorded
    extra: dict
    bank: tuple = ()            # BankMember per actuator of a bank, in `actuators` order; () single
    kernel_arithmetic: int = 1  # dea_twin.kernel.ARITHMETIC of the recorder (1 before the key)

    @property
    def actuators(self) -> tuple[str, ...]:
        """The bank's actuator names (() for the single twin)."""
        return tuple(m.name for m in self.bank)


@dataclass(frozen=True)
class BankMember:
    """One actuator of a recorded bank: what replaying it as a single twin needs."""

    name: str
    params: Any                 # dea_twin.model.Params
    y0: tuple
    resolved: dict


def _resolved_parts(resolved) -> tuple[Any, dict]:
    from ..model import Params
    if hasattr(resolved, "params") and hasattr(resolved, "as_dict"):
        return resolved.params, resolved.as_dict()
    if isinstance(resolved, Mapping) and "params" in resolved:
        return Params.from_mapping(resolved["params"]), dict(resolved)
    raise ValueError("`resolved` must be a ResolvedParams or its as_dict() mapping, got "
                     f"{type(resolved).__name__}")


def run_metadata_record(resolved, *, epoch_ns: int, start_wall_ns: int,
                        dt_s: float | None = None, dt_ns: int | None = None,
                        y0: Sequence[float] | None = None, first_step: int = 0,
                        start_full_state: Sequence[float] | None = None,
                        topics: Mapping[str, str] | None = None,
                        extra: Mapping[str, Any] | None = None,
                        actuators: Sequence[tuple[str, Any]] | None = None) -> dict[str, str]:
    """The ``dea_twin`` metadata record (string map) for one run.

    Parameters
    ----------
    resolved : ResolvedParams or mapping
        The resolved parameters, or their ``as_dict()`` (as the node's
        ``RunInfo.params``). The mapping is stored, and the packed float64
        parameter vector in exact hex form, so replay can check it rebuilt the
        same model.
    epoch_ns : int
        Stamp of step 0.
    start_wall_ns : int
        Wall-clock time the run started (``time.time_ns()``).
    dt_s, dt_ns : float, int
        The step exactly as given to ``FixedStepDP5`` and in integer ns; give
        either (dt_s defaults to ``dt_ns * 1e-9``, the node's rule; dt_ns to
        ``round(dt_s * 1e9)``).
    y0 : array_like, shape (5,), optional
        The initial state, restored by every reset (default: the rest state).
    first_step : int
        Step index at which the recording starts.
    start_full_state : array_like, shape (13,) or (12,), optional
        ``FixedStepDP5.get_full_state()`` at `first_step` when the recording
        starts in the middle of a run (default: `y0` with no derivative); 12 entries
        leave out the amplifier's last voltage (see ``FixedStepDP5.set_full_state``).
    actuators : sequence of (name, resolved), optional
        A bank: each actuator's name and resolved parameters (as `resolved`), in
        the bank's order. Stored as ``actuators`` (the names) and ``bank`` (per
        actuator: resolved parameters, packed vector, initial state = its rest
        state); `resolved` is then the bank's base set.
    """
    from .. import __version__
    from ..kernel import ARITHMETIC
    from ..model import initial_state, pack
    params, as_dict = _resolved_parts(resolved)
    if dt_s is None and dt_ns is None:
        raise ValueError("give `dt_s` or `dt_ns`")
    if dt_ns is not None and not (isinstance(dt_ns, int) and dt_ns > 0):
        raise ValueError(f"`dt_ns` must be a positive integer, got {dt_ns!r}")
    if dt_s is None:
        dt_s = dt_ns * 1e-9
    if not (isinstance(dt_s, float) and math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"`dt_s` must be a positive finite float, got {dt_s!r}")
    dt_ns = round(dt_s * 1e9) if dt_ns is None else int(dt_ns)
    if dt_ns <= 0:
        raise ValueError(f"`dt_s` = {dt_s!r} is below one nanosecond")
    y = initial_state(params) if y0 is None else np.asarray(y0, dtype=np.float64)
    if y.shape != (5,):
        raise ValueError(f"`y0` must have 5 entries, got shape {y.shape}")
    rec = {
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "kernel_arithmetic": str(ARITHMETIC),
        "preset": as_dict.get("preset") or "",
        "dt_s": float_hex(dt_s),
        "dt_s_decimal": repr(dt_s),
        "dt_ns": str(dt_ns),
        "epoch_ns": str(int(epoch_ns)),
        "start_wall_ns": str(int(start_wall_ns)),
        "first_step": str(int(first_step)),
        "initial_state": json.dumps([float_hex(v) for v in y]),
        "params_packed": json.dumps([float_hex(v) for v in pack(params)]),
        "resolved_params": json.dumps(as_dict, sort_keys=True),
        "topics": json.dumps(dict(topics or {}), sort_keys=True),
        "applied_input_layout": f"{APPLIED_TYPE} rows [{APPLIED_LABEL}], causes "
                                + json.dumps(CAUSES, sort_keys=True),
    }
    if start_full_state is not None:
        full = [float(v) for v in start_full_state]
        if len(full) not in (12, 13):
            raise ValueError(f"`start_full_state` must have 13 entries (or 12), got {len(full)}")
        rec["start_full_state"] = json.dumps([float_hex(v) for v in full])
    if actuators:
        if start_full_state is not None:
            raise ValueError("`start_full_state` is not supported for a bank")
        members = []
        for name, res in actuators:
            p_i, d_i = _resolved_parts(res)
            members.append({"name": str(name), "resolved_params": d_i,
                            "params_packed": [float_hex(v) for v in pack(p_i)],
                            "initial_state": [float_hex(v) for v in initial_state(p_i)]})
        rec["actuators"] = json.dumps([m["name"] for m in members])
        rec["bank"] = json.dumps(members, sort_keys=True)
    for k, v in (extra or {}).items():
        rec[f"x_{k}"] = v if isinstance(v, str) else json.dumps(v)
    return rec


def parse_run_metadata(rec: Mapping[str, str]) -> RunMetadata:
    """Rebuild :class:`RunMetadata` from a ``dea_twin`` record; ``ValueError`` if unusable."""
    from ..model import Params, pack
    try:
        if rec.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"unsupported dea_twin record format_version "
                             f"{rec.get('format_version')!r} (expected {FORMAT_VERSION})")
        resolved = json.loads(rec["resolved_params"])
        params = Params.from_mapping(resolved["params"])
        packed = [hex_float(s) for s in json.loads(rec["params_packed"])]
        if not _same_packed(params, packed):
            diff = [i for i, (a, b) in enumerate(zip(pack(params), packed)) if a != b]
            raise ValueError("the recorded parameters do not rebuild the same model bit for bit "
                             f"(packed entries {diff} differ); replay would not be exact")
        y0 = tuple(hex_float(s) for s in json.loads(rec["initial_state"]))
        if len(y0) != 5:
            raise ValueError(f"`initial_state` must have 5 entries, got {len(y0)}")
        full = None
        if "start_full_state" in rec:
            full = tuple(hex_float(s) for s in json.loads(rec["start_full_state"]))
            if len(full) not in (12, 13):
                raise ValueError(f"`start_full_state` must have 13 entries (or 12), "
                                 f"got {len(full)}")
        extra = {k[2:]: v for k, v in rec.items() if k.startswith("x_")}
        bank = tuple(_bank_member(m) for m in json.loads(rec["bank"])) if "bank" in rec else ()
        if bank and [m.name for m in bank] != json.loads(rec.get("actuators", "[]")):
            raise ValueError("the `bank` and `actuators` entries of the dea_twin record disagree")
        return RunMetadata(params=params, dt_s=hex_float(rec["dt_s"]), dt_ns=int(rec["dt_ns"]),
                           epoch_ns=int(rec["epoch_ns"]), y0=y0,
                           first_step=int(rec.get("first_step", "0")), start_full_state=full,
                           preset=rec.get("preset") or None,
                           package_version=rec.get("package_version", ""),
                           start_wall_ns=int(rec.get("start_wall_ns", "0")),
                           topics=json.loads(rec.get("topics", "{}")), resolved=resolved,
                           extra=extra, bank=bank,
                           kernel_arithmetic=int(rec.get("kernel_arithmetic", "1")))
    except KeyError as exc:
        raise ValueError(f"the dea_twin metadata record lacks the key {exc.args[0]!r}") from None
    except (json.JSONDecodeError, TypeError, struct.error) as exc:
        raise ValueError(f"the dea_twin metadata record is malformed: {exc}") from None


def _same_packed(params, packed: list) -> bool:
    """Whether `params` packs to the recorded `packed`, bit for bit.

    A run recorded before the rig's slots (13 mechanical entries) matches on those,
    provided the parameters leave the rig at its defaults (no amplifier limit or leakage:
    what that run integrated).
    """
    from ..model import P_MECH_SIZE, pack
    mine = [float(v) for v in pack(params)]
    if len(packed) == P_MECH_SIZE:
        return (mine[:P_MECH_SIZE] == packed and not params.amplifier_limited
                and params.leakage_resistance_Ohm is None)
    return mine == packed


def _bank_member(m: Mapping[str, Any]) -> BankMember:
    from ..model import Params
    name = m["name"]
    params = Params.from_mapping(m["resolved_params"]["params"])
    packed = [hex_float(s) for s in m["params_packed"]]
    if not _same_packed(params, packed):
        raise ValueError(f"actuator `{name}`: the recorded parameters do not rebuild the same "
                         "model bit for bit; replay would not be exact")
    y0 = tuple(hex_float(s) for s in m["initial_state"])
    if len(y0) != 5:
        raise ValueError(f"actuator `{name}`: `initial_state` must have 5 entries, got {len(y0)}")
    return BankMember(name=str(name), params=params, y0=y0, resolved=dict(m["resolved_params"]))
