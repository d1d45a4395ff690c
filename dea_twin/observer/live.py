"""The observer inside the twin node, ROS-free: a sink that feeds one :class:`Observer` per actuator.

:class:`ObserverSink` is a :class:`~dea_twin.runtime.sinks.Sink` of the node's
dispatcher. It gets the engine's :class:`AppliedInput` records exactly as the
bag records them (so the filter propagates with the very voltages the twin
applied, bit for bit), and the measurements the node receives
(:meth:`ObserverSink.submit`, called on the executor thread: parse, queue,
return). Its own thread does the filtering:

1. add every queued applied-input record to its actuator's observer;
2. take the queued measurements in arrival order. A measurement is *held* until
   the twin has published a state at or past its step (the dispatcher delivers
   records in the order the engine made them, so every input up to that step is
   then known), or until it has waited ``hold_s`` of wall time (a paused twin,
   a sensor ahead of the twin). The rows are then those of the offline
   ``dea-twin estimate`` over the same messages, bit for bit;
3. hand a :class:`Batch` (the innovation rows, the new estimates) to `publish`.

Nothing here blocks the integration thread or the executor: the queues are
bounded (``max_queue``); what does not fit is dropped and counted. A message
that carries no usable measurement (no ``stretch`` entry, lengths that differ,
a zero stamp, a stamp more than ``future_s`` ahead of the twin) is refused and
counted by reason; a NaN is the observer's ``nan`` status.

Output layouts (see ``msgs_doc/observer.md``): :func:`estimate_arrays`,
:func:`covariance_array`, :func:`innovation_array`.
"""
from __future__ import annotations

import collections
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ..runtime.layout import joint_names
from ..runtime.sinks import AppliedInput, PublishedMessage, RunInfo, Sink
from .filter import MEASUREMENT_KINDS, Estimate, Observer, ObserverConfig, Update

__all__ = ["MESSAGE_REFUSALS", "parse_measurement", "ObserverSink", "Batch", "estimate_arrays",
           "covariance_array", "innovation_array", "innovation_label"]

#: Why a measurement message (or one entry of it) was not given to a filter, in report order.
MESSAGE_REFUSALS = ("undecodable", "no_stretch", "bad_length", "no_stamp", "future_stamp",
                    "ignored_inactive", "dropped_overflow")


def parse_measurement(names: Sequence[str], positions: Sequence[float], stamp_ns: int,
                      actuators: Sequence[str] = ()
                      ) -> tuple[list[tuple[int, int, float, str]], str | None]:
    """The measurements in one ``measurement`` message: ``[(actuator, stamp_ns, value, kind)]``.

    The single twin (`actuators` empty) takes the entries named ``stretch`` (λ) and
    ``capacitance`` (F, self-sensing), the stretch first; a bank the entries
    ``<name>/stretch`` and ``<name>/capacitance`` of its actuators, in message order
    (others are ignored). `kind` is ``"stretch"`` or ``"capacitance"`` (the argument of
    :meth:`Observer.process`). Returns the list and None, or ``[]`` and the reason of
    :data:`MESSAGE_REFUSALS` it is refused for (``no_stretch``: neither entry). NaN
    values are passed on (the filter refuses and counts them).
    """
    if len(names) != len(positions):
        return [], "bad_length"
    if int(stamp_ns) <= 0:
        return [], "no_stamp"
    stamp_ns = int(stamp_ns)
    if not actuators:
        out = []
        for kind in MEASUREMENT_KINDS:
            for n, v in zip(names, positions):
                if n == kind:
                    out.append((0, stamp_ns, float(v), kind))
                    break
        return (out, None) if out else ([], "no_stretch")
    want = {f"{a}/{kind}": (i, kind) for i, a in enumerate(actuators) for kind in MEASUREMENT_KINDS}
    out, seen = [], set()
    for n, v in zip(names, positions):
        ik = want.get(n)
        if ik is not None and ik not in seen:
            seen.add(ik)
            out.append((ik[0], stamp_ns, float(v), ik[1]))
    return (out, None) if out else ([], "no_stretch")


def innovation_label(bank: bool) -> str:
    """Label of the innovation message's row dimension entries."""
    return "actuator,innovation,variance,nis" if bank else "innovation,variance,nis"


