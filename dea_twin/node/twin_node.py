"""The twin as a ROS 2 managed (lifecycle) node: ``voltage_cmd`` in, ``state`` and ``/diagnostics`` out.

The interface is documented in ``msgs_doc/node.md``. The node itself only
translates: ROS parameters into a :class:`~dea_twin.model.Params` and an
:class:`~dea_twin.runtime.engine.Engine`, messages into engine calls, engine
states into messages. The rules are ROS-free, in :mod:`dea_twin.runtime`: the
configuration and service replies (``policy``), single twin or bank (``shape``),
command verdicts and counters (``commands``, ``joints``), QoS (``qos``) and the
``/diagnostics`` array (``report``). Integration runs on the engine's own thread;
the executor thread serves the subscriptions, the services, the parameters and the
diagnostics timer.
"""
from __future__ import annotations

import time
from typing import Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterUninitializedException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from .. import __version__
from ..bag.cdr import float64_multi_array_values
from ..integrate import StepSizeError
from ..jitcache import warm_up
from ..model import ParameterError
from ..runtime import joints as jc
from ..runtime import parameters as node_params
from ..runtime import policy
from ..runtime import report
from ..runtime.commands import CommandInput
from ..runtime.layout import output_topics
from ..runtime.parameters import PARAMETERS
from ..runtime.engine import Engine
from ..runtime.shape import SINGLE, shape_for
from ..runtime.sinks import (AppliedRows, CommandRecord, PublishedMessage, RunInfo, Sink,
                             SinkDispatcher, optional_sinks)
from .engine_process import EngineProcess, EngineProcessError
from .outputs import StateOutput
from .qos import qos_profile

__all__ = ["DeaTwinNode"]


