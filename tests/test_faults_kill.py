"""SIGKILL of the recording node (a few trials; bench/reliability/kill_trials.py runs many).

Each kill leaves a bag that opens, that ``bag recover`` makes complete with every readable
message, and whose recovered part replays bit for bit against the twin.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")

_DIR = Path(__file__).resolve().parents[1] / "bench" / "reliability"


def _load(name: str):
    sys.path.insert(0, str(_DIR))
    spec = importlib.util.spec_from_file_location(f"reliability_{name}", _DIR / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sigkill_while_recording_recovers_and_replays(tmp_path):
    kt = _load("kill_trials")
    # kills 0.32 s (inside the first 0.5 s chunk) and 2.11 s after the bag appears (seed 14)
    s = kt.run_trials(2, seed=14, work=tmp_path, max_wait_s=3.0, log=lambda line: None)
    assert s["failures"] == [], s["failures"]
    assert s["opened"] == s["recovered_complete"] == 2
    assert s["replayed"] >= 1 and s["replayed_bitwise"] == s["replayed"]
    # how much a kill loses (seconds, bytes) depends on timing: the script reports it
    assert all(t["lost_bytes"] >= 0 for t in s["details"])