def innovation_array(rows: Sequence[tuple[int, Update]], bank: bool):
    """``(dims, data)`` of an ``innovation`` message: one row per measurement, arrival order.

    Rows ``[ν, S, NIS]`` (the single twin) or ``[actuator, ν, S, NIS]`` (a bank);
    NaN where the filter computed none (``nan``, ``duplicate``, ``too_old``).
    """
    w = 4 if bank else 3
    data: list[float] = []
    for i, up in rows:
        if bank:
            data.append(float(i))
        data += up.innovation_row()
    n = len(rows)
    return ((("measurement", n, w * n), (innovation_label(bank), w, w)), data)


def estimate_arrays(estimates: Sequence[Estimate], actuators: Sequence[str] = (),
                    estimate_params: Sequence[str] = ()):
    """``(stamp_ns, names, position, velocity, effort)`` of an ``estimate`` message.

    The first 4·N joints are those of ``state`` (:func:`joint_names`), each
    actuator's entries its estimate at its newest measurement; the stamp is the
    newest of those. Tracked scales follow as joints ``<scale>`` (a bank:
    ``<name>/<scale>``), position = the estimate, velocity = 0, effort = its σ.
    """
    names = list(joint_names(actuators))
    pos: list[float] = []
    vel: list[float] = []
    eff: list[float] = []
    for e in estimates:
        pos += e.position.tolist()
        vel += e.velocity.tolist()
        eff += e.effort.tolist()
    prefixes = [f"{a}/" for a in actuators] if actuators else [""]
    for pre, e in zip(prefixes, estimates):
        for j, s in enumerate(estimate_params):
            names.append(pre + s)
            pos.append(float(e.params[j]))
            vel.append(0.0)
            eff.append(float(e.params_std[j]))
    stamp = max(e.stamp_ns for e in estimates)
    return stamp, names, pos, vel, eff


def covariance_array(estimates: Sequence[Estimate], bank: bool):
    """``(dims, data)`` of ``estimate_covariance``: the m × m covariance of the published vector.

    ``dim = [("state", m, m·m), ("state", m, m)]`` (a bank:
    ``[("actuator", N, N·m·m), ("state", m, m·m), ("state", m, m)]``), row-major;
    rows/columns in :func:`~dea_twin.observer.filter.published_names` order.
    """
    m = estimates[0].covariance.shape[0]
    data = np.concatenate([e.covariance.ravel() for e in estimates]).tolist()
    dims = (("state", m, m * m), ("state", m, m))
    if bank:
        n = len(estimates)
        dims = (("actuator", n, n * m * m),) + dims
    return dims, data


@dataclass
class Batch:
    """What one pass of the observer thread produced, for the publisher."""

    rows: list                      # [(actuator, Update)] in arrival order
    estimates: list                 # the newest Estimate of every actuator
    updated: set = field(default_factory=set)


