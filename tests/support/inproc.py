"""A :class:`DeaTwinNode` in the test process, driven through its lifecycle under recording.

The node has its own rclpy context in a domain of this process, runs in lockstep at a few
times real time, and gets commands through its own command callback; a :class:`Watch`
sink collects what its dispatcher delivers. :func:`run_lifecycle_session` is the scenario
the lifecycle tests record (pause/resume, reset, deactivate/activate, cleanup/configure).
"""
from __future__ import annotations

import contextlib

import rclpy

from dea_twin.runtime.sinks import CallbackSink
from support.domains import free_domain, isolated_context
from support.events import Events
from support.spin import in_spin_thread, spinning

__all__ = ["Watch", "inproc_twin", "command", "service", "transition", "run_lifecycle_session"]

DOMAIN = free_domain()
DEADLINE_S = 30.0


class Watch(Events):
    """Collects what the node's dispatcher delivers, with waits that have deadlines."""

    timeout_s = DEADLINE_S

    def __init__(self) -> None:
        super().__init__()
        self.applied: list = []
        self.events: list = []
        self.states = 0
        self.diagnostics = 0
        self.infos: list = []

    def sink(self) -> CallbackSink:
        def pub(rec):
            with self.cond:
                if rec.type_name == "sensor_msgs/msg/JointState":
                    self.states += 1
                elif rec.type_name == "diagnostic_msgs/msg/DiagnosticArray":
                    self.diagnostics += 1
                self.cond.notify_all()
        return CallbackSink(on_applied=self.collector(self.applied),
                            on_event=self.collector(self.events),
                            on_start=self.collector(self.infos), on_published=pub)

    def more_states(self, n: int) -> None:
        with self.cond:
            n0 = self.states
        self.wait(lambda: self.states >= n0 + n, f"{n} more states")

    def more_diagnostics(self, n: int = 1) -> None:
        with self.cond:
            n0 = self.diagnostics
        self.wait(lambda: self.diagnostics >= n0 + n, f"{n} more /diagnostics messages")


@contextlib.contextmanager
def inproc_twin(tmp_path, extra_sinks=(), **params):
    """A DeaTwinNode in this process (not started: drive its transitions), and a Watch."""
    from rclpy.parameter import Parameter

    from dea_twin.node.twin_node import DeaTwinNode

    ctx = isolated_context(DOMAIN)
    watch = Watch()
    defaults = {"lockstep": True, "real_time_factor": 4.0, "autostart": False,
                "diagnostics_period": 0.2}
    defaults.update(params)
    node = DeaTwinNode("seg", sinks=[watch.sink(), *extra_sinks], context=ctx,
                       parameter_overrides=[Parameter(k, value=v) for k, v in defaults.items()])
    try:
        with spinning(ctx, node) as ex:
            try:
                yield node, watch
            finally:
                in_spin_thread(ex, node.shutdown)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def command(node, watch: Watch, volts: float) -> None:
    """Send `volts` through the node's command callback and wait until it is applied."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    with watch.cond:
        n0 = len(watch.applied)
    node._on_cmd(serialize_message(Float64(data=float(volts))))
    watch.wait(lambda: any(a.voltage_V == volts and a.cause == "command"
                           for a in watch.applied[n0:]), f"{volts} V applied")


def service(node, name: str, data=None):
    from std_srvs.srv import SetBool as SB, Trigger as TR
    if name == "reset":
        res = node._srv_reset(TR.Request(), TR.Response())
    else:
        res = node._srv_pause(SB.Request(data=bool(data)), SB.Response())
    assert res.success, res.message
    return res


def transition(node, name: str, label: str) -> None:
    """Trigger transition `name` in the node's spin thread (where a lifecycle service would:
    cleanup destroys endpoints the executor waits on) and check the label it ends in."""
    in_spin_thread(node.executor, getattr(node, f"trigger_{name}"))
    assert node.lifecycle_label == label, (name, node.lifecycle_label)


def run_lifecycle_session(tmp_path, **params):
    """The lifecycle scenario under recording; returns (bag path, the watch's records)."""
    bag = tmp_path / "run.mcap"
    with inproc_twin(tmp_path, record_path=str(bag), **params) as (node, w):
        transition(node, "configure", "inactive")
        transition(node, "activate", "active")
        w.more_states(20)
        command(node, w, 2000.0)
        w.more_states(20)
        service(node, "pause", True)
        w.wait(lambda: any(e.kind == "pause" for e in w.events), "the pause event")
        service(node, "pause", False)
        command(node, w, 3000.0)
        w.more_states(20)
        service(node, "reset")
        command(node, w, 1500.0)
        w.more_states(20)
        # deactivate/activate: the same run goes on (k continues) in the same file
        transition(node, "deactivate", "inactive")
        w.wait(lambda: sum(e.kind == "stop" for e in w.events) >= 1, "the stop event")
        service(node, "reset")          # a reset while inactive is part of the run
        transition(node, "activate", "active")
        command(node, w, 2500.0)
        w.more_states(20)
        w.more_diagnostics()
        # cleanup/configure: a new integrator (k = 0, new epoch): the next file
        transition(node, "deactivate", "inactive")
        transition(node, "cleanup", "unconfigured")
        transition(node, "configure", "inactive")
        transition(node, "activate", "active")
        command(node, w, 1000.0)
        w.more_states(20)
        service(node, "pause", True)
        service(node, "pause", False)
        w.more_states(10)
        w.more_diagnostics()
        transition(node, "deactivate", "inactive")
    return bag, w
