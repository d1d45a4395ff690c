"""A node whose integration runs in a process of its own (``engine_process:=true``): where
the engine runs and who publishes, that the recording replays bit for bit, that the child
ends with the node, and that a child that dies is a reported fault, not a dead node.

test_node.py and test_node_bank.py run every behaviour of the single twin and of a bank in
both modes; this module holds what only the process mode has.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time

import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool
from support.twin_graph import BANK_3, STARTUP_S, BankClient, twin_graph

pytestmark = pytest.mark.ros

NS = "/ep"
NAMES = ("left", "mid", "right")


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as fh:
        return [int(c) for c in fh.read().split()]


def _thread_names(pid: int) -> set[str]:
    names = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as fh:
                names.add(fh.read().strip())
        except OSError:   # the thread ended
            pass
    return names


def _gone(pid: int, timeout_s: float = 60.0) -> bool:
    """True once process `pid` has ended (a zombie counts: its parent reaps it)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as fh:
                if fh.read().rsplit(")", 1)[1].split()[0] == "Z":
                    return True
        except OSError:
            return True
        time.sleep(0.05)
    return False


def _engine_child(proc) -> int:
    kids = _children(proc.pid)
    assert len(kids) == 1, kids
    with open(f"/proc/{kids[0]}/cmdline", "rb") as fh:
        assert b"dea_twin.node.engine_process" in fh.read()
    return kids[0]


@contextlib.contextmanager
def _bank(tmp_path):
    """The bank node with ``engine_process`` and a recording, once its states arrive: yields
    (bag, node process, clients, a BankClient)."""
    f = tmp_path / "bank.toml"
    f.write_text(BANK_3)
    bag = tmp_path / "ep.mcap"
    with twin_graph({NS: ("actuators:=[left, mid, right]", f"params_file:={f}",
                          "engine_process:=true", f"record_path:={bag}")}) as (procs, clients):
        c = BankClient(clients[NS].node, NS)
        c.wait(lambda: c.states and c.joints, "states of the bank", timeout=120)
        yield bag, procs[NS], clients, c


def _replay(bag):
    from dea_twin.bag.replay import replay
    rep = replay(bag)
    assert rep["passed"] and rep["n_actuators"] == 3 and rep["bitwise_equal"], rep
    return rep


def test_the_engine_runs_and_publishes_in_its_own_process_and_ends_with_the_node(tmp_path):
    with _bank(tmp_path) as (bag, proc, clients, c):
        child = _engine_child(proc)
        # the integration thread is the child's; the node keeps its executor and sinks
        assert "dea_twin-engine" in _thread_names(child)
        assert "dea_twin-engine" not in _thread_names(proc.pid)
        assert {"dea_twin-spin", "dea_twin-sinks", "dea_twin-eng-rx"} <= _thread_names(proc.pid)
        # the states come from the child's node, on the names the twin node resolved; the
        # applied inputs from the twin node
        node = clients[NS].node
        engine, twin = {("dea_twin_engine", NS)}, {("dea_twin", NS)}
        want = {f"{NS}/state": engine, f"{NS}/joint_states": engine,
                f"{NS}/electrical": engine, f"{NS}/dea_twin/applied_input": twin}

        def publishers():   # the graph as this client has discovered it so far
            return {t: {(i.node_name, i.node_namespace)
                        for i in node.get_publishers_info_by_topic(t)} for t in want}
        try:
            c.wait(lambda: publishers() == want, "the publishers of the states and inputs")
        except AssertionError:
            assert publishers() == want   # says which differ
        c.until_applied(lambda: c.commands.publish(Float64MultiArray(data=[1000.0, 2500.0, 4000.0])),
                        {(0, 1000.0), (1, 2500.0), (2, 4000.0)}, "commands [1000, 2500, 4000]")
        d = c.next_diag(lambda d: "engine" in d and float(d["left"][2]["applied_voltage_V"]) == 1000.0,
                        "the engine's figures through the twin node")
        # (a loaded machine may make it a WARN, falling behind real time; never an ERROR)
        assert d["engine"][0] < 2 and d["engine"][2]["lifecycle_state"] == "active", d["engine"]
        assert d["engine"][2]["mode"] == "realtime" and d["engine"][2]["backend"] == "numba"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "Traceback" not in err, err[-3000:]
        assert _gone(child), "the engine's process outlived the node"
    rep = _replay(bag)
    assert rep["complete"] and rep["messages_compared"] > 100, rep


