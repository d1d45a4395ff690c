"""SIGKILL of the recording node (a few trials; bench/reliability/kill_trials.py runs many).

Each kill leaves a bag that opens, that ``bag recover`` makes complete with every readable
message, and whose recovered part replays bit for bit against the twin.
"""
from __future__ import annotations

import pytest
from support.reliability import load_script

pytestmark = pytest.mark.ros


def test_sigkill_while_recording_recovers_and_replays(tmp_path):
    kt = load_script("kill_trials")
    # kills 0.32 s (inside the first 0.5 s chunk) and 2.11 s after the bag appears (seed 14)
    s = kt.run_trials(2, seed=14, work=tmp_path, max_wait_s=3.0, log=lambda line: None)
    assert s["failures"] == [], s["failures"]
    assert s["opened"] == s["recovered_complete"] == 2
    assert s["replayed"] >= 1 and s["replayed_bitwise"] == s["replayed"]
    # how much a kill loses (seconds, bytes) depends on timing: the script reports it
    assert all(t["lost_bytes"] >= 0 for t in s["details"])
