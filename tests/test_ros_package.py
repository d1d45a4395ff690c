"""colcon builds this repository as the ament_python package ``dea_twin``, and what
``ros2 run`` starts answers a client.

A fresh workspace gets this checkout in ``src/dea_twin`` (a link, as a clone would be).
The lines of README's ROS-user block then run there: ``colcon build`` (colcon from
PyPI) and ``source install/setup.bash`` as written, and each ``ros2 run dea_twin EXE
ARGS`` as ``<prefix>/lib/dea_twin/EXE ARGS`` with the prefix that ``ament_index_python``
gives for the package, which is what ``ros2 run`` executes (there is no ros2cli here).
The ``git``, ``rosdep`` and ``pip`` lines need a network or a ROS installation and are
the only ones left out. The nodes run in an isolated domain on the pure-Python kernel
(``DEA_TWIN_DISABLE_NUMBA=1``, bit for bit the numba one): the installed copy has a numba
cache of its own, and compiling it cold would cost this test some 13 s per kernel.
"""
from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import ament_index_python.packages as ament_index
import colcon_core  # noqa: F401  (a test dependency: the builds below need it)
import pytest
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from support.domains import free_domain, isolated_context
from support.readme import bash_blocks, command_lines, section
from support.spin import spinning

from dea_twin.node.executables import EXECUTABLES

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TIMEOUT = 60.0
#: README lines that need a network or a ROS installation (see the module docstring).
NOT_HERE = ("git", "rosdep", "pip")


def readme_ros_lines() -> list[str]:
    """The command lines of README's ROS-user block, comments dropped."""
    return command_lines(bash_blocks(section("As a ROS 2 package"))[0])


LINES = readme_ros_lines()


def test_readme_ros_lines_are_all_known_here():
    kinds = [shlex.split(ln)[0] for ln in LINES]
    assert set(kinds) <= {"colcon", "source", "ros2", *NOT_HERE}, kinds
    assert "colcon" in kinds and "source" in kinds and kinds.count("ros2") >= 2


def test_every_ros_executable_is_a_dea_twin_command():
    from dea_twin.cli import build_parser
    from dea_twin.node import executables
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert executables.EXECUTABLES["twin_node"] == "node"
    for exe, command in executables.EXECUTABLES.items():
        assert command in sub.choices, (exe, command)
        assert callable(getattr(executables, exe))


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    """The workspace after README's ``colcon build`` and ``source`` lines: (path, environment)."""
    root = tmp_path_factory.mktemp("ws")
    (root / "src").mkdir()
    (root / "src" / "dea_twin").symlink_to(ROOT)
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    env.pop("COLCON", None)
    for line in LINES:
        args = shlex.split(line)
        if args[0] == "colcon":
            t0 = time.monotonic()
            r = subprocess.run([*args, "--event-handlers", "console_direct-"], cwd=root, env=env,
                               capture_output=True, text=True, timeout=600)
            assert r.returncode == 0, f"{line}\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
            print(f"{line}: {time.monotonic() - t0:.1f} s")
        elif args[0] == "source":
            out = subprocess.run(["bash", "-c", f"{line} && env -0"], cwd=root, env=env,
                                 capture_output=True, timeout=120, check=True).stdout
            env = dict(kv.split("=", 1) for kv in out.decode().split("\0") if "=" in kv)
    assert "AMENT_PREFIX_PATH" in env, "README's block never sourced the workspace"
    return root, env


def _prefix(ws_env: dict) -> Path:
    saved = os.environ.get("AMENT_PREFIX_PATH")
    os.environ["AMENT_PREFIX_PATH"] = ws_env["AMENT_PREFIX_PATH"]
    try:
        return Path(ament_index.get_package_prefix("dea_twin"))
    finally:
        if saved is None:
            os.environ.pop("AMENT_PREFIX_PATH")
        else:
            os.environ["AMENT_PREFIX_PATH"] = saved


