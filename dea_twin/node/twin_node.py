"""The twin as a ROS 2 managed (lifecycle) node: ``voltage_cmd`` in, ``state`` and ``/diagnostics`` out.

The interface is documented in ``msgs_doc/node.md``. The node itself only
translates: ROS parameters into a :class:`~dea_twin.model.Params` and an
:class:`~dea_twin.runtime.engine.Engine`, messages into engine calls, engine
states into messages. Integration runs on the engine's own thread; the
executor thread serves the subscription, the services, the parameters and the
1 Hz diagnostics timer.
"""
from __future__ import annotations

import array
import math
import os
import signal
import sys
import threading
import time
from typing import Sequence

import numpy as np
import rclpy
import rclpy.signals
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension
from std_srvs.srv import SetBool, Trigger

from .. import __version__
from ..integrate import FixedStepDP5, StepSizeError, check_dt
from ..jitcache import warm_up
from ..model import ParameterError
from ..runtime import diagnostics as diag
from ..runtime import parameters as node_params
from ..runtime import policy
from ..config import resolve_bank
from ..runtime.layout import (CAUSES, JOINT_NAMES, applied_dims, bank_applied_dims, joint_names,
                              output_names, output_topics)
from ..runtime.parameters import PARAMETERS
from ..runtime import joints as jc
from ..bag.cdr import JointStateEncoder, encode_diagnostic_array
from ..runtime.engine import Engine, StateOut
from ..runtime.stop import SignalStop
from ..runtime.sinks import (AppliedInput, CommandRecord, DiagnosticsRecord, PublishedMessage, RunEvent,
                    RunInfo, Sink, SinkDispatcher, optional_sinks)

__all__ = ["DeaTwinNode", "main", "run_node"]


# Parameters that define the model: changeable only while the node is unconfigured.
_CONFIGURE_TIME = tuple(p.name for p in PARAMETERS if p.applies == "configure")


_NO_VALUES = np.empty(0)


def _stamp(ns: int) -> TimeMsg:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TimeMsg(sec=sec, nanosec=nsec)


def _reliability(name: str, value: str) -> ReliabilityPolicy:
    if value == "best_effort":
        return ReliabilityPolicy.BEST_EFFORT
    if value == "reliable":
        return ReliabilityPolicy.RELIABLE
    raise ValueError(f"`{name}` must be 'best_effort' or 'reliable', got {value!r}")


class _AppliedInputTopic(Sink):
    """Publishes the applied-input records on ``~/applied_input`` (off the integration thread)."""

    #: Commands are batched for up to this long (s of wall time) into one message.
    BATCH_S = 0.02

    def __init__(self, node: "DeaTwinNode") -> None:
        self.node = node
        self.buf: list[float] = []
        self.first_ns = 0
        #: Rows handed to the publisher so far (an in-process client can wait for them).
        self.rows_published = 0

    def on_applied(self, rec: AppliedInput) -> None:
        if not self.buf:
            self.first_ns = time.monotonic_ns()
        cause = float(CAUSES.get(rec.cause, -1))
        if self.node.names:
            self.buf += [float(rec.step), float(rec.actuator), rec.voltage_V, cause]
        else:
            self.buf += [float(rec.step), rec.voltage_V, cause]
        if len(self.buf) >= 4 * 256 or rec.cause != "command":
            self.flush()

    def on_applied_rows(self, rec) -> None:
        """A bank's changes of one step (AppliedInputs): the same rows as one by one."""
        if not self.node.names:
            for row in rec.rows():
                self.on_applied(row)
            return
        block = np.empty((len(rec.actuators), 4))
        block[:, 0] = rec.step
        block[:, 1] = rec.actuators
        block[:, 2] = rec.voltages_V
        block[:, 3] = float(CAUSES.get(rec.cause, -1))
        flat = block.ravel().tolist()
        cap = 4 * 256
        while flat:
            if not self.buf:
                self.first_ns = time.monotonic_ns()
            take = cap - len(self.buf)
            self.buf += flat[:take]
            flat = flat[take:]
            if len(self.buf) >= cap:
                self.flush()
        if rec.cause != "command" and self.buf:
            self.flush()

    def on_published(self, rec: PublishedMessage) -> None:
        if self.buf and time.monotonic_ns() - self.first_ns >= self.BATCH_S * 1e9:
            self.flush()

    def on_event(self, rec: RunEvent) -> None:
        if self.buf:
            self.flush()

    def flush(self) -> None:
        pub = self.node._applied_pub
        if pub is None or not self.buf:
            self.buf = []
            return
        width = 4 if self.node.names else 3
        dims = (bank_applied_dims if self.node.names else applied_dims)(len(self.buf) // width)
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                          for label, size, stride in dims]
        msg.data = array.array("d", self.buf)
        n_rows = len(self.buf) // width
        self.buf = []
        pub.publish(msg)
        self.rows_published += n_rows


