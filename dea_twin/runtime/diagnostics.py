"""What the twin says in ``/diagnostics``: pure functions from its figures to statuses.

ROS-free: each rule (when the integrator is OK, WARN, ERROR or STALE, when the
command input warns) is a function of plain values that tests call without a
ROS graph; the node only turns the returned :class:`Status` records into
``diagnostic_msgs/msg/DiagnosticStatus``. Levels are those of diagnostic_msgs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import repeat
from operator import attrgetter
from typing import Any, Callable, Mapping, Sequence

from .stats import EngineStats

__all__ = ["OK", "WARN", "ERROR", "STALE", "Status", "EngineInfo", "fmt", "integrator_status",
           "command_status", "actuator_status", "actuator_statuses", "recorder_status",
           "observer_status", "worst", "COUNTERS", "BANK_COUNTERS"]

OK, WARN, ERROR, STALE = 0, 1, 2, 3

#: The command-input counters of the node, in the order they are published.
COUNTERS = ("received", "accepted", "clamped", "rejected_nonfinite", "rejected_negative",
            "ignored_inactive", "undecodable", "dropped_overflow")
#: A bank actuator's counters: also `commands` messages of the wrong length.
BANK_COUNTERS = COUNTERS + ("rejected_length",)


@dataclass(frozen=True)
class Status:
    """One diagnostic status: level, name, message, hardware id and key/value pairs (text)."""

    level: int
    name: str
    message: str
    hardware_id: str = ""
    values: tuple[tuple[str, str], ...] = ()

    def as_dict(self) -> dict[str, str]:
        return dict(self.values)


@dataclass(frozen=True)
class EngineInfo:
    """The engine's settings that the integrator status reports next to its figures."""

    running: bool
    lockstep: bool
    backend: str
    thread_priority: str
    epoch_ns: int
    dt_ns: int
    publish_stride: int
    gent_margin: float
    command_timeout_s: float
    preset: str
    thread_priority_releases: int = 0


def worst(statuses: Sequence[Status]) -> Status:
    """The first of the highest level: the status that speaks for all of them."""
    return max(statuses, key=attrgetter("level"))


def fmt(v: Any) -> str:
    """Text of a diagnostic value: ``true``/``false``, 6 significant digits, or str()."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _values(d: Mapping[str, Any]) -> tuple[tuple[str, str], ...]:
    return tuple((k, fmt(v)) for k, v in d.items())


def integrator_level(stats: EngineStats, info: EngineInfo, lifecycle: str) -> tuple[int, str]:
    """The integrator's level and message for a running or configured engine."""
    if not info.running and stats.fault is None:
        return STALE, f"not integrating ({lifecycle})"
    if stats.fault is not None:
        return ERROR, f"fault: {stats.fault} (call ~/reset)"
    if stats.paused:
        return OK, f"paused at step {stats.step}"
    period_ms = info.publish_stride * info.dt_ns * 1e-6
    rtf = stats.real_time_factor
    if not info.lockstep and (stats.step_overruns and stats.lag_max_ms > period_ms
                              or (math.isfinite(rtf) and rtf < 0.99)):
        return WARN, "falling behind real time"
    if stats.gent_min_denominator < 5 * info.gent_margin:
        return WARN, "close to the Gent lock"
    if stats.breakdown_margin >= stats.breakdown_warn_margin:
        return WARN, (f"close to dielectric breakdown: field at {stats.breakdown_margin:.3g} of "
                      f"the breakdown field (warns from {stats.breakdown_warn_margin:g})")
    return OK, "running"


