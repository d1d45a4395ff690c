"""Every command line of README's tour runs as written (or, for the slow ones, parses).

The lines are read from README.md itself, so an example that changes is tested as it
now reads. Offline commands run in a scratch folder (with ``bags/`` linked in and a
cut-short ``killed.mcap`` made for ``bag recover``); the ROS commands run as one
scenario in an isolated domain: the namespaced node records while ``drive`` drives
it and ``record`` listens, then ``play`` drives a second twin from that recording.
Commands that take minutes (benchmarks, sweeps, maps, fits) are only parsed here:
their own tests run them on small inputs.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from support.domains import free_domain, isolated_context
from support.readme import README, bash_blocks, command_lines
from support.spin import spinning

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
ROS_COMMANDS = ("node", "drive", "record", "play")
#: Subcommands that run for minutes: parsed, not run (their tests run small cases).
SLOW_COMMANDS = ("bench", "sweep", "map", "demo", "screenshot")


def tour_lines() -> list[str]:
    """The ``.venv/bin/dea-twin ...`` lines of README outside the two setup commands."""
    text = README.read_text()
    text = re.sub(r"## Two commands.*?(?=\n## )", "", text, count=1, flags=re.S)
    return [line for block in bash_blocks(text) for line in command_lines(block)
            if line.startswith(".venv/bin/dea-twin")]


def _argv(line: str) -> list[str]:
    args = shlex.split(line)
    return [str(BIN / "dea-twin"), *args[1:]]


def _sub(line: str) -> str:
    return shlex.split(line)[1]


LINES = tour_lines()
OFFLINE = [ln for ln in LINES if _sub(ln) not in ROS_COMMANDS + SLOW_COMMANDS]
SLOW = [ln for ln in LINES if _sub(ln) in SLOW_COMMANDS]
ROS = [ln for ln in LINES if _sub(ln) in ROS_COMMANDS]


def test_readme_has_a_tour():
    assert len(LINES) >= 15 and OFFLINE and ROS


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    (d / "bags").symlink_to(ROOT / "bags")
    (d / "tests").symlink_to(ROOT / "tests")
    data = (ROOT / "bags" / "paper_sine_1hz.mcap").read_bytes()
    (d / "killed.mcap").write_bytes(data[: len(data) * 2 // 3])   # as after a SIGKILL
    return d


@pytest.mark.parametrize("line", OFFLINE)
def test_offline_command_runs_as_written(line, scratch):
    r = subprocess.run(_argv(line), cwd=scratch, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"{line}\n{r.stderr[-3000:]}"
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("line", SLOW)
def test_slow_command_parses(line):
    from dea_twin.cli import build_parser
    args = build_parser().parse_args(shlex.split(line)[1:])
    assert callable(args.func)


def _ros_env(domain: int) -> dict:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                PYTHONUNBUFFERED="1")


def _count_applied(env: dict, topic: str, want: int, timeout_s: float) -> int:
    """Listen on the twin's applied-input topic until `want` command rows arrived (or timeout)."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    ctx = isolated_context(int(env["ROS_DOMAIN_ID"]))
    done = threading.Event()
    rows = [0]

    def on_applied(m) -> None:
        d = m.data
        rows[0] += sum(1 for i in range(2, len(d), 3) if d[i] == 1.0)   # cause 1: a command
        if rows[0] >= want:
            done.set()
    try:
        node = rclpy.create_node("readme_listener", context=ctx)
        node.create_subscription(Float64MultiArray, topic, on_applied, QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))
        with spinning(ctx, node):
            done.wait(timeout_s)
        return rows[0]
    finally:
        rclpy.try_shutdown(context=ctx)


class _Proc:
    """A README command in the background with its stderr collected."""

    def __init__(self, argv: list[str], cwd: Path, env: dict) -> None:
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

    def wait_for(self, text: str, count: int = 1, timeout: float = 60.0) -> None:
        with self.cond:
            ok = self.cond.wait_for(lambda: sum(text in ln for ln in self.err) >= count, timeout)
        assert ok, f"never saw {text!r} from {self.p.args}:\n{''.join(self.err)[-3000:]}"

    def stop(self, timeout: float = 30.0) -> str:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
        try:
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:   # stuck: its threads' stacks (SIGUSR1), then kill
            self.p.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
            self.p.kill()
            self.p.wait(5)
            time.sleep(0.05)
            raise AssertionError(f"{self.p.args} did not stop within {timeout} s of SIGINT:\n"
                                 + "".join(self.err)[-6000:]) from None
        time.sleep(0.05)   # let the reader thread take the last lines
        err = "".join(self.err)
        assert rc == 0, f"{self.p.args} exited {rc}:\n{err[-3000:]}"
        assert "Traceback" not in err, err
        return err


