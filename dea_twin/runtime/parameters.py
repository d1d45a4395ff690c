"""The twin node's parameters as one table: name, default, range, read-only flag, when it applies.

ROS-free. The node (:mod:`dea_twin.node.twin_node`) declares one ROS parameter
per :class:`ParamSpec` (descriptor, range and read-only flag from the table),
and every rule that depends only on the table lives here as a pure function
that tests call without ROS: :func:`coerce` (an integer given for a double
parameter is taken as that double, the way ROS users type ``-p rate:=500``),
:func:`check` (type and range, one line naming the parameter and the remedy).

``applies`` says when a change takes effect:

* ``configure`` — read when the node is configured; changeable only while it is
  unconfigured (deactivate and clean up first);
* ``live`` — changeable at any time, applied by the running twin at once;
* ``start`` — read once when the node is constructed (read-only).
"""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Any, Sequence

__all__ = ["ParamSpec", "PARAMETERS", "BY_NAME", "OBSERVER_SETTINGS", "observer_settings", "coerce",
           "check", "ParameterValueError", "undeclared"]


class ParameterValueError(ValueError):
    """A parameter value has the wrong type or is out of range; the message says which and why."""


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter.

    Attributes
    ----------
    name : str
    default : bool, float, str or tuple of str
        Also fixes the type (a tuple is a string array).
    description : str
        What it does, with its unit.
    applies : {"configure", "live", "start"}
    low, high : float, optional
        Inclusive range of a double parameter.
    """

    name: str
    default: Any
    description: str
    applies: str = "start"
    low: float | None = None
    high: float | None = None

    def __post_init__(self) -> None:
        if self.applies not in ("configure", "live", "start"):
            raise ValueError(f"`applies` of {self.name!r} must be configure, live or start")

    @property
    def kind(self) -> str:
        """``bool``, ``double``, ``string`` or ``string_array``."""
        d = self.default
        if isinstance(d, bool):
            return "bool"
        if isinstance(d, int):
            return "integer"
        if isinstance(d, float):
            return "double"
        if isinstance(d, tuple):
            return "string_array"
        return "string"

    @property
    def read_only(self) -> bool:
        return self.applies == "start"

    def full_description(self) -> str:
        tail = {"configure": " Configure-time: changeable only while the node is unconfigured.",
                "live": "", "start": " Read-only: set it at start (--ros-args -p NAME:=VALUE)."}
        return self.description + tail[self.applies]


_CFG, _LIVE = "configure", "live"

#: Every parameter of the twin node, in declaration order.
PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("actuators", (), "Names of a bank's actuators, in order (e.g. [left, right]): each "
              "has its own parameters (the [actuators.<name>] tables of params_file on top of "
              "the base set), <name>/voltage_cmd topic and <name>/reset service, and all take "
              "the commands topic; empty (default): the single twin with today's topics and "
              "layout, unless params_file has [actuators.*] tables (then those, in file order)."),
    ParamSpec("joint_name", "dea", "The single twin's joint in joint_states and joint_commands "
              "(the URDF joint ros2_control drives); a bank's joints are its actuators."),
    ParamSpec("preset", "vhb4910", "Parameter preset (see `dea-twin presets`).", _CFG),
    ParamSpec("params_file", "", "TOML/YAML parameter file on top of `preset` ('' = none).", _CFG),
    ParamSpec("dt", 0.0, "Fixed step (s), a whole number of nanoseconds; 0 = the preset's "
              "recommended step (or, when a params file makes that step unstable, a step "
              "below the stability bound). Must be within the explicit stability bound for "
              "0..voltage_limit.", _CFG, 0.0, 0.01),
    ParamSpec("initial_stretch", 0.0, "Pre-stretch λ0 (-): initial stretch and the U = 0 "
              "equilibrium (dead load re-derived); 0 = from the preset.", _CFG, 0.0, 20.0),
    ParamSpec("publish_rate", 500.0, "State publish rate (Hz); the period is rounded to a whole "
              "number of steps.", _LIVE, 0.1, 100000.0),
    ParamSpec("command_timeout", 0.0, "A command older than this (s) falls back to 0 V and is "
              "reported; 0 disables.", _LIVE, 0.0, 3600.0),
    ParamSpec("voltage_limit", 5000.0, "|U| above this (V) is clamped and counted; dt is checked "
              "against the stability bound up to this voltage.", _LIVE, 1.0, 100000.0),
    ParamSpec("allow_negative", False, "Accept negative voltages (the model depends on U² "
              "only); false: refuse and count them.", _LIVE),
    ParamSpec("gent_margin", 0.02, "Fault when a Gent denominator falls below this (1 unloaded, "
              "0 locked).", _LIVE, 0.0, 0.99),
    ParamSpec("real_time_factor", 1.0, "Lockstep pace: N× real time; 0 = as fast as possible. "
              "Ignored in real-time mode.", _LIVE, 0.0, 1e6),
    ParamSpec("lockstep", False, "Run decoupled from wall time at `real_time_factor`, stamping "
              "with sim time."),
    ParamSpec("command_wait", 0.0, "Lockstep only: after each published state wait up to this "
              "long (wall-clock s) for a command before going on (0 = never wait): a controller "
              "that answers every state then acts at that state's step whatever the load; a "
              "wait that runs out is counted (command_waits_timed_out).", "start", 0.0, 60.0),
    ParamSpec("publish_clock", False, "Publish /clock with the sim time and stamp with it (the "
              "node is the time source)."),
    ParamSpec("engine_process", False, "Run the integration in a process of its own "
              "(true), which publishes the states from a node <name>_engine; this node keeps "
              "the subscriptions, services, parameters, diagnostics and the recording, and its "
              "other threads never hold the GIL the integration needs. For a large bank in "
              "real time."),
    ParamSpec("cmd_reliability", "best_effort", "QoS reliability of the voltage_cmd "
              "subscription: best_effort|reliable."),
    ParamSpec("state_reliability", "best_effort", "QoS reliability of the state publisher: "
              "best_effort|reliable."),
    ParamSpec("diagnostics_period", 1.0, "Period of /diagnostics (s).", "start", 0.05, 60.0),
    ParamSpec("autostart", True, "Configure and activate on start."),
    ParamSpec("hardware_id", "", "DiagnosticStatus.hardware_id ('' = node name)."),
    ParamSpec("frame_id", "", "header.frame_id of the state messages."),
    ParamSpec("record_path", "", "Record the run to this MCAP bag (voltage_cmd, state, "
              "/diagnostics, applied inputs, metadata); '' = no recording."),
    ParamSpec("rerun_save", "", "Stream the live Rerun views into this .rrd file; '' = off."),
    ParamSpec("rerun_serve", False, "Serve the live Rerun views over gRPC (and the web viewer) "
              "on loopback."),
    ParamSpec("rerun_spawn", False, "Spawn a local Rerun viewer (needs a display; reported once "
              "and ignored without one)."),
    ParamSpec("foxglove_port", 0, "Serve the node's topics live to the Foxglove app over its "
              "WebSocket protocol on ws://127.0.0.1:PORT (same ros2msg schemas and CDR as the "
              "bag; 8765 is Foxglove's default); 0 = off.", "start", 0, 65535),
    ParamSpec("estimator", False, "Run the state and parameter observer (an EKF, "
              "msgs_doc/observer.md) alongside the twin: measurement in; estimate, "
              "estimate_covariance, innovation and an estimator status in /diagnostics out."),
    ParamSpec("measurement_noise", 1e-3, "Standard deviation of the measured stretch (-), > 0.",
              "start", 0.0, 1.0),
    ParamSpec("capacitance_noise_rel", 1e-3, "Standard deviation of a measured capacitance "
              "(self-sensing entry `capacitance`, F), relative to the capacitance at rest, > 0.",
              "start", 0.0, 1.0),
    ParamSpec("process_noise_lambda", 0.0, "Process noise of λ: square root of its white-noise "
              "spectral density (1/√s).", "start", 0.0, 100.0),
    ParamSpec("process_noise_dlambda", 2.0, "Process noise of dλ/dt (1/s/√s).", "start",
              0.0, 1e4),
    ParamSpec("process_noise_xi", 2e-3, "Process noise of each ξ_i (1/√s).", "start", 0.0, 100.0),
    ParamSpec("process_noise_param", 2e-3, "Random-walk speed of each tracked parameter scale "
              "(1/√s: its σ grows by this × √t).", "start", 0.0, 10.0),
    ParamSpec("estimate_params", (), "Parameter scales tracked by the observer (random walks), "
              "any of mu_alpha_scale, eta_beta_scale, eta_alpha_scale, electrostatic_scale; "
              "empty: the states only."),
    ParamSpec("estimator_max_latency", 0.25, "A measurement up to this much (s) older than the "
              "newest one taken is still put in its place; older ones are refused (too_old).",
              "start", 0.0, 10.0),
    ParamSpec("measurement_reliability", "best_effort", "QoS reliability of the measurement "
              "subscription: best_effort (accepts both kinds of publishers)|reliable."),
)

#: Node parameter -> :class:`dea_twin.observer.filter.ObserverConfig` field, for the observer.
OBSERVER_SETTINGS: dict[str, str] = {
    "measurement_noise": "measurement_noise",
    "capacitance_noise_rel": "capacitance_noise_rel",
    "process_noise_lambda": "process_noise_lambda",
    "process_noise_dlambda": "process_noise_dlambda",
    "process_noise_xi": "process_noise_xi",
    "process_noise_param": "process_noise_param",
    "estimate_params": "estimate_params",
    "estimator_max_latency": "max_latency_s",
}

BY_NAME: dict[str, ParamSpec] = {p.name: p for p in PARAMETERS}

_CHOICES = {"cmd_reliability": ("best_effort", "reliable"),
            "state_reliability": ("best_effort", "reliable"),
            "measurement_reliability": ("best_effort", "reliable")}


def coerce(name: str, value: Any) -> Any:
    """The value a parameter takes from `value`: an integer for a double becomes that double.

    Values of another type are returned unchanged (:func:`check` refuses them).
    """
    spec = BY_NAME.get(name)
    if (spec is not None and spec.kind == "double" and isinstance(value, int)
            and not isinstance(value, bool)):
        return float(value)
    return value


def check(name: str, value: Any) -> None:
    """Raise :class:`ParameterValueError` when `value` does not fit parameter `name`."""
    spec = BY_NAME.get(name)
    if spec is None:
        return
    kind = spec.kind
    ok = {"bool": isinstance(value, bool),
          "double": isinstance(value, float),
          "integer": isinstance(value, int) and not isinstance(value, bool),
          "string": isinstance(value, str),
          "string_array": isinstance(value, (list, tuple))
          and all(isinstance(v, str) for v in value)}[kind]
    if not ok:
        raise ParameterValueError(f"`{name}` must be a {kind.replace('_', ' ')}, got {value!r}")
    if kind == "integer" and spec.low is not None and not spec.low <= value <= spec.high:
        raise ParameterValueError(f"`{name}` = {value} is out of range; use a value in "
                                  f"[{spec.low:g}, {spec.high:g}]")
    if kind == "double":
        if not math.isfinite(value):
            raise ParameterValueError(f"`{name}` must be finite, got {value!r}")
        if (spec.low is not None and value < spec.low) or (spec.high is not None and value > spec.high):
            raise ParameterValueError(f"`{name}` = {value:g} is out of range; use a value in "
                                      f"[{spec.low:g}, {spec.high:g}]")
    if name in _CHOICES and value not in _CHOICES[name]:
        raise ParameterValueError(f"`{name}` must be one of {', '.join(_CHOICES[name])}, "
                                  f"got {value!r}")


def observer_settings(value_of) -> dict[str, Any]:
    """The observer's settings from the node's parameters (``value_of(name)``), by
    :data:`OBSERVER_SETTINGS`: keyword arguments of ``ObserverConfig.from_mapping``."""
    out: dict[str, Any] = {}
    for name, key in OBSERVER_SETTINGS.items():
        v = value_of(name)
        out[key] = tuple(v or ()) if BY_NAME[name].kind == "string_array" else v
    return out


def undeclared(given: Sequence[str], declared: Sequence[str]) -> list[str]:
    """One warning per name in `given` (parameters passed at start, e.g. from
    ``--params-file``) that is not in `declared`, naming the closest declared one.

    ROS ignores such a parameter without a word; a typo (``publish_rte``) would
    otherwise leave the default in force unnoticed.
    """
    known = set(declared)
    out = []
    for name in given:
        if name in known:
            continue
        close = difflib.get_close_matches(name, list(declared), n=1, cutoff=0.6)
        hint = (f"did you mean `{close[0]}`?" if close
                else "see msgs_doc/node.md for the node's parameters")
        out.append(f"parameter `{name}` is not a parameter of this node and is ignored; {hint}")
    return out
