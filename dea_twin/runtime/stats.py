"""The engine's figures as diagnostics read them: :class:`EngineStats`, one
:class:`ActuatorStats` per actuator, and the lag histogram's resolution.

ROS-free and light: :mod:`~dea_twin.runtime.diagnostics` and the tests build and read these
records without the engine (or its compiled kernels) imported.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["ActuatorStats", "ActuatorRecords", "EngineStats", "LAG_BIN_NS", "LAG_BINS",
           "percentile_ns"]

#: Lag histogram resolution (ns) and range (bins); beyond the range the last bin counts.
LAG_BIN_NS = 5_000
LAG_BINS = 40_000   # 200 ms


@dataclass(frozen=True)
class ActuatorStats:
    """One actuator's figures in :class:`EngineStats` (names as in its diagnostics)."""

    u_held_V: float
    u_since_step: int
    fault: str | None
    fault_step: int | None
    gent_min_denominator: float
    gent_min_denominator_run: float
    integrator_error_estimate: float
    command_age_s: float
    command_timed_out: bool
    timeouts: int
    breakdown_margin: float = 0.0        # largest E/E_B at a published state, this period
    breakdown_margin_run: float = 0.0
    breakdown_warn_margin: float = 0.8
    membrane_voltage_V: float = 0.0      # what the membrane gets (after the amplifier)
    slew_limited_steps: int = 0          # steps the amplifier spent slew-/current-limited
    current_limited_steps: int = 0


class ActuatorRecords(Sequence):
    """The :class:`ActuatorStats` of every actuator, each built when it is read: a bank's
    diagnostics read them a slice at a time (``records[lo:hi]``), and building a thousand
    at once took milliseconds on the node's executor. `columns` maps each field to its
    values, one per actuator."""

    __slots__ = ("_n", "_columns")

    def __init__(self, n: int, columns: dict) -> None:
        self._n = n
        self._columns = columns

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return tuple(map(self._record, range(*i.indices(self._n))))
        if not -self._n <= i < self._n:
            raise IndexError(f"actuator {i} of {self._n}")
        return self._record(i % self._n)

    def _record(self, i: int) -> ActuatorStats:
        return ActuatorStats(**{f: v[i] for f, v in self._columns.items()})


@dataclass(frozen=True)
class EngineStats:
    """A snapshot of the engine's figures (:meth:`~dea_twin.runtime.engine.Engine.stats`).

    ``*_run`` figures cover the run since its start (or the last reset); the others
    the period since the previous snapshot. Field names are the keys the node
    publishes in ``/diagnostics``. The per-actuator fields at the top level are those
    of the first actuator (the single twin); :attr:`actuators` has them all.
    """

    step: int                       # current step k
    t_s: float                      # k·dt (s)
    stamp_ns: int                   # epoch_ns + k·dt_ns
    u_held_V: float                 # the voltage held now
    u_since_step: int               # ... since this step
    paused: bool
    fault: str | None               # why the twin is frozen, or None
    fault_step: int | None
    real_time_factor: float         # sim time / wall time over the period
    sim_over_wall_run: float        # the same since the run started (pauses excluded)
    lag_p50_ms: float               # sim-time lag behind wall time once caught up
    lag_p99_ms: float
    lag_max_ms: float
    lag_p50_run_ms: float
    lag_p99_run_ms: float
    lag_max_run_ms: float
    step_overruns: int              # iterations capped or later than one publish period
    iterations: int
    published: int                  # state messages handed to the publisher
    gent_min_denominator: float     # smallest Gent denominator (1 unloaded, 0 locked)
    gent_min_denominator_run: float
    integrator_error_estimate: float
    integrator_error_estimate_run: float
    paused_total_s: float
    command_age_s: float            # since the last command was applied (inf: none yet)
    command_timed_out: bool
    timeouts: int
    dropped_overflow: int           # commands refused because the queue was full
    pending_commands: int
    stamp_offset_s: float           # wall time − stamp of the current step (real time only)
    actuators: Sequence = ()        # ActuatorStats per actuator (built when read)
    # the rig (the first actuator's, the largest margin of all): dea_twin.electrical
    breakdown_margin: float = 0.0         # largest |E|/E_B(λ) at a published state, this period
    breakdown_margin_run: float = 0.0
    breakdown_warn_margin: float = 0.8    # WARN from this margin (parameter breakdown_warn_margin)
    membrane_voltage_V: float = 0.0       # the voltage the membrane gets now, after the amplifier
    slew_limited_steps: int = 0           # steps spent slew-limited since the run start / reset
    current_limited_steps: int = 0        # ... current-limited
    limit_point_voltage_V: float = math.nan   # the quasi-static pull-in voltage (nan: none)
    limit_point_margin: float = math.nan      # membrane voltage / limit-point voltage
    command_waits_timed_out: int = 0      # lockstep: waits for a command that ran out (run)


def percentile_ns(hist: np.ndarray, q: float) -> float:
    """The `q` quantile of a lag histogram (bins of :data:`LAG_BIN_NS`), in ns: the upper edge of
    its bin; NaN for an empty histogram."""
    total = int(hist.sum())
    if total == 0:
        return math.nan
    idx = int(np.searchsorted(np.cumsum(hist), math.ceil(q * total)))
    return float((idx + 1) * LAG_BIN_NS)   # upper edge of the bin: a conservative figure
