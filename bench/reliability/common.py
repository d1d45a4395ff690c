"""Helpers shared by the reliability scripts (kill trials, disk full, soak): ROS-free.

Each script starts the twin (and a driver) as subprocesses in a ROS domain of its own with
localhost-only discovery, so runs never see each other or the network.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def ros_env(domain: int) -> dict:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                PYTHONUNBUFFERED="1")


def start_node(domain: int, *params: str, ns: str = "/rel", log=None) -> subprocess.Popen:
    args = [sys.executable, "-m", "dea_twin.node", "--ros-args", "-r", f"__ns:={ns}"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, env=ros_env(domain), stdout=log or subprocess.DEVNULL,
                            stderr=log or subprocess.DEVNULL, cwd=ROOT)


def start_driver(domain: int, waveform: str, rate_hz: float = 200.0, ns: str = "/rel",
                 duration_s: float | None = None, log=None) -> subprocess.Popen:
    args = [sys.executable, "-m", "dea_twin", "drive", "--waveform", waveform,
            "--rate", str(rate_hz)]
    if duration_s is not None:
        args += ["--duration", str(duration_s)]
    args += ["--ros-args", "-r", f"__ns:={ns}"]
    return subprocess.Popen(args, env=ros_env(domain), stdout=log or subprocess.DEVNULL,
                            stderr=log or subprocess.DEVNULL, cwd=ROOT)


def wait_for(pred, timeout_s: float, what: str, poll_s: float = 0.02):
    """Poll `pred` until it is truthy (returned) or raise TimeoutError after `timeout_s`."""
    t_end = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > t_end:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


def stop(p: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if p.poll() is None:
        p.kill()
    return p.wait(timeout_s)


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0
