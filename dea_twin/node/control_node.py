"""``dea-twin control``: the closed-loop controller node (feedforward + PI, msgs_doc/control.md).

One node per actuator: it subscribes the actuator's measured stretch (``state`` of a twin
or rig, or ``estimate`` of the observer) and ``stretch_cmd``, and publishes
``voltage_cmd``, ``stretch_target``, ``tracking_error`` and its status in
``/diagnostics``. The law is :class:`dea_twin.control.law.Controller` (pure); this module
is only its ROS side: messages, timing, the watchdog and the safe 0 V.

Time base: the measurements' own stamps. t = 0 is the stamp of the first measurement;
each tick uses the stamp of its measurement, so the controller follows the actuator's
clock (wall time of a real-time twin, sim time of a lockstep one), not its own.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from ..cli_support import fail
from ..control.law import Controller, LawConfig
from ..control.reference import TargetError
from ..control.status import controller_status
from ..runtime.layout import joint_names
from ..runtime.parameters import ParamSpec, ParameterValueError

__all__ = ["ControllerNode", "CONTROL_PARAMETERS", "run_controller"]

#: The controller node's parameters (all read-only: set them at start with -p NAME:=VALUE).
CONTROL_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("measurement", "state", "Measured stretch to follow: `state` (a twin or rig, "
              "joint `stretch`) or `estimate` (the observer's estimate, same layout); a topic "
              "relative to the namespace."),
    ParamSpec("actuator", "", "Bank actuator to control: its joint `<actuator>/stretch` is read "
              "and `<actuator>/voltage_cmd` published ('' = the single twin)."),
    ParamSpec("feedback", True, "PI feedback on the measured error; false: the feedforward "
              "alone (open loop, the plan)."),
    ParamSpec("bandwidth", 20.0, "Loop crossover (Hz) of the PI: K_p = 2πf·η_α/H, K_i = 2πf·k.",
              "start", 0.1, 200.0),
    ParamSpec("second_integrator", 0.25, "Corner of the second integrator as a fraction of "
              "the bandwidth (0 = a plain PI): the loop becomes type 2, and the error left at "
              "1 Hz falls 5x for 14° of phase margin.", "start", 0.0, 1.0),
    ParamSpec("voltage_limit", 5000.0, "Largest voltage commanded (V); the integral does not "
              "wind up against it.", "start", 1.0, 100000.0),
    ParamSpec("lead_in", 0.5, "Smooth start from the measured stretch into the target (s).",
              "start", 0.0, 3600.0),
    ParamSpec("transition", 0.1, "Minimum-jerk time of target edges and of each stretch_cmd "
              "change (s).", "start", 0.0, 3600.0),
    ParamSpec("feedforward_lead", -1.0, "How far ahead of its measurement a command takes hold "
              "(s); -1 = measured live: twice the measurement latency plus half the "
              "measurement interval.", "start", -1.0, 1.0),
    ParamSpec("measurement_timeout", 0.1, "No new measurement for this long (s): 0 V and an "
              "ERROR status until measurements come back.", "start", 0.001, 60.0),
    ParamSpec("start_delay", 1.0, "Time (s) between the match of voltage_cmd's subscriber and "
              "t = 0: discovery is not symmetric, and commands sent before the subscriber's "
              "reader has matched this writer are lost.", "start", 0.0, 60.0),
    ParamSpec("measurement_reliability", "best_effort", "QoS reliability of the measurement "
              "subscription: best_effort (accepts both kinds of publishers)|reliable."),
    ParamSpec("command_reliability", "best_effort", "QoS reliability of voltage_cmd: "
              "best_effort (a lost command is replaced by the next; never blocks the loop; "
              "matches the twin's default subscription)|reliable (for a rig that subscribes "
              "reliable only; a slow reliable reader can then stall the loop up to 100 ms)."),
    ParamSpec("diagnostics_period", 1.0, "Period of /diagnostics (s).", "start", 0.05, 60.0),
    ParamSpec("hardware_id", "", "DiagnosticStatus.hardware_id ('' = the node's name)."),
)
_BY_NAME = {p.name: p for p in CONTROL_PARAMETERS}
_CHOICES = {"measurement_reliability": ("best_effort", "reliable"),
            "command_reliability": ("best_effort", "reliable")}
#: Ticks kept for the CPU-per-tick figures.
_CPU_WINDOW = 2000


def _check(name: str, value):
    spec = _BY_NAME[name]
    if spec.kind == "double" and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    ok = {"bool": isinstance(value, bool), "double": isinstance(value, float),
          "string": isinstance(value, str)}[spec.kind]
    if not ok:
        raise ParameterValueError(f"`{name}` must be a {spec.kind}, got {value!r}")
    if spec.kind == "double" and not (math.isfinite(value) and spec.low <= value <= spec.high):
        raise ParameterValueError(f"`{name}` = {value!r} is out of range; use a value in "
                                  f"[{spec.low:g}, {spec.high:g}]")
    if name in _CHOICES and value not in _CHOICES[name]:
        raise ParameterValueError(f"`{name}` must be one of {', '.join(_CHOICES[name])}, "
                                  f"got {value!r}")
    return value


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class ControllerNode(Node):
    """The controller node for one actuator (``dea_control``)."""

    def __init__(self, params, target, target_spec: str, *, node_name: str = "dea_control",
                 duration_s: float | None = None, **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        overrides = self._parameter_overrides
        from rclpy.parameter import Parameter
        for spec in CONTROL_PARAMETERS:
            if spec.name in overrides:
                overrides[spec.name] = Parameter(spec.name,
                                                 value=_check(spec.name, overrides[spec.name].value))
            kw = {"description": spec.description + " Read-only.", "read_only": True}
            if spec.kind == "double":
                kw["floating_point_range"] = [FloatingPointRange(from_value=spec.low,
                                                                 to_value=spec.high, step=0.0)]
            self.declare_parameter(spec.name, spec.default, ParameterDescriptor(**kw))
        p = lambda n: self.get_parameter(n).value  # noqa: E731
        self.config = LawConfig(bandwidth_hz=p("bandwidth"), feedback=p("feedback"),
                                second_integrator=p("second_integrator"),
                                u_max_V=p("voltage_limit"), lead_in_s=p("lead_in"),
                                transition_s=p("transition"))
        self.law = Controller(params, target, self.config)
        self.target_spec = target_spec
        self.duration_s = duration_s
        self.lead_param = p("feedforward_lead")
        self.timeout_ns = int(p("measurement_timeout") * 1e9)
        act = p("actuator")
        # the state's joints of this actuator, named by the output contract: λ, then ξ1..3
        self.joints = joint_names((act,) if act else ())
        self.joint = self.joints[0]
        prefix = f"{act}/" if act else ""
        self.fqn = self.get_fully_qualified_name()
        self.hw = p("hardware_id") or self.fqn
        rel = (ReliabilityPolicy.RELIABLE if p("measurement_reliability") == "reliable"
               else ReliabilityPolicy.BEST_EFFORT)
        self.lock = threading.Lock()
        # best effort out: a reliable writer whose history is full of samples a slow reliable
        # reader has not acknowledged blocks in publish() for up to max_blocking_time
        # (100 ms), and that stalled the loop every second with a loaded subscriber
        cmd_rel = (ReliabilityPolicy.RELIABLE if p("command_reliability") == "reliable"
                   else ReliabilityPolicy.BEST_EFFORT)
        self.pub_u = self.create_publisher(Float64, f"{prefix}voltage_cmd",
                                           QoSProfile(depth=10, reliability=cmd_rel))
        out_qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        self.pub_target = self.create_publisher(JointState, f"{prefix}stretch_target", out_qos)
        self.pub_error = self.create_publisher(JointState, f"{prefix}tracking_error", out_qos)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.sub_meas = self.create_subscription(JointState, p("measurement"), self._on_measurement,
                                                 QoSProfile(depth=10, reliability=rel))
        self.sub_cmd = self.create_subscription(
            Float64, f"{prefix}stretch_cmd", self._on_stretch_cmd,
            QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.measurement_topic = self.sub_meas.topic_name
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.02, self._watchdog, clock=steady)
        self.create_timer(p("diagnostics_period"), self._publish_diagnostics, clock=steady)
        # state
        self.t0_ns: int | None = None
        self.last_stamp_ns: int | None = None
        self.last_recv_mono: int | None = None
        self.timed_out = False
        self.fault: str | None = None
        self.latency_s = math.nan
        self.latencies: deque = deque(maxlen=500)
        self.max_gap_period_s = 0.0
        self.ticks_since_median = 0
        self.period_s = math.nan
        self.lead_s = 0.0
        self.last_u = 0.0
        self.last_tick = None
        self.mode = f"target {target_spec}"
        self.cpu_ns: deque = deque(maxlen=_CPU_WINDOW)
        self.err_period: list[float] = []
        self.err_sq_sum = 0.0
        self.err_n = 0
        self.period_counts = dict.fromkeys(("clipped_zero", "clipped_limit", "infeasible",
                                            "setpoints_refused", "measurements_refused"), 0)
        self.measurements_refused = 0
        self.last_refusal = ""
        self.last_measurement_refusal = ""
        self.done = threading.Event()
        self.thread_priority = "normal"
        self.waiting_for: str | None = None
        self.matched_mono: int | None = None
        self.start_delay_ns = int(p("start_delay") * 1e9)
        self._msg_u = Float64()

    # -- inputs -------------------------------------------------------------------
    def _refuse_measurement(self, why: str) -> None:
        self.measurements_refused += 1
        self.period_counts["measurements_refused"] += 1
        self.last_measurement_refusal = why

    def _on_measurement(self, msg: JointState) -> None:
        c0 = time.thread_time_ns()
        recv_wall = time.time_ns()
        try:
            i = list(msg.name).index(self.joint)
            lam = float(msg.position[i])
        except (ValueError, IndexError):
            return self._refuse_measurement(f"no `{self.joint}` position")
        stamp = _stamp_ns(msg)
        if not math.isfinite(lam) or stamp == 0:
            return self._refuse_measurement("not finite" if stamp else "no stamp")
        with self.lock:
            if self.done.is_set() or self.fault:
                return
            if self.last_stamp_ns is not None and stamp <= self.last_stamp_ns:
                return   # a repeat (a paused or faulted twin republishes its last state): not new
            if self.t0_ns is None:
                now = time.monotonic_ns()
                if self.pub_u.get_subscription_count() == 0:
                    self.waiting_for = f"a subscriber on {self.pub_u.topic_name}"
                    self.matched_mono = None
                    return   # commands would be lost: the clock starts once they can arrive
                if self.matched_mono is None:
                    self.matched_mono = now
                if now - self.matched_mono < self.start_delay_ns:
                    # discovery is not symmetric: the subscription is matched here before
                    # its reader has matched this writer, and the first commands are lost
                    self.waiting_for = (f"{self.start_delay_ns * 1e-9:g} s after the match of "
                                        f"{self.pub_u.topic_name}")
                    return
                self.waiting_for = None
                xi = None
                names = list(msg.name)
                if all(j in names for j in self.joints[1:]):
                    xi = [float(msg.position[names.index(j)]) for j in self.joints[1:]]
                try:
                    self.law.start(lam, xi)
                except TargetError as exc:
                    self.fault = str(exc)
                    self._publish_u(0.0)
                    return
                self.t0_ns = stamp
            else:
                gap = (stamp - self.last_stamp_ns) * 1e-9
                self.period_s = gap if not math.isfinite(self.period_s) else (
                    0.95 * self.period_s + 0.05 * gap)
            lat = (recv_wall - stamp) * 1e-9
            if abs(lat) < 1.0:   # stamps on this machine's wall clock: a real-time actuator
                # the median of the last ticks: a late burst must not move the lead
                self.latencies.append(lat)
                if len(self.latencies) < 50 or self.ticks_since_median >= 50:
                    self.latency_s = sorted(self.latencies)[len(self.latencies) // 2]
                    self.ticks_since_median = 0
                self.ticks_since_median += 1
            if self.lead_param >= 0.0:
                self.lead_s = self.lead_param
            else:
                per = self.period_s if math.isfinite(self.period_s) else 0.0
                latency = self.latency_s if math.isfinite(self.latency_s) else 0.0
                self.lead_s = min(max(2.0 * latency + 0.5 * per, 0.0), 0.05)
            self.last_stamp_ns = stamp
            now_mono = time.monotonic_ns()
            if self.last_recv_mono is not None:
                self.max_gap_period_s = max(self.max_gap_period_s,
                                            (now_mono - self.last_recv_mono) * 1e-9)
            self.last_recv_mono = now_mono
            if self.timed_out:
                self.timed_out = False
                self.law.integral = 0.0
                self.law.integral2 = 0.0
                self.law.t_last = None
            t = (stamp - self.t0_ns) * 1e-9
            tk = self.law.tick(t, lam, self.lead_s)
            self._publish_u(tk.u_V)
            self.last_tick = tk
            self._publish_loop(msg.header.stamp, tk)
            if tk.clipped:
                self.period_counts["clipped_" + tk.clipped] += 1
            if tk.u2_ff < 0.0:
                self.period_counts["infeasible"] += 1
            self.err_period.append(tk.error)
            if t >= self.config.lead_in_s:
                self.err_sq_sum += tk.error * tk.error
                self.err_n += 1
            if self.duration_s is not None and t >= self.duration_s:
                self.done.set()
            self.cpu_ns.append(time.thread_time_ns() - c0)

    def _on_stretch_cmd(self, msg: Float64) -> None:
        v = msg.data
        with self.lock:
            ok = self.law.set_target(float(v))
            if ok:
                self.mode = f"stretch_cmd {v:g}"
            else:
                self.period_counts["setpoints_refused"] += 1
                self.last_refusal = (f"{v!r} is not a stretch in (0, {self.law.lock:.6g})")
                self.get_logger().warning(f"stretch_cmd refused: {self.last_refusal}")

    # -- outputs ------------------------------------------------------------------
    def _publish_u(self, u: float) -> None:
        self._msg_u.data = float(u)
        self.pub_u.publish(self._msg_u)
        self.last_u = float(u)

    def _publish_loop(self, stamp, tk) -> None:
        m = JointState()
        m.header.stamp = stamp
        m.name = [self.joint]
        m.position = [tk.lam_ref]
        m.velocity = [tk.dlam_ref]
        m.effort = [tk.u_V]
        self.pub_target.publish(m)
        e = JointState()
        e.header.stamp = stamp
        e.name = [self.joint]
        e.position = [tk.error]
        self.pub_error.publish(e)

    def _watchdog(self) -> None:
        with self.lock:
            if self.fault or self.done.is_set():
                self._publish_u(0.0)
                return
            if self.last_recv_mono is None:
                self._publish_u(0.0)     # nothing measured yet: hold the actuator at 0 V
                return
            if time.monotonic_ns() - self.last_recv_mono > self.timeout_ns:
                if not self.timed_out:
                    self.get_logger().error(
                        f"no new measurement on {self.measurement_topic} for "
                        f"{self.timeout_ns * 1e-9:g} s: holding 0 V")
                self.timed_out = True
                self._publish_u(0.0)

    def figures(self) -> dict:
        """Everything /diagnostics reports (also used by tests and the summary)."""
        cpu = sorted(self.cpu_ns)

        def q(f):
            return cpu[min(len(cpu) - 1, int(f * len(cpu)))] * 1e-3 if cpu else math.nan
        err = self.err_period
        tk = self.last_tick
        c = self.law.counts
        age = ((time.monotonic_ns() - self.last_recv_mono) * 1e-9
               if self.last_recv_mono is not None else math.nan)
        f = {"fault": self.fault, "started": self.t0_ns is not None, "timed_out": self.timed_out,
             "waiting_for": self.waiting_for,
             "mode": self.mode, "target": self.target_spec,
             "measurement_topic": self.measurement_topic, "joint": self.joint,
             "start_stamp_ns": self.t0_ns if self.t0_ns is not None else 0,
             "ticks": c["ticks"], "feedback": self.config.feedback,
             "rms_error_period": math.sqrt(sum(e * e for e in err) / len(err)) if err else math.nan,
             "max_error_period": max(abs(e) for e in err) if err else math.nan,
             "rms_error_after_lead_in": (math.sqrt(self.err_sq_sum / self.err_n)
                                         if self.err_n else math.nan),
             "u_V": self.last_u, "u_ff_V": (math.sqrt(max(tk.u2_ff, 0.0)) if tk else math.nan),
             "lambda_target": tk.lam_ref if tk else math.nan,
             "error": tk.error if tk else math.nan,
             "integral_Pa": self.law.integral, "integral2_Pa_s": self.law.integral2, "kp_Pa": self.law.kp, "ki_Pa_s": self.law.ki,
             "bandwidth_hz": self.config.bandwidth_hz,
             "bandwidth_effective_hz": self.config.bandwidth_hz * self.law.gain_scale(self.lead_s),
             "voltage_limit_V": self.config.u_max_V,
             "lead_s": self.lead_s, "latency_s": self.latency_s,
             "measurement_period_s": self.period_s,
             "max_tick_gap_period_s": self.max_gap_period_s, "measurement_age_s": age,
             "measurement_timeout_s": self.timeout_ns * 1e-9,
             "clipped_zero": c["clipped_zero"], "clipped_limit": c["clipped_limit"],
             "infeasible": c["infeasible"], "setpoints": c["setpoints"],
             "setpoints_refused": c["setpoints_refused"],
             "measurements_refused": self.measurements_refused,
             "last_refusal": self.last_refusal or None,
             "last_measurement_refusal": self.last_measurement_refusal or None,
             "thread_priority": self.thread_priority,
             "cpu_per_tick_us_p50": q(0.5), "cpu_per_tick_us_p99": q(0.99),
             "cpu_per_tick_us_mean": (sum(cpu) / len(cpu) * 1e-3) if cpu else math.nan}
        for k, v in self.period_counts.items():
            f[k + "_period"] = v
        return f

    def _publish_diagnostics(self) -> None:
        with self.lock:
            f = self.figures()
            self.err_period = []
            self.max_gap_period_s = 0.0
            self.period_counts = dict.fromkeys(self.period_counts, 0)
        s = controller_status(f"{self.fqn}: controller", self.hw, f)
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [DiagnosticStatus(level=bytes([s.level]), name=s.name, message=s.message,
                                       hardware_id=s.hardware_id,
                                       values=[KeyValue(key=k, value=v) for k, v in s.values])]
        self.pub_diag.publish(arr)

    def safe_stop(self) -> None:
        """0 V on the way out, and the run's last diagnostics (a run shorter than a diagnostics
        period would otherwise end without any), each waited for (reliable) up to 1 s: the
        process ends right after, and what DDS has not sent by then is lost."""
        self.done.set()
        with self.lock:
            self._publish_u(0.0)
        self._publish_diagnostics()
        for pub in (self.pub_u, self.pub_diag):
            try:
                pub.wait_for_all_acked(Duration(seconds=1.0))
            except Exception:   # noqa: BLE001 - the context may already be going down
                pass


def _build(args):
    """Parameters and the smoothed target, checked before ROS starts (exit 2 on a bad one)."""
    from ..cli_support import resolve_args
    from ..control.reference import parse_target
    from ..model import lock_stretch
    rp = resolve_args(args)
    horizon = args.duration if args.duration is not None else 3600.0
    target, wave = parse_target(args.target, transition_s=_transition_arg(args), t0_s=0.0,
                                t1_s=horizon + 1.0)
    lo, hi = wave.bounds()
    lock = lock_stretch(rp.params.J_alpha)
    if not (lo > 0.0 and hi < lock):
        raise TargetError(f"the target stretch spans {lo:g} .. {hi:g}; it must stay in (0, "
                          f"{lock:.6g}) (positive, below the Gent lock of branch α)")
    return rp, target, wave


def _transition_arg(args) -> float:
    """The `transition` parameter given with --ros-args, for smoothing the spec's edges."""
    ros = list(args.ros_args or [])
    for i, a in enumerate(ros):
        if a == "-p" and i + 1 < len(ros) and ros[i + 1].startswith("transition:="):
            try:
                return float(ros[i + 1].split(":=", 1)[1])
            except ValueError:
                raise TargetError(f"`transition` must be a double, got {ros[i + 1]!r}") from None
    return _BY_NAME["transition"].default