def integrator_status(name: str, hardware_id: str, *, lifecycle: str,
                      config_error: str | None = None, stats: EngineStats | None = None,
                      info: EngineInfo | None = None, publish_rate_hz: float = math.nan,
                      sink_dropped: int = 0, sink_errors: int = 0) -> Status:
    """The ``<node>: integrator`` status; without `stats` (not configured) STALE or ERROR."""
    values: dict[str, Any] = {"lifecycle_state": lifecycle}
    if stats is None or info is None:
        if config_error:
            return Status(ERROR, name, f"configuration failed: {config_error}", hardware_id,
                          _values(values))
        return Status(STALE, name, f"not configured ({lifecycle})", hardware_id, _values(values))
    st = stats
    values.update({
        "mode": "lockstep" if info.lockstep else "realtime", "backend": info.backend,
        "thread_priority": info.thread_priority,
        "thread_priority_releases": info.thread_priority_releases,
        "real_time_factor": st.real_time_factor, "sim_over_wall_run": st.sim_over_wall_run,
        "lag_p50_ms": st.lag_p50_ms, "lag_p99_ms": st.lag_p99_ms, "lag_max_ms": st.lag_max_ms,
        "lag_p50_run_ms": st.lag_p50_run_ms, "lag_p99_run_ms": st.lag_p99_run_ms,
        "lag_max_run_ms": st.lag_max_run_ms, "step_overruns": st.step_overruns,
        "step": st.step, "t_s": st.t_s, "epoch_ns": info.epoch_ns, "dt_ns": info.dt_ns,
        "publish_stride": info.publish_stride, "publish_rate_hz": publish_rate_hz,
        "published": st.published,
        "gent_min_denominator": st.gent_min_denominator,
        "gent_min_denominator_run": st.gent_min_denominator_run, "gent_margin": info.gent_margin,
        "integrator_error_estimate": st.integrator_error_estimate,
        "integrator_error_estimate_run": st.integrator_error_estimate_run,
        "paused": st.paused, "paused_total_s": st.paused_total_s,
        "stamp_offset_s": st.stamp_offset_s,
        "fault": st.fault or "", "fault_step": st.fault_step if st.fault else "",
        "sink_dropped": sink_dropped, "sink_errors": sink_errors, "preset": info.preset,
        "breakdown_margin": st.breakdown_margin, "breakdown_margin_run": st.breakdown_margin_run,
        "breakdown_warn_margin": st.breakdown_warn_margin,
        "membrane_voltage_V": st.membrane_voltage_V,
        "slew_limited_steps": st.slew_limited_steps,
        "current_limited_steps": st.current_limited_steps,
        "limit_point_voltage_V": st.limit_point_voltage_V,
        "limit_point_margin": st.limit_point_margin,
    })
    level, message = integrator_level(st, info, lifecycle)
    return Status(level, name, message, hardware_id, _values(values))


def command_level(period: Mapping[str, int], timed_out: bool) -> tuple[int, str]:
    """The command input's level and message from the counters of the last period."""
    rejected = (period["rejected_nonfinite"] + period["rejected_negative"] + period["undecodable"]
                + period.get("rejected_length", 0))
    return _input_level(rejected, period["dropped_overflow"], period["clamped"], timed_out)


def _input_level(rejected: int, dropped_overflow: int, clamped: int,
                 timed_out: bool) -> tuple[int, str]:
    """:func:`command_level` of the period's counts that it reads (summed: `rejected`)."""
    if rejected or dropped_overflow:
        return WARN, f"rejected {rejected} command(s) in the last period"
    if clamped:
        return WARN, f"clamped {clamped} command(s) to ±voltage_limit"
    if timed_out:
        return WARN, "command stale: timed out, holding 0 V"
    return OK, "ok"


def command_status(name: str, hardware_id: str, *, stats: EngineStats | None = None,
                   info: EngineInfo | None = None, totals: Mapping[str, int] | None = None,
                   period: Mapping[str, int] | None = None, voltage_limit_V: float = math.nan,
                   allow_negative: bool = False) -> Status:
    """The ``<node>: command input`` status (STALE without a configured engine)."""
    if stats is None or info is None:
        return Status(STALE, name, "not configured", hardware_id, ())
    totals = dict(totals or {k: 0 for k in COUNTERS})
    period = dict(period or {k: 0 for k in COUNTERS})
    values: dict[str, Any] = {
        "applied_voltage_V": stats.u_held_V, "applied_since_step": stats.u_since_step,
        "command_age_s": stats.command_age_s, "command_timeout_s": info.command_timeout_s,
        "command_timed_out": stats.command_timed_out, "timeouts": stats.timeouts,
        "voltage_limit_V": voltage_limit_V, "allow_negative": allow_negative,
        "pending_commands": stats.pending_commands,
        "command_waits_timed_out": stats.command_waits_timed_out,
    }
    for key in COUNTERS:
        values[key] = totals[key]
        values[key + "_period"] = period[key]
    level, message = command_level(period, stats.command_timed_out)
    return Status(level, name, message, hardware_id, _values(values))


