"""A "plant": a twin with its own (hidden) parameters and drift, measured by a noisy sensor.

Stands in for the physical actuator in the tests, the benchmark and demos: the
plant is integrated with the same fixed-step kernel under the same per-step
voltages as the observer, its parameter scales can step at given steps
(:func:`dea_twin.observer.filter.scaled_packed`, dead load kept), and its
stretch is sampled every `measure_every` steps with Gaussian noise of a known
standard deviation from a seeded generator.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from ..integrate import FixedStepDP5
from ..model import Params, pack
from .filter import scaled_packed

__all__ = ["PlantRun", "LivePlant", "simulate_plant", "sine_commands", "held_voltages", "set_packed",
           "write_plant_bag", "MEASUREMENT_TOPIC"]

MEASUREMENT_TOPIC = "/measurement"


def set_packed(integ: FixedStepDP5, P: np.ndarray) -> None:
    """Make `integ` use the packed parameters `P` from its next step on (both backends)."""
    arr = integ._arr
    if isinstance(arr["P"], list):
        arr["P"] = [float(v) for v in P]
    else:
        arr["P"][:] = P


def sine_commands(n_steps: int, dt_s: float, *, every: int = 100, mean_V: float = 2000.0,
                  amp_V: float = 1500.0, freq_Hz: float = 0.5) -> list[tuple[int, float]]:
    """Commands (step, V) every `every` steps sampling mean + amp·sin(2πft): the applied inputs."""
    return [(k, float(mean_V + amp_V * np.sin(2 * np.pi * freq_Hz * k * dt_s)))
            for k in range(0, n_steps, every)]


def held_voltages(commands: Sequence[tuple[int, float]], n_steps: int, u0: float = 0.0) -> np.ndarray:
    """Per-step voltages, shape (n_steps,), from step-indexed commands (zero-order hold;
    :func:`dea_twin.runtime.layout.held_voltages`)."""
    from ..runtime.layout import held_voltages as held
    return held([c[0] for c in commands], [c[1] for c in commands], np.arange(n_steps), u0)


@dataclass
class PlantRun:
    """A plant run: per-measurement stamps, values, the plant's true state and scales."""

    dt_s: float
    dt_ns: int
    epoch_ns: int
    commands: list[tuple[int, float]]
    steps: np.ndarray          # (m,) step of each measurement
    stamps_ns: np.ndarray      # (m,) = epoch + step·dt_ns
    values: np.ndarray         # (m,) measured λ (noisy)
    truth: np.ndarray          # (m, 5) plant state at each measurement step
    scales: np.ndarray         # (m, len(scale_names)) plant scales in force at each step
    scale_names: tuple[str, ...] = ()
    noise_std: float = 0.0
    drift: list = field(default_factory=list)


def simulate_plant(params: Params, dt_s: float, n_steps: int,
                   commands: Sequence[tuple[int, float]], *, measure_every: int = 10,
                   noise_std: float = 1e-3, seed: int = 0, epoch_ns: int = 0,
                   drift: Sequence[tuple[int, Mapping[str, float]]] = (),
                   y0: Sequence[float] | None = None, dt_ns: int | None = None) -> PlantRun:
    """Integrate the plant under `commands` and sample its stretch with noise.

    Parameters
    ----------
    params : Params
        The plant's parameters (may differ from the observer's nominal ones).
    dt_s, n_steps : float, int
        Step and number of steps.
    commands : sequence of (step, voltage_V)
        Applied voltages (held from each step on; 0 V before the first).
    measure_every : int
        A measurement every this many steps (first at step `measure_every`).
    noise_std : float
        Standard deviation of the additive Gaussian sensor noise.
    drift : sequence of (step, {scale_name: value})
        From `step` on the plant runs with these scales of `params`
        (``scaled_packed``; the dead load is kept).
    y0 : array_like, shape (5,), optional
        The plant's initial state (its rest state by default).
    """
    rng = np.random.default_rng(seed)
    dt_ns = int(round(dt_s * 1e9)) if dt_ns is None else int(dt_ns)
    u = held_voltages(commands, n_steps)
    integ = FixedStepDP5(params, dt_s, y0=y0)
    P0 = pack(params)
    names = tuple(sorted({n for _, d in drift for n in d}))
    cur = {n: 1.0 for n in names}
    drift_at = {int(k): dict(d) for k, d in drift}
    meas_steps = np.arange(measure_every, n_steps + 1, measure_every, dtype=np.int64)
    stops = sorted(set(meas_steps.tolist()) | set(drift_at))
    truth, scales = [], []
    for k in stops:
        if k > integ.k:
            r = integ.advance_held(u[integ.k:k])
            if r.failure is not None:
                raise RuntimeError(f"plant failed: {r.failure}")
        if k in drift_at:
            cur.update(drift_at[k])
            set_packed(integ, scaled_packed(P0, names, [cur[n] for n in names]))
        if k % measure_every == 0 and k >= measure_every and k <= n_steps:
            truth.append(integ.y)
            scales.append([cur[n] for n in names])
    truth = np.array(truth).reshape(-1, 5)
    values = truth[:, 0] + noise_std * rng.standard_normal(truth.shape[0])
    return PlantRun(dt_s, dt_ns, int(epoch_ns), list(commands), meas_steps,
                    int(epoch_ns) + meas_steps * dt_ns, values, truth,
                    np.array(scales).reshape(len(truth), len(names)), names, float(noise_std),
                    list(drift))


