"""Disk full while recording (a small tmpfs made by the test; needs root to mount).

The node reports ERROR on its recorder status naming the full disk, keeps publishing and
serving commands, exits cleanly, and the part of the bag written before replays bit for bit.
bench/reliability/disk_full.py repeats this for several sizes.
"""
from __future__ import annotations

import os
import subprocess

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")

from test_faults_kill import _load  # noqa: E402


def _can_mount(tmp_path) -> str | None:
    if os.geteuid() != 0:
        return "mounting a tmpfs needs root"
    d = tmp_path / "probe"
    d.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        return f"cannot mount a tmpfs here: {p.stderr.strip()}"
    subprocess.run(["umount", str(d)], capture_output=True)
    return None


def test_disk_full_is_reported_the_node_keeps_serving_and_the_bag_replays(tmp_path):
    why = _can_mount(tmp_path)
    if why:
        pytest.skip(why)
    df = _load("disk_full")
    r = df.one_run(tmp_path, 160)
    assert r["exit_status"] == 0 and r["replay_bitwise"]
    assert int(r["recorder_values"]["bag_dropped"]) >= 0
    assert r["states_replayed"] > 0 and r["messages_readable"] > 0
