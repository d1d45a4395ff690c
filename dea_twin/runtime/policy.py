"""The node's rules, as pure functions: command verdicts, step choice, configuration, live
parameter changes, service replies.

ROS-free: :class:`dea_twin.node.twin_node.DeaTwinNode` calls these, tests call them
without a ROS graph.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from ..config import resolve_bank
from ..integrate import StepSizeError, check_dt, default_dt

__all__ = ["command_verdict", "command_verdicts", "VERDICTS", "whole_ns_dt", "choose_dt",
           "publish_stride", "ENGINE_SETTINGS", "engine_settings", "parameter_change_problem",
           "RELIABILITIES", "reliability", "with_initial_stretch", "Plan", "configure_plan",
           "config_failure_hint", "configured_line", "reset_reply", "pause_reply", "run_summary"]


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


#: The QoS reliabilities a ``*_reliability`` parameter may name.
RELIABILITIES = ("best_effort", "reliable")


def reliability(name: str, value: str) -> str:
    """`value` of reliability parameter `name`, checked (ValueError naming the choices)."""
    if value not in RELIABILITIES:
        raise ValueError(f"`{name}` must be 'best_effort' or 'reliable', got {value!r}")
    return value


def with_initial_stretch(resolved, lambda0: float):
    """`resolved` with the ``initial_stretch`` parameter applied (0 or less: as it is)."""
    lam0 = float(lambda0)
    if lam0 <= 0:
        return resolved
    return type(resolved)(resolved.params.replace(lambda0=lam0), resolved.preset,
                          resolved.recommended_dt_s,
                          resolved.sources + (f"initial_stretch={lam0:g}",), resolved.description)


@dataclass(frozen=True)
class Plan:
    """What configuring the node builds, from its parameters (:func:`configure_plan`).

    `actuators` are the resolved parameters of each actuator in order (the single twin:
    one, equal to `base`), initial stretch applied.
    """

    bank: Any
    actuators: tuple
    base: Any
    dt_s: float
    dt_ns: int
    cmd_reliability: str
    state_reliability: str


def configure_plan(value_of: Callable[[str], Any], warn: Callable[[str], None]) -> Plan:
    """Resolve the model and choose the step from the node's parameters (``value_of(name)``).

    The step is the smallest of the actuators' (:func:`choose_dt`; `warn` gets each note on
    a default that moved) and must be stable for every actuator and not shorter than the
    publish period allows. Raises ValueError, ``ParameterError`` or ``StepSizeError`` with
    the one line the node logs.
    """
    bank = resolve_bank(value_of("preset") or None, value_of("params_file") or None,
                        tuple(value_of("actuators") or ()))
    lam0 = value_of("initial_stretch")
    rps = tuple(with_initial_stretch(a, lam0) for a in bank.actuators)
    rp = with_initial_stretch(bank.base, lam0)
    limit = value_of("voltage_limit")

    def dt_of(resolved):
        dt_s, dt_ns, note = choose_dt(value_of("dt"), resolved, limit)
        if note:
            warn(f"`dt` = 0: {note}")
        return dt_s, dt_ns
    dt_s, dt_ns = min((dt_of(a) for a in rps), key=lambda d: d[1])
    for name, a in zip(bank.names or ("",), rps):
        try:
            check_dt(a.params, dt_s, limit)
        except StepSizeError as exc:
            raise StepSizeError(f"actuator `{name}`: {exc}" if name else str(exc)) from None
    if value_of("command_wait") > 0 and not value_of("lockstep"):
        warn("`command_wait` applies in lockstep only: ignored in real time")
    rate = value_of("publish_rate")
    if rate * dt_s > 1.0 + 1e-12:
        raise ValueError(f"`publish_rate` = {rate:g} Hz is faster than one "
                         f"state per step (dt = {dt_s:g} s)")
    return Plan(bank, rps, rp, dt_s, dt_ns,
                reliability("cmd_reliability", value_of("cmd_reliability")),
                reliability("state_reliability", value_of("state_reliability")))


def config_failure_hint(exits: bool) -> str:
    """What follows a failed configuration in the node's ERROR line (`exits`: autostart ends it)."""
    if exits:
        return (". Exiting (status 2): the node configured itself (autostart); start it "
                "again with corrected --ros-args, or with -p autostart:=false to stay up "
                "unconfigured for a lifecycle manager")
    return (". The node stays UNCONFIGURED and keeps serving its parameters, lifecycle "
            "services and /diagnostics: fix the parameter (e.g. `ros2 param set`), then "
            "request the lifecycle transitions configure and activate, or stop it and "
            "start again with corrected --ros-args")


def configured_line(intro: str, *, preset: str | None, dt_s: float, stride: int, lockstep: bool,
                    publish_clock: bool, backend: str) -> str:
    """The INFO line of a configured node (`intro`: the shape's ``configured_intro()``)."""
    return (intro + f"preset {preset or 'custom'}, dt = {dt_s:g} s, publish every "
            f"{stride} steps, {'lockstep' if lockstep else 'real time'}"
            f"{', publishing /clock' if publish_clock else ''}, backend {backend}")


_NO_ANSWER = "the integration thread did not answer"


def reset_reply(*, configured: bool, lifecycle: str, step: int | None, who: str = "",
                u0_V: float = 0.0) -> tuple[bool, str]:
    """(success, message) of a reset service; `step` is the engine's answer (None: none)."""
    if not configured:
        return False, f"not configured ({lifecycle}); nothing to reset"
    if step is None:
        return False, _NO_ANSWER
    return True, (f"reset at step {step}: {who}initial state restored, held command "
                  f"{u0_V:g} V, counters cleared")


def pause_reply(*, configured: bool, lifecycle: str, step: int | None,
                pause: bool) -> tuple[bool, str]:
    """(success, message) of ``~/pause`` (`pause`: the request's data)."""
    if not configured:
        return False, f"not configured ({lifecycle})"
    if step is None:
        return False, _NO_ANSWER
    return True, f"paused at step {step}" if pause else f"running from step {step}"


def run_summary(lifecycle: str, steps: int | None, dt_ns: int = 0) -> str:
    """Where the twin stands when it exits (`steps`: None without an engine)."""
    if steps is None:
        return f"{lifecycle}, nothing simulated"
    return f"{lifecycle}, {steps} steps simulated (t = {steps * dt_ns * 1e-9:.6g} s)"
