"""Observer (sink) interface of the twin node: how recorders and viewers plug in.

The node never does slow work on its integration thread. Everything that a
recorder or a viewer needs is put, as small immutable records, on a bounded
queue; one dispatcher thread drains it and calls the sinks. A sink that is
slow only makes the queue fill up: records are then dropped and counted
(``SinkDispatcher.dropped``, reported in ``/diagnostics``), the integrator is
never blocked. This module does not import rclpy.

Records (all times are integer nanoseconds):

:class:`RunInfo`
    Once per activation, before any other record: resolved parameters
    (``ResolvedParams.as_dict()``), ``dt_ns``, preset, package version,
    ``epoch_ns`` (stamp of step 0; 0 in sim-time modes), the wall time at
    start, the node's name and namespace, and the mode.
:class:`CommandRecord`
    Every message received on ``voltage_cmd`` (a bank: on ``commands`` and
    each ``<name>/voltage_cmd``, with the topic and type): the raw CDR bytes,
    the receive time (``time.time_ns()``), the decoded value, and what the
    node did with it (a bank's ``commands``: the first entry and its verdict) (``accepted``, ``clamped``, ``rejected_nonfinite``, ``rejected_negative``,
    ``ignored_inactive``, ``dropped_overflow``) together with the value it passed on.
:class:`AppliedInput`
    Each time the held voltage changes, and at step 0 and after each reset:
    the voltage holds from step ``step`` on (t = step·dt) until the next record.
    These records alone rebuild the per-step inputs of a run exactly.
:class:`AppliedInputs`
    A bank's changes of one step together (arrays of actuators and voltages): a sink
    with ``on_applied_rows`` takes them whole, any other gets them as AppliedInput rows.
:class:`RunEvent`
    ``reset`` (state restored at ``step``), ``pause``/``resume``, ``fault``
    (with the reason), ``stop``.
:class:`PublishedMessage`
    Every message the node published on ``state``, ``/diagnostics`` or
    ``/clock``: topic (fully resolved), message type name, the message object
    and the publish time; ``cdr`` holds the serialized bytes when any sink has
    ``wants_cdr = True`` (serialization happens on the dispatcher thread).
:class:`Sample`
    One per published state, for viewers: t_s, step, U, y, dy/dt, stresses and the
    values of the other output channels (:mod:`dea_twin.runtime.layout`).
    The dispatcher throttles these per sink to ``sample_period_s`` of sim time.
:class:`DiagnosticsRecord`
    Once per diagnostics period: worst level (0 OK, 1 WARN, 2 ERROR, 3 STALE),
    real-time factor, and the key-values that were published.

A sink subclasses :class:`Sink` and overrides the hooks it needs; each hook
runs on the dispatcher thread, and an exception in a hook is caught, counted
(``SinkDispatcher.errors``) and logged once per sink, never propagated.
"""
from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from .osthread import name_this_thread

__all__ = ["RunInfo", "CommandRecord", "AppliedInput", "AppliedInputs", "RunEvent", "PublishedMessage", "Sample",
           "DiagnosticsRecord", "Sink", "SinkDispatcher", "CallbackSink", "SinkKind",
           "OPTIONAL_SINKS", "optional_sinks", "AppliedRows"]


@dataclass(frozen=True)
class RunInfo:
    """Run metadata, delivered first on every activation."""

    params: dict
    dt_ns: int
    preset: str | None
    version: str
    epoch_ns: int
    start_wall_ns: int
    node_name: str
    namespace: str
    mode: str                 # "realtime" or "lockstep"
    publish_clock: bool
    first_step: int           # step index at activation (0 on the first one)
    topics: dict = field(default_factory=dict)   # role -> resolved topic name
    #: a bank: (name, resolved parameters as_dict()) per actuator, in order; () for the single twin
    actuators: tuple = ()
    #: ``ObserverConfig.as_dict()`` when the node runs the observer (``estimator``), else None
    observer: dict | None = None


