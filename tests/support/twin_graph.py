"""Twin nodes in subprocesses and a client for each in the test process, on a domain of its own.

:func:`twin_graph` starts one ``python -m dea_twin.node`` per namespace in this process's
ROS domain (localhost-only discovery) and a :class:`Client` for each: subscriptions to its
state, applied inputs and ``/diagnostics``, a command publisher and its services. Every
wait is on an event with a deadline.
"""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from support.diagnostics import statuses
from support.domains import free_domain, isolated_context
from support.events import Events
from support.spin import spinning

__all__ = ["DOMAIN", "TIMEOUT", "STARTUP_S", "DT_NS", "node_env", "start_node", "state_step", "Client",
           "BankClient", "BANK_3", "twin_graph"]

#: this test process's ROS domain (held by it alone on this machine)
DOMAIN = free_domain()
#: the deadline of one wait on the graph, in seconds
TIMEOUT = 20.0
#: the deadline for a node process to be up (its first /diagnostics): a start on a loaded
#: machine imports, loads the compiled kernels and discovers the graph for tens of seconds
STARTUP_S = 120.0
#: the default step of the vhb4910 preset, in ns
DT_NS = 100_000
#: a bank parameter file of three actuators, each its own set
BANK_3 = """base = "vhb4910"
[actuators.left]
mu_alpha_Pa = 16000.0
[actuators.right]
tau_beta_s = [0.5, 5.0, 50.0]
"""


def node_env() -> dict:
    """The environment of a process that joins this test process's graph."""
    return dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                PYTHONUNBUFFERED="1")


