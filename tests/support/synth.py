"""Synthetic twin runs written through the recorder exactly as the node's contract says.

Used by the tests, the benchmark and to make sample bags without a ROS graph:
commands are applied at step boundaries with :meth:`FixedStepDP5.advance_held`,
every applied value is recorded with its step, a ``state`` message is
published every `publish_every` steps and a ``/diagnostics`` message every
`diagnostics_every` steps.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from dea_twin.bag import cdr
from dea_twin.bag import contract as C
from dea_twin.bag.recorder import Recorder

__all__ = ["SyntheticRun", "write_synthetic_run"]


@dataclass
class SyntheticRun:
    """What was written: the expected contents, for checks."""

    path: str
    dt_s: float
    dt_ns: int
    epoch_ns: int
    n_steps: int
    state_steps: list[int] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)    # y at each state step
    applied: list[C.AppliedRecord] = field(default_factory=list)
    n_commands: int = 0
    n_diagnostics: int = 0
    status: object = None


def write_synthetic_run(path, *, preset: str = "vhb4910", dt_s: float | None = None,
                        n_steps: int = 2000,
                        commands: Sequence[tuple[int, float]] = ((100, 2000.0),),
                        resets: Sequence[int] = (), publish_every: int = 20,
                        diagnostics_every: int = 10_000, initial_voltage_V: float = 0.0,
                        epoch_ns: int = 1_700_000_000_000_000_000,
                        recorder: Recorder | None = None, close: bool = True,
                        **recorder_options) -> SyntheticRun:
    """Simulate `n_steps` under step-indexed `commands` and record it as the node does.

    At each step boundary k, in this order: a reset due at k restores the
    initial state and the initial voltage; the commands due at k are applied
    (the last one wins; a change is recorded as an applied input); then, on a
    publish boundary, the state at k is published with the integrator's f and
    the voltage now held.

    Parameters
    ----------
    commands : sequence of (step, voltage_V)
        A command received just before step `step`, applied from that step on.
    resets : sequence of int
        Steps at which the state is reset.
    """
    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.model import pack

    rp = resolve(preset)
    dt = rp.recommended_dt_s if dt_s is None else float(dt_s)
    rec = recorder or Recorder(path, **recorder_options)
    rec.record_metadata(rp, dt_s=dt, epoch_ns=epoch_ns, start_wall_ns=time.time_ns())
    dt_ns = rec._dt_ns
    P = pack(rp.params)
    out = SyntheticRun(str(path), dt, dt_ns, epoch_ns, n_steps)
    integ = FixedStepDP5(rp.params, dt)
    cmd_at: dict[int, list[float]] = {}
    for k, u in commands:
        cmd_at.setdefault(int(k), []).append(float(u))
    reset_at = set(int(k) for k in resets)
    u_hold = float(initial_voltage_V)

    def applied(k: int, u: float, cause: str) -> None:
        rec.record_applied(k, u, cause)
        out.applied.append(C.AppliedRecord(k, u, C.CAUSES[cause]))

    applied(0, u_hold, "start")
    stops = sorted((set(cmd_at) | reset_at | set(range(0, n_steps + 1, publish_every))
                    | set(range(0, n_steps + 1, diagnostics_every)) | {n_steps}) - {0})
    for k in [0] + [k for k in stops if k <= n_steps]:
        if k > integ.k:
            integ.advance_held(u_hold, k - integ.k)
        if k in reset_at:
            integ.reset()
            u_hold = float(initial_voltage_V)
            applied(k, u_hold, "reset")
        for u in cmd_at.get(k, ()):
            stamp = epoch_ns + k * dt_ns - 1000
            rec.record_command(cdr.encode_float64(u), stamp)
            out.n_commands += 1
            if u != u_hold:
                u_hold = u
                applied(k, u, "command")
        if k % publish_every == 0 and k > 0:
            stamp = epoch_ns + k * dt_ns
            y, f = integ.y, integ.f
            rec.record_state(C.encode_state(stamp, y, f, u_hold, P), stamp)
            out.state_steps.append(k)
            out.states.append(y)
        if k % diagnostics_every == 0:
            stamp = epoch_ns + k * dt_ns
            rec.record_diagnostics(cdr.encode_diagnostic_array(
                stamp, [(0, "dea_twin: integrator", "ok", "dea0",
                         [("applied_voltage_V", repr(u_hold)), ("step", str(k))])]), stamp)
            out.n_diagnostics += 1
    if close and recorder is None:
        out.status = rec.close()
    else:
        out.status = rec.status
    return out
