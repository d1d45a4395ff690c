"""Dynamic stability analysis: metrics, shooting/Floquet, sweep, statics, CLI schema, Dask."""
import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.linalg import expm

from dea_twin.analysis import metrics
from dea_twin.analysis.dmap import MAP_KEYS, make_cases, run_dask, run_local
from dea_twin.analysis.shooting import (VERDICT_NOT_CONVERGED, VERDICT_STABLE, VERDICT_UNSTABLE,
                                        FlowError, shoot)
from dea_twin.analysis.statics import static_curve, voltage_at_stretch
from dea_twin.analysis.sweep import (METRIC_KEYS, analyse_frequency, sine_waveform,
                                     steps_per_period)
from dea_twin.cli import main
from dea_twin.integrate import FixedStepDP5
from dea_twin.model import initial_state, relaxed_equilibrium
from dea_twin.reference import reference_waveform


# --- metrics on synthetic signals --------------------------------------------------
def _theta(n, phase0=0.0):
    return 2 * np.pi * np.arange(n) / n + phase0


@pytest.mark.parametrize("lag", [0.0, 7.5, 45.0, 135.0, 179.0, -30.0, 200.0])
def test_phase_lag_of_pure_sines(lag):
    th = _theta(256, 0.3)
    u = 2000 + 2000 * np.sin(th)
    lam = 3.1 + 0.2 * np.sin(th - math.radians(lag))
    expect = metrics.wrap_deg(lag)
    assert -180 < expect <= 180
    assert metrics.phase_lag_deg(u, lam) == pytest.approx(expect, abs=1e-9)


def test_wrap_deg_interval():
    assert metrics.wrap_deg(180.0) == 180.0
    assert metrics.wrap_deg(-180.0) == 180.0
    assert metrics.wrap_deg(540.0) == 180.0
    assert metrics.wrap_deg(-190.0) == pytest.approx(170.0)


def test_ellipse_area_width_and_amplitude():
    A, b, c, phi, off = 1500.0, 0.07, 3.2, math.radians(35.0), 2500.0
    th = _theta(400)          # samples on both crossings of U = offset (θ = 0, π)
    u = off + A * np.sin(th)
    lam = c + b * np.sin(th - phi)
    assert metrics.loop_area(u, lam) == pytest.approx(math.pi * A * b * math.sin(phi), rel=1e-12)
    assert metrics.loop_width_at(u, lam, off) == pytest.approx(2 * b * math.sin(phi), rel=1e-12)
    assert metrics.peak_to_peak(lam) == pytest.approx(2 * b, rel=1e-12)
    # crossings between samples: linear interpolation, second-order accurate
    th2 = _theta(2000, 0.00123)
    w = metrics.loop_width_at(off + A * np.sin(th2), c + b * np.sin(th2 - phi), off)
    assert w == pytest.approx(2 * b * math.sin(phi), rel=1e-5)
    # extrema between samples are found by Fourier interpolation
    assert metrics.peak_to_peak(np.sin(_theta(16, 0.1))) == pytest.approx(2.0, abs=1e-3)


def test_area_with_harmonics_is_exact():
    th = _theta(64)
    u = np.cos(th) + 0.3 * np.cos(2 * th)
    lam = np.sin(th) + 0.1 * np.sin(2 * th)
    # ∮ λ dU = ∫ λ U'(θ) dθ = -π(1 + 2·0.3·0.1)
    assert metrics.loop_area(u, lam) == pytest.approx(math.pi * (1 + 0.06), rel=1e-12)


