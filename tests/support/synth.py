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

__all__ = ["SyntheticRun", "write_synthetic_run", "SyntheticBank", "write_synthetic_bank"]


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


@dataclass
class SyntheticBank:
    """What a synthetic bank run wrote."""

    path: str
    names: tuple
    params: list                  # Params per actuator
    dt_s: float
    dt_ns: int
    epoch_ns: int
    state_steps: list[int] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)    # (N, 5) at each state step
    applied: list[C.AppliedRecord] = field(default_factory=list)
    status: object = None


def write_synthetic_bank(path, resolved: Sequence, names: Sequence[str], *, dt_s: float = 1e-4,
                         n_steps: int = 2000,
                         commands: Sequence[tuple[int, int, float]] = (),
                         resets: Sequence[tuple[int, int | None]] = (), publish_every: int = 20,
                         epoch_ns: int = 1_700_000_000_000_000_000, base=None,
                         **recorder_options) -> SyntheticBank:
    """A bank run stepped by :class:`BankIntegrator` and recorded as the node records one.

    `resolved`: one ``ResolvedParams`` per actuator; `commands`: (step, actuator,
    voltage_V), applied from that step on; `resets`: (step, actuator or None for all);
    `base`: the bank's base set for the metadata (default: the first actuator's).
    Applied rows go out as 4-column messages at each state message, commands on
    ``/commands`` (``Float64MultiArray``, all N values).
    """
    from dea_twin.bank.integrator import BankIntegrator
    from dea_twin.model import pack
    from dea_twin.runtime.layout import bank_state_arrays, joint_names

    names = tuple(names)
    n = len(names)
    rec = Recorder(path, command_topic=None, **recorder_options)
    rec.record_metadata(resolved[0] if base is None else base, dt_s=dt_s, epoch_ns=epoch_ns, start_wall_ns=time.time_ns(),
                        actuators=list(zip(names, resolved)))
    params = [r.params for r in resolved]
    out = SyntheticBank(str(path), names, params, dt_s, rec._dt_ns, epoch_ns)
    bank = BankIntegrator(params, dt_s)
    PT = np.stack([pack(p) for p in params], axis=1)
    u = np.zeros(n)
    rows: list[tuple] = []

    def applied(k: int, i: int, v: float, cause: str) -> None:
        rows.append((k, i, v, cause))
        out.applied.append(C.AppliedRecord(k, v, C.CAUSES[cause], i))

    for i in range(n):
        applied(0, i, 0.0, "start")
    cmd_at: dict[int, list] = {}
    for k, i, v in commands:
        cmd_at.setdefault(int(k), []).append((int(i), float(v)))
    reset_at: dict[int, list] = {}
    for k, i in resets:
        reset_at.setdefault(int(k), []).append(i)
    stops = sorted((set(cmd_at) | set(reset_at) | set(range(0, n_steps + 1, publish_every))
                    | {n_steps}) - {0})
    jn = joint_names(names)
    for k in stops:
        if k > bank.k:
            bank.advance_held(u, k - bank.k)
        for i in reset_at.get(k, ()):
            for j in (range(n) if i is None else (i,)):
                bank.reset(j)
                u[j] = 0.0
                applied(k, j, 0.0, "reset")
        if k in cmd_at:
            for i, v in cmd_at[k]:
                if not 0 <= i < n:        # a bad row, for the checks of readers
                    applied(k, i, v, "command")
                elif v != u[i]:
                    u[i] = v
                    applied(k, i, v, "command")
            stamp = epoch_ns + k * out.dt_ns - 1000
            rec.record_message("/commands", "std_msgs/msg/Float64MultiArray",
                               cdr.encode_float64_multi_array(list(u), ()), stamp)
        if k % publish_every == 0:
            stamp = epoch_ns + k * out.dt_ns
            rec.record_applied_rows(rows)
            rows = []
            # the stresses at the voltages the membranes get (after their amplifiers)
            us = u if bank.amplifier is None else bank.amplifier.applied(bank.y[:, 0], u)
            pos, vel, eff = bank_state_arrays(bank.y, bank.f, us, PT)
            rec.record_state(cdr.encode_joint_state(stamp, jn, pos.ravel().tolist(),
                                                    vel.ravel().tolist(), eff.ravel().tolist()),
                             stamp)
            out.state_steps.append(k)
            out.states.append(np.array(bank.y))
    rec.record_applied_rows(rows)
    out.status = rec.close()
    return out