def actuator_status(name: str, hardware_id: str, act, *, info: EngineInfo,
                    totals: Mapping[str, int], period: Mapping[str, int],
                    voltage_limit_V: float = math.nan) -> Status:
    """One bank actuator's status: its fault, Gent margin, command age and rejected inputs.

    `act` is its :class:`~dea_twin.runtime.stats.ActuatorStats`. ERROR while it is frozen
    by a fault (``<name>/reset`` revives it); WARN close to the Gent lock or when commands
    were refused, clamped or timed out in the period; OK otherwise. The one actuator of
    :func:`actuator_statuses`.
    """
    return actuator_statuses([name], [hardware_id], [act], info=info, totals=[totals],
                             period=[period], voltage_limit_V=voltage_limit_V)[0]


#: What :func:`fmt` gives for values of exactly these types, as callables that ``map`` runs
#: from C (any other type, a subclass or numpy's included, goes through :func:`fmt` itself).
_FMT_BY_TYPE: dict[type, Callable[[Any], str]] = {
    bool: {True: "true", False: "false"}.__getitem__, float: "{:.6g}".format, int: str, str: str}


def _texts(column: Sequence[Any]) -> list[str]:
    """``[fmt(v) for v in column]``, from C when every value is of one type of
    :data:`_FMT_BY_TYPE` (the common case: a bank formats 36 columns of 1000 each second)."""
    types = set(map(type, column))
    f = _FMT_BY_TYPE.get(types.pop()) if len(types) == 1 else None
    return list(map(f or fmt, column))


def actuator_statuses(names: Sequence[str], hardware_ids: Sequence[str], acts: Sequence, *,
                      info: EngineInfo, totals: Sequence[Mapping[str, int]],
                      period: Sequence[Mapping[str, int]],
                      voltage_limit_V: float = math.nan) -> list[Status]:
    """:func:`actuator_status` of each actuator: ``acts[i]`` named ``names[i]``, ...

    Column by column (each key's values of all actuators, formatted by one C-level map),
    not actuator by actuator: a bank of a thousand actuators builds its statuses each
    diagnostics period on the node's executor, holding the GIL that the real-time
    integration thread needs.
    """
    n = len(acts)

    def column(field: str) -> list:
        return list(map(attrgetter(field), acts))
    fault = column("fault")
    columns: dict[str, list] = {   # key -> its values, one per actuator, in the published order
        "applied_voltage_V": column("u_held_V"), "applied_since_step": column("u_since_step"),
        "fault": [f or "" for f in fault],
        "fault_step": [s if f else "" for f, s in zip(fault, column("fault_step"))],
        "gent_min_denominator": column("gent_min_denominator"),
        "gent_min_denominator_run": column("gent_min_denominator_run"),
        "gent_margin": [info.gent_margin] * n,
        "integrator_error_estimate": column("integrator_error_estimate"),
        "command_age_s": column("command_age_s"),
        "command_timed_out": column("command_timed_out"), "timeouts": column("timeouts"),
        "voltage_limit_V": [voltage_limit_V] * n,
        "breakdown_margin": column("breakdown_margin"),
        "breakdown_margin_run": column("breakdown_margin_run"),
        "breakdown_warn_margin": column("breakdown_warn_margin"),
        "membrane_voltage_V": column("membrane_voltage_V"),
        "slew_limited_steps": column("slew_limited_steps"),
        "current_limited_steps": column("current_limited_steps"),
    }
    for key in BANK_COUNTERS:
        columns[key] = [t.get(key, 0) for t in totals]
        columns[key + "_period"] = [p.get(key, 0) for p in period]
    # each status's values, (key, text) pairs made a column at a time and gathered by zip
    values = zip(*(list(zip(repeat(key), _texts(column))) for key, column in columns.items()))
    rejected = map(sum, zip(columns["rejected_nonfinite_period"],
                            columns["rejected_negative_period"], columns["undecodable_period"],
                            columns["rejected_length_period"]))
    gent_lock = 5 * info.gent_margin
    out = []
    for name, hw, act, vals, rej, dropped, clamped in zip(
            names, hardware_ids, acts, values, rejected, columns["dropped_overflow_period"],
            columns["clamped_period"], strict=True):
        if act.fault is not None:
            level, message = ERROR, f"fault: {act.fault} (call its reset service)"
        elif act.gent_min_denominator < gent_lock:
            level, message = WARN, "close to the Gent lock"
        elif act.breakdown_margin >= act.breakdown_warn_margin:
            level, message = WARN, (f"close to dielectric breakdown: field at "
                                    f"{act.breakdown_margin:.3g} of the breakdown field")
        else:
            level, message = _input_level(rej, dropped, clamped, act.command_timed_out)
            if level == OK:
                message = "running"
        out.append(Status(level, name, message, hw, vals))
    return out


