"""Short soak in CI: the real engine in lockstep for 30 simulated seconds, recorded and replayed.

RSS after warm-up within a bound, queues bounded and drained, the engine's counts equal to
what the publisher saw, the bag holding every published state and replaying bit for bit.
``python bench/reliability/soak.py --sim-hours 24`` is the long run (msgs_doc/reliability.md).
"""
from __future__ import annotations

from support.reliability import load_script


def test_lockstep_soak_half_a_simulated_minute(tmp_path):
    soak = load_script("soak")
    r = soak.lockstep_soak(30.0, sample_s=3.0, record=str(tmp_path / "soak.mcap"),
                           rss_bound_mib=32.0)
    assert r["checks"] == {"reached_the_end": True, "published_consistent": True,
                           "rss_flat": True, "queues_bounded": True, "bag_consistent": True,
                           "replay_bitwise": True}, {k: v for k, v in r.items() if k != "samples"}
    # the lockstep engine runs on until the soak's thread sees the end and stops it: one
    # period more or less is scheduling, not a fault; every step taken is a published period
    assert 300_000 <= r["steps"] <= 300_000 + 100 * 20, r["steps"]
    assert r["published_engine"] == r["steps"] // 20
    # every published state is in the bag and compared: the 15 000 and any the engine ran on
    assert r["bag_states"] == r["replay_compared"] == r["published_engine"] >= 15_000