def control_rt_priority(environ=None) -> int:
    """SCHED_FIFO priority of the controller: ``DEA_TWIN_CONTROL_RT_PRIORITY`` (default 20,
    above the twins' integration threads at 10, which can run for up to a guard window
    when they catch up; 0 turns it off)."""
    import os
    env = os.environ if environ is None else environ
    try:
        return max(0, int(env.get("DEA_TWIN_CONTROL_RT_PRIORITY", "20")))
    except ValueError:
        return 0


def run_controller(args) -> int:
    prog = "dea-twin control"
    sys.setswitchinterval(5e-4)
    try:
        rp, target, wave = _build(args)
        # the first tick loads the compiled inversion (about a second): not in the loop
        warm = Controller(rp.params, target)
        warm.start(rp.params.lambda0)
        warm.tick(0.0, rp.params.lambda0, 1e-3)
    except (TargetError, ValueError) as exc:
        return fail(prog, str(exc))
    from ..cli_support import ros_argv
    from ..runtime.priority import ThreadPriority
    from .session import make_executor, start_ros
    # a 500 Hz loop on a shared machine: SCHED_FIFO where allowed (else 10 nice levels up)
    # taken before ROS starts, so that the DDS threads that deliver the measurements and
    # send the commands inherit it; the loop below gives it up above its release share
    prio = ThreadPriority(realtime=True, rt_priority=control_rt_priority(), nice_increment=-10)
    prio.enter()
    try:
        stop, finish = start_ros(["dea-twin-control", *ros_argv(args)])
    except Exception as exc:  # noqa: BLE001 - malformed --ros-args: rcl says why
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        return fail(prog, f"cannot start ROS with these arguments: {first}")
    node = None
    try:
        try:
            node = ControllerNode(rp.params, target, wave.spec, duration_s=args.duration)
        except (ParameterValueError, ValueError) as exc:
            return fail(prog, str(exc))
        print(f"{prog}: following {wave.spec} (stretch) on {node.measurement_topic} -> "
              f"{node.pub_u.topic_name}; feedback "
              + (f"PI at {node.config.bandwidth_hz:g} Hz" if node.config.feedback
                 else "off (feedforward only)"),
              file=sys.stderr, flush=True)
        ex = make_executor("DEA_TWIN_CONTROL_EXECUTOR")
        ex.add_node(node)
        # the loop runs on the main thread, SCHED_FIFO while it sleeps between measurements
        # and given up above its release share (dea_twin.runtime.priority, as the twin's
        # integration thread). No other Python thread runs here: a FIFO thread waiting for
        # the GIL held by a preempted normal thread stalled the loop for ~80 ms at a time,
        # and so did DDS threads of normal priority that delivered the measurements late.
        node.thread_priority = prio.label
        # what the start-up allocated never becomes garbage: keep the collector from
        # walking it (a full collection of rclpy's objects took tens of ms, a stalled loop)
        import gc
        gc.collect()
        gc.freeze()
        while not stop.is_set() and not node.done.is_set() and rclpy.ok():
            ex.spin_once(timeout_sec=0.05)
            prio.update()
            node.thread_priority = prio.label
        f = node.figures()
        node.safe_stop()
        if f["ticks"]:
            print(f"{prog}: stopped after {f['ticks']} ticks; rms error after the lead-in "
                  f"{f['rms_error_after_lead_in']:.3g}; CPU per tick p50 "
                  f"{f['cpu_per_tick_us_p50']:.0f} µs, p99 {f['cpu_per_tick_us_p99']:.0f} µs; "
                  "holding 0 V", file=sys.stderr)
        else:
            why = node.fault or f"no measurement on {node.measurement_topic}"
            print(f"{prog}: stopped before tracking began ({why}); holding 0 V", file=sys.stderr)
        ex.shutdown(timeout_sec=0.5)
        return 0 if node.fault is None else 1
    finally:
        if node is not None:
            node.destroy_node()
        finish()