def test_ament_index_finds_the_package_and_its_files(ws):
    root, env = ws
    prefix = _prefix(env)
    assert prefix == root / "install" / "dea_twin"
    share = prefix / "share" / "dea_twin"
    assert (share / "package.xml").read_bytes() == (ROOT / "package.xml").read_bytes()
    presets = sorted(p.name for p in (ROOT / "dea_twin" / "presets").glob("*.toml"))
    assert sorted(p.name for p in (share / "presets").glob("*.toml")) == presets
    assert sorted(p.name for p in (share / "config").iterdir()) == ["bank.yaml", "twin.yaml"]
    lib = prefix / "lib" / "dea_twin"
    assert sorted(p.name for p in lib.iterdir()) == sorted([*EXECUTABLES, "dea-twin"])
    assert all(os.access(p, os.X_OK) for p in lib.iterdir())
    # the sourced environment imports the workspace's copy of the package
    site = env["PYTHONPATH"].split(os.pathsep)[0]
    assert Path(site).is_relative_to(prefix) and (Path(site) / "dea_twin" / "cli.py").is_file()


class _Proc:
    """A started executable with its stderr collected."""

    def __init__(self, argv: list[str], cwd: Path, env: dict) -> None:
        self.argv = argv
        self.p = subprocess.Popen(argv, cwd=cwd, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        self.err: list[str] = []
        self.cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stderr:
            with self.cond:
                self.err.append(line)
                self.cond.notify_all()

    def wait_for(self, text: str, timeout: float = TIMEOUT) -> None:
        with self.cond:
            ok = self.cond.wait_for(lambda: any(text in ln for ln in self.err), timeout)
        assert ok, f"never saw {text!r} from {self.argv}:\n{''.join(self.err)[-3000:]}"

    def stop(self) -> str:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        rc = self.p.wait(30)
        time.sleep(0.05)
        err = "".join(self.err)
        assert rc == 0 and "Traceback" not in err, f"{self.argv} exited {rc}:\n{err[-3000:]}"
        return err


class _Listener:
    """``state`` and ``joint_states`` of one namespace."""

    def __init__(self, node, ns: str) -> None:
        self.cond = threading.Condition()
        self.msgs: dict[str, list] = {"state": [], "joint_states": []}
        be = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
        for topic, box in self.msgs.items():
            node.create_subscription(JointState, f"{ns}/{topic}", self._cb(box), be)

    def _cb(self, box):
        def cb(m) -> None:
            with self.cond:
                box.append(m)
                self.cond.notify_all()
        return cb

    def wait(self, pred, what: str, timeout: float = TIMEOUT):
        with self.cond:
            assert self.cond.wait_for(pred, timeout), f"timed out waiting for {what}"


def _stamp(m) -> int:
    return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec


def test_readme_ros2_run_lines_answer(ws, tmp_path):
    """Both twins of README's block answer on ``state`` and ``joint_states`` (a single twin's
    joint is ``joint_name``, its effort the held voltage), the driver drives ``/dea1``, and a
    single reliable ``joint_commands`` message is taken and held."""
    root, env = ws
    lib = _prefix(env) / "lib" / "dea_twin"
    domain = free_domain()
    env = dict(env, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1", DEA_TWIN_DISABLE_NUMBA="1")
    runs = [shlex.split(ln) for ln in LINES if ln.startswith("ros2 run ")]
    assert all(a[2] == "dea_twin" for a in runs)
    twins = [a for a in runs if a[3] == "twin_node"]
    drivers = [a for a in runs if a[3] == "driver"]
    ns_of = {id(a): next(x.split(":=", 1)[1] for x in a if x.startswith("__ns:=")) for a in runs}
    ctx = isolated_context(domain)
    procs: list[_Proc] = []
    try:
        node = rclpy.create_node("ros_package_client", context=ctx)
        listeners = {ns_of[id(a)]: _Listener(node, ns_of[id(a)]) for a in twins}
        hw = rclpy.create_node("topic_based_hardware", context=ctx)   # never spun
        with spinning(ctx, node):
            for a in twins:
                procs.append(_Proc([str(lib / a[3]), *a[4:]], root, env))
            for p in procs:
                p.wait_for("configured")
            for a, p in zip(twins, procs):
                assert "is not a parameter of this node" not in "".join(p.err), p.err
            # one twin: its state and joint_states carry the same stretch at the same stamp
            single = next(ns_of[id(a)] for a in twins if "twin.yaml" in " ".join(a))
            c = listeners[single]

            def pair():
                states = {_stamp(s): s for s in c.msgs["state"]}
                return next(((states[_stamp(j)], j) for j in reversed(c.msgs["joint_states"])
                             if _stamp(j) in states), None)
            c.wait(lambda: pair() is not None, f"state and joint_states of {single}")
            with c.cond:
                s, j = pair()
            assert list(j.name) == ["dea"]
            assert (j.position[0], j.velocity[0]) == (s.position[0], s.velocity[0])
            assert j.effort[0] == 0.0
            # the bank answers with one joint per actuator
            bank = next(ns for ns in listeners if ns != single)
            b = listeners[bank]
            b.wait(lambda: b.msgs["joint_states"], f"joint_states of {bank}")
            assert list(b.msgs["joint_states"][-1].name) == ["left", "mid", "right"]
            # ros2_control's way: one reliable command, then silence; it holds
            pub = hw.create_publisher(JointState, f"{single}/joint_commands", QoSProfile(
                depth=1, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.VOLATILE))
            t_end = time.monotonic() + TIMEOUT
            while pub.get_subscription_count() == 0:
                assert time.monotonic() < t_end, "joint_commands never matched"
                time.sleep(0.01)
            pub.publish(JointState(name=["dea"], effort=[1200.0]))
            c.wait(lambda: c.msgs["joint_states"] and c.msgs["joint_states"][-1].effort[0] == 1200.0,
                   "the joint command in joint_states")
            with c.cond:
                t_cmd = _stamp(c.msgs["joint_states"][-1])
            c.wait(lambda: _stamp(c.msgs["joint_states"][-1]) > t_cmd + 200_000_000,
                   "joint_states 0.2 s later")
            assert c.msgs["joint_states"][-1].effort[0] == 1200.0
            # the driver's sine reaches its twin
            for a in drivers:
                d = _Proc([str(lib / a[3]), *a[4:]], root, env)
                procs.append(d)
                d.wait_for("subscriber matched, sending")
                dl = listeners[ns_of[id(a)]]
                dl.wait(lambda: any(m.effort[0] not in (0.0, 1200.0) for m in
                                    dl.msgs["joint_states"][-20:]), "the driver's voltages")
                d.stop()
            for p in procs[:len(twins)]:
                p.stop()
            procs.clear()
    finally:
        for p in procs:
            if p.p.poll() is None:
                p.p.kill()
                p.p.wait(5)
        rclpy.try_shutdown(context=ctx)


def test_an_undeclared_parameter_in_a_params_file_is_named(ws, tmp_path):
    root, env = ws
    f = tmp_path / "typo.yaml"
    f.write_text("/**:\n  ros__parameters:\n    publish_rte: 250.0\n    voltage_limit: 4000.0\n")
    env = dict(env, ROS_DOMAIN_ID=str(free_domain()), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1", DEA_TWIN_DISABLE_NUMBA="1")
    p = _Proc([str(_prefix(env) / "lib" / "dea_twin" / "twin_node"), "--ros-args",
               "--params-file", str(f), "-p", "autostart:=false"], root, env)
    try:
        p.wait_for("publish_rte")
    finally:
        err = p.stop()
    warned = [ln for ln in err.splitlines() if "is not a parameter of this node" in ln]
    assert len(warned) == 1 and "[WARN]" in warned[0], err
    assert warned[0].endswith("parameter `publish_rte` is not a parameter of this node and is "
                              "ignored; did you mean `publish_rate`?"), warned
