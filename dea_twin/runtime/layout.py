"""The twin's output contract: every channel it outputs, and the conversions to messages.

ROS-free. One table, :data:`CHANNELS`, names every quantity the twin outputs once:
its name (the column of every CSV the project writes and the key of its Rerun
series), its unit, the message that carries it (topic, joint, field) and how it is
computed from the state y = [λ, dλ/dt, ξ1, ξ2, ξ3], its derivative f, the voltage in
force U and the packed parameters. The node publishes with it, the recorder and
replay encode and decode with it (:mod:`dea_twin.bag.contract` re-exports these
names), the CSV writers take their headers from it, and the viewers read with it.

State (``sensor_msgs/msg/JointState`` on ``state``), one joint per state of the membrane:

=========  ====================  ======================  =============================
joint      position              velocity                effort (Pa)
=========  ====================  ======================  =============================
stretch    λ (``lambda``)        dλ/dt (``dlambda``)     e·ε(U/H)²λ³ (``stress_elec``)
xi_1..3    ξ_i (``xi1``..)       dξ_i/dt (``dxi1``..)    branch i (``stress_b1``..)
=========  ====================  ======================  =============================

A channel on another topic (:func:`output_topics`) is published as a
``sensor_msgs/msg/JointState`` of its own, one name per channel (``<actuator>/<name>``
in a bank), the values in ``position``, with the stamp of the state message.

Adding an output is one row of :data:`CHANNELS` (with ``topic`` other than
``state`` and a vectorised ``compute``): the node publishes it, bags record it,
``simulate`` and the demo write its column, the Rerun views plot it as
``ROOT/series/<name>``.

Applied input (``std_msgs/msg/Float64MultiArray``): n rows ``[step, voltage_V, cause]``,
``layout.dim = [("change", n, 3n), ("step,voltage_V,cause", 3, 3)]``; the voltage
holds from step k on (:func:`held_voltages`); :data:`CAUSES` says why it changed. A
bank of named actuators (``actuators = [left, right, ...]``) prefixes each joint with
the actuator's name (``left/stretch``, ``left/xi_1``, ...), actuator after actuator,
and its applied-input rows are ``[step, actuator, voltage_V, cause]`` (label
:data:`BANK_APPLIED_LABEL`).

CSV vocabulary: ``t`` (s, printed from the step count as an exact decimal by
:func:`step_time_text`), ``U`` (V, the voltage in force), then the channel names
(:func:`csv_columns`); ``stamp_ns``, ``step``, ``cause`` and ``actuator`` where a file
has them.
"""
from __future__ import annotations

import decimal
import functools
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ..model import N_BRANCHES, P_ELEC, P_J_B, P_SIZE, P_TWO_MU_B

__all__ = ["Channel", "CHANNELS", "STATE_TOPIC_ROLE", "ELECTRICAL_TOPIC_ROLE", "TIME_COLUMN", "INPUT_COLUMN", "INPUT_UNIT",
           "JOINT_NAMES", "CAUSES", "CAUSE_NAMES", "APPLIED_ROWS_LABEL", "APPLIED_LABEL",
           "BANK_APPLIED_LABEL", "joint_names", "bank_applied_dims", "applied_dims",
           "finite_derivative", "state_arrays", "bank_state_arrays", "y_from_arrays", "positions_of",
           "channel", "csv_name", "state_channels", "output_topics", "output_names", "output_values",
           "csv_columns", "channel_table", "held_voltages", "step_time_text", "step_time_text_s",
           "states_csv_header", "write_states_csv", "write_applied_csv"]

#: Topic role of the state message (``<node>/state``).
STATE_TOPIC_ROLE = "state"
#: CSV column of the time (s) and of the voltage in force (V).
TIME_COLUMN = "t"
INPUT_COLUMN = "U"
INPUT_UNIT = "V"