class _StateEncoders:
    """CDR encoders of ``state`` (and a bank's ``joint_states``) for fixed names and frame_id."""

    def __init__(self, joint_names: Sequence[str], actuators: Sequence[str], frame_id: str,
                 bank: Sequence[str] = ()) -> None:
        self.frame_id = frame_id
        self.state = JointStateEncoder(joint_names, frame_id)
        self.joints = JointStateEncoder(actuators, frame_id)   # joint_states
        self.outputs = {t: JointStateEncoder(output_names(t, bank), frame_id)   # other topics
                        for t in output_topics()}


class DeaTwinNode(LifecycleNode):
    """The DEA twin node (managed). Configure → build the model; activate → start integrating.

    Parameters
    ----------
    node_name : str
        Default ``dea_twin``; remappable with ``--ros-args -r __node:=...``.
    sinks : sequence of Sink
        Observers fed through :class:`~dea_twin.runtime.sinks.SinkDispatcher`.
    **kwargs
        Passed to :class:`rclpy.lifecycle.LifecycleNode` (e.g. ``parameter_overrides``).
    """

    def __init__(self, node_name: str = "dea_twin", *, sinks: Sequence[Sink] = (),
                 **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        self.dispatcher = SinkDispatcher(serialize=serialize_message,
                                         log=lambda t: self.get_logger().error(t))
        self.applied_topic = _AppliedInputTopic(self)
        self.dispatcher.add(self.applied_topic)
        for s in sinks:
            self.dispatcher.add(s)
        self._bag_sinks, self._viewer_sinks = optional_sinks(
            self._p, lambda t: self.get_logger().warning(t), self.get_fully_qualified_name(),
            info=lambda t: self.get_logger().info(t))
        for s in self._bag_sinks + self._viewer_sinks:
            self.dispatcher.add(s)
        self._bag_sinks += [s for s in sinks if hasattr(s, "diagnostic_values")]
        self.dispatcher.start()
        self.engine: Engine | None = None
        self.resolved = None
        self.config_error: str | None = None
        # set by run_node around its own (autostart) configure: a failure then ends the process
        self.exit_on_config_failure = False
        self.lifecycle_label = "unconfigured"
        self._state_pub = self._clock_pub = self._applied_pub = self._cmd_sub = None
        self._joint_pub = None
        self._output_pubs: dict = {}            # output topic role -> its publisher
        self._bank_entities: list = []          # commands + <name>/voltage_cmd subs, reset services
        self._bank_topics: dict[str, str] = {}   # their roles -> resolved topic names
        self.names: tuple[str, ...] = ()          # the bank's actuators; () = the single twin
        self._bank_resolved: tuple = ()           # their ResolvedParams, in order
        self._state_enc: _StateEncoders | None = None
        self._counts_lock = threading.Lock()
        self._reset_counts()
        self.fqn = self.get_fully_qualified_name()
        self._topics = {}
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_timer = self.create_timer(self.get_parameter("diagnostics_period").value,
                                             self._publish_diagnostics, clock=steady)
        self.create_service(Trigger, "~/reset", self._srv_reset)
        self.create_service(SetBool, "~/pause", self._srv_pause)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._last_diag_mono = time.monotonic_ns()
        self._last_published = 0
        self._estimator = None
        if self._p("estimator"):   # the observer beside the twin (msgs_doc/observer.md)
            from .estimator import Estimator
            self._estimator = Estimator(self)
        self._joint_sub = None
        self._joints: tuple[str, ...] = ()
        self._reset_joint_counts()
        for text in node_params.undeclared(list(self._parameter_overrides), list(self._parameters)):
            self.get_logger().warning(text)

    # -- parameters --------------------------------------------------------------
    def _declare_parameters(self) -> None:
        """Declare every parameter of :data:`~dea_twin.runtime.parameters.PARAMETERS`.

        Values given at start (``--ros-args -p NAME:=VALUE``) are checked first: an
        integer for a double is taken as that double, anything else that does not fit
        raises :class:`~dea_twin.runtime.parameters.ParameterValueError` (one line).
        """
        overrides = self._parameter_overrides
        for spec in PARAMETERS:
            if spec.name in overrides:
                value = node_params.coerce(spec.name, overrides[spec.name].value)
                node_params.check(spec.name, value)
                overrides[spec.name] = Parameter(spec.name, value=value)
            kw = {"description": spec.full_description(), "read_only": spec.read_only}
            if spec.kind == "double" and spec.low is not None:
                kw["floating_point_range"] = [FloatingPointRange(
                    from_value=spec.low, to_value=spec.high, step=0.0)]
            if spec.kind == "integer" and spec.low is not None:
                kw["integer_range"] = [IntegerRange(from_value=int(spec.low),
                                                    to_value=int(spec.high), step=1)]
            default = spec.default
            if spec.kind == "string_array":   # an empty array has no type of its own in rclpy
                kw["type"] = ParameterType.PARAMETER_STRING_ARRAY
                default = Parameter.Type.STRING_ARRAY if not default else list(default)
            self.declare_parameter(spec.name, default, ParameterDescriptor(**kw))
        self.add_pre_set_parameters_callback(self._coerce_parameters)

    @staticmethod
    def _coerce_parameters(params: list) -> list:
        # `ros2 param set /dea_twin publish_rate 250` sends an INTEGER: take it as 250.0
        out = []
        for p in params:
            v = node_params.coerce(p.name, p.value)
            out.append(p if v is p.value else Parameter(p.name, value=v))
        return out

    def _p(self, name):
        try:
            return self.get_parameter(name).value
        except ParameterUninitializedException:   # a string array declared without a default
            return None

    def _with_stretch(self, rp):
        """`rp` with the `initial_stretch` parameter applied (0: as it is)."""
        lam0 = float(self._p("initial_stretch"))
        if lam0 <= 0:
            return rp
        return type(rp)(rp.params.replace(lambda0=lam0), rp.preset, rp.recommended_dt_s,
                        rp.sources + (f"initial_stretch={lam0:g}",), rp.description)

    def _dt_from(self, dt_param: float, rp) -> tuple[float, int]:
        dt_s, dt_ns, note = policy.choose_dt(dt_param, rp, self._p("voltage_limit"))
        if note:
            self.get_logger().warning(f"`dt` = 0: {note}")
        return dt_s, dt_ns

    def _validate_parameters(self, params) -> SetParametersResult:
        eng = self.engine
        reason = policy.parameter_change_problem(
            {p.name: p.value for p in params}, self._p, lifecycle_label=self.lifecycle_label,
            configure_time=_CONFIGURE_TIME, dt_ns=None if eng is None else eng.dt_ns,
            params=None if self.resolved is None else self.resolved.params)
        if reason is not None:
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        if self.engine is None:
            return
        settings = policy.engine_settings({p.name: p.value for p in params}, self.engine.dt_ns)
        if settings:
            self.engine.request("set", settings)

    # -- lifecycle ---------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        # rclpy swallows an exception raised by a transition callback without a word:
        # say what went wrong and stay unconfigured
        try:
            return self._configure()
        except Exception as exc:
            self._teardown()
            self.config_error = f"internal error while configuring: {exc!r}"
            self.get_logger().error(f"configuration failed: {self.config_error}"
                                    f"{self._config_failure_hint()}")
            return TransitionCallbackReturn.FAILURE

    def _config_failure_hint(self) -> str:
        if self.exit_on_config_failure:
            return (". Exiting (status 2): the node configured itself (autostart); start it "
                    "again with corrected --ros-args, or with -p autostart:=false to stay up "
                    "unconfigured for a lifecycle manager")
        return (". The node stays UNCONFIGURED and keeps serving its parameters, lifecycle "
                "services and /diagnostics: fix the parameter (e.g. `ros2 param set`), then "
                "request the lifecycle transitions configure and activate, or stop it and "
                "start again with corrected --ros-args")

    def _configure(self) -> TransitionCallbackReturn:
        try:
            preset = self._p("preset") or None
            pfile = self._p("params_file") or None
            bank = resolve_bank(preset, pfile, tuple(self._p("actuators") or ()))
            rps = [self._with_stretch(a) for a in bank.actuators]
            rp = self._with_stretch(bank.base)
            dt_s, dt_ns = min((self._dt_from(self._p("dt"), a) for a in rps), key=lambda d: d[1])
            for name, a in zip(bank.names or ("",), rps):
                try:
                    check_dt(a.params, dt_s, self._p("voltage_limit"))
                except StepSizeError as exc:
                    raise StepSizeError(f"actuator `{name}`: {exc}" if name else str(exc)) from None
            if self._p("publish_rate") * dt_s > 1.0 + 1e-12:
                raise ValueError(f"`publish_rate` = {self._p('publish_rate'):g} Hz is faster than one "
                                 f"state per step (dt = {dt_s:g} s)")
            cmd_rel = _reliability("cmd_reliability", self._p("cmd_reliability"))
            state_rel = _reliability("state_reliability", self._p("state_reliability"))
        except (ValueError, ParameterError, StepSizeError) as exc:
            self.config_error = str(exc)
            self.get_logger().error(f"configuration failed: {exc}{self._config_failure_hint()}")
            return TransitionCallbackReturn.FAILURE
        self.config_error = None
        self.resolved = rp
        self.bank = bank
        self._bank_resolved = tuple(rps) if bank.names else ()
        self.names = bank.names
        self._joint_names = list(joint_names(self.names))
        self._state_enc = None
        with self._counts_lock:
            self._reset_counts()
        self.lockstep = bool(self._p("lockstep"))
        self.publish_clock = bool(self._p("publish_clock"))
        if self.names:
            from ..bank.integrator import BankIntegrator
            integ = BankIntegrator([a.params for a in rps], dt_s)
        else:
            integ = FixedStepDP5(rp.params, dt_s)
        # compile (a first run: said, tens of seconds) or load the kernel before the clock
        # starts, whether autostart or a lifecycle manager configures
        warm_up(integ, prog="dea-twin node",
                print_fn=lambda text, flush=False: self.get_logger().info(text))
        self.frame_id = self._p("frame_id")
        self._state_pub = self.create_publisher(
            JointState, "state", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                            reliability=state_rel,
                                            durability=DurabilityPolicy.VOLATILE))
        # every other output topic of the contract: one JointState each, values in position
        self._output_pubs = {
            topic: self.create_publisher(JointState, topic, QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=10, reliability=state_rel,
                durability=DurabilityPolicy.VOLATILE))
            for topic in output_topics()}
        self._applied_pub = self.create_publisher(
            Float64MultiArray, "~/applied_input",
            QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        if self.publish_clock:
            self._clock_pub = self.create_publisher(ClockMsg, "/clock", 10)
        cmd_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=cmd_rel)
        self._create_joint_entities(state_rel)
        if self.names:
            self._create_bank_entities(cmd_qos, state_rel)
        else:
            self._cmd_sub = self.create_subscription(Float64, "voltage_cmd", self._on_cmd, cmd_qos,
                                                     raw=True)
        self._topics = {"state": self._state_pub.topic_name,
                        "applied_input": self._applied_pub.topic_name, "diagnostics": "/diagnostics"}
        self._topics.update({t: pub.topic_name for t, pub in self._output_pubs.items()})
        if self._cmd_sub is not None:
            self._topics["voltage_cmd"] = self._cmd_sub.topic_name
        self._topics.update(self._bank_topics)
        self._topics["joint_commands"] = self._joint_sub.topic_name
        self._topics["joint_states"] = self._joint_pub.topic_name
        if self._clock_pub:
            self._topics["clock"] = "/clock"
        sim_time = self.lockstep or self.publish_clock
        self.engine = Engine(
            integ, dt_ns=dt_ns, publish_stride=1, epoch_ns=0, on_publish=self._on_state,
            dispatcher=self.dispatcher, lockstep=self.lockstep,
            real_time_factor=self._p("real_time_factor"),
            command_timeout_s=self._p("command_timeout"), gent_margin=self._p("gent_margin"),
            log=lambda t: self.get_logger().error(t))
        self.engine.stride = policy.publish_stride(self._p("publish_rate"), dt_ns)
        self._sim_time = sim_time
        self.get_logger().info(
            (f"configured a bank of {len(self.names)} actuators ({', '.join(self.names)}): "
             if self.names else "configured: ") +
            f"preset {rp.preset or 'custom'}, dt = {dt_s:g} s, publish every "
            f"{self.engine.stride} steps, {'lockstep' if self.lockstep else 'real time'}"
            f"{', publishing /clock' if self.publish_clock else ''}, backend {integ.backend}")
        if self._estimator is not None:
            self._estimator.configure()
        self.lifecycle_label = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        eng = self.engine
        first = eng.integ.k == 0
        params = self.resolved.as_dict()
        members = tuple((n, a.as_dict()) for n, a in zip(self.names, self._bank_resolved))

        def run_info():
            self.dispatcher.emit(RunInfo(
                params=params, dt_ns=eng.dt_ns, preset=self.resolved.preset,
                version=__version__, epoch_ns=eng.epoch_ns, start_wall_ns=time.time_ns(),
                node_name=self.get_name(), namespace=self.get_namespace(),
                mode="lockstep" if self.lockstep else "realtime",
                publish_clock=self.publish_clock, first_step=eng.integ.k,
                topics=dict(self._topics), actuators=members,
                observer=self._estimator.sink.config_dict() if self._estimator else None))
        # the epoch is fixed on the first activation: wall time at k = 0, or 0 for sim time
        eng.start(wall_epoch=first and not self._sim_time, on_started=run_info)
        self.lifecycle_label = "active"
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.engine is not None:
            self.engine.stop()
        self.lifecycle_label = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def _teardown(self) -> None:
        if self.engine is not None:
            self.engine.stop()
        for ent in (self._state_pub, self._applied_pub, self._clock_pub):
            if ent is not None:
                self.destroy_publisher(ent)
        if self._cmd_sub is not None:
            self.destroy_subscription(self._cmd_sub)
        if self._joint_pub is not None:
            self.destroy_publisher(self._joint_pub)
        for pub in self._output_pubs.values():
            self.destroy_publisher(pub)
        self._output_pubs = {}
        if self._joint_sub is not None:
            self.destroy_subscription(self._joint_sub)
        self._joint_sub = None
        for kind, ent in self._bank_entities:
            (self.destroy_subscription if kind == "sub" else self.destroy_service)(ent)
        self._bank_entities = []
        self._bank_topics = {}
        self._state_pub = self._applied_pub = self._clock_pub = self._cmd_sub = None
        self._joint_pub = None
        if self._estimator is not None:
            self._estimator.teardown()
        self.engine = None

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        self.lifecycle_label = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        self.lifecycle_label = "finalized"
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown()
        self.lifecycle_label = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def run_summary(self) -> str:
        """Where the twin stands, for the line it logs when it exits."""
        eng = self.engine
        if eng is None:
            return f"{self.lifecycle_label}, nothing simulated"
        k = eng.integ.k
        return f"{self.lifecycle_label}, {k} steps simulated (t = {k * eng.dt_ns * 1e-9:.6g} s)"

    def shutdown(self) -> None:
        """Stop the engine, then deliver what the sinks have queued and close them (idempotent)."""
        if self.engine is not None:
            self.engine.stop()
        self.dispatcher.stop(timeout_s=10.0)
        if self._estimator is not None:
            self._estimator.close()

    # -- command input -----------------------------------------------------------
    def _reset_counts(self, i: int | None = None) -> None:
        keys = diag.BANK_COUNTERS if self.names else diag.COUNTERS
        if i is not None:
            self._fold_counts()
            self.counts[i] = dict.fromkeys(keys, 0)
            self.counts_period[i] = dict.fromkeys(keys, 0)
            return
        n = max(1, len(self.names))
        self._batch_counts: dict = {}     # key -> counts per actuator not folded in yet
        self.counts = [dict.fromkeys(keys, 0) for _ in range(n)]
        self.counts_period = [dict.fromkeys(keys, 0) for _ in range(n)]

    def _count(self, key: str, i: int = 0) -> None:
        with self._counts_lock:
            self.counts[i][key] += 1
            self.counts_period[i][key] += 1

    def _verdict(self, v: float, i: int, recv_mono: int) -> tuple[str, float | None]:
        """What the node does with voltage `v` for actuator `i` (and submits it)."""
        verdict, passed = policy.command_verdict(v, self._p_cached("voltage_limit"),
                                                 self._p_cached("allow_negative"))
        if passed is not None:
            eng = self.engine
            if eng is None or not eng.running:
                verdict, passed = "ignored_inactive", None
            elif not eng.submit(passed, recv_mono, i):
                verdict, passed = "dropped_overflow", None
        return verdict, passed

    def _on_cmd(self, raw: bytes, i: int = 0) -> None:
        recv_mono = time.monotonic_ns()
        recv_ns = time.time_ns()
        self._count("received", i)
        try:
            v = float(deserialize_message(raw, Float64).data)
        except Exception:
            self._count("undecodable", i)
            return
        verdict, passed = self._verdict(v, i, recv_mono)
        self._count(verdict, i)
        if self.dispatcher.active:
            topic = (self._topics.get(f"{self.names[i]}/voltage_cmd", "") if self.names
                     else self._topics.get("voltage_cmd", ""))
            self.dispatcher.emit(CommandRecord(recv_ns, bytes(raw), v, verdict, passed, topic))

    def _count_many(self, counted) -> None:
        """``_count(key, i)`` for every (key, actuator index array) of `counted` (each index
        once per key): added to per-key arrays, folded into `counts` when they are read
        (:meth:`_fold_counts`), so a message for 1000 actuators costs a few array adds."""
        with self._counts_lock:
            for key, idx in counted:
                arr = self._batch_counts.get(key)
                if arr is None:
                    arr = self._batch_counts[key] = np.zeros(len(self.counts), dtype=np.int64)
                arr[idx] += 1

    def _fold_counts(self) -> None:
        """Move the counts of :meth:`_count_many` into `counts` and `counts_period` (lock held)."""
        for key, arr in self._batch_counts.items():
            for i, c in zip(np.flatnonzero(arr).tolist(), arr[arr != 0].tolist()):
                self.counts[i][key] += c
                self.counts_period[i][key] += c
        self._batch_counts = {}

    def _verdicts(self, values: np.ndarray, recv_mono: int) -> tuple[list, list, np.ndarray]:
        """:meth:`_verdict` of a whole ``commands`` message (value j for actuator j), the
        passed values submitted together: (verdict names, actuator indices per verdict,
        passed values (NaN where none))."""
        codes, passed = policy.command_verdicts(values, self._p_cached("voltage_limit"),
                                                self._p_cached("allow_negative"))
        names = list(policy.VERDICTS)
        ok = np.flatnonzero(codes <= 1)    # accepted or clamped: passed on
        if ok.size:
            eng = self.engine
            late = None
            if eng is None or not eng.running:
                late = "ignored_inactive"
            elif not eng.submit_many(passed[ok], recv_mono, ok):
                late = "dropped_overflow"
            if late is not None:
                codes[ok] = len(names)
                names.append(late)
                passed[ok] = np.nan
        groups = [np.flatnonzero(codes == c) for c in range(len(names))]
        return names, groups, passed

    def _on_commands(self, raw: bytes) -> None:
        """``commands``: N voltages in `actuators` order, each judged as on its own topic."""
        recv_mono = time.monotonic_ns()
        recv_ns = time.time_ns()
        n = len(self.names)
        everyone = np.arange(n)
        first = (math.nan, "undecodable", None)
        try:
            values = np.array(deserialize_message(raw, Float64MultiArray).data, dtype=np.float64)
        except Exception:
            values = None
            self._count_many([("received", everyone), ("undecodable", everyone)])
        if values is not None and len(values) != n:
            # which entry is whose is unknown: refuse the whole message
            first = (float(values[0]) if len(values) else math.nan, "rejected_length", None)
            self._count_many([("received", everyone), ("rejected_length", everyone)])
        elif values is not None:
            names, groups, passed = self._verdicts(values, recv_mono)
            self._count_many([("received", everyone), *zip(names, groups)])
            if n:
                v0 = next(nm for nm, g in zip(names, groups) if g.size and g[0] == 0)
                first = (float(values[0]), v0, None if math.isnan(passed[0]) else float(passed[0]))
        if self.dispatcher.active:
            self.dispatcher.emit(CommandRecord(recv_ns, bytes(raw), *first,
                                               self._topics.get("commands", ""),
                                               "std_msgs/msg/Float64MultiArray"))

    def _create_bank_entities(self, cmd_qos: QoSProfile, state_rel) -> None:
        """A bank's topics and services: commands, <name>/voltage_cmd, joint_states, <name>/reset."""
        sub = self.create_subscription(Float64MultiArray, "commands", self._on_commands, cmd_qos,
                                       raw=True)
        ents = [("sub", sub)]
        self._bank_topics = {"commands": sub.topic_name}   # role -> resolved name, for the sinks
        for i, name in enumerate(self.names):
            sub = self.create_subscription(Float64, f"{name}/voltage_cmd",
                                           lambda raw, i=i: self._on_cmd(raw, i), cmd_qos, raw=True)
            ents.append(("sub", sub))
            self._bank_topics[f"{name}/voltage_cmd"] = sub.topic_name
            ents.append(("srv", self.create_service(
                Trigger, f"{name}/reset", lambda req, res, i=i: self._srv_reset(req, res, i))))
        self._bank_entities = ents

    def _p_cached(self, name):
        # get_parameter takes a lock and builds an object; fine at 10 kHz, but keep it cheap
        return self._parameters[name].value

    # -- state output (engine thread) -----------------------------------------------
    def _on_state(self, s: StateOut) -> None:
        pub = self._state_pub
        if pub is None:
            return
        msg = JointState()
        msg.header.stamp = _stamp(s.stamp_ns)
        msg.header.frame_id = self.frame_id
        msg.name = self._joint_names
        if self.names:   # array-backed fields: thousands of entries cost microseconds
            msg.position = array.array("d", s.position.tobytes())
            msg.velocity = array.array("d", s.velocity.tobytes())
            msg.effort = array.array("d", s.effort.tobytes())
        else:
            msg.position = list(s.position)
            msg.velocity = list(s.velocity)
            msg.effort = list(s.effort)
        enc = self._state_enc
        if enc is None or enc.frame_id != self.frame_id:   # frame_id is a live parameter
            enc = self._state_enc = _StateEncoders(self._joint_names, self._joints, self.frame_id,
                                                    self.names)
        # serialised once, here: published as bytes and handed to the sinks (the recorder)
        if self.names:
            data = enc.state.encode(s.stamp_ns, s.position, s.velocity, s.effort)
        else:
            data = enc.state.encode(s.stamp_ns, *(array.array("d", v) for v in
                                                  (s.position, s.velocity, s.effort)))
        now = time.time_ns()
        pub.publish(data)
        if self._joint_pub is not None:
            self._publish_joint_states(enc, s)
        if self.dispatcher.active:
            self.dispatcher.emit(PublishedMessage(self._topics["state"], "sensor_msgs/msg/JointState",
                                                  msg, now, data))
        for topic, values in s.outputs.items():
            data = enc.outputs[topic].encode(s.stamp_ns, np.ascontiguousarray(values, dtype=np.float64),
                                             _NO_VALUES, _NO_VALUES)
            opub = self._output_pubs[topic]
            opub.publish(data)
            if self.dispatcher.active:
                self.dispatcher.emit(PublishedMessage(opub.topic_name, "sensor_msgs/msg/JointState",
                                                      None, now, data))
        if self._clock_pub is not None and s.fresh:
            cm = ClockMsg(clock=_stamp(s.stamp_ns))
            self._clock_pub.publish(cm)
            self.dispatcher.emit(PublishedMessage("/clock", "rosgraph_msgs/msg/Clock", cm, now))

    # -- ros2_control: joint_commands in, joint_states out (runtime/joints.py) -------
    def _create_joint_entities(self, state_rel) -> None:
        """``joint_states`` and ``joint_commands``, one joint per actuator (msgs_doc/node.md).

        The command subscription is RELIABLE: ros2_control's topic-based hardware sends a
        command once (reliable, depth 1) and then holds it, so none may be lost.
        """
        self._joints = jc.joint_names_for(self.names, self._p("joint_name"))
        self._reset_joint_counts()
        self._joint_pub = self.create_publisher(
            JointState, "joint_states", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                                   reliability=state_rel,
                                                   durability=DurabilityPolicy.VOLATILE))
        self._joint_sub = self.create_subscription(
            JointState, "joint_commands", self._on_joint_commands,
            QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.RELIABLE), raw=True)

    def _publish_joint_states(self, enc: "_StateEncoders", s: StateOut) -> None:
        # per actuator: position λ, velocity dλ/dt, effort the voltage held from this step on
        self._joint_pub.publish(enc.joints.encode(
            s.stamp_ns, np.ascontiguousarray(s.position[0::len(JOINT_NAMES)], dtype=np.float64),
            np.ascontiguousarray(s.velocity[0::len(JOINT_NAMES)], dtype=np.float64),
            np.ascontiguousarray(s.u, dtype=np.float64)))

    def _reset_joint_counts(self) -> None:
        self.joint_counts = dict.fromkeys(jc.JOINT_COUNTERS, 0)
        self.joint_counts_period = dict.fromkeys(jc.JOINT_COUNTERS, 0)
        self._joint_last_unknown: tuple[str, ...] = ()
        self._joint_last_refusal = ""

    def _count_joint(self, key: str, n: int = 1) -> None:
        with self._counts_lock:
            self.joint_counts[key] += n
            self.joint_counts_period[key] += n

    def _on_joint_commands(self, raw: bytes) -> None:
        """Voltages by joint name in ``effort``; a partial message changes only the named ones."""
        recv_mono = time.monotonic_ns()
        self._count_joint("messages")
        try:
            m = deserialize_message(raw, JointState)
            cmd = jc.match_command(m.name, m.effort, self._joints, positions=len(m.position),
                                   velocities=len(m.velocity))
        except Exception as exc:
            cmd = jc.JointCommand(refused=f"undecodable message ({type(exc).__name__})")
        if cmd.refused is not None:
            self._joint_last_refusal = cmd.refused
            self._count_joint("refused")
            return
        if cmd.unknown:
            self._joint_last_unknown = cmd.unknown
            self._count_joint("unknown_names", len(cmd.unknown))
        if cmd.targets:
            self._count_joint("applied")
        for i, v in cmd.targets:
            self._count("received", i)
            verdict, _ = self._verdict(v, i, recv_mono)
            self._count(verdict, i)

    def _joint_statuses(self, hw: str) -> list:
        if self._joint_sub is None:
            return []
        with self._counts_lock:
            totals, period = dict(self.joint_counts), self.joint_counts_period
            self.joint_counts_period = dict.fromkeys(jc.JOINT_COUNTERS, 0)
        return [jc.joint_commands_status(f"{self.fqn}: joint_commands", hw, joints=self._joints,
                                         totals=totals, period=period,
                                         last_unknown=self._joint_last_unknown,
                                         last_refusal=self._joint_last_refusal)]

    # -- services ------------------------------------------------------------------
    def _srv_reset(self, request, response, i: int | None = None):
        if self.engine is None:
            response.success = False
            response.message = f"not configured ({self.lifecycle_label}); nothing to reset"
            return response
        step = self.engine.request("reset", i)
        if step is None:
            response.success, response.message = False, "the integration thread did not answer"
            return response
        with self._counts_lock:
            self._reset_counts(i)
            if i is None:
                self._reset_joint_counts()
        response.success = True
        who = f"actuator `{self.names[i]}`: " if i is not None else ""
        response.message = (f"reset at step {step}: {who}initial state restored, held command "
                            f"{self.engine.u0:g} V, counters cleared")
        return response

    def _srv_pause(self, request, response):
        if self.engine is None:
            response.success = False
            response.message = f"not configured ({self.lifecycle_label})"
            return response
        step = self.engine.request("pause", bool(request.data))
        if step is None:
            response.success, response.message = False, "the integration thread did not answer"
            return response
        response.success = True
        response.message = (f"paused at step {step}" if request.data else f"running from step {step}")
        return response

    # -- diagnostics -----------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        hw = self._p("hardware_id") or self.fqn
        now_mono = time.monotonic_ns()
        period_s = (now_mono - self._last_diag_mono) * 1e-9
        self._last_diag_mono = now_mono
        with self._counts_lock:
            self._fold_counts()
            cps = self.counts_period
            self.counts_period = [dict.fromkeys(c, 0) for c in self.counts]
            all_totals = [dict(c) for c in self.counts]
        eng = self.engine
        st = info = None
        rate = math.nan
        if eng is not None:
            st = eng.stats()
            rate = (st.published - self._last_published) / period_s if period_s > 0 else math.nan
            self._last_published = st.published
            info = diag.EngineInfo(
                running=eng.running, lockstep=self.lockstep, backend=eng.integ.backend,
                thread_priority=eng.priority, epoch_ns=eng.epoch_ns, dt_ns=eng.dt_ns,
                publish_stride=eng.stride, gent_margin=eng.gent_margin,
                command_timeout_s=eng.command_timeout_ns * 1e-9,
                preset=self.resolved.preset or "custom")
        bank = bool(self.names) and st is not None
        integ = diag.integrator_status(
            f"{self.fqn}: {'engine' if bank else 'integrator'}", hw, lifecycle=self.lifecycle_label,
            config_error=self.config_error, stats=st, info=info, publish_rate_hz=rate,
            sink_dropped=self.dispatcher.dropped, sink_errors=self.dispatcher.errors)
        if bank:
            per = [diag.actuator_status(f"{self.fqn}: {name}", f"{hw}/{name}", st.actuators[i],
                                        info=info, totals=all_totals[i], period=cps[i],
                                        voltage_limit_V=self._p("voltage_limit"))
                   for i, name in enumerate(self.names)]
            cmd = max(per, key=lambda x: x.level)
        else:
            cmd = diag.command_status(
                f"{self.fqn}: command input", hw, stats=st, info=info, totals=all_totals[0],
                period=cps[0], voltage_limit_V=self._p("voltage_limit"),
                allow_negative=self._p("allow_negative"))
            per = [cmd]
        recorders = [diag.recorder_status(f"{self.fqn}: recorder" + (f" {i}" if i else ""), hw,
                                          getattr(sink, "status", None), sink.diagnostic_values())
                     for i, sink in enumerate(self._bag_sinks)]
        stamp_ns = st.stamp_ns if st is not None else 0
        est = ([] if self._estimator is None else self._estimator.statuses(
            self.fqn, hw, stamp_ns or None, eng.epoch_ns if eng is not None else 0))
        # serialised here, once, straight to CDR (a bank of 1000 has 1000 statuses of 30 keys:
        # message objects cost a fifth of a second of GIL time per period), published as bytes
        statuses = [integ, *per, *self._joint_statuses(hw), *recorders, *est]
        data = encode_diagnostic_array(
            stamp_ns if stamp_ns else self.get_clock().now().nanoseconds,
            [(s.level, s.name, s.message, s.hardware_id, s.values) for s in statuses])
        self._diag_pub.publish(data)
        if self.dispatcher.active:
            now = time.time_ns()
            self.dispatcher.emit(PublishedMessage("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray",
                                                  None, now, data))
            self.dispatcher.emit(DiagnosticsRecord(
                stamp_ns, max(integ.level, cmd.level), f"{integ.message}; {cmd.message}",
                st.real_time_factor if st is not None else math.nan,
                {**integ.as_dict(), **cmd.as_dict()}))