def test_metric_errors():
    with pytest.raises(ValueError, match="`u`"):
        metrics.loop_area([1.0, 2.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="same length"):
        metrics.phase_lag_deg(np.ones(8), np.ones(9))
    with pytest.raises(ValueError, match="fundamental"):
        metrics.phase_lag_deg(np.ones(8), np.sin(_theta(8)))
    with pytest.raises(ValueError, match="cross"):
        metrics.loop_width_at(np.sin(_theta(8)), np.ones(8), 5.0)
    with pytest.raises(ValueError, match="finite"):
        metrics.peak_to_peak([0.0, 1.0, math.nan, 2.0])


# --- shooting and Floquet multipliers on a linear test system ----------------------
def _linear_map(A, b, omega):
    """Exact period map of x' = A x + b sin(ωt) via the augmented autonomous system."""
    n = A.shape[0]
    T = 2 * math.pi / omega
    aug = np.zeros((n + 2, n + 2))
    aug[:n, :n] = A
    aug[:n, n] = b                     # forcing = z1 = sin(ωt)
    aug[n, n + 1] = omega
    aug[n + 1, n] = -omega
    E = expm(aug * T)
    z0 = np.array([0.0, 1.0])

    def flow(x):
        return E[:n, :n] @ x + E[:n, n:] @ z0

    return flow, E[:n, :n], T


@pytest.mark.parametrize("eigs, verdict", [((-0.5, -3.0 + 8.0j, -3.0 - 8.0j), VERDICT_STABLE),
                                           ((0.4, -1.0, -20.0), VERDICT_UNSTABLE)])
def test_floquet_multipliers_of_linear_system(eigs, verdict):
    # A with the given eigenvalues (real block form), not symmetric
    re, cx = eigs[0], eigs[1]
    if isinstance(cx, complex):
        D = np.array([[re, 0, 0], [0, cx.real, cx.imag], [0, -cx.imag, cx.real]])
    else:
        D = np.diag(eigs)
    S = np.array([[1.0, 0.3, -0.2], [0.1, 1.0, 0.5], [-0.4, 0.2, 1.0]])
    A = S @ D @ np.linalg.inv(S)
    flow, E, T = _linear_map(A, np.array([1.0, -2.0, 0.5]), omega=2 * math.pi * 0.7)
    orbit = shoot(flow, np.zeros(3), tol=1e-12)
    expect = np.exp(np.array(eigs, dtype=complex) * T)
    got = orbit.multipliers
    assert orbit.converged and orbit.verdict == verdict
    # central differences of a linear map: exact up to rounding, ~1e-11 of the largest |μ|
    assert sorted(abs(got)) == pytest.approx(sorted(abs(expect)), rel=1e-7, abs=1e-9)
    for mu in expect:
        assert np.min(np.abs(got - mu)) < 1e-9 + 1e-7 * abs(mu)
    x_star = np.linalg.solve(np.eye(3) - E, flow(np.zeros(3)))
    assert np.max(np.abs(orbit.y0 - x_star)) < 1e-10
    assert np.max(np.abs(flow(orbit.y0) - orbit.y0)) < 1e-11


def test_shoot_reports_not_converged():
    def failing(x):
        raise FlowError("Gent lock")
    orbit = shoot(failing, np.zeros(2))
    assert orbit.verdict == VERDICT_NOT_CONVERGED and "Gent lock" in orbit.message
    flow, _, _ = _linear_map(np.diag([-0.1, -0.2]), np.array([1.0, 1.0]), 1.0)
    orbit = shoot(flow, np.full(2, 100.0), max_iter=0, tol=1e-12)
    assert not orbit.converged and orbit.verdict == VERDICT_NOT_CONVERGED


# --- the model: shooting against brute force, metrics against scipy ----------------
def test_shooting_equals_long_brute_force_run_at_0p1_hz(vhb):
    p, f, dt_max = vhb.params, 0.1, 2e-4
    res = analyse_frequency(p, f, dt_max_s=dt_max, keep_traces=False)
    row = res.row
    assert row["verdict"] == VERDICT_STABLE and row["residual"] < 1e-10
    mu = row["floquet_abs"][0]
    assert 0.85 < mu < 0.93
    n_T = row["steps_per_period"]
    n_cycles = 250                      # mu**250 ~ 1e-12
    brute = FixedStepDP5(p, row["dt_s"])
    out = brute.advance_waveform(sine_waveform(f, 2000.0, 2000.0), n_cycles * n_T, stride=n_T)
    section = out.samples_y
    assert np.max(np.abs(section[-1] - res.orbit_y[0])) < 1e-9
    # the measured settle point is where the brute-force section enters the tolerance
    w = np.array([1.0, 1 / (2 * math.pi * f), 1.0, 1.0, 1.0])
    d = np.concatenate([[np.max(w * np.abs(initial_state(p) - section[-1]))],
                        np.max(w * np.abs(section - section[-1]), axis=1)])
    n = row["settle_cycles"]
    assert not row["settle_extrapolated"]
    assert d[n] <= res.settle_tol < d[n - 1]
    assert row["settle_time_s"] == pytest.approx(n / f)


@pytest.mark.parametrize("preset", ["vhb", "seed"])
def test_sweep_metrics_agree_with_scipy_reference(preset, request):
    rp = request.getfixturevalue(preset)
    f = 10.0
    res = analyse_frequency(rp.params, f, dt_max_s=rp.recommended_dt_s, keep_traces=False,
                            settle_budget_steps=0)
    t = np.append(res.orbit_t_s, 1.0 / f)
    ref = reference_waveform(rp.params, sine_waveform(f, 2000.0, 2000.0), t, y0=res.orbit_y[0])
    # the orbit is periodic under the reference solver too
    assert np.max(np.abs(ref[-1] - ref[0])[[0, 2, 3, 4]]) < 1e-8
    ref = ref[:-1]
    u = res.orbit_u_V
    assert np.max(np.abs(ref[:, 0] - res.orbit_y[:, 0])) < 1e-9
    r = res.row
    assert metrics.peak_to_peak(ref[:, 0]) == pytest.approx(r["amplitude_pp"], rel=1e-7)
    assert metrics.phase_lag_deg(u, ref[:, 0]) == pytest.approx(r["phase_lag_deg"], abs=1e-6)
    assert metrics.loop_area(u, ref[:, 0]) == pytest.approx(r["loop_area_V"], rel=1e-7)
    assert metrics.loop_width_at(u, ref[:, 0], 2000.0) == pytest.approx(r["loop_width_mid"], rel=1e-6)
    assert ref[:, 0].mean() == pytest.approx(r["mean_lambda"], rel=1e-10)
    # budget 0: only the first cycles from rest were run, so the settle time is extrapolated
    assert r["settle_extrapolated"] and r["settle_cycles"] > 2


def test_extrapolated_settle_time_is_close_to_measured(seed):
    kw = dict(dt_max_s=seed.recommended_dt_s, keep_traces=False)
    full = analyse_frequency(seed.params, 10.0, **kw).row
    short = analyse_frequency(seed.params, 10.0, settle_budget_steps=1_000_000, **kw).row
    assert not full["settle_extrapolated"] and short["settle_extrapolated"]
    assert short["settle_cycles"] == pytest.approx(full["settle_cycles"], rel=0.15)


def test_steps_per_period_and_errors(vhb):
    assert steps_per_period(0.01, 1e-5) == 10_000_000
    assert steps_per_period(10.0, 1e-4) == 2000       # a whole multiple of the samples
    assert steps_per_period(0.3, 1e-4) % 2000 == 0
    assert (1 / 0.3) / steps_per_period(0.3, 1e-4) <= 1e-4
    with pytest.raises(ValueError, match="frequency"):
        steps_per_period(0.0, 1e-4)
    with pytest.raises(ValueError, match="stability bound"):
        analyse_frequency(vhb.params, 0.01, dt_max_s=1e-3)   # dt = 1e-3 s > ~2.1e-4 s


# --- statics -------------------------------------------------------------------------
def test_statics_against_root_solve(vhb):
    p = vhb.params
    for u, lam_spec in ((2000.0, 3.095), (3000.0, 3.238), (4000.0, 3.510)):
        lam = relaxed_equilibrium(u, p)
        assert lam == pytest.approx(lam_spec, abs=1e-3)
        assert voltage_at_stretch(lam, p) == pytest.approx(u, rel=1e-9)
    c = static_curve(p, stretch=3.3)
    assert c.limit_stretch is None                        # monotonic for this preset
    assert c.lock_stretch == pytest.approx(7.336, abs=1e-3)
    assert relaxed_equilibrium(c.query_voltage_V, p) == pytest.approx(3.3, rel=1e-10)
    assert voltage_at_stretch(p.lambda0, p) == pytest.approx(0.0, abs=1e-3)
    with pytest.raises(ValueError, match="`stretch`"):
        static_curve(p, stretch=8.0)


def test_statics_limit_point(vhb):
    q = vhb.params.replace(J_alpha=400.0)
    c = static_curve(q)
    assert c.limit_stretch is not None
    h = 1e-4
    u_l = c.limit_voltage_V
    assert voltage_at_stretch(c.limit_stretch - h, q) < u_l > voltage_at_stretch(c.limit_stretch + h, q)
    # below the limit voltage the branch through λ0 stays below the limit stretch; above, it jumps
    assert relaxed_equilibrium(0.999 * u_l, q) < c.limit_stretch
    assert relaxed_equilibrium(1.001 * u_l, q) > c.limit_stretch + 1.0


# --- CLI: schema and errors ------------------------------------------------------------
def test_sweep_cli_json_csv_schema(tmp_path, capsys):
    out = tmp_path / "sw"
    rc = main(["sweep", "--preset", "seed-paper-trends", "--freqs", "10", "--workers", "1",
               "--out", str(out), "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["preset"] == "seed-paper-trends"
    (row,) = doc["results"]
    assert tuple(row) == METRIC_KEYS
    assert row["freq_hz"] == 10.0 and row["verdict"] == VERDICT_STABLE
    assert len(row["floquet_abs"]) == 5 and all(0 <= m < 1 for m in row["floquet_abs"])
    with open(out / "sweep.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == METRIC_KEYS and len(rows) == 1
    assert float(rows[0]["amplitude_pp"]) == row["amplitude_pp"]
    assert [float(x) for x in rows[0]["floquet_abs"].split(";")] == row["floquet_abs"]
    assert json.loads((out / "sweep.json").read_text())["results"] == doc["results"]
    assert (out / "sweep_summary.png").stat().st_size > 1000
    assert (out / "response_10Hz.png").stat().st_size > 1000
    from rerun.chunk import RrdReader
    ents = {c.entity_path for c in RrdReader(str(out / "sweep.rrd")).stream().to_chunks()}
    assert {"/sweep/10Hz/from_rest/stretch", "/sweep/10Hz/phase_portrait",
            "/sweep/10Hz/hysteresis", "/sweep/summary/amplitude_pp"} <= ents


@pytest.mark.parametrize("argv, needle", [
    (["sweep", "--freqs", "0.1,abc"], "--freqs"),
    (["sweep", "--freqs", "-1"], "positive"),
    (["sweep", "--preset", "nope"], "nope"),
    (["statics", "--stretch", "99"], "`stretch`"),
    (["map", "--amplitudes", "x"], "--amplitudes"),
])
def test_cli_bad_input(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"dea-twin {argv[0]}: error:") and needle in err
    assert "Traceback" not in err


def test_statics_cli(tmp_path, capsys):
    assert main(["statics", "--stretch", "3.51", "--json", "--out", str(tmp_path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["limit_stretch"] is None and info["query_voltage_V"] == pytest.approx(4000, rel=1e-3)
    assert (tmp_path / "statics.png").exists() and (tmp_path / "statics.csv").exists()


# --- Dask --------------------------------------------------------------------------------
def test_dask_local_cluster_equals_local_path(seed):
    from dask.distributed import Client, LocalCluster
    cases = make_cases([10.0], [500.0, 1000.0])
    opts = {"settle_budget_steps": 100_000}
    kw = dict(offset_V=2000.0, dt_max_s=seed.recommended_dt_s, options=opts)
    local = run_local(seed.params, cases, **kw)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        remote = run_dask(seed.params, cases, client=client, **kw)
    assert remote == local
    assert [r["amplitude_V"] for r in local] == [500.0, 1000.0]
    assert set(MAP_KEYS) == set(local[0])
    assert local[0]["amplitude_pp"] < local[1]["amplitude_pp"]


def test_analysis_imports_no_ros_and_nothing_heavy():
    code = ("import sys, dea_twin.analysis, dea_twin.analysis.commands, dea_twin.analysis.dmap, "
            "dea_twin.analysis.plots, dea_twin.analysis.report; "
            "bad = [m for m in ('rclpy', 'matplotlib', 'dask', 'rerun') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
