"""A minimal MCAP bag with the twin's topics, for tests and the viz benchmark.

It follows the topic contract that :mod:`dea_twin.viz.bagview` reads (state as
sensor_msgs/JointState, voltage_cmd as std_msgs/Float64, /diagnostics as
diagnostic_msgs/DiagnosticArray), written with ``mcap_ros2``'s own CDR encoder,
so no rclpy is needed. The project's recorder lives in :mod:`dea_twin.bag`.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["write_bag", "JOINT_STATE_DEF", "FLOAT64_DEF", "DIAGNOSTIC_ARRAY_DEF"]

_SEP = "=" * 80
_HEADER = f"""{_SEP}
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
{_SEP}
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
JOINT_STATE_DEF = ("std_msgs/Header header\nstring[] name\nfloat64[] position\n"
                   "float64[] velocity\nfloat64[] effort\n" + _HEADER)
FLOAT64_DEF = "float64 data\n"
DIAGNOSTIC_ARRAY_DEF = f"""std_msgs/Header header
DiagnosticStatus[] status
{_SEP}
MSG: diagnostic_msgs/DiagnosticStatus
byte OK=0
byte WARN=1
byte ERROR=2
byte STALE=3
byte level
string name
string message
string hardware_id
KeyValue[] values
{_SEP}
MSG: diagnostic_msgs/KeyValue
string key
string value
""" + _HEADER

MULTI_ARRAY_DEF = f"""std_msgs/MultiArrayLayout layout
float64[] data
{_SEP}
MSG: std_msgs/MultiArrayLayout
MultiArrayDimension[] dim
uint32 data_offset
{_SEP}
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride
"""

NAMES = ["stretch", "xi_1", "xi_2", "xi_3"]


def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def write_bag(path, t_s, u_V, y, *, dy=None, stresses=None, namespace: str = "",
              cmd_every: int = 1, diagnostics: Sequence[tuple] = (), stamp_offset_ns: int = 0,
              log_offset_ns: int = 0, applied=None) -> None:
    """Write states (and the voltage commands, diagnostics) to an MCAP bag.

    Parameters
    ----------
    path : str or Path
    t_s, u_V : array_like, shape (n,)
        State times (s) and the voltage applied at them (V).
    y : array_like, shape (n, 5)
    dy : array_like, shape (n, 5), optional
        Velocities; default: [dλ/dt, 0, 0, 0] per row.
    stresses : array_like, shape (n, 4), optional
    namespace : str
        Topic prefix, e.g. ``/dea1``.
    cmd_every : int
        A voltage_cmd message at every `cmd_every`-th state (0: none). The command is
        logged 1 ns before its state, so the held voltage at that state is `u_V`.
    diagnostics : sequence of (t_s, level, name, message, {key: value})
    stamp_offset_ns : int
        Added to every header stamp (e.g. a wall-clock epoch).
    log_offset_ns : int
        Added to every MCAP log time (a recorder on another clock).
    applied : (epoch_ns, dt_ns, [(step, voltage_V, event), ...]), optional
        Write ``NS/applied_input`` records and a ``dea_twin`` metadata record with
        `epoch_ns` and `dt_ns` (the layout of :mod:`dea_twin.bag.contract`).
    """
    from mcap_ros2.writer import Writer

    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    t = np.asarray(t_s, dtype=float)
    u = np.asarray(u_V, dtype=float)
    y = np.asarray(y, dtype=float)
    with open(path, "wb") as f:
        w = Writer(f)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE_DEF)
        fl = w.register_msgdef("std_msgs/msg/Float64", FLOAT64_DEF)
        da = w.register_msgdef("diagnostic_msgs/msg/DiagnosticArray", DIAGNOSTIC_ARRAY_DEF)
        diags = sorted(diagnostics, key=lambda d: d[0])
        if applied is not None:
            epoch_ns, dt_ns, records = applied
            ma = w.register_msgdef("std_msgs/msg/Float64MultiArray", MULTI_ARRAY_DEF)
            w.add_metadata("dea_twin", {"format_version": "1", "epoch_ns": str(int(epoch_ns)),
                                        "dt_ns": str(int(dt_ns))})
            for step, volts, event in records:
                lt = int(step) * int(dt_ns) + log_offset_ns
                w.write_message(f"{ns}/applied_input", ma, {
                    "layout": {"dim": [{"label": "step|voltage_V|event", "size": 3, "stride": 3}],
                               "data_offset": 0},
                    "data": [float(step), float(volts), float(event)]}, log_time=lt, publish_time=lt)
        j = 0
        for i in range(t.size):
            t_ns = int(round(t[i] * 1e9))
            while j < len(diags) and diags[j][0] <= t[i]:
                td, level, name, message, values = diags[j]
                td_ns = int(round(td * 1e9))
                w.write_message(f"{ns}/diagnostics", da, {
                    "header": {"stamp": _stamp(td_ns + stamp_offset_ns), "frame_id": ""},
                    "status": [{"level": int(level), "name": name, "message": message,
                                "hardware_id": "dea",
                                "values": [{"key": k, "value": str(v)} for k, v in values.items()]}]},
                    log_time=td_ns + log_offset_ns, publish_time=td_ns + log_offset_ns)
                j += 1
            if cmd_every and i % cmd_every == 0:
                lt = max(t_ns - 1, 0) + log_offset_ns
                w.write_message(f"{ns}/voltage_cmd", fl, {"data": float(u[i])},
                                log_time=lt, publish_time=lt)
            vel = list(dy[i][[0, 2, 3, 4]]) if dy is not None else [float(y[i, 1]), 0.0, 0.0, 0.0]
            w.write_message(f"{ns}/state", js, {
                "header": {"stamp": _stamp(t_ns + stamp_offset_ns), "frame_id": "dea"},
                "name": NAMES,
                "position": [float(y[i, 0]), float(y[i, 2]), float(y[i, 3]), float(y[i, 4])],
                "velocity": [float(v) for v in vel],
                "effort": [] if stresses is None else [float(v) for v in stresses[i]],
            }, log_time=t_ns + log_offset_ns, publish_time=t_ns + log_offset_ns, sequence=i)
        w.finish()