@dataclass(frozen=True)
class CommandRecord:
    """A message received on ``voltage_cmd`` and what the node did with it."""

    recv_ns: int
    cdr: bytes
    value_V: float            # decoded value (may be NaN/inf)
    verdict: str              # accepted | clamped | rejected_nonfinite | rejected_negative | ignored_inactive | dropped_overflow
    passed_V: float | None    # the value handed to the integrator (None when rejected)
    topic: str = ""
    type_name: str = "std_msgs/msg/Float64"   # a bank's ``commands``: std_msgs/msg/Float64MultiArray


@dataclass(frozen=True)
class AppliedInput:
    """The held voltage is `voltage_V` from step `step` on."""

    step: int
    voltage_V: float
    cause: str = "command"    # start | command | timeout | reset
    actuator: int = 0         # index in the bank (0 for the single twin)


@dataclass(frozen=True)
class AppliedInputs:
    """Several actuators of a bank hold new voltages from step `step` on: the rows
    ``AppliedInput(step, voltages_V[j], cause, actuators[j])`` in that order.

    A sink with an ``on_applied_rows`` hook gets the record whole; any other gets the rows
    one by one through ``on_applied`` (:meth:`rows`).
    """

    step: int
    actuators: Any            # int array, indices in the bank
    voltages_V: Any           # float array, the same length
    cause: str = "command"

    def rows(self) -> list[AppliedInput]:
        return [AppliedInput(self.step, v, self.cause, i)
                for i, v in zip(self.actuators.tolist(), self.voltages_V.tolist())]


@dataclass(frozen=True)
class RunEvent:
    """A discrete event of the run (reset, pause, resume, fault, stop)."""

    kind: str
    step: int
    wall_ns: int
    detail: str = ""


@dataclass(frozen=True)
class PublishedMessage:
    """A message the node published."""

    topic: str
    type_name: str            # e.g. "sensor_msgs/msg/JointState"
    msg: Any
    publish_ns: int           # wall time of the publish call
    cdr: bytes | None = None  # filled in by the dispatcher when a sink wants it


@dataclass(frozen=True)
class Sample:
    """A state sample for viewers (one per published state, throttled per sink)."""

    step: int
    t_s: float
    u_V: float
    y: tuple                  # [λ, dλ/dt, ξ1, ξ2, ξ3]
    dydt: tuple               # d/dt of y
    stresses_Pa: tuple        # [electrostatic, branch 1, branch 2, branch 3]
    stamp_ns: int
    actuator: int = 0         # index in the bank (0 for the single twin)
    #: values of the output-topic channels (``runtime.layout.output_topics`` order)
    outputs: tuple = ()


@dataclass(frozen=True)
class DiagnosticsRecord:
    """Summary of one diagnostics period."""

    stamp_ns: int
    level: int
    message: str
    real_time_factor: float
    values: dict


class Sink:
    """Base class of the node's observers; override the hooks you need.

    Attributes
    ----------
    wants_cdr : bool
        Ask the dispatcher to serialize published messages to CDR.
    sample_period_s : float or None
        Deliver :class:`Sample` records at most this often (None: none at all;
        0: every published state).
    """

    wants_cdr: bool = False
    sample_period_s: float | None = None
    all_actuators: bool = False      # samples of every actuator of a bank, not just the first

    def on_start(self, info: RunInfo) -> None: ...
    def on_command(self, rec: CommandRecord) -> None: ...
    def on_applied(self, rec: AppliedInput) -> None: ...
    def on_event(self, rec: RunEvent) -> None: ...
    def on_published(self, rec: PublishedMessage) -> None: ...
    def on_sample(self, rec: Sample) -> None: ...
    def on_diagnostics(self, rec: DiagnosticsRecord) -> None: ...

    def close(self) -> None:
        """Called once, on the dispatcher thread, after the last record."""


class CallbackSink(Sink):
    """A sink from plain functions, e.g. ``CallbackSink(on_applied=lst.append)``."""

    def __init__(self, *, wants_cdr: bool = False, sample_period_s: float | None = None,
                 **hooks: Callable) -> None:
        self.wants_cdr = wants_cdr
        self.sample_period_s = sample_period_s
        for name, fn in hooks.items():
            if not name.startswith("on_") and name != "close":
                raise ValueError(f"unknown sink hook `{name}`; hooks are on_start, on_command, "
                                 "on_applied, on_event, on_published, on_sample, on_diagnostics, close")
            setattr(self, name, fn)