def test_a_node_killed_takes_its_engine_process_with_it(tmp_path):
    with _bank(tmp_path) as (bag, proc, clients, c):
        child = _engine_child(proc)
        proc.kill()
        proc.wait(10)
        assert _gone(child), "the engine's process outlived a killed node"


def test_an_engine_process_that_dies_is_a_fault_and_the_node_keeps_serving(tmp_path):
    with _bank(tmp_path) as (bag, proc, clients, c):
        os.kill(_engine_child(proc), signal.SIGKILL)
        d = c.next_diag(lambda d: "engine" in d and d["engine"][0] == 2,
                        "an ERROR for the engine")
        assert "engine's process ended" in d["engine"][1], d["engine"]
        assert "killed by SIGKILL" in d["engine"][1], d["engine"]
        assert proc.poll() is None
        # the twin node still answers: a pause is refused (nothing runs), the diagnostics go on
        pause = clients[NS].node.create_client(SetBool, f"{NS}/dea_twin/pause")
        r = c.call(pause, SetBool.Request(data=True))
        assert not r.success, r.message
        n0 = len(c.diag)
        c.wait(lambda: len(c.diag) > n0 + 1, "diagnostics after the engine's end")
        # what the fault says to do starts the twin anew, in a new engine process
        for t in (Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_CLEANUP,
                  Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
            # (a configure starts the process anew: imports, kernels loaded, the graph joined)
            r = clients[NS].call("change_state", ChangeState.Request(transition=Transition(id=t)),
                                 timeout=STARTUP_S)
            assert r.success, t
        n0 = len(c.states)
        c.wait(lambda: len(c.states) > n0 + 50, "states from the new engine process")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "Traceback" not in err, err[-3000:]
    # what was recorded before the engine's end is a complete bag
    r = subprocess.run([sys.executable, "-m", "dea_twin", "bag", "info", str(bag)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "Complete:          yes" in r.stdout, r.stdout + r.stderr


def test_a_call_in_flight_when_the_engine_process_dies_returns_none_and_the_fault_is_kept():
    """The node's side alone (no twin node): a call that the child never answers, because it
    was stopped and then killed, returns None instead of raising in the caller (the
    executor, whose diagnostics timer calls ``stats``), and the statistics say why."""
    import threading

    from support.domains import free_domain

    from dea_twin.config import resolve
    from dea_twin.node.engine_process import EngineProcess, EngineProcessError
    from dea_twin.runtime.layout import joint_names
    from dea_twin.runtime.sinks import SinkDispatcher
    from dea_twin.runtime.state_cdr import state_roles

    names = ["a", "b"]
    p = resolve("vhb4910").params
    logs = []
    publishers = {"topics": {r: (f"/ep_alone/{t}", q) for r, (t, q) in state_roles().items()},
                  "reliability": {"state_reliability": "best_effort"}, "clock": False,
                  "joint_names": list(joint_names(names)), "actuators": names, "frame_id": "",
                  "bank": names}

    def start(**engine):
        return EngineProcess(
            names=names, params=[p, p], dt_s=1e-4, dt_ns=100_000, publishers=publishers,
            ros={"domain_id": free_domain(), "node_name": "alone_engine", "namespace": "/ep_alone"},
            to_sinks=lambda *a: None, dispatcher=SinkDispatcher(),
            log=lambda lv, t: logs.append(t), engine=engine)

    # a child that cannot build its engine: one line with its reason, nothing left running
    with pytest.raises(EngineProcessError, match="did not start .*TypeError.*no_such_setting"):
        start(publish_stride=20, no_such_setting=1)
    eng = start(publish_stride=20)
    try:
        assert eng.stats().step == 0 and not eng.running
        os.kill(eng.pid, signal.SIGSTOP)
        got = {}
        caller = threading.Thread(target=lambda: got.update(r=eng.request("pause", True, 30.0)))
        caller.start()
        time.sleep(0.2)   # the call is sent; the stopped child cannot answer it
        assert caller.is_alive()
        os.kill(eng.pid, signal.SIGKILL)
        caller.join(20)
        assert not caller.is_alive() and got == {"r": None}
        st = eng.stats()
        assert "killed by SIGKILL" in st.fault and eng.fault == st.fault, st.fault
        assert any("engine's process ended" in t for t in logs), logs
        assert eng.request("reset") is None and not eng.running
    finally:
        eng.close()
