"""A slow disk under the recorder (every fsync stalls 0.3 s), on the node's real engine.

The recorder's backlog absorbs the stalls; nothing is dropped, the drained bag holds every
published state and replays bit for bit. bench/reliability/slow_disk.py reports the
integrator's real-time figures for longer runs.
"""
from __future__ import annotations

from support.reliability import load_script


def test_stalling_fsync_loses_nothing_and_the_bag_replays(tmp_path):
    mod = load_script("slow_disk")
    r = mod.slow_disk_run(str(tmp_path / "slow.mcap"), seconds=2.0, stall_s=0.3)
    assert r["fsync_stalls"] >= 1
    assert r["writer_dropped"] == 0 and r["dispatcher_dropped"] == 0
    assert r["published"] == r["published_seen"] == r["bag_states"] == r["replay_compared"]
    assert r["bag_complete"] and r["replay_bitwise"]
