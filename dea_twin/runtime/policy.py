"""The node's rules, as pure functions: command verdicts, step choice, live parameter changes.

ROS-free: :class:`dea_twin.node.twin_node.DeaTwinNode` calls these, tests call them
without a ROS graph.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping

from ..integrate import StepSizeError, check_dt, default_dt

__all__ = ["command_verdict", "command_verdicts", "VERDICTS", "whole_ns_dt", "choose_dt", "publish_stride", "ENGINE_SETTINGS",
           "engine_settings", "parameter_change_problem"]


def command_verdict(value_V: float, limit_V: float, allow_negative: bool) -> tuple[str, float | None]:
    """What the twin does with a commanded voltage: (verdict, value passed on or None).

    ``rejected_nonfinite`` (NaN, ±inf), ``rejected_negative`` (below 0 V unless
    `allow_negative`), ``clamped`` (to ±`limit_V`) or ``accepted``. The node then
    turns a passed value into ``ignored_inactive`` or ``dropped_overflow`` when the
    engine does not take it.
    """
    if not math.isfinite(value_V):
        return "rejected_nonfinite", None
    if value_V < 0 and not allow_negative:
        return "rejected_negative", None
    if abs(value_V) > limit_V:
        return "clamped", math.copysign(limit_V, value_V)
    return "accepted", value_V


#: The verdicts of :func:`command_verdicts`, by code.
VERDICTS = ("accepted", "clamped", "rejected_nonfinite", "rejected_negative")


def command_verdicts(values_V, limit_V: float, allow_negative: bool):
    """:func:`command_verdict` of every value of an array at once: (codes, passed).

    ``codes[j]`` indexes :data:`VERDICTS`; ``passed[j]`` is the value passed on (the
    clamped value for ``clamped``), NaN where the value is rejected.
    """
    import numpy as np
    v = np.asarray(values_V, dtype=np.float64)
    codes = np.zeros(v.shape, dtype=np.int8)
    passed = v.copy()
    finite = np.isfinite(v)
    big = finite & (np.abs(v) > limit_V)
    codes[big] = 1
    passed[big] = np.copysign(limit_V, v[big])
    neg = finite & (v < 0) if not allow_negative else np.zeros(v.shape, dtype=bool)
    codes[neg] = 3
    codes[~finite] = 2
    passed[neg | ~finite] = np.nan
    return codes, passed


def whole_ns_dt(dt_s: float) -> tuple[float, int]:
    """(dt in s, dt in ns) for a step that is a whole number of nanoseconds (ValueError else)."""
    dt_ns = round(dt_s * 1e9)
    if dt_ns <= 0 or abs(dt_ns - dt_s * 1e9) > 1e-6:
        raise ValueError(f"`dt` = {dt_s!r} s is not a whole number of nanoseconds; "
                         "stamps are epoch + k·dt in integer ns, so use e.g. 1e-4 or 2.5e-5")
    return dt_ns * 1e-9, dt_ns


def choose_dt(dt_param: float, resolved, voltage_limit_V: float) -> tuple[float, int, str | None]:
    """The step of the node: `dt_param` when > 0, else the preset's (or one below the
    stability bound); returns (dt_s, dt_ns, note), the note saying why a default moved."""
    note = None
    if dt_param > 0:
        dt_s = float(dt_param)
    else:
        choice = default_dt(resolved.params, resolved.recommended_dt_s, voltage_limit_V)
        dt_s, note = choice.dt_s, choice.note
    dt_s, dt_ns = whole_ns_dt(dt_s)
    return dt_s, dt_ns, note


def publish_stride(rate_hz: float, dt_ns: int) -> int:
    """Steps between published states for `rate_hz` (at least 1)."""
    return max(1, round(1.0 / (rate_hz * dt_ns * 1e-9)))


#: Live parameters the engine takes while running: parameter -> (engine setting, conversion
#: of the value given dt_ns).
ENGINE_SETTINGS: dict[str, tuple[str, Callable[[Any, int], Any]]] = {
    "publish_rate": ("publish_stride", publish_stride),
    "command_timeout": ("command_timeout_s", lambda v, dt_ns: v),
    "gent_margin": ("gent_margin", lambda v, dt_ns: v),
    "real_time_factor": ("real_time_factor", lambda v, dt_ns: v),
}


def engine_settings(changes: Mapping[str, Any], dt_ns: int) -> dict[str, Any]:
    """The engine settings (``Engine.request("set", ...)``) for changed parameters."""
    out = {}
    for name, value in changes.items():
        if name in ENGINE_SETTINGS:
            key, conv = ENGINE_SETTINGS[name]
            out[key] = conv(value, dt_ns)
    return out


def parameter_change_problem(changes: Mapping[str, Any], current: Callable[[str], Any], *,
                             lifecycle_label: str, configure_time, dt_ns: int | None,
                             params=None) -> str | None:
    """Why a set of parameter changes is refused (one line), or None when it is accepted.

    `current(name)` gives a parameter's value now; `dt_ns` and `params` are those of the
    configured model (None while unconfigured).
    """
    for name in changes:
        if name in configure_time and lifecycle_label != "unconfigured":
            return (f"`{name}` can only be changed while the node is unconfigured "
                    f"(now {lifecycle_label}); deactivate and clean up first")
    try:
        if "dt" in changes and changes["dt"] > 0:
            whole_ns_dt(float(changes["dt"]))
        if dt_ns is not None and ("voltage_limit" in changes or "publish_rate" in changes):
            limit = changes.get("voltage_limit", current("voltage_limit"))
            rate = changes.get("publish_rate", current("publish_rate"))
            dt_s = dt_ns * 1e-9
            if rate * dt_s > 1.0 + 1e-12:
                return (f"`publish_rate` = {rate:g} Hz is faster than one state per step "
                        f"(dt = {dt_s:g} s); use at most {1 / dt_s:g} Hz")
            if "voltage_limit" in changes:
                check_dt(params, dt_s, limit)
    except (ValueError, StepSizeError) as exc:
        return str(exc)
    return None