@pytest.mark.ros
def test_ros_commands_run_as_written(tmp_path):
    """node (records dea1.mcap) + drive + record, then play into a second twin."""
    by = {}
    for line in ROS:
        by.setdefault(_sub(line), []).append(line)
    assert set(by) == set(ROS_COMMANDS), by
    env = _ros_env(free_domain())
    rec_node = next(ln for ln in by["node"] if "record_path" in ln)
    node = _Proc(_argv(rec_node), tmp_path, env)
    procs = [node]
    try:
        node.wait_for("configured:")
        record = _Proc(_argv(by["record"][0]), tmp_path, env)
        procs.append(record)
        drive = _Proc(_argv(by["drive"][0]), tmp_path, env)
        procs.append(drive)
        record.wait_for("subscribed to", count=2)
        drive.wait_for("subscriber matched, sending")
        # drive until the twin has applied 150 commands (a loaded machine sends them late)
        n = _count_applied(env, "/dea1/dea_twin/applied_input", 150, timeout_s=90.0)
        assert n >= 150, f"the twin applied {n} commands in 90 s"
        for p in (drive, record, node):
            p.stop()
        procs.clear()
        assert (tmp_path / "dea1.mcap").is_file() and (tmp_path / "graph.mcap").is_file()
        from dea_twin.bag.replay import replay
        rep = replay(tmp_path / "dea1.mcap", "twin")
        assert rep["complete"] and rep["bitwise_equal"] and rep["applied_inputs"] > 100, rep

        # a bank's drive line, against a bank of the names it drives
        for line in by["drive"][1:]:
            args = shlex.split(line)
            names = args[args.index("--actuators") + 1]
            ns = next(a.split(":=", 1)[1] for a in args if a.startswith("__ns:="))
            bank = _Proc([str(BIN / "dea-twin"), "node", "--ros-args", "-r", f"__ns:={ns}", "-p",
                          f"actuators:=[{names}]"], tmp_path, env)
            procs.append(bank)
            bank.wait_for("configured a bank", timeout=180)
            drv = _Proc(_argv(line), tmp_path, env)
            procs.append(drv)
            drv.wait_for("subscriber matched, sending")
            drv.stop()
            bank.stop()
            procs.clear()

        # the other node lines (e.g. lockstep with /clock), briefly
        for line in by["node"]:
            if line == rec_node:
                continue
            p = _Proc(_argv(line), tmp_path, env)
            procs.append(p)
            p.wait_for("configured:")
            p.stop()
            procs.clear()

        # play the recording into a second twin in /dea2
        twin2 = _Proc([str(BIN / "dea-twin"), "node", "--ros-args", "-r", "__ns:=/dea2"],
                      tmp_path, env)
        procs.append(twin2)
        twin2.wait_for("configured:")
        r = subprocess.run(_argv(by["play"][0]), cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert "on /dea2/voltage_cmd" in r.stderr and "Traceback" not in r.stderr
        m = re.search(r"sent (\d+) of (\d+) messages", r.stderr)
        assert m and m.group(1) == m.group(2) and int(m.group(1)) > 100, r.stderr
        twin2.stop()
        procs.clear()
    finally:
        for p in procs:
            if p.p.poll() is None:
                p.p.kill()
                p.p.wait(5)


def test_readme_lines_use_existing_files():
    """Paths in README's examples that point into the repository exist."""
    for line in LINES:
        for tok in shlex.split(line):
            if tok.startswith(("bags/", "msgs_doc/", "tests/")) and "*" not in tok:
                assert (ROOT / tok).exists(), f"{line}: {tok} does not exist"
    assert shutil.which("dea-twin", path=str(BIN)), "dea-twin is not installed in this venv"