def recorder_status(name: str, hardware_id: str, writer_status,
                    values: list[tuple[str, str]]) -> Status:
    """A bag recorder's status: its writer's level (an unwritable path or full disk is ERROR)."""
    if writer_status is None:
        return Status(OK, name, "waiting for activation", hardware_id,
                      tuple((str(k), str(v)) for k, v in values))
    level = min(max(int(writer_status.level), OK), ERROR)
    return Status(level, name, str(writer_status.message), hardware_id,
                  tuple((str(k), str(v)) for k, v in values))


#: Filter statuses that took the measurement (every other one refused it).
_TAKEN = ("accepted", "recovered", "reinitialized")


def _refusals(health: Mapping[str, Any]) -> dict[str, int]:
    out = {k: int(v) for k, v in health.get("counts", {}).items() if k not in _TAKEN}
    for k, v in health.get("refused_messages", {}).items():
        if k != "ignored_inactive":
            out[k] = out.get(k, 0) + int(v)
    return out


def observer_status(name: str, hardware_id: str, health: Mapping[str, Any] | None, *,
                    previous: Mapping[str, Any] | None = None, epoch_ns: int = 0,
                    stale_after_s: float = 1.0) -> Status:
    """The ``<node>: estimator`` status of one actuator's observer.

    `health` is :meth:`dea_twin.observer.filter.Observer.health` (with the live
    sink's ``refused_messages``, ``queued``, ``inputs_dropped``); `previous` the
    health of the last period (for the ``_period`` counts). Levels: the model-mismatch
    status (WARN/ERROR, with the sim time at which it began), else WARN when no
    measurement was taken for `stale_after_s` or some were refused in the period,
    else OK. STALE before the run starts.
    """
    if health is None:
        return Status(STALE, name, "not running (the twin is not active)", hardware_id, ())
    h = health

    def t_of(ns):
        return "" if ns is None else (int(ns) - int(epoch_ns)) * 1e-9
    lo, hi = h["nis_bounds_warn"]
    values: dict[str, Any] = {
        "mismatch": h["mismatch"],
        "mismatch_since_ns": "" if h["mismatch_since_ns"] is None else int(h["mismatch_since_ns"]),
        "mismatch_since_s": t_of(h["mismatch_since_ns"]),
        "mismatch_error_since_s": t_of(h["mismatch_error_since_ns"]),
        "nis_window_mean": h["nis_window_mean"], "nis_window": h["nis_window"],
        "nis_window_filled": h["nis_window_filled"], "nis_bound_warn_low": lo,
        "nis_bound_warn_high": hi, "nis_bound_error": h["nis_bound_error"],
        "measurement_age_s": h.get("measurement_age_s", math.nan),
        "last_stamp_ns": "" if h["last_stamp_ns"] is None else int(h["last_stamp_ns"]),
        "max_interval_s": h["max_interval_s"], "filter_step": h["filter_step"],
        "queued": h.get("queued", 0), "inputs_dropped": h.get("inputs_dropped", 0),
    }
    for k, v in h.get("counts", {}).items():
        values[k] = v
    for k, v in h.get("refused_messages", {}).items():
        values[k] = v
    for k, v in h.get("events", {}).items():
        values[k] = v
    now, before = _refusals(h), _refusals(previous or {})
    period = {k: v - before.get(k, 0) for k, v in now.items()}
    refused = sum(period.values())
    values["refused"] = sum(now.values())
    values["refused_period"] = refused
    for k, v in h.get("params", {}).items():
        values[k] = v
    age = values["measurement_age_s"]
    level = h.get("mismatch_level", OK)
    if level == ERROR:
        message = (f"model mismatch (ERROR) since t = {values['mismatch_error_since_s']:.3f} s: "
                   f"NIS window mean {h['nis_window_mean']:.3g} > {h['nis_bound_error']:.3g}")
    elif level == WARN:
        message = (f"model mismatch (WARN) since t = {values['mismatch_since_s']:.3f} s: "
                   f"NIS window mean {h['nis_window_mean']:.3g} > {hi:.3g}")
    elif h["last_stamp_ns"] is None:
        level, message = WARN, "no measurement taken yet"
    elif isinstance(age, float) and age > stale_after_s:
        level, message = WARN, f"no measurement for {age:.3g} s"
    elif refused:
        worst = max(period, key=period.get)
        level, message = WARN, f"refused {refused} measurement(s) in the last period ({worst} ...)"
    else:
        level, message = OK, "tracking"
    return Status(level, name, message, hardware_id, _values(values))