_HOOK = {RunInfo: "on_start", CommandRecord: "on_command", AppliedInput: "on_applied",
         AppliedInputs: "on_applied_rows",
         RunEvent: "on_event", PublishedMessage: "on_published", Sample: "on_sample",
         DiagnosticsRecord: "on_diagnostics"}

_STOP = object()


class SinkDispatcher:
    """Fans records out to sinks on its own thread, off the integration path.

    Parameters
    ----------
    serialize : callable, optional
        ``serialize(msg) -> bytes`` (rclpy's ``serialize_message``); needed only
        when a sink wants CDR.
    maxsize : int
        Queue bound; records beyond it are dropped and counted.
    period_s : float
        The dispatcher thread drains the queue this often (s).
    log : callable, optional
        ``log(text)`` for sink errors.
    """

    def __init__(self, sinks: Sequence[Sink] = (), *, serialize: Callable | None = None,
                 maxsize: int = 100_000, period_s: float = 0.01,
                 log: Callable[[str], None] | None = None) -> None:
        self._sinks: list[Sink] = list(sinks)
        self._serialize = serialize
        # a deque drained in batches: emit() is one append, and the dispatcher wakes
        # every `period_s` instead of once per record (fewer GIL hand-offs)
        self._q: collections.deque = collections.deque()
        self._maxsize = int(maxsize)
        self._period_s = float(period_s)
        self._wake = threading.Event()
        self._stopping = False
        self._log = log or (lambda text: None)
        self._last_sample_t: dict[tuple[int, int], float] = {}
        self._failed: set[int] = set()
        self.dropped = 0
        self.errors = 0
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._recompute()

    def _recompute(self) -> None:
        self.active = bool(self._sinks)
        self.wants_samples = any(s.sample_period_s is not None for s in self._sinks)
        self.wants_all_samples = any(s.sample_period_s is not None and getattr(s, "all_actuators", False)
                                     for s in self._sinks)
        self.wants_cdr = any(s.wants_cdr for s in self._sinks)

    def add(self, sink: Sink) -> None:
        """Attach a sink (before :meth:`start`, or at any time: it sees records from then on)."""
        with self._lock:
            self._sinks.append(sink)
            self._recompute()

    @property
    def sinks(self) -> tuple[Sink, ...]:
        return tuple(self._sinks)

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="dea_twin-sinks", daemon=True)
            self._thread.start()

    def emit(self, record: Any) -> None:
        """Queue a record; never blocks (drops and counts when the queue is full)."""
        if not self.active:
            return
        if len(self._q) >= self._maxsize:
            self.dropped += 1
            return
        self._q.append(record)

    def stop(self, timeout_s: float = 2.0) -> None:
        """Deliver what is queued (up to `timeout_s`), call each sink's ``close``, end the thread."""
        if self._thread is None:
            for s in self._sinks:
                self._call(s, "close")
            return
        self._q.append(_STOP)
        self._wake.set()
        self._thread.join(timeout_s)
        self._thread = None

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until the queue has been drained (True) or `timeout_s` passed (False)."""
        if self._thread is None:
            return True
        done = threading.Event()
        self._q.append(done)
        self._wake.set()
        return done.wait(timeout_s)

    # -- dispatcher thread -----------------------------------------------------
    def _call(self, sink: Sink, hook: str, *args) -> None:
        try:
            getattr(sink, hook)(*args)
        except Exception as exc:  # a broken sink must not stop the others
            self.errors += 1
            if id(sink) not in self._failed:
                self._failed.add(id(sink))
                self._log(f"sink {type(sink).__name__}.{hook} failed: {exc!r} "
                          "(further errors of this sink are counted, not logged)")

    def _run(self) -> None:
        name_this_thread()
        while True:
            if not self._q:
                self._wake.wait(self._period_s)
                self._wake.clear()
                continue
            rec = self._q.popleft()
            if rec is _STOP:
                break
            if isinstance(rec, threading.Event):
                rec.set()
                continue
            hook = _HOOK.get(type(rec))
            if hook is None:
                continue
            with self._lock:
                sinks = list(self._sinks)
                wants_cdr = self.wants_cdr
            if hook == "on_published" and wants_cdr and rec.cdr is None and self._serialize:
                try:
                    rec = PublishedMessage(rec.topic, rec.type_name, rec.msg, rec.publish_ns,
                                           self._serialize(rec.msg))
                except Exception as exc:
                    self.errors += 1
                    self._log(f"cannot serialize {rec.type_name}: {exc!r}")
            for s in sinks:
                if hook == "on_applied_rows":
                    if hasattr(s, "on_applied_rows"):
                        self._call(s, hook, rec)
                    elif _overrides(s, "on_applied"):
                        for row in rec.rows():
                            self._call(s, "on_applied", row)
                    continue
                if hook == "on_sample":
                    period = s.sample_period_s
                    if period is None or (rec.actuator and not getattr(s, "all_actuators", False)):
                        continue   # a sink sees the first actuator unless it asks for all
                    # throttled on sim time, so lockstep runs are thinned the same way
                    key = (id(s), rec.actuator)
                    last = self._last_sample_t.get(key)
                    if last is not None and rec.t_s - last < period * (1 - 1e-9):
                        continue
                    self._last_sample_t[key] = rec.t_s
                self._call(s, hook, rec)
        for s in self._sinks:
            self._call(s, "close")


def _overrides(sink: Sink, hook: str) -> bool:
    """Whether `sink` does something in `hook` (not the base class's no-op)."""
    fn = getattr(sink, hook, None)
    return fn is not None and getattr(fn, "__func__", None) is not getattr(Sink, hook)


class AppliedRows(Sink):
    """The applied-input records as rows of ``~/applied_input`` messages, batched.

    Rows are laid out by the node's shape (:mod:`dea_twin.runtime.shape`; ``shape()``
    gives the current one). A batch goes out after :attr:`BATCH_S` of wall time, once it
    holds :attr:`BATCH_VALUES` values (256 rows of a bank), on any cause but a command
    (start, timeout, reset) and before any run event; ``publish(dims, data)`` sends it
    (`data`: the rows' values, one float64 array) and returns False when there is no
    publisher (the rows are then dropped).
    """

    #: Commands are batched for up to this long (s of wall time) into one message.
    BATCH_S = 0.02

    #: A batch goes out once it holds this many values (256 rows of a bank's 4).
    BATCH_VALUES = 4 * 256

    def __init__(self, shape: Callable[[], Any],
                 publish: Callable[[Any, np.ndarray], bool]) -> None:
        self._shape = shape
        self._publish = publish
        self._blocks: list[np.ndarray] = []   # the batch: rows of the shape's width, flat
        self._values = 0
        self.first_ns = 0
        #: Rows handed to the publisher so far (an in-process client can wait for them).
        self.rows_published = 0

    @property
    def buf(self) -> list[float]:
        """The values of the batch not published yet, row after row."""
        return [x for b in self._blocks for x in b.tolist()]

    def _add(self, values: np.ndarray) -> None:
        if not self._values:
            self.first_ns = time.monotonic_ns()
        self._blocks.append(values)
        self._values += values.size

    def on_applied(self, rec: AppliedInput) -> None:
        from .layout import CAUSES
        self._add(np.array(self._shape().applied_row(rec.step, rec.actuator, rec.voltage_V,
                                                     float(CAUSES.get(rec.cause, -1)))))
        if self._values >= self.BATCH_VALUES or rec.cause != "command":
            self.flush()

    def on_applied_rows(self, rec: AppliedInputs) -> None:
        """A bank's changes of one step together: the same rows as :meth:`on_applied` one by
        one, laid out with array operations (a step can change thousands of actuators)."""
        from .layout import CAUSES
        shape = self._shape()
        if shape.applied_width != 4:
            for row in rec.rows():
                self.on_applied(row)
            return
        block = np.empty((len(rec.actuators), 4))
        block[:, 0] = rec.step
        block[:, 1] = rec.actuators
        block[:, 2] = rec.voltages_V
        block[:, 3] = float(CAUSES.get(rec.cause, -1))
        flat = block.ravel()
        while flat.size:   # whole rows: the batch's size is a multiple of 4 here
            take = self.BATCH_VALUES - self._values
            self._add(flat[:take])
            flat = flat[take:]
            if self._values >= self.BATCH_VALUES:
                self.flush()
        if rec.cause != "command" and self._values:
            self.flush()

    def on_published(self, rec: PublishedMessage) -> None:
        if self._values and time.monotonic_ns() - self.first_ns >= self.BATCH_S * 1e9:
            self.flush()

    def on_event(self, rec: RunEvent) -> None:
        if self._values:
            self.flush()

    def flush(self) -> None:
        blocks, values = self._blocks, self._values
        self._blocks, self._values = [], 0
        if not values:
            return
        shape = self._shape()
        n_rows = values // shape.applied_width
        data = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
        if self._publish(shape.applied_dims(n_rows), data):
            self.rows_published += n_rows


# --- the optional sinks a node's parameters turn on -------------------------------------------
def _bag_sink(v: dict, report: Callable[[str], None], node_name: str, info: Callable[[str], None]):
    if not v["record_path"]:
        return None
    from ..bag.sink import BagSink
    return BagSink(v["record_path"])


def _rerun_sink(v: dict, report: Callable[[str], None], node_name: str,
                info: Callable[[str], None]):
    save, serve, spawn = v["rerun_save"], v["rerun_serve"], v["rerun_spawn"]
    if not (save or serve or spawn):
        return None
    from ..viz import RerunNodeSink
    return RerunNodeSink(save_path=save or None, serve=bool(serve), web=bool(serve),
                         spawn=bool(spawn), report=report)


def _foxglove_sink(v: dict, report: Callable[[str], None], node_name: str,
                   info: Callable[[str], None]):
    if not v["foxglove_port"]:
        return None
    from ..foxglove.sink import FoxgloveSink
    fox = FoxgloveSink(int(v["foxglove_port"]), name=node_name, report=report)
    if fox.url:
        info(f"Foxglove: serving on {fox.url} (Foxglove app: Open connection -> Foxglove WebSocket)")
    return fox


@dataclass(frozen=True)
class SinkKind:
    """A sink that node parameters turn on: which ones, and how it is built.

    ``build(values, report, node_name, info)`` gets the values of `parameters` and returns
    the sink, or None when they leave it off (`info` says where it serves, if it does); an exception (a missing or broken optional
    package) is reported as ``"<label> unavailable: ..."`` and the twin runs on.
    ``recorder`` sinks are the ones whose status goes into ``/diagnostics``.
    """

    label: str
    parameters: tuple
    build: Callable
    recorder: bool = False


#: The optional sinks, in the order they are added to the dispatcher.
OPTIONAL_SINKS: tuple[SinkKind, ...] = (
    SinkKind("bag recorder", ("record_path",), _bag_sink, recorder=True),
    SinkKind("Rerun views", ("rerun_save", "rerun_serve", "rerun_spawn"), _rerun_sink),
    SinkKind("Foxglove server", ("foxglove_port",), _foxglove_sink),
)


def optional_sinks(value_of: Callable[[str], Any], report: Callable[[str], None],
                   node_name: str = "", info: Callable[[str], None] | None = None
                   ) -> tuple[list, list]:
    """(recorder sinks, viewer sinks) that the parameters (``value_of(name)``) ask for.

    `report` gets the warnings (a sink unavailable), `info` the notes (where one serves).
    """
    recorders: list = []
    viewers: list = []
    for kind in OPTIONAL_SINKS:
        try:
            sink = kind.build({n: value_of(n) for n in kind.parameters}, report, node_name,
                              info or (lambda t: None))
        except Exception as exc:  # a missing/broken optional package must not stop the twin
            report(f"{kind.label} unavailable: {exc}")
            continue
        if sink is not None:
            (recorders if kind.recorder else viewers).append(sink)
    return recorders, viewers

