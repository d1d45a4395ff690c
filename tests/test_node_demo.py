"""``dea-twin demo`` end to end (short run, no display), checked against the offline twin."""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from support.domains import free_domain

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not importable")

from dea_twin.config import resolve  # noqa: E402
from dea_twin.node.demo import phase_and_amplitude  # noqa: E402
from dea_twin.signals import parse_waveform  # noqa: E402
from dea_twin.simulate import simulate  # noqa: E402

SPEC = "sine:offset=2000,amplitude=2000,freq=1"


def test_demo_writes_states_and_a_summary_that_match_the_offline_twin(tmp_path):
    out = tmp_path / "demo"
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env.pop("DISPLAY", None)
    p = subprocess.run([sys.executable, "-m", "dea_twin", "demo", "--duration", "3.2",
                        "--waveform", SPEC, "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    assert f"output: {out}" in p.stdout
    assert "phase lag" in p.stdout and "sim/wall" in p.stdout
    summary = json.loads((out / "summary.json").read_text())
    with open(out / "states.csv") as fh:
        rows = list(csv.DictReader(fh))
    steps = np.array([int(r["step"]) for r in rows])
    assert len(rows) > 1000
    assert np.all(np.diff(steps) > 0) and np.all(steps % 20 == 0)
    assert all(int(r["stamp_ns"]) == summary["epoch_ns"] + int(r["step"]) * 100_000 for r in rows)
    a = summary["analysis"]
    assert a["periods"] == 2
    # the same waveform offline, sampled at the same rate, analysed the same way
    tr = simulate(resolve("vhb4910").params, parse_waveform(SPEC), 3.0, 1e-4, 0.002)
    ref = phase_and_amplitude(np.round(tr.t_s / 1e-4).astype(int), tr.u_V, tr.y[:, 0], 1e-4, 1.0, 0)
    # the demo's U is the driver's 500 Hz zero-order hold plus the transport delay (~1 ms = 0.4°)
    assert abs(a["phase_lag_deg"] - ref["phase_lag_deg"]) < 1.5
    assert abs(a["lambda_pp"] - ref["lambda_pp"]) < 0.02 * ref["lambda_pp"]
    assert summary["real_time"]["states_received"] == len(rows)