def write_plant_bag(path, resolved, run: PlantRun, *, order: Sequence[int] | None = None,
                    arrival_delay_ns: Sequence[int] | int = 0, values: Sequence[float] | None = None,
                    stamps_ns: Sequence[int] | None = None, observer: Mapping | None = None,
                    measurement_topic: str = MEASUREMENT_TOPIC, state_every: int = 0,
                    capacitance_F: Sequence[float] | None = None, stretch: bool = True):
    """Record a plant run as the live node would: metadata, applied inputs, measurements.

    Parameters
    ----------
    resolved : ResolvedParams
        The observer's nominal parameters (the twin's), stored in the metadata record.
    run : PlantRun
    order : sequence of int, optional
        Arrival order of the measurements (indices into the run); stamp order by default.
    arrival_delay_ns : int or sequence
        Log time = stamp + delay (the arrival time), per measurement or for all.
    values, stamps_ns : optional overrides of the measured values and stamps (bad streams).
    observer : mapping, optional
        ``ObserverConfig.as_dict()`` stored as the metadata extra ``observer``.
    state_every : int
        Also record the open-loop twin's ``state`` every this many steps (0: none).
    capacitance_F : sequence of float, optional
        Measured capacitances (F), one per measurement: each message then also carries
        the entry ``capacitance`` (self-sensing), after ``stretch``.
    stretch : bool
        Whether the messages carry the entry ``stretch`` (False: capacitance only).

    Returns
    -------
    WriterStatus of the closed recorder.
    """
    from ..bag import cdr
    from ..bag import contract as C
    from ..bag.recorder import Recorder
    vals = np.asarray(run.values if values is None else values, dtype=np.float64)
    caps = None if capacitance_F is None else np.asarray(capacitance_F, dtype=np.float64)
    if not stretch and caps is None:
        raise ValueError("`stretch=False` needs `capacitance_F`: a message must measure something")
    stamps = np.asarray(run.stamps_ns if stamps_ns is None else stamps_ns, dtype=np.int64)
    idx = list(range(len(vals))) if order is None else list(order)
    delays = (np.full(len(vals), int(arrival_delay_ns)) if np.ndim(arrival_delay_ns) == 0
              else np.asarray(arrival_delay_ns, dtype=np.int64))
    rec = Recorder(path, fsync=False)
    extra = {"observer": dict(observer)} if observer is not None else None
    rec.record_metadata(resolved, dt_s=run.dt_s, dt_ns=run.dt_ns, epoch_ns=run.epoch_ns,
                        start_wall_ns=0, extra=extra)
    rec.add_topic(measurement_topic, C.STATE_TYPE)
    rec.record_applied(0, 0.0, "start")
    cmds = sorted(run.commands, key=lambda c: c[0])
    events = []   # (log_ns, kind order, payload)
    for k, v in cmds:
        events.append((run.epoch_ns + k * run.dt_ns, 0, ("applied", k, v)))
    for j, i in enumerate(idx):
        t_log = int(stamps[i]) + int(delays[i])
        events.append((t_log, 1, ("meas", j, i)))
    if state_every:
        from ..integrate import FixedStepDP5
        params = resolved.params
        P = pack(params)
        n_end = int(run.steps[-1]) if len(run.steps) else 0
        u = held_voltages(cmds, n_end + 1)
        integ = FixedStepDP5(params, run.dt_s)
        for k in range(state_every, n_end + 1, state_every):
            integ.advance_held(u[integ.k:k])
            t = run.epoch_ns + k * run.dt_ns
            events.append((t, 2, ("state", C.encode_state(t, integ.y, integ.f, u[k], P))))
    # measurements keep their arrival order among themselves (stable sort on log time
    # would reorder a given `order`): merge the other events around them by log time
    meas = [e for e in events if e[1] == 1]
    other = sorted((e for e in events if e[1] != 1), key=lambda e: (e[0], e[1]))
    merged, oi = [], 0
    for e in meas:
        while oi < len(other) and other[oi][0] <= e[0]:
            merged.append(other[oi])
            oi += 1
        merged.append(e)
    merged.extend(other[oi:])
    for t_log, _, payload in merged:
        if payload[0] == "applied":
            rec.record_applied(payload[1], payload[2], "command")
        elif payload[0] == "meas":
            i = payload[2]
            names, pos = (["stretch"], [float(vals[i])]) if stretch else ([], [])
            if caps is not None:
                names.append("capacitance")
                pos.append(float(caps[i]))
            data = cdr.encode_joint_state(int(stamps[i]), names, pos, [], [])
            rec.record_message(measurement_topic, C.STATE_TYPE, data, t_log)
        else:
            rec.record_state(payload[1], t_log)
    return rec.close()


