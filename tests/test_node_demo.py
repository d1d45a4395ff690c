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
from dea_twin.integrate import FixedStepDP5  # noqa: E402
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
    # every output is named relative to the folder summary.json is in, and is there
    assert summary["outputs"] == {"states": "states.csv", "applied_inputs": "applied_inputs.csv",
                                  "summary": "summary.json", "bag": "run.mcap",
                                  "rerun": "run.rrd"}, summary["outputs"]
    assert all((out / f).is_file() for f in summary["outputs"].values())
    with open(out / "states.csv") as fh:
        rows = list(csv.DictReader(fh))
    steps = np.array([int(r["step"]) for r in rows])
    assert len(rows) > 1000
    assert np.all(np.diff(steps) > 0) and np.all(steps % 20 == 0)
    assert all(int(r["stamp_ns"]) == summary["epoch_ns"] + int(r["step"]) * 100_000 for r in rows)
    a = summary["analysis"]
    assert a["periods"] == 2
    # the offline twin on the inputs the demo applied (applied_inputs.csv), at the states'
    # steps, analysed the same way: the same figures (the trajectories are bit-identical)
    with open(out / "applied_inputs.csv") as fh:
        applied = [(int(r["step"]), float(r["U"]), r["cause"]) for r in csv.DictReader(fh)]
    assert applied[0] == (0, 0.0, "start")
    u = np.zeros(int(steps.max()) + 1)     # u[k]: the voltage held from step k on
    for k, v, _ in applied:
        u[k:] = v
    twin = FixedStepDP5(resolve("vhb4910").params, 1e-4)
    res = twin.advance_held(u[:-1], stride=20)
    lam = dict(zip(res.sample_steps.tolist(), res.samples_y[:, 0]))
    lam_rows = np.array([float(r["lambda"]) for r in rows])
    assert (np.array([lam[k] for k in steps]).view(np.uint64) == lam_rows.view(np.uint64)).all()
    first = next(k for k, _, c in applied if c == "command")
    end = first + int(round(3.2 / 1e-4))
    own = phase_and_amplitude(steps, u[steps], lam_rows, 1e-4, 1.0, first, end)
    assert own["periods"] == a["periods"]
    assert abs(a["phase_lag_deg"] - own["phase_lag_deg"]) < 1e-6
    assert abs(a["lambda_pp"] - own["lambda_pp"]) < 1e-12
    # and against the ideal waveform offline: the demo's U is the driver's 500 Hz hold, sent
    # on a shared machine (its samples late by up to milliseconds under load), so only close
    tr = simulate(resolve("vhb4910").params, parse_waveform(SPEC), 3.0, 1e-4, 0.002)
    ref = phase_and_amplitude(np.round(tr.t_s / 1e-4).astype(int), tr.u_V, tr.y[:, 0], 1e-4, 1.0, 0)
    why = (a, ref, p.stdout[-2000:])
    assert abs(a["phase_lag_deg"] - ref["phase_lag_deg"]) < 10.0, why
    assert abs(a["lambda_pp"] - ref["lambda_pp"]) < 0.1 * ref["lambda_pp"], why
    assert summary["real_time"]["states_received"] == len(rows)


def test_phase_and_amplitude_is_exact_on_whole_periods_and_unmoved_by_lost_samples():
    """A best-effort state topic loses samples in bursts on a loaded machine; the fit must
    not pick up the mean through the gaps (a plain Fourier sum gave −134° for 7°)."""
    k = np.arange(0, 40_000, 20)
    t = k * 1e-4
    u = 2000 + 2000 * np.sin(2 * np.pi * t)
    lam = 3.1 + 0.08 * np.sin(2 * np.pi * t - 0.3)
    full = phase_and_amplitude(k, u, lam, 1e-4, 1.0, 0)
    assert full["periods"] == 2 and full["window_s"] == [1.0, 3.0]
    assert abs(full["phase_lag_deg"] - np.degrees(0.3)) < 1e-9
    assert abs(full["u_fundamental_V"] - 2000) < 1e-9 and abs(full["lambda_fundamental"] - 0.08) < 1e-12
    rng = np.random.default_rng(3)
    keep = np.ones(k.size, bool)
    for start in rng.integers(0, k.size - 30, 60):   # 60 bursts of up to 29 lost states
        keep[start:start + rng.integers(1, 30)] = False
    gappy = phase_and_amplitude(k[keep], u[keep], lam[keep], 1e-4, 1.0, 0, 40_000)
    assert keep.sum() < 0.8 * k.size
    assert abs(gappy["phase_lag_deg"] - np.degrees(0.3)) < 1e-9
    assert abs(gappy["lambda_fundamental"] - 0.08) < 1e-12


def test_an_interrupted_demo_says_so_and_still_writes_its_files(tmp_path):
    import signal
    out = tmp_path / "stopped"
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain()),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "dea_twin", "demo", "--duration", "60",
                          "--waveform", SPEC, "--out", str(out)], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = []   # up to the line that says the run has started ('' if the demo ended)
        while not (seen and ("writing to" in seen[-1] or seen[-1] == "")):
            seen.append(p.stdout.readline())   # (a cold numba cache first says it compiles)
        assert "writing to" in seen[-1], seen
        p.send_signal(signal.SIGINT)
        rest, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err[-3000:]
    assert "Traceback" not in err
    said = [ln for ln in rest.splitlines() if "interrupted after" in ln]
    assert len(said) == 1 and said[0].startswith("dea-twin demo: interrupted after "), rest
    assert "of 60 s" in said[0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and (out / "states.csv").is_file()