# Parameters that define the model: changeable only while the node is unconfigured.
_CONFIGURE_TIME = tuple(p.name for p in PARAMETERS if p.applies == "configure")
#: The shortest time between two slices of a bank's diagnostics (runtime/report.py); the
#: slices of a period spread over half of it
DIAG_SLICE_GAP_S = 0.002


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
        log = self.get_logger()
        self.dispatcher = SinkDispatcher(serialize=serialize_message, log=log.error)
        self.shape = SINGLE                       # a Bank of the actuators once configured
        self.output = StateOutput(self)
        self.applied_topic = AppliedRows(lambda: self.shape, self.output.publish_applied)
        self.dispatcher.add(self.applied_topic)
        for s in sinks:
            self.dispatcher.add(s)
        self._bag_sinks, self._viewer_sinks = optional_sinks(
            self._p, log.warning, self.get_fully_qualified_name(), info=log.info)
        for s in self._bag_sinks + self._viewer_sinks:
            self.dispatcher.add(s)
        self._bag_sinks += [s for s in sinks if hasattr(s, "diagnostic_values")]
        self.dispatcher.start()
        self.engine: Engine | EngineProcess | None = None
        self.resolved = self.plan = self.config_error = None
        # set by process.run_node around its own (autostart) configure: a failure then ends it
        self.exit_on_config_failure = False
        self.lifecycle_label = "unconfigured"
        self._joint_sub = None
        self._entities: list = []               # (destroy, entity) of what configure created
        self.names: tuple[str, ...] = ()          # the bank's actuators; () = the single twin
        self._new_command_input()
        self.joint_input = jc.JointInput()
        self.fqn = self.get_fully_qualified_name()
        self._topics: dict[str, str] = {}       # role -> resolved topic name, for the sinks
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._diag_period_s = self.get_parameter("diagnostics_period").value
        self._diag_timer = self.create_timer(self._diag_period_s, self._publish_diagnostics,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))
        # a bank's statuses are built a slice per tick of this one (running while there are)
        self._diag_build: report.ReportBuild | None = None
        self._diag_slices = self.create_timer(DIAG_SLICE_GAP_S, self._diag_slice,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._diag_slices.cancel()
        self.create_service(Trigger, "~/reset", self._srv_reset)
        self.create_service(SetBool, "~/pause", self._srv_pause)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._rate = report.PublishRate(time.monotonic_ns())
        self._estimator = None
        if self._p("estimator"):   # the observer beside the twin (msgs_doc/observer.md)
            from .estimator import Estimator
            self._estimator = Estimator(self)
        for text in node_params.undeclared(list(self._parameter_overrides), list(self._parameters)):
            log.warning(text)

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

    def _p_cached(self, name):
        # get_parameter takes a lock and builds an object; fine at 10 kHz, but keep it cheap
        return self._parameters[name].value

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
            return self._config_failed(f"internal error while configuring: {exc!r}")

    def _config_failed(self, reason: str) -> TransitionCallbackReturn:
        self.config_error = reason
        self.get_logger().error(f"configuration failed: {reason}"
                                f"{policy.config_failure_hint(self.exit_on_config_failure)}")
        return TransitionCallbackReturn.FAILURE

    def _configure(self) -> TransitionCallbackReturn:
        try:
            plan = policy.configure_plan(self._p, self.get_logger().warning)
        except (ValueError, ParameterError, StepSizeError) as exc:
            return self._config_failed(str(exc))
        self.config_error = None
        self.plan, self.resolved = plan, plan.base
        self.shape = shape_for(plan.bank.names)
        self.names = self.shape.names
        self._new_command_input()
        self.lockstep = bool(self._p("lockstep"))
        self.publish_clock = bool(self._p("publish_clock"))
        integ = self.shape.integrator([a.params for a in plan.actuators], plan.dt_s)
        # compile (a first run: said, tens of seconds) or load the kernels, the observer's with
        # the twin's, before the clock starts, whether autostart or a lifecycle manager configures
        est = self._estimator
        warm_up(integ, prog="dea-twin node",
                print_fn=lambda text, flush=False: self.get_logger().info(text),
                observer=None if est is None else (
                    lambda: est.sink.warm(plan.actuators[0].params, plan.dt_s, plan.dt_ns)))
        self.frame_id = self._p("frame_id")
        rel = {"state_reliability": plan.state_reliability,
               "cmd_reliability": plan.cmd_reliability}
        self.joint_input = jc.JointInput(jc.joint_names_for(self.names, self._p("joint_name")))
        remote = bool(self._p("engine_process"))
        out = self.output.configure(self.names, self.joint_input.joints, self.frame_id, rel,
                                    self.publish_clock, remote=remote)
        self._joint_sub = self._subscription(JointState, "joint_commands", self._on_joint_commands,
                                             qos_profile("joint_commands", rel))
        self._topics = {"state": out["state"], "applied_input": out["applied_input"],
                        "diagnostics": "/diagnostics", **{t: out[t] for t in output_topics()},
                        **self._create_command_entities(qos_profile("voltage_cmd", rel)),
                        "joint_commands": self._joint_sub.topic_name,
                        "joint_states": out["joint_states"],
                        **({"clock": out["clock"]} if "clock" in out else {})}
        settings = dict(
            publish_stride=policy.publish_stride(self._p("publish_rate"), plan.dt_ns),
            lockstep=self.lockstep, real_time_factor=self._p("real_time_factor"),
            command_timeout_s=self._p("command_timeout"), gent_margin=self._p("gent_margin"),
            command_wait_s=self._p("command_wait"))
        if remote:   # the same engine, publishing the states, in a process of its own
            try:
                self.engine = EngineProcess(
                    names=self.names, params=[a.params for a in plan.actuators],
                    dt_s=plan.dt_s, dt_ns=plan.dt_ns, publishers=self.output.publisher_spec(),
                    ros={"domain_id": self.context.get_domain_id(),
                         "node_name": f"{self.get_name()}_engine",
                         "namespace": self.get_namespace()},
                    to_sinks=self.output.to_sinks, dispatcher=self.dispatcher,
                    log=self._engine_log, engine=settings)
            except EngineProcessError as exc:
                self._teardown()
                return self._config_failed(str(exc))
        else:
            self.engine = Engine(integ, dt_ns=plan.dt_ns, epoch_ns=0,
                                 on_publish=self.output.on_state, dispatcher=self.dispatcher,
                                 log=lambda t: self.get_logger().error(t), **settings)
        self._sim_time = self.lockstep or self.publish_clock
        self.get_logger().info(policy.configured_line(
            self.shape.configured_intro(), preset=plan.base.preset, dt_s=plan.dt_s,
            stride=self.engine.stride, lockstep=self.lockstep, publish_clock=self.publish_clock,
            backend=integ.backend))
        if self._estimator is not None:
            self._estimator.configure()
        self.lifecycle_label = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def _engine_log(self, level: str, text: str) -> None:
        (self.get_logger().error if level == "error" else self.get_logger().info)(text)

    def _subscription(self, msg_type, topic: str, callback, profile: QoSProfile):
        sub = self.create_subscription(msg_type, topic, callback, profile, raw=True)
        self._entities.append((self.destroy_subscription, sub))
        return sub

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        eng = self.engine
        first = eng.integ.k == 0
        params = self.resolved.as_dict()
        members = tuple((n, a.as_dict()) for n, a in zip(self.names, self.plan.actuators))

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
            self.engine.close()
        for destroy, ent in self._entities:
            destroy(ent)
        self._entities = []
        self._joint_sub = None
        self.output.teardown()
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
        return policy.run_summary(self.lifecycle_label, None if eng is None else eng.integ.k,
                                  0 if eng is None else eng.dt_ns)

    def shutdown(self) -> None:
        """Stop the engine, then deliver what the sinks have queued and close them (idempotent)."""
        if self.engine is not None:
            self.engine.close()
        self.dispatcher.stop(timeout_s=10.0)
        if self._estimator is not None:
            self._estimator.close()

    # -- command input (runtime/commands.py) -----------------------------------------
    def _new_command_input(self) -> None:
        self.commands = CommandInput(
            self.shape.counters, self.shape.n, engine=lambda: self.engine,
            limits=lambda: (self._p_cached("voltage_limit"), self._p_cached("allow_negative")))

    def _create_command_entities(self, cmd_qos: QoSProfile) -> dict[str, str]:
        """``voltage_cmd``; a bank: ``commands``, ``<name>/voltage_cmd`` and ``<name>/reset``.
        Returns their roles -> resolved topic names."""
        if not self.shape.bank:
            return {"voltage_cmd": self._subscription(Float64, "voltage_cmd", self._on_cmd,
                                                      cmd_qos).topic_name}
        topics = {"commands": self._subscription(Float64MultiArray, "commands",
                                                 self._on_commands, cmd_qos).topic_name}
        for i, name in enumerate(self.names):
            topics[f"{name}/voltage_cmd"] = self._subscription(
                Float64, f"{name}/voltage_cmd", lambda raw, i=i: self._on_cmd(raw, i),
                cmd_qos).topic_name
            self._entities.append((self.destroy_service, self.create_service(
                Trigger, f"{name}/reset", lambda req, res, i=i: self._srv_reset(req, res, i))))
        return topics

    def _on_cmd(self, raw: bytes, i: int = 0) -> None:
        recv_mono = time.monotonic_ns()
        recv_ns = time.time_ns()
        try:
            v = float(deserialize_message(raw, Float64).data)
        except Exception:
            v = None
        verdict, passed = self.commands.one(v, i, recv_mono)
        if v is not None and self.dispatcher.active:
            topic = self._topics.get(self.shape.command_role(i), "")
            self.dispatcher.emit(CommandRecord(recv_ns, bytes(raw), v, verdict, passed, topic))

    def _on_commands(self, raw: bytes) -> None:
        """``commands``: N voltages in `actuators` order, each judged as on its own topic."""
        recv_mono = time.monotonic_ns()
        recv_ns = time.time_ns()
        values = float64_multi_array_values(raw)   # the usual message, without a message object
        if values is None:
            try:
                values = np.array(deserialize_message(raw, Float64MultiArray).data,
                                  dtype=np.float64)
            except Exception:
                values = None
        first = self.commands.vector(values, recv_mono)
        if self.dispatcher.active:
            self.dispatcher.emit(CommandRecord(recv_ns, bytes(raw), *first,
                                               self._topics.get("commands", ""),
                                               "std_msgs/msg/Float64MultiArray"))

    # -- ros2_control: joint_commands in (runtime/joints.py); joint_states: outputs.py --
    def _on_joint_commands(self, raw: bytes) -> None:
        """Voltages by joint name in ``effort``; a partial message changes only the named ones."""
        recv_mono = time.monotonic_ns()
        try:
            m = deserialize_message(raw, JointState)
            cmd = jc.match_command(m.name, m.effort, self.joint_input.joints,
                                   positions=len(m.position), velocities=len(m.velocity))
        except Exception as exc:
            cmd = jc.JointCommand(refused=f"undecodable message ({type(exc).__name__})")
        self.commands.joint_targets(self.joint_input.take(cmd), recv_mono)

    # -- services ------------------------------------------------------------------
    def _srv_reset(self, request, response, i: int | None = None):
        eng = self.engine
        step = None if eng is None else eng.request("reset", i)
        if step is not None:
            self.commands.reset(i)
            if i is None:
                self.joint_input.reset()
        response.success, response.message = policy.reset_reply(
            configured=eng is not None, lifecycle=self.lifecycle_label, step=step,
            who=self.shape.who(i), u0_V=eng.u0 if eng is not None else 0.0)
        return response

    def _srv_pause(self, request, response):
        eng = self.engine
        step = None if eng is None else eng.request("pause", bool(request.data))
        response.success, response.message = policy.pause_reply(
            configured=eng is not None, lifecycle=self.lifecycle_label, step=step,
            pause=bool(request.data))
        return response

    # -- diagnostics (runtime/report.py) -------------------------------------------------
    def _publish_diagnostics(self) -> None:
        """The diagnostics period: read everything now, build a slice of it now and the rest
        a slice per tick of the slice timer, spread over half the period (runtime/report.py),
        publish when built."""
        if self._diag_build is not None:   # a period shorter than the last build: it goes first
            self._diag_publish()
        hw = self._p("hardware_id") or self.fqn
        totals, period = self.commands.counters.take_period()
        eng = self.engine
        st = info = None
        if eng is not None:
            st = eng.stats()
            info = report.engine_info(eng, lockstep=self.lockstep, preset=self.resolved.preset)
        self._diag_build = report.ReportBuild(
            self.fqn, hw, shape=self.shape, lifecycle=self.lifecycle_label,
            config_error=self.config_error, stats=st, info=info,
            publish_rate_hz=self._rate.update(time.monotonic_ns(),
                                              None if st is None else st.published),
            sink_dropped=self.dispatcher.dropped, sink_errors=self.dispatcher.errors,
            totals=totals, period=period, voltage_limit_V=self._p("voltage_limit"),
            allow_negative=self._p("allow_negative"),
            joints=[] if self._joint_sub is None else [
                self.joint_input.status(f"{self.fqn}: joint_commands", hw)],
            recorders=report.recorder_statuses(self.fqn, hw, self._bag_sinks),
            estimator=None if self._estimator is None else (
                lambda now_ns, epoch_ns: self._estimator.statuses(self.fqn, hw, now_ns, epoch_ns)))
        # the slices spread over half the period, a gap of at least DIAG_SLICE_GAP_S after each
        gap_ns = int(max(DIAG_SLICE_GAP_S, 0.5 * self._diag_period_s
                         / max(1, self._diag_build.slices_left)) * 1e9)
        if self._diag_slices.timer_period_ns != gap_ns:
            self._diag_slices.timer_period_ns = gap_ns
        self._diag_slice()

    def _diag_slice(self) -> None:
        """One slice of the diagnostics being built (also the slice timer's callback)."""
        build = self._diag_build
        if build is None:
            self._diag_slices.cancel()
        elif build.step():
            self._diag_publish()
        else:   # the next slice a whole gap after this one ends, however long it took
            self._diag_slices.reset()

    def _diag_publish(self) -> None:
        build, self._diag_build = self._diag_build, None
        self._diag_slices.cancel()
        rep = build.finish()
        # CDR, built as it went (a bank of 1000 has 1000 statuses of 36 keys: message objects
        # cost a fifth of a second of GIL time per period), published and recorded as bytes
        data = build.encode(rep.record.stamp_ns or self.get_clock().now().nanoseconds)
        self._diag_pub.publish(data)
        if self.dispatcher.active:
            self.dispatcher.emit(PublishedMessage("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray",
                                                  None, time.time_ns(), data))
            self.dispatcher.emit(rep.record)