def run_node(argv: Sequence[str] | None = None, *, sinks: Sequence[Sink] = ()) -> int:
    """Run the twin node until Ctrl-C / SIGTERM; returns the exit status (0 on a clean stop)."""
    args = list(sys.argv if argv is None else argv)
    try:
        rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    except Exception as exc:  # malformed --ros-args: rcl says why
        print(f"dea-twin node: error: cannot start ROS with these arguments: "
              f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}", file=sys.stderr)
        return 2
    signals = SignalStop()
    stop = signals.event
    stopping = ""
    node = None
    executor = None
    spin_thread = None
    try:
        try:
            node = DeaTwinNode(sinks=sinks)
        except node_params.ParameterValueError as exc:
            print(f"dea-twin node: error: {exc}", file=sys.stderr)
            return 2
        executor = _make_executor()
        executor.add_node(node)
        if node.get_parameter("autostart").value:
            node.exit_on_config_failure = True
            node.trigger_configure()   # says so when it compiles the kernels (jitcache.warm_up)
            node.exit_on_config_failure = False
            if node.config_error is not None:
                return 2   # the ERROR line said why; a lifecycle manager would set autostart off
            if node.lifecycle_label == "inactive":
                node.trigger_activate()
        spin_thread = threading.Thread(target=_spin, args=(executor, stop), name="dea_twin-spin")
        spin_thread.start()
        signals.wait()   # bounded waits: see runtime/stop.py
        stopping = (f"stopping on {signal.Signals(signals.signum).name}" if signals.signum
                    else "stopping")
        return 0
    finally:
        stop.set()
        if node is not None:
            node.shutdown()
            if stopping:
                node.get_logger().info(f"{stopping}: {node.run_summary()}")
        # the spin loop sees `stop` within one spin_once timeout; then the executor is idle
        if spin_thread is not None:
            spin_thread.join(2.0)
        if executor is not None:
            executor.shutdown(timeout_sec=0.5)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        signals.restore()