@dataclass(frozen=True)
class Channel:
    """One output of the twin.

    Attributes
    ----------
    name : str
        The one name of the quantity: CSV column, Rerun series key, and the JointState
        entry on a topic other than ``state``.
    unit : str
        SI unit (``-`` for none).
    doc : str
        What it is, in a few words (msgs_doc and the Rerun series label use it).
    topic : str
        Topic role of the message that carries it (``state`` or a relative topic name).
    joint, field : str
        On ``state``: the joint and the JointState array (position, velocity, effort).
        Elsewhere: joint = name, field = position.
    compute : callable
        ``compute(Y, F, U, PT) -> (m,)``, vectorised over rows: Y, F (m, 5) states and
        their derivatives, U (m,) the voltage in force, PT (P_SIZE, m) the packed
        parameters of each row (:func:`dea_twin.model.pack`). F may be None for a
        channel that does not use it (``uses_f`` False).
    uses_f : bool
        Whether `compute` reads F (such channels are not in ``simulate``'s CSV).
    uses_prev : bool
        Whether the value needs the step before (the step-averaged current): `compute`
        then takes a fifth argument ``prev = (λ_{k−1} (m,), U_{k−1} (m,), dt_s)``, NaN
        where there is no step before (the first row of a run or of a reset, a state frozen
        by a fault), or None when no row has one; such rows take the first-row rule
        (U/R_leak).
    state_index : int or None
        Index in y when the channel is a component of the state vector.
    rerun : str or None
        Entity path below the view's root; None: not plotted. Default
        ``series/<name>``.
    color : (int, int, int)
        Series colour in the Rerun views.
    """

    name: str
    unit: str
    doc: str
    topic: str
    joint: str
    field: str
    compute: Callable
    uses_f: bool = False
    uses_prev: bool = False
    state_index: int | None = None
    rerun: str | None = ""
    color: tuple = (120, 120, 120)

    @property
    def rerun_path(self) -> str | None:
        """Entity path below the root (``series/<name>`` unless the row says otherwise)."""
        if self.rerun is None:
            return None
        return self.rerun or f"series/{self.name}"

    @property
    def label(self) -> str:
        """Series label with the unit, e.g. ``stress_b1 [Pa]``."""
        return self.name if self.unit == "-" else f"{self.name} [{self.unit}]"


def _y(i: int) -> Callable:
    return lambda Y, F, U, PT: Y[:, i]


def _f(i: int) -> Callable:
    def rate(Y, F, U, PT):
        ok = np.isfinite(F).all(axis=1)   # the derivative is unknown (NaN) unless all of f is
        return np.where(ok, F[:, i], np.nan)
    return rate


def _electrostatic_stress(Y, F, U, PT):
    lam = Y[:, 0]
    return PT[P_ELEC] * U * U * lam * lam * lam


def _branch_stress(i: int) -> Callable:
    def stress(Y, F, U, PT):   # the operations of dea_twin.model.stresses, in its order
        lam = Y[:, 0]
        il = 1.0 / lam
        l2 = lam * lam
        il2 = il * il
        lm4 = il2 * il2
        lm5 = lm4 * il
        x = Y[:, 2 + i]
        ix = 1.0 / x
        ix2 = ix * ix
        x2 = x * x
        x4 = x2 * x2
        d = 1.0 - (2.0 * l2 * ix2 + lm4 * x4 - 3.0) * (1.0 / PT[P_J_B])
        return PT[P_TWO_MU_B + i] * (lam * ix2 - lm5 * x4) * (1.0 / d)
    return stress


_XI_COLORS = ((200, 60, 60), (150, 80, 200), (90, 90, 90))

#: Topic role of the electrical outputs (``<node>/electrical``): what the rig measures.
ELECTRICAL_TOPIC_ROLE = "electrical"


def _elec(fn_name: str) -> Callable:
    def compute(Y, F, U, PT):   # dea_twin.electrical's function, on the rows
        from .. import electrical
        lam = Y[:, 0]
        fn = getattr(electrical, fn_name)
        return fn(lam, PT) if fn_name == "capacitance" else fn(lam, U, PT)
    return compute


def _elec_current(Y, F, U, PT, prev):
    from .. import electrical
    if prev is None:   # no step before these rows (a run's or a reset's first): U/R_leak
        nan = np.full(Y.shape[0], np.nan)
        prev = (nan, nan, 0.0)
    lam_prev, u_prev, dt_s = prev
    return electrical.electrical_rows(Y[:, 0], U, lam_prev, u_prev, dt_s, PT).current