def start_node(ns: str, *params: str) -> subprocess.Popen:
    """``python -m dea_twin.node`` in namespace `ns` with ``-p`` `params`, pipes for its output."""
    args = [sys.executable, "-m", "dea_twin.node", "--ros-args", "-r", f"__ns:={ns}"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, env=node_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def state_step(m: JointState, epoch_ns: int, dt_ns: int = DT_NS) -> int:
    """The step of a state message, from its stamp (which must lie on the step grid)."""
    ns = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
    assert (ns - epoch_ns) % dt_ns == 0, "stamp is not on the step grid"
    return (ns - epoch_ns) // dt_ns


def applied_rows(data, width: int) -> list[tuple]:
    """The rows of an ``~/applied_input`` message of `width` values each (3: step, voltage_V,
    cause; 4: step, actuator, voltage_V, cause): the voltage as float, the others as int."""
    d = list(data)
    return [tuple(v if j == width - 2 else int(v) for j, v in enumerate(d[i:i + width]))
            for i in range(0, len(d) - width + 1, width)]


class _Listener(Events):
    """A twin's applied-input rows (:attr:`width` values each) and its ``/diagnostics``."""

    timeout_s = TIMEOUT
    width = 3

    def _listen(self, node, ns: str) -> None:
        self.ns = ns
        self.applied: list[tuple] = []
        self.layouts: list[str] = []
        self.diag: list[dict] = []
        node.create_subscription(Float64MultiArray, f"{ns}/dea_twin/applied_input", self._on_applied,
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)

    def _on_applied(self, m):
        rows = applied_rows(m.data, self.width)
        with self.cond:
            self.layouts.append(m.layout.dim[1].label if len(m.layout.dim) > 1 else "")
            self.applied += rows
            self.cond.notify_all()

    def _on_diag(self, m):
        out = statuses(m, f"{self.ns}/dea_twin")
        if out:
            with self.cond:
                self.diag.append(out)
                self.cond.notify_all()

    def next_diag(self, pred=lambda d: True, what="a diagnostics message"):
        return self.next_in(self.diag, pred, what)


class Client(_Listener):
    """A client node in this process: subscriptions, a command publisher and service calls.
    :attr:`applied` holds rows (step, volts, cause)."""

    def __init__(self, ns: str, context) -> None:
        super().__init__()
        self.node = rclpy.create_node(f"client_{ns.strip('/')}", context=context)
        self.states: list[JointState] = []
        n = self.node
        n.create_subscription(JointState, f"{ns}/state", self.collector(self.states),
                              QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
        self._listen(n, ns)
        self.pub = n.create_publisher(Float64, f"{ns}/voltage_cmd", 10)
        self.pub_be = n.create_publisher(Float64, f"{ns}/voltage_cmd",
                                         QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.srv = {name: n.create_client(t, f"{ns}/dea_twin/{name}") for name, t in
                    (("reset", Trigger), ("pause", SetBool), ("set_parameters", SetParameters),
                     ("change_state", ChangeState), ("get_state", GetState))}

    def describe(self) -> str:
        return (f"{len(self.states)} states, {len(self.applied)} applied inputs, "
                f"{len(self.diag)} diagnostics")

    # -- waiting
    def state_after(self, step: int, epoch_ns: int):
        return self.wait(lambda: next((s for s in reversed(self.states)
                                       if state_step(s, epoch_ns) > step), None),
                         f"a state after step {step}")

    def call(self, name: str, request, timeout: float = TIMEOUT):
        cli = self.srv[name]
        assert cli.wait_for_service(timeout_sec=TIMEOUT), f"service {name} not available"
        fut = cli.call_async(request)
        done = threading.Event()
        fut.add_done_callback(lambda f: done.set())
        assert done.wait(timeout), f"no reply from {name} in {timeout:g} s"
        return fut.result()

    def set_params(self, **values):
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        return self.call("set_parameters", req).results

    def send_until_applied(self, value: float) -> tuple[int, float, int]:
        """Publish `value` (reliable) until the node reports it applied; the record."""
        with self.cond:
            n0 = len(self.applied)
        t_end = time.monotonic() + TIMEOUT

        def found():
            return next((a for a in self.applied[n0:] if a[1] == value and a[2] == 1), None)
        self.sends = 0
        while True:
            self.pub.publish(Float64(data=value))
            self.sends += 1
            with self.cond:
                if self.cond.wait_for(lambda: found() is not None, 0.2):
                    return found()
            assert time.monotonic() < t_end, f"{value} V was never applied"

    def counters(self) -> dict:
        """The command-input counters of a diagnostics message made after this call."""
        # the first message may have been built before the call: take the second one
        self.next_diag(lambda d: "command input" in d, "a command-input diagnostic")
        d = self.next_diag(lambda d: "command input" in d, "a later command-input diagnostic")
        return {k: int(v) for k, v in d["command input"][2].items()
                if k in ("received", "accepted", "clamped", "rejected_nonfinite",
                         "rejected_negative", "undecodable", "ignored_inactive",
                         "dropped_overflow")}

    def send_until_counted(self, want: dict) -> dict:
        """Publish the values of each counter in `want` until the node has counted them all.

        `want` maps a command-input counter to the values that must each raise it by one;
        a value lost on the way (best effort) is sent again, one that arrived is not.
        Returns the counters named in `want`.
        """
        base = self.counters()
        t_end = time.monotonic() + 3 * TIMEOUT
        missing = {k: len(v) for k, v in want.items()}
        while True:
            for key, n in missing.items():
                for v in want[key][len(want[key]) - n:]:
                    self.pub.publish(Float64(data=v))
            now = self.counters()
            got = {k: now[k] - base[k] for k in want}
            missing = {k: len(want[k]) - got[k] for k in want if got[k] < len(want[k])}
            if not missing:
                return got
            assert time.monotonic() < t_end, f"the node never counted {missing}"

    def wait_matched(self):
        """Wait until the node's voltage_cmd subscription has matched this client's publisher."""
        self.wait_for_subscriber(self.pub, "the node's voltage_cmd subscription")

    def wait_for_subscriber(self, pub, what: str, timeout: float | None = None) -> None:
        """Wait until `pub` (on this client's node) has matched a subscription."""
        t_end = time.monotonic() + (TIMEOUT if timeout is None else timeout)
        while pub.get_subscription_count() == 0:
            assert time.monotonic() < t_end, f"{what} never matched"
            self.pause(0.05)


class BankClient(_Listener):
    """A client of a bank node in namespace `ns`, on `node`: states, joint states, applied rows
    (step, actuator, volts, cause), diagnostics, the commands publishers and two services."""

    width = 4

    def __init__(self, node, ns: str) -> None:
        super().__init__()
        self.node = node
        self.states: list[JointState] = []
        self.joints: list[JointState] = []
        be = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        node.create_subscription(JointState, f"{ns}/state", self.collector(self.states), be)
        node.create_subscription(JointState, f"{ns}/joint_states", self.collector(self.joints), be)
        self._listen(node, ns)
        self.commands = node.create_publisher(Float64MultiArray, f"{ns}/commands", 10)
        self.left = node.create_publisher(Float64, f"{ns}/left/voltage_cmd", 10)
        self.reset_mid = node.create_client(Trigger, f"{ns}/mid/reset")
        self.set_params = node.create_client(SetParameters, f"{ns}/dea_twin/set_parameters")

    def describe(self) -> str:
        return (f"{len(self.states)} states, {len(self.joints)} joint_states, "
                f"{len(self.applied)} applied, {len(self.diag)} diagnostics")

    def until_applied(self, publish, want: set, what: str) -> None:
        """Publish (best effort on the twin's side) until every (actuator, volts) in `want` is applied."""
        t_end = time.monotonic() + TIMEOUT
        while True:
            with self.cond:
                n0 = len(self.applied)
            publish()
            with self.cond:
                self.cond.wait_for(lambda: want <= {(a[1], a[2]) for a in self.applied[n0:]
                                                     if a[3] == 1}, 0.2)
                if want <= {(a[1], a[2]) for a in self.applied[n0:] if a[3] == 1}:
                    return
            assert time.monotonic() < t_end, f"{what} was never applied"

    def call(self, cli, req):
        assert cli.wait_for_service(timeout_sec=TIMEOUT)
        fut = cli.call_async(req)
        done = threading.Event()
        fut.add_done_callback(lambda f: done.set())
        assert done.wait(TIMEOUT)
        return fut.result()


@contextlib.contextmanager
def twin_graph(instances: dict):
    """One twin process per namespace (``{ns: (param, ...)}``) and a client for each, here.

    Yields ``(processes, clients)`` keyed by namespace once every node is up (its first
    ``/diagnostics`` message has arrived); kills what is left and shuts the client context
    down on exit.
    """
    procs = {ns: start_node(ns, *params) for ns, params in instances.items()}
    ctx = isolated_context(DOMAIN)
    clients = {ns: Client(ns, ctx) for ns in instances}
    try:
        with spinning(ctx, *(c.node for c in clients.values())):
            for ns, c in clients.items():
                p = procs[ns]
                c.wait(lambda c=c, p=p: c.diag or p.poll() is not None,
                       f"{ns} to start (its first /diagnostics)", STARTUP_S)
                assert p.poll() is None, f"{ns} exited at start:\n{p.stderr.read()[-3000:]}"
            yield procs, clients
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5)
        rclpy.try_shutdown(context=ctx)