class LivePlant:
    """A plant beside a live twin: integrated under the twin's applied inputs as they come.

    Feed it the twin's applied-input records (:meth:`add_input`, in step order) and
    call :meth:`advance_to` with a step up to which the inputs are known; it returns
    the measurements due on the way, ``(step, value, true y, scales)``: a sample every
    `measure_every` steps with Gaussian noise of `noise_std` (seeded). `drift` as in
    :func:`simulate_plant`: ``[(step, {scale: value})]``.
    """

    def __init__(self, params: Params, dt_s: float, *, measure_every: int = 10,
                 noise_std: float = 1e-3, seed: int = 0,
                 drift: Sequence[tuple[int, Mapping[str, float]]] = (), k0: int = 0) -> None:
        self.integ = FixedStepDP5(params, dt_s, k0=int(k0))
        self.P0 = pack(params)
        self.every = int(measure_every)
        self.noise_std = float(noise_std)
        self.rng = np.random.default_rng(seed)
        self.names = tuple(sorted({n for _, d in drift for n in d}))
        self.scales = {n: 1.0 for n in self.names}
        self.drift = sorted((int(k), dict(d)) for k, d in drift)
        self.inputs: list[tuple[int, float]] = []
        self.u = 0.0
        self.next_meas = (int(k0) // self.every + 1) * self.every

    def add_input(self, step: int, voltage_V: float) -> None:
        self.inputs.append((int(step), float(voltage_V)))
        self.inputs.sort(key=lambda r: r[0])

    def _take(self, k: int) -> None:
        while self.inputs and self.inputs[0][0] <= k:
            self.u = self.inputs.pop(0)[1]
        while self.drift and self.drift[0][0] <= k:
            self.scales.update(self.drift.pop(0)[1])
            set_packed(self.integ, scaled_packed(self.P0, self.names,
                                                 [self.scales[n] for n in self.names]))

    def advance_to(self, k_target: int) -> list[tuple[int, float, np.ndarray, dict]]:
        out = []
        integ = self.integ
        while integ.k < k_target:
            k = integ.k
            self._take(k)
            nxt = min(k_target, self.next_meas,
                      self.inputs[0][0] if self.inputs else k_target,
                      self.drift[0][0] if self.drift else k_target)
            nxt = max(nxt, k + 1)
            r = integ.advance_held(self.u, nxt - k)
            if r.failure is not None:
                raise RuntimeError(f"plant failed: {r.failure}")
            if integ.k == self.next_meas:
                y = integ.y
                out.append((integ.k, float(y[0] + self.noise_std * self.rng.standard_normal()),
                            y, dict(self.scales)))
                self.next_meas += self.every
        return out
