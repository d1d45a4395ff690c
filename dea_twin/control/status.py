"""What the controller says in ``/diagnostics``: a pure function from its figures to a status.

ROS-free; the node only turns the :class:`~dea_twin.runtime.diagnostics.Status` into a
``diagnostic_msgs/msg/DiagnosticStatus``.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

from ..runtime.diagnostics import ERROR, OK, WARN, Status, fmt

__all__ = ["controller_level", "controller_status"]


def controller_level(f: Mapping[str, Any]) -> tuple[int, str]:
    """Level and message from the figures `f` (see :func:`controller_status`)."""
    topic = f.get("measurement_topic", "?")
    if f.get("fault"):
        return ERROR, f"{f['fault']}; holding 0 V"
    if not f.get("started"):
        if f.get("waiting_for"):
            return WARN, f"waiting for {f['waiting_for']}: holding 0 V"
        return WARN, f"no measurement yet on {topic}: holding 0 V"
    age = f.get("measurement_age_s", math.nan)
    if f.get("timed_out"):
        return ERROR, (f"no new measurement on {topic} for {age:.3g} s (timeout "
                       f"{f.get('measurement_timeout_s', math.nan):g} s): holding 0 V")
    notes = []
    if f.get("clipped_zero_period"):
        notes.append(f"{f['clipped_zero_period']} ticks clipped at 0 V")
    if f.get("clipped_limit_period"):
        notes.append(f"{f['clipped_limit_period']} ticks at the voltage limit")
    if f.get("infeasible_period"):
        notes.append(f"the target is infeasible for {f['infeasible_period']} ticks (needs U² < 0)")
    if f.get("setpoints_refused_period"):
        notes.append(f"{f['setpoints_refused_period']} stretch_cmd refused "
                     f"({f.get('last_refusal', '')})")
    if f.get("measurements_refused_period"):
        notes.append(f"{f['measurements_refused_period']} measurements refused "
                     f"({f.get('last_measurement_refusal', '')})")
    rms = f.get("rms_error_period", math.nan)
    head = f"tracking {f.get('mode', 'target')}: rms error {rms:.3g} over the last period"
    if notes:
        return WARN, head + "; " + "; ".join(notes)
    return OK, head


def controller_status(name: str, hardware_id: str, figures: Mapping[str, Any]) -> Status:
    """The ``<node>: controller`` status; every figure becomes a key/value pair."""
    level, msg = controller_level(figures)
    values = tuple((k, fmt(v)) for k, v in figures.items() if v is not None)
    return Status(level, name, msg, hardware_id, values)
