"""A bank of actuators in one node, over ROS: topics, layout, commands, faults kept apart.

One twin process in an isolated domain runs ``actuators:=[left, mid, right]`` with a
parameter file that gives each its own set; a client here drives it through
``commands`` and ``left/voltage_cmd`` and checks each actuator against a single
twin integrated offline from the published applied inputs, bit for bit.
"""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from support.domains import free_domain

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from dea_twin.config import resolve_bank  # noqa: E402
from dea_twin.integrate import FixedStepDP5  # noqa: E402
from test_node import DT_NS, TIMEOUT, twin_graph  # noqa: E402

NAMES = ("left", "mid", "right")
NS = "/b1"
BANK = """base = "vhb4910"
[actuators.left]
mu_alpha_Pa = 16000.0
[actuators.right]
tau_beta_s = [0.5, 5.0, 50.0]
"""


class BankClient:
    def __init__(self, node, ns: str = NS) -> None:
        self.node = node
        self.ns = ns
        self.cond = threading.Condition()
        self.states: list[JointState] = []
        self.joints: list[JointState] = []
        self.applied: list[tuple[int, int, float, int]] = []
        self.layouts: list[str] = []
        self.diag: list[dict] = []
        be = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
        node.create_subscription(JointState, f"{ns}/state", self._cb(self.states), be)
        node.create_subscription(JointState, f"{ns}/joint_states", self._cb(self.joints), be)
        node.create_subscription(Float64MultiArray, f"{ns}/dea_twin/applied_input", self._on_applied,
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.commands = node.create_publisher(Float64MultiArray, f"{ns}/commands", 10)
        self.left = node.create_publisher(Float64, f"{ns}/left/voltage_cmd", 10)
        self.reset_mid = node.create_client(Trigger, f"{ns}/mid/reset")
        self.set_params = node.create_client(SetParameters, f"{ns}/dea_twin/set_parameters")

    def _cb(self, lst):
        def cb(m):
            with self.cond:
                lst.append(m)
                self.cond.notify_all()
        return cb

    def _on_applied(self, m):
        d = list(m.data)
        with self.cond:
            self.layouts.append(m.layout.dim[1].label)
            for i in range(0, len(d) - 3, 4):
                self.applied.append((int(d[i]), int(d[i + 1]), d[i + 2], int(d[i + 3])))
            self.cond.notify_all()

    def _on_diag(self, m):
        out = {s.name.split(": ", 1)[1]: (s.level[0] if isinstance(s.level, bytes) else int(s.level),
                                          s.message, {kv.key: kv.value for kv in s.values})
               for s in m.status if s.name.startswith(f"{self.ns}/dea_twin:")}
        if out:
            with self.cond:
                self.diag.append(out)
                self.cond.notify_all()

    def wait(self, pred, what, timeout=TIMEOUT):
        with self.cond:
            ok = self.cond.wait_for(pred, timeout)
        assert ok, (f"timed out waiting for {what} ({len(self.states)} states, {len(self.joints)} "
                    f"joint_states, {len(self.applied)} applied, {len(self.diag)} diagnostics)")

    def next_diag(self, pred, what):
        with self.cond:
            n0 = len(self.diag)
        self.wait(lambda: any(pred(d) for d in self.diag[n0:]), what)
        with self.cond:
            return next(d for d in self.diag[n0:] if pred(d))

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


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    f = tmp_path_factory.mktemp("bank") / "bank.toml"
    f.write_text(BANK)
    with twin_graph({NS: ("actuators:=[left, mid, right]", f"params_file:={f}")}) as (procs, clients):
        node = clients[NS].node
        yield {"proc": procs[NS], "c": BankClient(node), "file": f}


def _step(m: JointState, epoch_ns: int) -> int:
    return (m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec - epoch_ns) // DT_NS


def test_bank_layout_commands_and_bit_identity(bank):
    c = bank["c"]
    # the first configure may compile the bank kernel (numba caches it afterwards)
    c.wait(lambda: c.states and c.joints, "state and joint_states from the bank", timeout=120)
    m = c.states[-1]
    assert list(m.name) == [f"{n}/{j}" for n in NAMES for j in ("stretch", "xi_1", "xi_2", "xi_3")]
    assert len(m.position) == len(m.velocity) == len(m.effort) == 12
    assert list(c.joints[-1].name) == list(NAMES)
    d = c.next_diag(lambda d: "engine" in d and all(n in d for n in NAMES), "bank diagnostics")
    epoch = int(d["engine"][2]["epoch_ns"])
    c.until_applied(lambda: c.commands.publish(Float64MultiArray(data=[1000.0, 2000.0, 3000.0])),
                    {(0, 1000.0), (1, 2000.0), (2, 3000.0)}, "commands [1000, 2000, 3000]")
    c.until_applied(lambda: c.left.publish(Float64(data=500.0)), {(0, 500.0)}, "left 500 V")
    assert c.layouts[-1] == "step,actuator,voltage_V,cause"
    with c.cond:
        k_last = max(a[0] for a in c.applied)
    c.wait(lambda: c.states and _step(c.states[-1], epoch) > k_last + 1000, "states after them")
    with c.cond:
        m = c.states[-1]
        applied = sorted(c.applied)
    k = _step(m, epoch)
    params = [a.params for a in resolve_bank(None, bank["file"], NAMES).actuators]
    for i, p in enumerate(params):
        u = np.zeros(k)
        for step, a, v, _ in applied:
            if a == i and step < k:
                u[step:] = v
        ref = FixedStepDP5(p, DT_NS * 1e-9)
        ref.advance_held(u)
        got = np.array(m.position[4 * i:4 * i + 4])
        want = ref.y[[0, 2, 3, 4]]
        assert (got.view(np.uint64) == want.view(np.uint64)).all(), (NAMES[i], got, want)
        assert c.joints and list(c.joints[-1].name) == list(NAMES)
    # a commands message of the wrong length is refused whole and counted for every actuator
    c.commands.publish(Float64MultiArray(data=[1.0, 2.0]))
    d = c.next_diag(lambda d: all(int(d[n][2].get("rejected_length", 0)) >= 1 for n in NAMES),
                    "the wrong-length message counted")
    assert all(d[n][0] == 1 for n in NAMES)   # WARN for each actuator


def test_a_fault_freezes_one_actuator_and_its_reset_revives_it(bank):
    c = bank["c"]
    req = SetParameters.Request()
    req.parameters = [Parameter("gent_margin", value=0.83).to_parameter_msg()]
    assert c.call(c.set_params, req).results[0].successful
    c.until_applied(lambda: c.commands.publish(Float64MultiArray(data=[1000.0, 4000.0, 1000.0])),
                    {(1, 4000.0)}, "mid 4000 V")
    d = c.next_diag(lambda d: d.get("mid", (0,))[0] == 2, "an ERROR for mid")
    assert "Gent" in d["mid"][1]
    assert d["left"][0] != 2 and d["right"][0] != 2 and d["engine"][0] != 2
    with c.cond:
        n0 = len(c.states)
    c.wait(lambda: len(c.states) > n0 + 20, "states while mid is frozen")
    with c.cond:
        later = c.states[n0 + 5:]
    assert len({s.position[4] for s in later}) == 1          # mid's stretch stands still
    assert len({s.header.stamp.nanosec for s in later}) > 1   # time goes on
    req.parameters = [Parameter("gent_margin", value=0.02).to_parameter_msg()]
    assert c.call(c.set_params, req).results[0].successful
    r = c.call(c.reset_mid, Trigger.Request())
    assert r.success and "actuator `mid`" in r.message
    c.next_diag(lambda d: d.get("mid", (2,))[0] != 2, "mid without fault after its reset")
    assert bank["proc"].poll() is None


def test_bank_demo_and_drive_arguments(tmp_path):
    import json
    import os
    import subprocess
    import sys
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = tmp_path / "bank"
    r = subprocess.run([sys.executable, "-m", "dea_twin", "demo", "--actuators", "3", "--duration",
                        "2.2", "--waveform", "sine:offset=2000,amplitude=2000,freq=1", "--out",
                        str(out)], env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["actuators"] == ["a0", "a1", "a2"] and s["phase_step_deg"] == 120.0
    assert all(s["analysis"].get(n, {}).get("periods", 0) >= 1 for n in s["actuators"]), \
        (s["analysis"], s["real_time"], r.stdout[-3000:])
    header = (out / "states.csv").read_text().splitlines()[0].split(",")
    assert header[3:] == [f"a{i}/{c}" for i in range(3) for c in ("U_V", "lambda")]
    # the demo records the bank: each actuator replays bit for bit; the views are written
    from dea_twin.bag.replay import replay
    rep = replay(out / "run.mcap")
    assert rep["passed"] and rep["n_actuators"] == 3 and rep["bitwise_equal"], rep
    assert (out / "run.rrd").stat().st_size > 0 and s["outputs"]["rerun"].endswith("run.rrd")
    assert "dea-twin replay" in r.stdout and "--actuator a2" in r.stdout, r.stdout
    # a travelling wave needs a periodic waveform; one waveform per actuator must match N
    for args, text in ((["demo", "--actuators", "2", "--waveform", "step:level=1000"],
                        "needs a periodic waveform"),
                       (["drive", "--actuators", "a,b,c", "--waveform", "constant:value=1",
                         "--waveform", "constant:value=2"], "one per actuator, got 2"),
                       (["drive", "--waveform", "constant:value=1", "--phase-step", "10"],
                        "needs `--actuators")):
        r = subprocess.run([sys.executable, "-m", "dea_twin", *args], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and text in r.stderr and "Traceback" not in r.stderr, r.stderr


BANK8 = """base = "vhb4910"
[actuators.a1]
mu_alpha_Pa = 16000.0
[actuators.a2]
tau_beta_s = [0.5, 5.0, 50.0]
[actuators.a3]
eta_alpha_Ns_m = 2.0
[actuators.a4]
mu_alpha_Pa = 20000.0
mu_beta_Pa = [24000.0, 25000.0, 11000.0]
[actuators.a6]
tau_beta_s = [0.8, 8.0, 80.0]
[actuators.a7]
mu_alpha_Pa = 14000.0
"""
NAMES8 = tuple(f"a{i}" for i in range(8))


def test_two_bank_nodes_side_by_side_a_travelling_wave_recorded_and_replayed(tmp_path):
    """Two bank nodes in their own namespaces, each driven by `dea-twin drive --actuators`;
    the one recording (8 heterogeneous actuators) replays bit for bit per actuator."""
    import json
    import signal
    import subprocess
    import sys

    from dea_twin.bag.replay import load_run, members, replay
    from test_node import _env
    f8 = tmp_path / "bank8.toml"
    f8.write_text(BANK8)
    f3 = tmp_path / "bank3.toml"
    f3.write_text(BANK)
    bag = tmp_path / "bank8.mcap"
    wave = "sine:offset=2000,amplitude=1500,freq=2"
    with twin_graph({"/k1": (f"actuators:=[{', '.join(NAMES8)}]", f"params_file:={f8}",
                             f"record_path:={bag}"),
                     "/k2": ("actuators:=[left, mid, right]", f"params_file:={f3}")}) \
            as (procs, clients):
        c1, c2 = BankClient(clients["/k1"].node, "/k1"), BankClient(clients["/k2"].node, "/k2")
        for c in (c1, c2):   # the first configure may compile the bank kernel
            c.wait(lambda c=c: c.states and c.joints, f"states of {c.ns}", timeout=120)
        drives = [subprocess.Popen(
            [sys.executable, "-m", "dea_twin", "drive", "--actuators", ",".join(names),
             "--waveform", wave, "--phase-step", str(step), "--duration", "1.5",
             "--ros-args", "-r", f"__ns:={ns}"], env=_env(), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
            for ns, names, step in (("/k1", NAMES8, 45), ("/k2", ("left", "mid", "right"), 120))]
        for d in drives:
            out, err = d.communicate(timeout=60)
            assert d.returncode == 0 and "sent" in err, err
        # both nodes applied commands to all their actuators, each its own
        for c, n in ((c1, 8), (c2, 3)):
            c.wait(lambda c=c, n=n: {a[1] for a in c.applied if a[3] == 1} == set(range(n)),
                   f"commands applied to the {n} actuators of {c.ns}")
        assert list(c2.joints[-1].name) == ["left", "mid", "right"]
        assert len(c1.states[-1].position) == 32
        procs["/k1"].send_signal(signal.SIGINT)
        _, err = procs["/k1"].communicate(timeout=30)
        assert procs["/k1"].returncode == 0, err[-2000:]
        assert procs["/k2"].poll() is None
    rep = replay(bag)
    assert rep["passed"] and rep["n_actuators"] == 8, json.dumps(rep)[:2000]
    assert all(a["bitwise_equal"] for a in rep["actuators"].values())
    # a travelling wave: at one step the actuators hold different voltages, 45° apart
    run = load_run(bag)
    per = dict(members(run))
    assert list(per) == list(NAMES8)
    firsts = [next(r.step for r in m.applied if r.event == 1) for m in per.values()]
    assert max(firsts) - min(firsts) < 1000     # driven together
    k = max(r.step for r in per["a0"].applied if r.event == 1)
    held = [[r.voltage_V for r in m.applied if r.step <= k and r.event == 1][-1]
            for m in per.values()]
    assert len(set(held)) == 8, held
    r = subprocess.run([sys.executable, "-m", "dea_twin", "bag", "info", str(bag)],
                       capture_output=True, text=True, timeout=60)
    assert "actuators          8: a0, a1, a2, a3, a4, a5, a6, a7" in r.stdout
    assert "actuator a3: eta_alpha_Ns_m = 2.0" in r.stdout