class ObserverSink(Sink):
    """One :class:`Observer` per actuator, fed from the dispatcher and the measurement topic.

    Parameters
    ----------
    config : ObserverConfig
    publish : callable, optional
        ``publish(batch)`` on the observer thread after each pass that processed
        measurements.
    max_queue : int
        Bound of the measurement queue (and of the applied-input queue × 10).
    hold_s : float
        Longest wall time a measurement waits for the twin to reach its step.
    future_s : float
        A measurement stamped more than this ahead of the twin's newest state is
        refused (``future_stamp``): propagating to a wrong clock's stamp would cost
        seconds and push every later measurement out of the history.
    period_s : float
        The thread processes at most this often (batches of measurements).
    max_pass_s : float
        A pass ends after this much wall time of filtering, and never takes more than the
        measurements queued when it began, so that an estimator that has fallen behind still
        publishes its estimates (and answers ``health``, which waits for the pass's lock) every
        ``max_pass_s`` instead of once, at the end of its backlog.
    """

    all_actuators = True

    def __init__(self, config: ObserverConfig, *, publish: Callable[[Batch], None] | None = None,
                 max_queue: int = 10_000, hold_s: float = 0.25, future_s: float = 1.0,
                 period_s: float = 0.002, max_pass_s: float = 0.02,
                 log: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.publish = publish
        self.max_queue = int(max_queue)
        self.hold_ns = int(hold_s * 1e9)
        self.future_s = float(future_s)
        self.period_s = float(period_s)
        self.max_pass_ns = int(max_pass_s * 1e9)
        self._log = log or (lambda t: None)
        self.lock = threading.Lock()        # guards the observers
        self._wake = threading.Event()
        self._meas: collections.deque = collections.deque()
        self._inputs: collections.deque = collections.deque()
        self._thread: threading.Thread | None = None
        self._stop = False
        self.observers: list[Observer] | None = None
        self.actuators: tuple[str, ...] = ()
        self._params: list = []
        self.dt_s = 0.0
        self.dt_ns = 0
        self.epoch_ns: int | None = None
        self._state_topic: str | None = None
        self._known_step = -1               # newest state step delivered (inputs known up to it)
        self._estimates: list[Estimate] = []
        self.refused = [dict.fromkeys(MESSAGE_REFUSALS, 0) for _ in range(1)]
        self.messages = 0
        self.processed = 0
        self.inputs_dropped = 0
        self.errors = 0
        self._logged: set[str] = set()

    # -- control (node thread) -------------------------------------------------------
    def configure(self, params: Sequence, dt_s: float, dt_ns: int,
                  actuators: Sequence[str] = ()) -> None:
        """A new run: nominal parameters per actuator (one for the single twin), the step."""
        with self.lock:
            self._params = list(params)
            self.actuators = tuple(actuators)
            self.dt_s, self.dt_ns = float(dt_s), int(dt_ns)
            self.observers = None
            self.epoch_ns = None
            self._known_step = -1
            self._estimates = []
            self._meas.clear()
            self._inputs.clear()
            self.refused = [dict.fromkeys(MESSAGE_REFUSALS, 0) for _ in range(len(self._params))]
            self.messages = self.processed = self.inputs_dropped = 0
        self.warm(self._params[0], self.dt_s, self.dt_ns)

    def warm(self, params, dt_s: float, dt_ns: int) -> None:
        """The filter's kernels (numba compile or cache load) before the clock starts: a
        short run of an observer of `params` with this sink's settings."""
        warm = Observer(params, dt_s, dt_ns=dt_ns, config=self.config)
        warm.add_input(0, 1000.0)
        warm.process(20 * dt_ns, float(warm.estimate().position[0]))
        warm.estimate()

    def unconfigure(self) -> None:
        with self.lock:
            self.observers = None
            self._params = []
            self._meas.clear()
            self._inputs.clear()

    def start(self) -> None:
        if self._thread is None:
            self._stop = False
            self._thread = threading.Thread(target=self._run_guarded, name="dea_twin-observer",
                                            daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def n(self) -> int:
        return max(1, len(self.actuators))

    # -- the dispatcher's hooks (dispatcher thread) ------------------------------------
    def on_start(self, info: RunInfo) -> None:
        with self.lock:
            if not self._params:
                return
            self._state_topic = (info.topics or {}).get("state")
            if self.observers is None or self.epoch_ns != info.epoch_ns:
                self.epoch_ns = int(info.epoch_ns)
                self.observers = [Observer(p, self.dt_s, dt_ns=self.dt_ns, epoch_ns=self.epoch_ns,
                                           config=self.config, k0=int(info.first_step))
                                  for p in self._params]
                self._estimates = [o.estimate() for o in self.observers]
                self._known_step = int(info.first_step)

    def on_applied(self, rec: AppliedInput) -> None:
        if len(self._inputs) >= 10 * self.max_queue:
            self.inputs_dropped += 1
            return
        self._inputs.append((rec.actuator, rec.step, rec.voltage_V, rec.cause))

    def on_published(self, rec: PublishedMessage) -> None:
        if rec.topic != self._state_topic or self.epoch_ns is None:
            return
        if rec.msg is not None:
            st = rec.msg.header.stamp
            sec, nsec = st.sec, st.nanosec
        elif rec.cdr is not None and len(rec.cdr) >= 12 and rec.cdr[1] == 1:
            sec, nsec = struct.unpack_from("<iI", rec.cdr, 4)   # CDR LE: header.stamp first
        else:
            return
        k = (sec * 1_000_000_000 + nsec - self.epoch_ns) // self.dt_ns
        if k > self._known_step:
            self._known_step = k
            if self._meas:
                self._wake.set()

    # -- measurements (executor thread) ---------------------------------------------------
    def refuse(self, reason: str, actuator: int | None = None) -> None:
        """Count a message refused for `reason` (every actuator's count when None)."""
        for i in (range(len(self.refused)) if actuator is None else (actuator,)):
            self.refused[i][reason] += 1

    def submit(self, names: Sequence[str], positions: Sequence[float], stamp_ns: int) -> int:
        """Queue the measurements of one message; returns how many were queued."""
        self.messages += 1
        if self.observers is None:
            self.refuse("ignored_inactive")
            return 0
        items, why = parse_measurement(names, positions, stamp_ns, self.actuators)
        if why is not None:
            self.refuse(why)
            return 0
        now = time.monotonic_ns()
        n = 0
        for i, t, v, kind in items:
            if len(self._meas) >= self.max_queue:
                self.refuse("dropped_overflow", i)
                continue
            self._meas.append((i, t, v, now, kind))
            n += 1
        self._wake.set()
        return n

    # -- the observer thread ------------------------------------------------------------
    def _run_guarded(self) -> None:
        while not self._stop:
            try:
                self._run()
            except Exception as exc:  # keep filtering; say it once per kind
                self.errors += 1
                if type(exc).__name__ not in self._logged:
                    self._logged.add(type(exc).__name__)
                    self._log(f"observer thread error: {exc!r} (counted as thread_errors; "
                              "further errors of this kind are not logged)")

    def _run(self) -> None:
        last = 0.0
        while not self._stop:
            self._wake.wait(0.05)
            self._wake.clear()
            wait = self.period_s - (time.monotonic() - last)
            if wait > 0:
                time.sleep(wait)
            last = time.monotonic()
            batch = self.step()
            if batch is not None and self.publish is not None:
                self.publish(batch)

    def step(self, now_mono_ns: int | None = None) -> Batch | None:
        """One pass: inputs, then the releasable measurements; the batch (None if none)."""
        with self.lock:
            obs = self.observers
            if obs is None:
                return None
            while self._inputs:
                i, k, u, cause = self._inputs.popleft()
                if i < len(obs):
                    obs[i].add_input(k, u, cause)
            rows: list[tuple[int, Update]] = []
            updated: set[int] = set()
            now = time.monotonic_ns() if now_mono_ns is None else now_mono_ns
            known = self._known_step
            future = int(self.future_s * 1e9 / self.dt_ns)
            t_pass = time.monotonic_ns()
            for _ in range(len(self._meas)):   # those queued now; later ones next pass
                if rows and time.monotonic_ns() - t_pass >= self.max_pass_ns:
                    break
                i, t, v, recv, kind = self._meas[0]
                k = obs[i].step_of(t)
                if k > known and now - recv < self.hold_ns:
                    break   # wait for the twin's inputs up to this step (arrival order kept)
                self._meas.popleft()
                if k > known + future:
                    self.refused[i]["future_stamp"] += 1
                    continue
                if known >= k:   # inputs that came in meanwhile belong before it
                    while self._inputs:
                        j, kk, u, cause = self._inputs.popleft()
                        obs[j].add_input(kk, u, cause)
                rows.append((i, obs[i].process(t, v, kind)))
                updated.add(i)
            if not rows:
                return None
            for i in updated:
                self._estimates[i] = obs[i].estimate()
            self.processed += len(rows)
            return Batch(rows, list(self._estimates), updated)

    # -- health (any thread) --------------------------------------------------------------
    def health(self, now_ns: int | None) -> list[dict] | None:
        """Per actuator: :meth:`Observer.health` plus the message refusals and queue figures."""
        with self.lock:
            if self.observers is None:
                return None
            out = []
            for i, o in enumerate(self.observers):
                h = o.health(now_ns)
                h["refused_messages"] = dict(self.refused[i])
                h["queued"] = len(self._meas)
                h["inputs_dropped"] = self.inputs_dropped
                h["thread_errors"] = self.errors
                if self._estimates and o.p:
                    e = self._estimates[i]
                    h["params"] = {**{s: float(v) for s, v in zip(o.names, e.params)},
                                   **{s + "_std": float(v) for s, v in zip(o.names, e.params_std)}}
                out.append(h)
            return out

    def config_dict(self) -> dict:
        """``ObserverConfig.as_dict()``: what the bag's metadata extra ``observer`` holds."""
        return self.config.as_dict()