def _elec_power(Y, F, U, PT, prev):
    return U * _elec_current(Y, F, U, PT, prev)


def _electrical_topic(Y, F, U, PT, prev):
    """Every channel of the electrical topic at once, (m, 7): one
    :func:`dea_twin.electrical.electrical_rows` instead of one per channel (the current
    once, not again for the power); the same operations, so the same bits as each row's
    ``compute`` (tests/test_electrical.py holds them to each other)."""
    from .. import electrical
    if prev is None:
        nan = np.full(Y.shape[0], np.nan)
        prev = (nan, nan, 0.0)
    lam_prev, u_prev, dt_s = prev
    rows = electrical.electrical_rows(Y[:, 0], U, lam_prev, u_prev, dt_s, PT)
    return np.column_stack(rows.columns())


#: Topics whose channels are computed together (topic role -> ``compute(Y, F, U, PT, prev)``
#: returning the values of all its channels, in table order); the others channel by channel.
_TOPIC_COMPUTE = {ELECTRICAL_TOPIC_ROLE: _electrical_topic}


_ELEC_COLORS = {"capacitance": (40, 120, 220), "charge": (40, 170, 90), "current": (230, 120, 30),
                "power": (200, 60, 60), "energy": (150, 80, 200), "field": (90, 90, 90),
                "breakdown_margin": (220, 30, 30)}


def _electrical_channels() -> tuple:
    from ..electrical import CHANNELS as ELEC
    out = []
    for name, unit, doc in ELEC:
        if name in ("current", "power"):
            compute, prev = (_elec_current if name == "current" else _elec_power), True
        else:
            compute, prev = _elec({"energy": "stored_energy"}.get(name, name)), False
        out.append(Channel(name, unit, doc, ELECTRICAL_TOPIC_ROLE, name, "position", compute,
                           uses_prev=prev, rerun=f"electrical/{name}", color=_ELEC_COLORS[name]))
    return tuple(out)


#: Every output of the twin, in publishing order. The ``state`` rows fix the joints and
#: arrays of the state message (:func:`state_arrays` builds them; a test holds it to
#: these rows bit for bit).
CHANNELS: tuple[Channel, ...] = (
    Channel("lambda", "-", "in-plane stretch λ", STATE_TOPIC_ROLE, "stretch", "position", _y(0),
            state_index=0, rerun="series/stretch", color=(40, 120, 220)),
    Channel("dlambda", "1/s", "stretch rate dλ/dt", STATE_TOPIC_ROLE, "stretch", "velocity", _y(1),
            state_index=1, rerun="series/stretch_rate", color=(40, 170, 90)),
    *(Channel(f"xi{i + 1}", "-", f"viscous stretch ξ{i + 1} of Maxwell branch {i + 1}",
              STATE_TOPIC_ROLE, f"xi_{i + 1}", "position", _y(2 + i), state_index=2 + i,
              rerun=f"series/xi/{i + 1}", color=_XI_COLORS[i]) for i in range(N_BRANCHES)),
    *(Channel(f"dxi{i + 1}", "1/s", f"flow rate dξ{i + 1}/dt of Maxwell branch {i + 1}",
              STATE_TOPIC_ROLE, f"xi_{i + 1}", "velocity", _f(2 + i), uses_f=True, rerun=None)
      for i in range(N_BRANCHES)),
    Channel("stress_elec", "Pa", "electrostatic stress e·ε(U/H)²λ³", STATE_TOPIC_ROLE, "stretch",
            "effort", _electrostatic_stress, rerun="stress/electrostatic", color=(230, 120, 30)),
    *(Channel(f"stress_b{i + 1}", "Pa", f"stress of Maxwell branch {i + 1}", STATE_TOPIC_ROLE,
              f"xi_{i + 1}", "effort", _branch_stress(i), rerun=f"stress/branch_{i + 1}",
              color=_XI_COLORS[i]) for i in range(N_BRANCHES)),
    *_electrical_channels(),
)

_FIELDS = ("position", "velocity", "effort")


