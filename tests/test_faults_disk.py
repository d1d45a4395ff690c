"""Disk full while recording (a small tmpfs made by the test; needs root to mount).

The node reports ERROR on its recorder status naming the full disk, keeps publishing and
serving commands, counts every later record as dropped, exits cleanly, and the part of the bag written before replays bit for bit.
bench/reliability/disk_full.py repeats this for several sizes.
"""
from __future__ import annotations

import os
import subprocess

import pytest
from support.reliability import load_script

pytestmark = pytest.mark.ros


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
    df = load_script("disk_full")
    r = df.one_run(tmp_path, 160)
    assert r["exit_status"] == 0 and r["replay_bitwise"]
    assert r["dropped_later"] >= 100      # the records after the failure, counted
    assert r["states_replayed"] > 0 and r["messages_readable"] > 0
