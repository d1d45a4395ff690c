"""Recordings that survive the node's lifecycle: every file replays bit for bit.

An in-process :class:`DeaTwinNode` (its own rclpy context, lockstep at a few times real time,
``record_path`` set) is driven through pause/resume, reset, deactivate/activate and
cleanup/configure; commands go through the node's own command callback. One file per run
of the integrator: deactivate/activate continues ``run.mcap``; cleanup/configure starts
``run.1.mcap``. Every wait has a deadline.
"""
from __future__ import annotations

import contextlib
import json
import threading
import time

import pytest
from support.domains import free_domain, isolated_context
from support.spin import spinning

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")

from dea_twin.bag.reader import scan  # noqa: E402
from dea_twin.bag.replay import replay  # noqa: E402
from dea_twin.runtime.sinks import CallbackSink  # noqa: E402

DOMAIN = free_domain()
DEADLINE_S = 30.0


class Watch:
    """Collects what the node's dispatcher delivers, with waits that have deadlines."""

    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.applied: list = []
        self.events: list = []
        self.states = 0
        self.diagnostics = 0
        self.infos: list = []

    def sink(self) -> CallbackSink:
        def add(lst):
            def f(rec):
                with self.cv:
                    lst.append(rec)
                    self.cv.notify_all()
            return f

        def pub(rec):
            with self.cv:
                if rec.type_name == "sensor_msgs/msg/JointState":
                    self.states += 1
                elif rec.type_name == "diagnostic_msgs/msg/DiagnosticArray":
                    self.diagnostics += 1
                self.cv.notify_all()
        return CallbackSink(on_applied=add(self.applied), on_event=add(self.events),
                            on_start=add(self.infos), on_published=pub)

    def wait(self, pred, what: str, timeout: float = DEADLINE_S) -> None:
        end = time.monotonic() + timeout
        with self.cv:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
                self.cv.wait(left)

    def more_states(self, n: int) -> None:
        with self.cv:
            n0 = self.states
        self.wait(lambda: self.states >= n0 + n, f"{n} more states")

    def more_diagnostics(self, n: int = 1) -> None:
        with self.cv:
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
        with spinning(ctx, node):
            try:
                yield node, watch
            finally:
                node.shutdown()
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def command(node, watch: Watch, volts: float) -> None:
    """Send `volts` through the node's command callback and wait until it is applied."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64

    with watch.cv:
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
    getattr(node, f"trigger_{name}")()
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


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return run_lifecycle_session(tmp_path_factory.mktemp("seg"), publish_clock=True)


def test_one_file_per_run_of_the_integrator(session):
    bag, w = session
    files = sorted(p.name for p in bag.parent.glob("*.mcap"))
    assert files == ["run.1.mcap", "run.mcap"], files
    assert len(w.infos) == 3                 # three activations
    assert [i.first_step == 0 for i in w.infos] == [True, False, True]


@pytest.mark.parametrize("name", ["run.mcap", "run.1.mcap"])
def test_every_file_replays_bit_for_bit(session, name):
    bag, _ = session
    rep = replay(bag.parent / name, "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["messages_compared"] >= 30, rep   # the scenario waits for 30+ states per file
    assert not rep["notes"], rep["notes"]


def test_each_file_has_one_run_record_and_its_events(session):
    bag, _ = session
    first, second = scan(bag), scan(bag.parent / "run.1.mcap")
    for res in (first, second):
        assert [n for n, _ in res.metadata].count("dea_twin") == 1
    kinds = [e["kind"] for e in json.loads(first.metadata_record("dea_twin_events")["events"])]
    # pause/resume, reset, a stop and a second activation all in the first file
    for k in ("activate", "pause", "resume", "reset", "stop"):
        assert k in kinds, kinds
    assert kinds.count("activate") == 2 and kinds.count("reset") == 2, kinds
    kinds2 = [e["kind"] for e in json.loads(second.metadata_record("dea_twin_events")["events"])]
    assert kinds2[0] == "activate" and kinds2.count("activate") == 1, kinds2
    assert "pause" in kinds2 and "resume" in kinds2 and kinds2[-1] == "stop", kinds2
    assert second.metadata_record("dea_twin")["first_step"] == "0"
    # the second file's run restarted its step counter
    assert first.metadata_record("dea_twin")["x_file_index"] == "0"
    assert second.metadata_record("dea_twin")["x_file_index"] == "1"


@pytest.fixture(scope="module")
def session_realtime(tmp_path_factory):
    return run_lifecycle_session(tmp_path_factory.mktemp("seg_rt"), lockstep=False)


@pytest.mark.parametrize("name", ["run.mcap", "run.1.mcap"])
def test_real_time_files_replay_bit_for_bit(session_realtime, name):
    bag, w = session_realtime
    assert sorted(p.name for p in bag.parent.glob("*.mcap")) == ["run.1.mcap", "run.mcap"]
    rep = replay(bag.parent / name, "twin")
    assert rep["complete"] and rep["bitwise_equal"], rep
    assert rep["messages_compared"] >= 30, rep