def channel(name: str) -> Channel:
    """The channel called `name` (KeyError naming the known ones otherwise)."""
    for c in CHANNELS:
        if c.name == name:
            return c
    raise KeyError(f"no output channel {name!r} (known: {', '.join(c.name for c in CHANNELS)})")


def csv_name(joint: str, field: str) -> str:
    """The channel name (CSV column) of a state-message entry, e.g. ("xi_1", "velocity") -> dxi1."""
    for c in state_channels():
        if c.joint == joint and c.field == field:
            return c.name
    raise KeyError(f"the state message has no {field} entry for joint {joint!r}")


def state_channels() -> tuple[Channel, ...]:
    """The rows of :data:`CHANNELS` carried by the state message."""
    return tuple(c for c in CHANNELS if c.topic == STATE_TOPIC_ROLE)


def _joint_names() -> tuple[str, ...]:
    out: list[str] = []
    for c in state_channels():
        if c.joint not in out:
            out.append(c.joint)
    return tuple(out)


def output_topics() -> dict[str, tuple[Channel, ...]]:
    """Topic role -> its channels, for every topic other than ``state``, in table order."""
    out: dict[str, list[Channel]] = {}
    for c in CHANNELS:
        if c.topic != STATE_TOPIC_ROLE:
            out.setdefault(c.topic, []).append(c)
    return {k: tuple(v) for k, v in out.items()}


def output_names(topic: str, actuators: Sequence[str] = ()) -> tuple[str, ...]:
    """JointState names of an output topic: its channel names, ``<actuator>/<name>`` in a bank."""
    names = tuple(c.name for c in output_topics()[topic])
    if not actuators:
        return names
    return tuple(f"{a}/{n}" for a in actuators for n in names)