def _make_executor():
    # The events executor costs far less CPU per callback than the wait-set based
    # SingleThreadedExecutor (measured: see msgs_doc/node.md); DEA_TWIN_EXECUTOR=single
    # selects the classic one.
    if os.environ.get("DEA_TWIN_EXECUTOR", "events") == "events":
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor()
        except ImportError:
            pass
    return SingleThreadedExecutor()


def _spin(executor, stop: threading.Event) -> None:
    try:
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.05)
    except (ExternalShutdownException, KeyboardInterrupt):
        pass
    except Exception as exc:  # an executor failure must still end the process cleanly
        print(f"dea-twin node: executor stopped: {exc!r}", file=sys.stderr)
        stop.set()


def main(argv: Sequence[str] | None = None, *, fast_exit: bool = True) -> int:
    """Entry point of ``dea-twin node`` and ``python -m dea_twin.node``.

    With `fast_exit`, the process ends with ``os._exit`` once everything has been
    closed explicitly: the interpreter's own teardown (numba, DDS) takes about
    0.5 s here, and a node should stop within a second of SIGINT/SIGTERM.
    """
    # a shorter GIL switch interval keeps the integration thread's wake-ups punctual
    sys.setswitchinterval(5e-4)
    rc = run_node(argv)
    if fast_exit:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc
