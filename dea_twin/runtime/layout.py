"""The one definition of what the twin's messages hold: joint names, arrays, cause codes.

ROS-free. The node publishes with it, the recorder and replay encode and decode
with it (:mod:`dea_twin.bag.contract` re-exports these names), and the viewers
read with it.

State (``sensor_msgs/msg/JointState``), one joint per state of the membrane:

=========  ====================  ======================  =============================
joint      position              velocity                effort (Pa)
=========  ====================  ======================  =============================
stretch    λ                     dλ/dt (1/s)             electrostatic e·ε(U/H)²λ³
xi_1..3    ξ_i                   dξ_i/dt (1/s)           stress of Maxwell branch i
=========  ====================  ======================  =============================

Applied input (``std_msgs/msg/Float64MultiArray``): n rows ``[step, voltage_V, cause]``,
``layout.dim = [("change", n, 3n), ("step,voltage_V,cause", 3, 3)]``; the voltage
holds from step k on; :data:`CAUSES` says why it changed. A bank of named actuators
(``actuators = [left, right, ...]``) prefixes each joint with the actuator's name
(``left/stretch``, ``left/xi_1``, ...), actuator after actuator, and its applied-input
rows are ``[step, actuator, voltage_V, cause]`` (label :data:`BANK_APPLIED_LABEL`).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = ["JOINT_NAMES", "CAUSES", "CAUSE_NAMES", "APPLIED_ROWS_LABEL", "APPLIED_LABEL",
           "BANK_APPLIED_LABEL", "joint_names", "bank_applied_dims", "applied_dims", "finite_derivative", "state_arrays", "bank_state_arrays",
           "y_from_arrays"]

#: Joint names of the ``state`` message, in the order of its arrays.
JOINT_NAMES = ("stretch", "xi_1", "xi_2", "xi_3")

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


def finite_derivative(y: Sequence[float], f: Sequence[float]) -> list[float]:
    """`f` as floats, or ``[y[1], nan, nan, nan, nan]`` when it is not finite (unknown)."""
    ff = [float(v) for v in f]
    if not all(map(math.isfinite, ff)):
        ff = [float(y[1]), math.nan, math.nan, math.nan, math.nan]
    return ff


def state_arrays(y: Sequence[float], f: Sequence[float], voltage_V: float,
                 params) -> tuple[list, list, list]:
    """Position, velocity and effort arrays of the ``state`` message at step k.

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


def y_from_arrays(position, velocity) -> np.ndarray:
    """The states y = [λ, dλ/dt, ξ1, ξ2, ξ3] of state messages, shape (m, 5).

    `position` and `velocity` are arrays of shape (m, 4) (or (4,) for one message).
    """
    p = np.atleast_2d(np.asarray(position, dtype=np.float64))
    v = np.atleast_2d(np.asarray(velocity, dtype=np.float64))
    return np.column_stack([p[:, 0], v[:, 0], p[:, 1], p[:, 2], p[:, 3]])


def bank_state_arrays(Y: np.ndarray, F: np.ndarray, U: np.ndarray, PT: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`state_arrays` of every actuator of a bank at once, as (N, 4) arrays.

    `Y`, `F` (N, 5), `U` (N,), `PT` the packed parameters, shape (P_SIZE, N). The
    arithmetic is that of :func:`dea_twin.model.stresses`, operation for operation,
    so each row equals the single twin's arrays bit for bit.
    """
    from ..model import P_ELEC, P_J_B, P_TWO_MU_B
    Y = np.asarray(Y, dtype=np.float64)
    F = np.array(F, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    unknown = ~np.isfinite(F).all(axis=1)
    if unknown.any():
        F[unknown] = np.nan
        F[unknown, 0] = Y[unknown, 1]
    n = Y.shape[0]
    position = np.empty((n, 4))
    velocity = np.empty((n, 4))
    effort = np.empty((n, 4))
    lam = Y[:, 0]
    position[:, 0] = lam
    position[:, 1:] = Y[:, 2:]
    velocity[:, 0] = Y[:, 1]
    velocity[:, 1:] = F[:, 2:]
    effort[:, 0] = PT[P_ELEC] * U * U * lam * lam * lam
    l2 = lam * lam
    lm4 = 1.0 / (l2 * l2)
    lm5 = lm4 / lam
    for i in range(3):
        x = Y[:, 2 + i]
        x2 = x * x
        ix2 = 1.0 / x2
        x4 = x2 * x2
        d = 1.0 - (2.0 * l2 * ix2 + lm4 * x4 - 3.0) / PT[P_J_B]
        effort[:, 1 + i] = PT[P_TWO_MU_B + i] * (lam * ix2 - lm5 * x4) / d
    return position, velocity, effort