def _rows(Y, U, PT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Y = np.atleast_2d(np.asarray(Y, dtype=np.float64))
    U = np.broadcast_to(np.asarray(U, dtype=np.float64), (Y.shape[0],))
    PT = np.asarray(PT, dtype=np.float64)
    if PT.ndim == 1:
        PT = PT.reshape(P_SIZE, 1)
    return Y, U, PT


def _prev_rows(prev):
    if prev is None:
        return None
    return (np.asarray(prev[0], dtype=np.float64).reshape(-1),
            np.asarray(prev[1], dtype=np.float64).reshape(-1), float(prev[2]))


def output_values(topic: str, Y, U, PT, F=None, prev=None, *, topic_compute: bool = True
                  ) -> np.ndarray:
    """Values of the channels of `topic` for each row, shape (m, n_channels).

    `Y` (m, 5) states, `U` (m,) voltages in force, `PT` packed parameters, shape
    (P_SIZE,) (shared) or (P_SIZE, m); `F` (m, 5) derivatives where a channel uses them;
    `prev` ``(λ_{k−1}, U_{k−1}, dt_s)`` one step before each row for the channels that use
    it (``uses_prev``; NaN values without it). `topic_compute` False evaluates each
    channel's own ``compute`` even where the topic has a joint one (the same values).
    """
    Y, U, PT = _rows(Y, U, PT)
    chans = output_topics()[topic] if topic != STATE_TOPIC_ROLE else state_channels()
    together = _TOPIC_COMPUTE.get(topic) if topic_compute else None
    if together is not None:
        return together(Y, None, U, PT, _prev_rows(prev))
    out = np.empty((Y.shape[0], len(chans)))
    Fa = None if F is None else np.atleast_2d(np.asarray(F, dtype=np.float64))
    for j, c in enumerate(chans):
        if c.uses_f and Fa is None:
            raise ValueError(f"channel {c.name!r} needs the derivatives `F`")
        if c.uses_prev:
            out[:, j] = c.compute(Y, Fa, U, PT, _prev_rows(prev))
        else:
            out[:, j] = c.compute(Y, Fa, U, PT)
    return out


def csv_columns(*, with_rates: bool = True) -> tuple[str, ...]:
    """``t, U`` and the channel names: the columns of a CSV of outputs, in table order.

    ``with_rates=False`` leaves out the channels that need dy/dt (``simulate``, which
    samples states only: ``t,U,lambda,dlambda,xi1,xi2,xi3`` plus every channel of an
    output topic).
    """
    return (TIME_COLUMN, INPUT_COLUMN, *(c.name for c in CHANNELS
                                         if with_rates or not (c.uses_f or (
                                             c.topic == STATE_TOPIC_ROLE and c.state_index is None))))


def channel_table() -> str:
    """The table as Markdown (name, unit, topic, joint/field, meaning), for msgs_doc."""
    lines = ["| column | unit | topic | joint / field | meaning |", "|---|---|---|---|---|",
             f"| `{TIME_COLUMN}` | s | (stamp) | header.stamp | time of the step, k·dt |",
             f"| `{INPUT_COLUMN}` | {INPUT_UNIT} | applied_input | voltage_V | voltage in force |"]
    for c in CHANNELS:
        lines.append(f"| `{c.name}` | {c.unit} | {c.topic} | {c.joint} / {c.field} | {c.doc} |")
    return "\n".join(lines)


def _fixed_point(n: int, places: int) -> str:
    """The decimal text of n·10^-places, with at least one digit after the point."""
    sign = "-" if n < 0 else ""
    n = abs(n)
    if places <= 0:
        return f"{sign}{n * 10 ** -places}.0"
    whole, frac = divmod(n, 10 ** places)
    if not frac:
        return f"{sign}{whole}.0"
    return f"{sign}{whole}.{frac:0{places}d}".rstrip("0")


def step_time_text(step: int, dt_ns: int) -> str:
    """The time k·dt (s) of step `step` as an exact decimal, e.g. ``0.015``, ``2.0``.

    Printed from the integers, so a CSV never shows the float noise of k·dt
    (``0.015000000000000001``); ``float()`` of the text is the nearest double, and
    whole seconds read as Python prints floats (``2.0``).
    """
    return _fixed_point(int(step) * int(dt_ns), 9)


@functools.lru_cache(maxsize=64)
def _decimal_of(dt_s: float) -> tuple[int, int]:
    """(mantissa, places) with dt_s's shortest decimal = mantissa·10^-places."""
    sign, digits, exponent = decimal.Decimal(repr(float(dt_s))).as_tuple()
    mant = int("".join(map(str, digits)) or "0")
    return (-mant if sign else mant), -int(exponent)


def step_time_text_s(step: int, dt_s: float) -> str:
    """:func:`step_time_text` for a step length given in seconds: k times the shortest
    decimal of `dt_s`, exactly (an extreme step falls back to the float's repr)."""
    mant, places = _decimal_of(dt_s)
    if places > 40:
        return repr(float(step) * float(dt_s))
    return _fixed_point(int(step) * mant, places)


#: Joint names of the ``state`` message, in the order of its arrays.
JOINT_NAMES = _joint_names()

#: Cause codes of the applied-input rows (live topic and bag channel alike).
CAUSES = {"start": 0, "command": 1, "timeout": 2, "reset": 3}
CAUSE_NAMES = {v: k for k, v in CAUSES.items()}

APPLIED_ROWS_LABEL = "change"
APPLIED_LABEL = "step,voltage_V,cause"
#: A bank's applied-input rows carry the actuator's index (its place in `actuators`).
BANK_APPLIED_LABEL = "step,actuator,voltage_V,cause"


def joint_names(actuators: Sequence[str] = ()) -> tuple[str, ...]:
    """Joint names of the ``state`` message: :data:`JOINT_NAMES`, or ``<name>/stretch``,
    ``<name>/xi_1`` … for each actuator of a bank, actuator after actuator."""
    if not actuators:
        return JOINT_NAMES
    return tuple(f"{a}/{j}" for a in actuators for j in JOINT_NAMES)


def bank_applied_dims(n: int) -> tuple[tuple[str, int, int], tuple[str, int, int]]:
    """``layout.dim`` of a bank's applied-input message with `n` rows of 4."""
    return ((APPLIED_ROWS_LABEL, n, 4 * n), (BANK_APPLIED_LABEL, 4, 4))


def applied_dims(n: int) -> tuple[tuple[str, int, int], tuple[str, int, int]]:
    """``layout.dim`` (label, size, stride) of an applied-input message with `n` rows."""
    return ((APPLIED_ROWS_LABEL, n, 3 * n), (APPLIED_LABEL, 3, 3))


def held_voltages(steps, voltages, at, u0: float = 0.0) -> np.ndarray:
    """The voltage in force at each step of `at`, from applied-input rows.

    Parameters
    ----------
    steps, voltages : array_like, shape (n,)
        Applied-input rows in recording order: `voltages[j]` holds from step `steps[j]`
        on, until the next row's step; of several rows at one step the last one holds.
    at : array_like of int
        Step indices to evaluate at.
    u0 : float
        The voltage before the first row (0 V: the rest state).

    Returns
    -------
    ndarray, shape of `at`
    """
    s = np.asarray(steps, dtype=np.int64).reshape(-1)
    v = np.asarray(voltages, dtype=np.float64).reshape(-1)
    k = np.asarray(at, dtype=np.int64)
    if s.size == 0:
        return np.full(k.shape, float(u0))
    o = np.argsort(s, kind="stable")
    s, v = s[o], v[o]
    i = np.searchsorted(s, k, side="right") - 1
    return np.where(i >= 0, v[np.clip(i, 0, None)], float(u0))


def finite_derivative(y: Sequence[float], f: Sequence[float]) -> list[float]:
    """`f` as floats, or ``[y[1], nan, nan, nan, nan]`` when it is not finite (unknown)."""
    ff = [float(v) for v in f]
    if not all(map(math.isfinite, ff)):
        ff = [float(y[1]), math.nan, math.nan, math.nan, math.nan]
    return ff


def state_arrays(y: Sequence[float], f: Sequence[float], voltage_V: float,
                 params) -> tuple[list, list, list]:
    """Position, velocity and effort arrays of the ``state`` message at step k.

    The scalar fast path of the single twin: the ``state`` rows of :data:`CHANNELS`
    evaluated on one state (a test holds the two to each other bit for bit).

    Parameters
    ----------
    y : array_like, shape (5,)
        State [λ, dλ/dt, ξ1, ξ2, ξ3] at step k (``FixedStepDP5.y``).
    f : array_like, shape (5,)
        dy/dt the integrator holds at k (``FixedStepDP5.f``, the FSAL derivative of
        the last step; zeros right after a reset).
    voltage_V : float
        The voltage held from step k on (after the changes applied at k).
    params : Params or ndarray
        The parameters, or their packed array (:func:`dea_twin.model.pack`).

    Returns
    -------
    position : [λ, ξ1, ξ2, ξ3]
    velocity : [dλ/dt, dξ1/dt, dξ2/dt, dξ3/dt] = [y[1], f[2], f[3], f[4]]
        (NaN for the dξ/dt when `f` is not finite)
    effort : :func:`dea_twin.model.stresses` at (`y`, `voltage_V`), Pa
    """
    from ..model import pack, stresses
    yy = [float(v) for v in y]
    ff = finite_derivative(yy, f)
    position = [yy[0], yy[2], yy[3], yy[4]]
    velocity = [yy[1], ff[2], ff[3], ff[4]]
    P = params if isinstance(params, np.ndarray) else pack(params)
    effort = stresses(yy, float(voltage_V), P).tolist()
    return position, velocity, effort


def positions_of(y) -> np.ndarray:
    """The ``position`` entries of the state message from states y, shape (..., n_joints)."""
    idx = [channel(csv_name(j, "position")).state_index for j in JOINT_NAMES]
    return np.asarray(y, dtype=np.float64)[..., idx]


def y_from_arrays(position, velocity) -> np.ndarray:
    """The states y = [λ, dλ/dt, ξ1, ξ2, ξ3] of state messages, shape (m, 5).

    `position` and `velocity` are arrays of shape (m, n_joints) (or (n_joints,) for one
    message), in :data:`JOINT_NAMES` order; the ``state_index`` rows of
    :data:`CHANNELS` say where each entry of y is.
    """
    arrays = {"position": np.atleast_2d(np.asarray(position, dtype=np.float64)),
              "velocity": np.atleast_2d(np.asarray(velocity, dtype=np.float64))}
    m = arrays["position"].shape[0]
    y = np.empty((m, 5))
    for c in state_channels():
        if c.state_index is not None:
            y[:, c.state_index] = arrays[c.field][:, JOINT_NAMES.index(c.joint)]
    return y


def bank_state_arrays(Y: np.ndarray, F: np.ndarray, U: np.ndarray, PT: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``state`` arrays of every actuator of a bank at once, each (N, n_joints).

    `Y`, `F` (N, 5), `U` (N,), `PT` the packed parameters, shape (P_SIZE, N): the
    ``state`` rows of :data:`CHANNELS`, whose arithmetic is that of
    :func:`dea_twin.model.stresses`, operation for operation, so each row equals the
    single twin's arrays (:func:`state_arrays`) bit for bit. The three branches are
    evaluated together on (N, 3) columns (the same operations on the same operands as
    each branch's row; tests/test_runtime_bank_engine.py holds this to the table).
    """
    Y, U, PT = _rows(Y, U, PT)
    F = np.atleast_2d(np.asarray(F, dtype=np.float64))
    n = Y.shape[0]
    lam = Y[:, 0]
    pos = np.empty((n, len(JOINT_NAMES)))
    vel = np.empty((n, len(JOINT_NAMES)))
    eff = np.empty((n, len(JOINT_NAMES)))
    pos[:, 0] = lam
    pos[:, 1:] = Y[:, 2:5]
    vel[:, 0] = Y[:, 1]
    ok = np.isfinite(F).all(axis=1)   # the derivative is unknown (NaN) unless all of f is
    vel[:, 1:] = np.where(ok[:, None], F[:, 2:5], np.nan)
    eff[:, 0] = _electrostatic_stress(Y, F, U, PT)
    lamc = lam[:, None]
    il = 1.0 / lamc
    l2 = lamc * lamc
    il2 = il * il
    lm4 = il2 * il2
    lm5 = lm4 * il
    x = Y[:, 2:5]
    ix = 1.0 / x
    ix2 = ix * ix
    x2 = x * x
    x4 = x2 * x2
    d = 1.0 - (2.0 * l2 * ix2 + lm4 * x4 - 3.0) * (1.0 / PT[P_J_B])[:, None]
    eff[:, 1:] = PT[P_TWO_MU_B:P_TWO_MU_B + N_BRANCHES].T * (lamc * ix2 - lm5 * x4) * (1.0 / d)
    return pos, vel, eff


def bank_message_arrays(Y: np.ndarray, F: np.ndarray, U: np.ndarray, PT: np.ndarray,
                        prev=None, *, compiled: bool = True
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """A bank's message arrays: :func:`bank_state_arrays` and the values of every output
    topic (:func:`output_values`, topic role -> (N, n_channels)), the same bits.

    `prev` ``(λ_{k−1}, U_{k−1}, dt_s)`` as :func:`output_values` takes it. Where numba
    compiles and `compiled` (False for a bank on the python backend), the state arrays and
    the electrical topic come from one pass over the actuators
    (:func:`dea_twin.bank.kernel.message_rows`, a copy that tests/test_physics_copies.py
    holds to these functions) instead of a few dozen array operations; any other topic, and
    every one without numba, from the functions themselves.
    """
    from ..bank import kernel as BK
    topics = output_topics()
    if not (compiled and BK.NUMBA) or ELECTRICAL_TOPIC_ROLE not in topics:
        return (*bank_state_arrays(Y, F, U, PT),
                {t: output_values(t, Y, U, PT, F, prev=prev) for t in topics})
    Y, U, PT = _rows(Y, U, PT)
    n = Y.shape[0]
    if prev is None:
        lam_prev = u_prev = np.full(n, np.nan)
        dt_s = 0.0
    else:
        lam_prev, u_prev, dt_s = _prev_rows(prev)
    pos, vel, eff = (np.empty((n, len(JOINT_NAMES))) for _ in range(3))
    elec = np.empty((n, len(topics[ELECTRICAL_TOPIC_ROLE])))
    # rows (5, N), C-ordered: a bank's (N, 5) copies are column-major, so no copy is made;
    # every array C-ordered and writable (a read-only view, e.g. from _rows' broadcast, is
    # another numba signature: a compile at the first state)
    def c(x):
        return np.require(x, np.float64, "CW")
    F = np.atleast_2d(np.asarray(F, dtype=np.float64))
    BK.message_rows(c(Y.T), c(F.T), c(U), c(PT), c(lam_prev), c(u_prev), float(dt_s),
                    pos, vel, eff, elec)
    values = {t: elec if t == ELECTRICAL_TOPIC_ROLE else output_values(t, Y, U, PT, F, prev=prev)
              for t in topics}
    return pos, vel, eff, values


def _bank_state_arrays_by_table(Y, F, U, PT) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`bank_state_arrays` channel by channel from :data:`CHANNELS` (its reference)."""
    Y, U, PT = _rows(Y, U, PT)
    values = output_values(STATE_TOPIC_ROLE, Y, U, PT, F)
    n = Y.shape[0]
    out = {f: np.full((n, len(JOINT_NAMES)), np.nan) for f in _FIELDS}
    for j, c in enumerate(state_channels()):
        out[c.field][:, JOINT_NAMES.index(c.joint)] = values[:, j]
    return out["position"], out["velocity"], out["effort"]


# --- CSV files of received states and applied inputs ---------------------------------------
def states_csv_header() -> tuple[str, ...]:
    """``stamp_ns, step, t, U`` and every channel name: the demo's ``states.csv``."""
    return ("stamp_ns", "step", *csv_columns())


def write_states_csv(path, stamps_ns, steps, dt_ns: int, u_V, arrays, outputs=None) -> None:
    """Write a ``states.csv`` of received state messages (:func:`states_csv_header`).

    Parameters
    ----------
    stamps_ns, steps : array_like of int, shape (m,)
    dt_ns : int
        Step length; ``t`` is printed from ``step · dt_ns`` exactly.
    u_V : array_like, shape (m,)
        The voltage in force at each state (:func:`held_voltages`).
    arrays : array_like, shape (m, 3 · n_joints)
        Each message's position, velocity and effort, in :data:`JOINT_NAMES` order.
    outputs : dict, optional
        Topic role -> (m, n_channels) values of the output topics (NaN where a state
        had no message on that topic); missing topics are written as NaN.
    """
    import csv
    arrays = np.asarray(arrays, dtype=np.float64).reshape(len(steps), 3 * len(JOINT_NAMES))
    nj = len(JOINT_NAMES)
    cols = []
    for c in state_channels():
        cols.append(arrays[:, _FIELDS.index(c.field) * nj + JOINT_NAMES.index(c.joint)])
    for topic, chans in output_topics().items():
        vals = (outputs or {}).get(topic)
        vals = np.full((len(steps), len(chans)), np.nan) if vals is None else np.asarray(vals)
        cols.extend(vals.T)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(states_csv_header())
        for i, k in enumerate(np.asarray(steps).tolist()):
            w.writerow([int(stamps_ns[i]), int(k), step_time_text(k, dt_ns), repr(float(u_V[i])),
                        *(repr(float(c[i])) for c in cols)])


def write_applied_csv(path, rows, dt_ns: int, actuators: Sequence[str] = ()) -> None:
    """Write an ``applied_inputs.csv``: ``step, t, U, cause`` (a bank: ``step, actuator, t, U,
    cause``), one row per applied-input row (step, voltage, cause) or (step, actuator,
    voltage, cause), in the given order."""
    import csv
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        if actuators:
            w.writerow(["step", "actuator", TIME_COLUMN, INPUT_COLUMN, "cause"])
            for k, a, v, c in rows:
                w.writerow([k, actuators[a], step_time_text(k, dt_ns), repr(float(v)),
                            CAUSE_NAMES.get(c, str(c))])
        else:
            w.writerow(["step", TIME_COLUMN, INPUT_COLUMN, "cause"])
            for k, v, c in rows:
                w.writerow([k, step_time_text(k, dt_ns), repr(float(v)), CAUSE_NAMES.get(c, str(c))])
