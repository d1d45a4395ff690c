"""Calibration: data recognition, synthetic-truth fits, identifiability, outputs and errors."""
import json
from pathlib import Path

import numpy as np
import pytest

from dea_twin import kernel
from dea_twin.calibration import fit as F
from dea_twin.calibration import tensile as T
from dea_twin.calibration.data import DataError, DataOptions, parse_columns, read_dataset
from dea_twin.cli import main
from dea_twin.config import load_preset, resolve
from dea_twin.signals import parse_waveform
from dea_twin.simulate import simulate

BAGS = Path(__file__).resolve().parents[1] / "bags"
NOISE_PA = 200.0


@pytest.fixture(scope="module")
def base():
    return load_preset("vhb4910").params


@pytest.fixture(scope="module")
def truth(base):
    """A material unlike the preset: other moduli, locking, and relaxation times 9× longer."""
    return base.replace(tau_beta_s=list(T.twin_tau_s((0.6074, 6.56, 61.25), base.lambda0)),
                        J_alpha=60.0, J_beta=40.0, mu_alpha_Pa=12e3)


def tensile_csv(path, params, spec, seed, noise=NOISE_PA, header="t_s,stretch,nominal_stress_kPa",
                scale=1e3, law=T.DEFAULT_LAW):
    t, lam = T.parse_history(spec)
    s = T.simulate_tensile(params, t, lam, law=law).stress_Pa
    s = s + np.random.default_rng(seed).normal(0.0, noise, s.size)
    path.write_text(header + "\n" + "".join(f"{a!r},{b!r},{c / scale!r}\n"
                                            for a, b, c in zip(t.tolist(), lam.tolist(), s.tolist())))
    return str(path)


FIT_SPECS = ("cycle:max=3,rate=0.01,dt=2", "cycle:max=3.5,rate=0.05,dt=0.5",
             "relax:to=2.5,rate=0.5,hold=200,dt=1")


def test_synthetic_tensile_truth_is_recovered_within_the_reported_errors(tmp_path, base, truth):
    """Coverage over seeds: the truth lies within 2σ for most parameters; validation at noise."""
    inside = total = 0
    for seed in range(3):
        files = [tensile_csv(tmp_path / f"s{seed}_{i}.csv", truth, spec, 10 * seed + i)
                 for i, spec in enumerate(FIT_SPECS)]
        val = tensile_csv(tmp_path / f"s{seed}_val.csv", truth, "cycle:max=2.5,rate=0.02,dt=1",
                          10 * seed + 9)
        sets = [read_dataset(f) for f in files]
        prob = F.Problem(base, sets, F.make_free(F.default_free(sets), base, sets))
        res = F.fit(prob, n_starts=1)
        assert res.status == ["identified"] * 9
        assert 0.85 < res.residual_scale < 1.15
        z_true = prob.z_of(truth)
        dev = np.abs(res.z - z_true) / res.stderr_log
        inside += int(np.sum(dev <= 2.0))
        total += dev.size
        assert np.all(dev < 4.0), dict(zip(res.labels, dev))
        vd = read_dataset(val)
        pred = F.predict(res.problem, res.params, [vd])[0]
        rms = float(np.sqrt(np.mean((pred - vd.measured) ** 2)))
        assert 0.85 * NOISE_PA < rms < 1.15 * NOISE_PA
    # nominal coverage of ±2σ is 95 %; with 27 values allow a few misses
    assert inside >= 0.85 * total, (inside, total)


def test_fit_does_not_depend_on_the_start(tmp_path, base, truth):
    files = [tensile_csv(tmp_path / f"{i}.csv", truth, spec, 100 + i)
             for i, spec in enumerate(FIT_SPECS)]
    sets = [read_dataset(f) for f in files]
    prob = F.Problem(base, sets, F.make_free(F.default_free(sets), base, sets))
    res = F.fit(prob, n_starts=3, seed=4)
    costs = [s["cost"] for s in res.starts]
    assert max(costs) - min(costs) < 1e-6 * min(costs)
    # the branches come out ordered by relaxation time
    taus = [res.values[res.labels.index(f"tau_beta_s[{i}]")] for i in range(3)]
    assert taus == sorted(taus)


def test_a_test_shorter_than_the_slowest_relaxation_does_not_identify_it(tmp_path, base, truth):
    # under the film law the branches relax √2 times slower at λ = 2 than at small strain
    f = tensile_csv(tmp_path / "short.csv", truth, "relax:to=2,rate=1,hold=4,dt=0.05", 5,
                    law="film")
    sets = [read_dataset(f)]
    prob = F.Problem(base, sets, F.make_free(F.default_free(sets), base, sets), law="film")
    res = F.fit(prob, n_starts=1)
    st = dict(zip(res.labels, res.status))
    # τ_3 = 61 s (small strain; 87 s at λ = 2) cannot be seen in 5 s
    assert st["tau_beta_s[2]"] != "identified"
    assert res.directions, "a near-singular direction must be reported"
    from dea_twin.calibration.report import format_summary, report_dict
    rep = report_dict(res)
    assert "tau_beta_s[2]" in rep["not_identified"]
    text = format_summary(rep)
    assert "not determined by the data" in text


def synthetic_actuator(tmp_path, params, spec, duration, name, seed, noise=2e-4):
    wave = parse_waveform(spec)
    tr = simulate(params, wave, duration, 1e-4, 0.01)
    lam = tr.y[:, 0] + np.random.default_rng(seed).normal(0.0, noise, tr.t_s.size)
    path = tmp_path / name
    path.write_text("t_s,U_V,lambda\n" + "".join(f"{a!r},{b!r},{c!r}\n"
                                                 for a, b, c in zip(tr.t_s.tolist(), tr.u_V.tolist(), lam.tolist())))
    return str(path)


def test_synthetic_actuator_truth_is_recovered(tmp_path, base):
    truth = base.replace(electrostatic_factor=1.3, eta_alpha_Ns_m=2.0,
                         tau_beta_s=[1.2, 6.56, 61.25])
    f = synthetic_actuator(tmp_path, truth, "sine:offset=2000,amplitude=2000,freq=0.5", 4.0,
                           "act.csv", 1)
    v = synthetic_actuator(tmp_path, truth, "step:level=3000", 3.0, "val.csv", 2)
    sets = [read_dataset(f)]
    assert sets[0].kind == "actuator"
    free = F.make_free(["electrostatic_factor", "eta_alpha_Ns_m", "tau_beta_s[0]"], base, sets)
    res = F.fit(F.Problem(base, sets, free), n_starts=1)
    z_true = np.log([1.3, 2.0, 1.2])
    dev = np.abs(res.z - z_true) / res.stderr_log
    assert np.all(dev < 3.0), dict(zip(res.labels, dev))
    assert res.status == ["identified"] * 3
    vd = read_dataset(v)
    pred = F.predict(res.problem, res.params, [vd])[0]
    rms = float(np.sqrt(np.mean((pred - vd.measured) ** 2)))
    assert rms < 1.2 * 2e-4



def test_the_starts_surrogate_lands_on_the_samples_and_only_where_it_can(tmp_path, base):
    """k: the largest divisor (≤ 10) of the sample spacing in steps; none for tensile files,
    a bag's per-step voltages, or ``surrogate=1``."""
    def k_of(path, **kw):
        sets = [read_dataset(path)]
        free = F.make_free(["electrostatic_factor"], base, sets)
        return F.Problem(base, sets, free, **kw).surrogate_factor()

    f = synthetic_actuator(tmp_path, base, "step:level=3000", 0.2, "a.csv", 4)   # 100 steps
    assert k_of(f) == 10 and k_of(f, surrogate=4) == 4 and k_of(f, surrogate=1) == 1
    odd = tmp_path / "odd.csv"                         # samples 7 steps apart
    odd.write_text("t_s,U_V,lambda\n" + "".join(f"{i * 7e-4!r},1000.0,3.0\n" for i in range(50)))
    assert k_of(str(odd)) == 7
    assert k_of(str(BAGS / "step_3kv.mcap")) == 1
    tens = tensile_csv(tmp_path / "t.csv", base, FIT_SPECS[0], 1)
    assert k_of(tens) == 1


def test_the_surrogate_changes_where_a_start_goes_not_the_fit(tmp_path, base):
    """The surrogate (inertia and step × 10) follows the twin's stretch to a tenth of the
    noise (the most right after the 2 kV jump at t = 0), and a fit begun on it ends where the fit on the exact model alone ends, with
    fewer exact iterations."""
    truth = base.replace(electrostatic_factor=1.3, eta_alpha_Ns_m=2.0,
                         tau_beta_s=[1.2, 6.56, 61.25])
    f = synthetic_actuator(tmp_path, truth, "sine:offset=2000,amplitude=2000,freq=0.5", 4.0,
                           "act.csv", 1)
    sets = [read_dataset(f)]
    free = F.make_free(["electrostatic_factor", "eta_alpha_Ns_m", "tau_beta_s[0]"], base, sets)
    exact = F.Problem(base, sets, free, surrogate=1)
    warm = F.Problem(base, sets, free)
    assert warm.surrogate_factor() == 10
    surrogate = warm._surrogate()
    p_true = exact.params_at(exact.z_of(truth))
    lam = F.predict(exact, p_true, sets)[0]
    lam_s = F.predict(surrogate, surrogate.params_at(exact.z_of(truth)), sets)[0]
    assert surrogate.actuator_dt(surrogate.params_at(exact.z_of(truth))) == \
        10 * exact.actuator_dt(p_true)
    assert 0 < np.sqrt(np.mean((lam_s - lam) ** 2)) < 0.1 * 2e-4    # 1.5e-5
    a = F.fit(exact, n_starts=2, outlier_sigma=0)
    b = F.fit(warm, n_starts=2, outlier_sigma=0)
    assert all("surrogate_nfev" not in s for s in a.starts)
    assert all(s["surrogate_nfev"] > 0 for s in b.starts)
    assert sum(s["njev"] for s in b.starts) < sum(s["njev"] for s in a.starts)
    assert np.all(np.abs(b.z - a.z) < 1e-3 * a.stderr_log), (a.z, b.z, a.stderr_log)
    assert b.cost <= a.cost * (1 + 1e-9)


def test_a_trial_point_past_the_step_floor_is_outside_the_domain(tmp_path, base):
    """A trial point whose stable step is below 1/64 of the fit's step is refused with a
    StepSizeError, which the residuals take as the bounded cost of a point outside the
    model's domain (its grid would not fit in memory: 5e9 steps were asked for once)."""
    from dea_twin.integrate import StepSizeError
    f = synthetic_actuator(tmp_path, base, "step:level=3000", 0.2, "a.csv", 4)
    sets = [read_dataset(f)]
    prob = F.Problem(base, sets, F.make_free(["eta_alpha_Ns_m"], base, sets))
    assert prob.actuator_dt(base.replace(eta_alpha_Ns_m=20.0)) == 1e-4 / 16   # within reach
    stiff = base.replace(eta_alpha_Ns_m=500.0)
    with pytest.raises(StepSizeError, match="below 1/64 of the step"):
        prob.actuator_dt(stiff)
    r, grid = prob._evaluate(prob.z_of(stiff), None, None)
    assert grid is None and np.all(r == 1e6)

def test_actuator_data_alone_cannot_separate_moduli_from_the_electrostatic_factor(tmp_path, base):
    """Scaling every modulus, dashpot and e together leaves the membrane's motion unchanged
    (up to the tiny inertia): the report must name that combination, not print digits."""
    f = synthetic_actuator(tmp_path, base, "step:level=3000", 2.0, "a.csv", 3)
    sets = [read_dataset(f)]
    free = F.make_free(["mu_alpha_Pa", "mu_beta_Pa", "tau_beta_s", "eta_alpha_Ns_m",
                        "electrostatic_factor"], base, sets)
    prob = F.Problem(base, sets, free)
    z = prob.z_of(base)
    cov, se, scale, status, dirs = F.uncertainty(prob, z, prob.jacobian(z), prob.residuals(z))
    assert 0.8 < scale < 1.2
    assert status[prob.labels.index("electrostatic_factor")] == "not identified"
    assert any({"electrostatic_factor", "mu_alpha_Pa"} <= set(d["components"]) for d in dirs)


def test_twin_bag_is_read_and_fitted(base):
    from dea_twin.bag.replay import load_run
    ds = read_dataset(str(BAGS / "step_3kv.mcap"))
    # every recorded state is a sample
    n_states = len(load_run(BAGS / "step_3kv.mcap").state_y)
    assert ds.kind == "actuator" and ds.n == n_states > 1500 and ds.held[0] == "steps"
    assert ds.drive[0] == 0.0 and ds.drive.max() == 3000.0
    free = F.make_free(["electrostatic_factor"], base.replace(electrostatic_factor=0.7), [ds])
    res = F.fit(F.Problem(base.replace(electrostatic_factor=0.7), [ds], free), n_starts=1,
                outlier_sigma=0)
    # the node recorded the vhb4910 preset (e = 1) with sub-stepping after the jump; the
    # fit uses plain steps, so agreement is to the kernel's accuracy, not bitwise
    assert abs(res.values[0] - 1.0) < 1e-4


def test_outliers_are_reported_and_dropped(tmp_path, base, truth):
    t, lam = T.parse_history("cycle:max=3,rate=0.03,dt=1")
    s = T.simulate_tensile(truth, t, lam).stress_Pa
    s = s + np.random.default_rng(7).normal(0, NOISE_PA, s.size)
    s[50] += 40 * NOISE_PA
    p = tmp_path / "spike.csv"
    p.write_text("t_s,stretch,nominal_stress_Pa\n" + "".join(
        f"{a!r},{b!r},{c!r}\n" for a, b, c in zip(t.tolist(), lam.tolist(), s.tolist())))
    sets = [read_dataset(str(p))]
    free = F.make_free(["mu_alpha_Pa", "mu_beta_Pa"], truth, sets)
    res = F.fit(F.Problem(truth.replace(mu_alpha_Pa=20e3), sets, free), n_starts=1)
    assert res.outliers[0]["dropped"] == 1 and "t = 50 s" in res.outliers[0]["note"]
    assert res.problem.datasets[0].used.sum() == t.size - 1
    assert res.residuals.size == t.size - 1


def test_bootstrap_is_the_same_in_process_and_on_dask(tmp_path, base, truth):
    f = tensile_csv(tmp_path / "b.csv", truth, "cycle:max=3,rate=0.03,dt=1", 11)
    sets = [read_dataset(f)]
    free = F.make_free(["mu_alpha_Pa", "mu_beta_Pa[2]"], truth, sets)
    res = F.fit(F.Problem(truth, sets, free), n_starts=1)
    sync = F.bootstrap(res, 3, scheduler="sync")
    assert sync["mode"] == "residual-blocks" and sync["replicates"] == 3
    assert all(0 < v < 0.1 for v in sync["stderr_log"].values())
    from dask.distributed import Client, LocalCluster
    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cl, Client(cl) as c:
        dk = F.bootstrap(res, 3, client=c)
    assert dk["stderr_log"] == sync["stderr_log"]


# --- data recognition ---------------------------------------------------------------------------
def test_units_force_displacement_and_column_maps(tmp_path):
    rows = [(0.0, 1.0, 0.0), (1.0, 1.5, 20.0), (2.0, 2.0, 35.0), (3.0, 1.5, 25.0)]
    def write(name, header, conv):
        p = tmp_path / name
        p.write_text(header + "\n" + "".join(",".join(repr(v) for v in conv(r)) + "\n"
                                               for r in rows))
        return str(p)
    kpa = read_dataset(write("a.csv", "t_s,stretch,nominal_stress_kPa", lambda r: r))
    mpa = read_dataset(write("b.csv", "time (s),lambda,stress [MPa]",
                             lambda r: (r[0], r[1], r[2] / 1e3)))
    ms = read_dataset(write("c.csv", "t_ms,strain_pct,stress_Pa",
                            lambda r: (r[0] * 1e3, (r[1] - 1) * 100, r[2] * 1e3)))
    np.testing.assert_allclose(mpa.measured, kpa.measured, rtol=1e-15)
    np.testing.assert_allclose(ms.measured, kpa.measured, rtol=1e-15)
    np.testing.assert_allclose(ms.t_s, kpa.t_s, rtol=1e-15)
    np.testing.assert_allclose(ms.drive, kpa.drive, rtol=1e-15)
    assert (kpa.unit, mpa.unit, ms.unit) == ("kPa", "MPa", "Pa")
    # force in N over 2 mm² (20 kPa = 0.04 N), displacement in mm over a 10 mm gauge
    opts = DataOptions(area_mm2=2.0, gauge_length_mm=10.0)
    fd = read_dataset(write("d.csv", "t_s,displacement_mm,force_N",
                            lambda r: (r[0], (r[1] - 1) * 10.0, r[2] * 1e3 * 2e-6)), opts)
    np.testing.assert_allclose(fd.measured, kpa.measured, rtol=1e-12)
    np.testing.assert_allclose(fd.drive, kpa.drive, rtol=1e-12)
    mapped = read_dataset(write("e.csv", "Zeit,Dehnung,Spannung", lambda r: r),
                          DataOptions(columns=parse_columns(
                              "t_s=Zeit,stretch=Dehnung,nominal_stress_kPa=Spannung")))
    np.testing.assert_array_equal(mapped.measured, kpa.measured)
    act = read_dataset(write("f.csv", "t,U_kV,lambda", lambda r: (r[0], r[2] / 10, r[1] + 2)))
    assert act.kind == "actuator" and act.drive[2] == 3500.0


def test_nan_rows_are_dropped_and_reported(tmp_path):
    p = tmp_path / "n.csv"
    p.write_text("t_s,stretch,nominal_stress_kPa\n0,1,0\n1,1.1,nan\n2,1.2,3\n3,,4\n4,1.4,x\n"
                 "5,1.5,6\n")
    ds = read_dataset(str(p))
    assert ds.n == 3 and ds.t_s.tolist() == [0.0, 2.0, 5.0]
    assert ds.notes == ["dropped 3 row(s) with a missing or non-numeric value (line 3, 5, 6)"]


BAD = {
    "wrong_columns.csv": ("a,b,c\n1,2,3\n2,3,4\n3,4,5\n", "cannot tell the kind"),
    "nonmonotonic.csv": ("t_s,stretch,nominal_stress_kPa\n0,1,0\n2,1.1,1\n1,1.2,2\n3,1.3,3\n",
                         "time must increase"),
    "empty.csv": ("", "is empty"),
    "header_only.csv": ("t_s,stretch,nominal_stress_kPa\n", "no data rows"),
    "no_unit.csv": ("t_s,stretch,stress\n0,1,0\n1,1.1,1\n2,1.2,2\n", "has no unit"),
    "force_no_area.csv": ("t_s,stretch,force_N\n0,1,0\n1,1.1,1\n2,1.2,2\n", "--area-mm2"),
    "no_time.csv": ("stretch,nominal_stress_kPa\n1,0\n1.1,1\n1.2,2\n", "no time column"),
    "both.csv": ("t_s,U_V,lambda,stress_kPa\n0,0,3,1\n1,1,3,1\n2,2,3,1\n", "either"),
    "missing.csv": (None, "no such file"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_get_one_clear_error_line(tmp_path, name, capsys):
    text, msg = BAD[name]
    p = tmp_path / name
    if text is not None:
        p.write_text(text)
    with pytest.raises(DataError, match=msg):
        read_dataset(str(p))
    assert main(["fit", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dea-twin fit: error: ") and msg in err[0], err


@pytest.mark.parametrize("args, msg", [
    (["--free", "thickness_m"], "cannot be fitted"),
    (["--free", "mu_beta_Pa[5]"], "take an index"),
    (["--free", "mu_alpha_Pa", "--fixed", "mu_alpha_Pa"], "no parameter is left free"),
    (["--columns", "speed=v"], "not a known column"),
])
def test_bad_options_get_one_clear_error_line(tmp_path, base, args, msg, capsys):
    f = tensile_csv(tmp_path / "ok.csv", base, "cycle:max=2,rate=0.1,dt=1", 0)
    assert main(["fit", f, "--out", str(tmp_path / "o")] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dea-twin fit: error: ") and msg in err[0], err


# --- the command and its outputs ---------------------------------------------------------------
def test_fit_command_outputs_round_trip_into_simulate_and_the_node_loader(tmp_path, base, truth,
                                                                           capsys):
    files = [tensile_csv(tmp_path / f"{i}.csv", truth, spec, 20 + i)
             for i, spec in enumerate(FIT_SPECS[:2])]
    val = tensile_csv(tmp_path / "v.csv", truth, "cycle:max=2.5,rate=0.02,dt=1", 29)
    out = tmp_path / "out"
    rc = main(["fit", *files, "--starts", "1",
               "--validate", val, "--out", str(out)])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "fit: 2 file(s)" in stdout and "validate" in stdout
    rep = json.loads((out / "report.json").read_text())
    for key in ("values", "stderr", "correlation", "files", "iterations", "wall_s", "status",
                "near_singular_directions", "derived", "residual_scale"):
        assert key in rep
    roles = [(f["file"], f["role"]) for f in rep["files"]]
    assert roles == [("0.csv", "fit"), ("1.csv", "fit"), ("v.csv", "validate")]
    assert all(0.8 * NOISE_PA / 1e3 < f["rms"] < 1.2 * NOISE_PA / 1e3 for f in rep["files"])
    n = len(rep["free"])
    assert np.allclose(np.diag(rep["correlation"]["matrix"]), 1.0) and n == 9
    for png in ("fit_files.png", "residuals.png", "correlations.png"):
        assert (out / png).stat().st_size > 10_000
    fitted = out / "fitted.toml"
    for preset in (None, "vhb4910"):     # --params alone, and the node's preset + params_file
        rp = resolve(preset, fitted)
        assert rp.params.to_mapping() == rep["params"]
    for k, v in rep["values"].items():
        name, _, idx = k.partition("[")
        got = getattr(rp.params, name)
        assert (got if not idx else got[int(idx[0])]) == v
    tr = simulate(rp.params, parse_waveform("step:level=2000"), 0.01, rp.recommended_dt_s, 0.001)
    assert tr.failure is None and tr.y[-1, 0] > base.lambda0
    assert main(["simulate", "--params", str(fitted), "--duration", "0.01",
                 "--waveform", "step:level=2000", "--out", str(tmp_path / "s.csv")]) == 0


def test_any_bag_with_voltage_and_stretch_topics(base):
    opts = DataOptions(voltage_topic="/dea_demo/voltage_cmd", stretch_topic="/dea_demo/state")
    from dea_twin.bag.replay import load_run
    ds = read_dataset(str(BAGS / "step_3kv.mcap"), opts)
    n_states = len(load_run(BAGS / "step_3kv.mcap").state_y)
    assert ds.kind == "actuator" and ds.held[0] == "zoh" and ds.n == n_states > 1500
    assert ds.drive[0] == 0.0 and ds.drive[-1] == 3000.0
    p0 = base.replace(electrostatic_factor=0.7)
    free = F.make_free(["electrostatic_factor"], p0, [ds])
    res = F.fit(F.Problem(p0, [ds], free), n_starts=1, outlier_sigma=0)
    # commands are held from their log time, not from the step the node applied them at
    assert abs(res.values[0] - 1.0) < 0.02
    with pytest.raises(DataError, match="no topic '/nope'"):
        read_dataset(str(BAGS / "step_3kv.mcap"),
                     DataOptions(voltage_topic="/nope", stretch_topic="/dea_demo/state"))


# --- one file at a time, and the output set -----------------------------------------------------
SAMPLES = Path(__file__).resolve().parent / "data" / "calibration"
REPORT_KEYS = ("values", "stderr", "stderr_log", "interval_2sigma", "status", "not_identified",
               "near_singular_directions", "correlation", "files", "residual_scale", "cost",
               "n_points", "n_free", "starts", "iterations", "wall_s", "outliers", "derived",
               "params", "base", "law", "recommended_dt_s")
ALL_OUTPUTS = {"fitted.toml", "report.json", "fit_files.png", "residuals.png", "correlations.png",
               "overview.png"}


@pytest.mark.parametrize("name", sorted(p.name for p in SAMPLES.glob("*.csv")))
def test_a_one_file_fit_of_every_sample_file_finishes_with_a_complete_report(tmp_path, name,
                                                                            capsys):
    """One file rarely determines every parameter (a relaxation test cannot see the Gent lock,
    one cycle cannot see J_beta): the fit must say which, and still write everything."""
    out = tmp_path / "out"
    assert main(["fit", str(SAMPLES / name), "--starts", "1", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err and "fit: 1 file(s)" in cap.out
    assert ALL_OUTPUTS <= {p.name for p in out.iterdir()}
    assert not [p for p in out.iterdir() if p.name.startswith(".")]     # no temporary left
    rep = json.loads((out / "report.json").read_text())
    assert set(REPORT_KEYS) <= set(rep)
    rows = {ln.split()[0]: ln for ln in cap.out.splitlines() if ln.startswith("  ")}
    for label, status in rep["status"].items():
        lo, hi = rep["interval_2sigma"][label]
        assert rows[label].endswith(status)
        if status == "identified":
            assert 0 < lo < rep["values"][label] < hi
        else:
            assert label in rep["not_identified"] and "—" in rows[label]
    assert resolve(None, out / "fitted.toml").params.to_mapping() == rep["params"]


def test_a_fit_that_fails_while_writing_leaves_the_previous_set_untouched(tmp_path, monkeypatch,
                                                                          capsys):
    src = str(SAMPLES / "cycle_rate0p05.csv")
    out = tmp_path / "out"
    assert main(["fit", src, "--starts", "1", "--no-plots", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"fitted.toml", "report.json", "fitted_film.toml",
                           "fitted_isotropic.toml"}
    from dea_twin.calibration import report

    def broken(out_dir, *a, **k):
        (Path(out_dir) / "fit_files.png").write_bytes(b"half a figure")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(report, "write_plots", broken)
    capsys.readouterr()
    assert main(["fit", src, "--starts", "1", "--seed", "3", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.split("\n") if "error" in ln]     # (after the \r-updated bar)
    assert "Traceback" not in err and len(lines) == 1
    assert lines[0].startswith("dea-twin fit: error: cannot write into `--out`")
    assert "No space left on device" in lines[0] and "nothing was written" in lines[0]
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize("law", sorted(T.LAWS))
def test_law_auto_fits_both_laws_and_keeps_the_one_that_predicts_held_out_files(tmp_path, truth,
                                                                               law, capsys):
    """Data made with one law: `--law auto` must pick that law by the held-out RMS, write both
    fitted sets, and record the law for `tensile` (which then reproduces the fit)."""
    files = [tensile_csv(tmp_path / f"{i}.csv", truth, spec, 40 + i, law=law)
             for i, spec in enumerate(("cycle:max=3,rate=0.01,dt=2", "relax:to=2.5,rate=0.5,hold=150,dt=1"))]
    val = tensile_csv(tmp_path / "v.csv", truth, "cycle:max=3.5,rate=0.05,dt=0.5", 49, law=law)
    out = tmp_path / "out"
    assert main(["fit", *files, "--validate", val, "--starts", "1", "--no-plots",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    rep = json.loads((out / "report.json").read_text())
    comp = rep["law_comparison"]
    assert comp["chosen"] == law == rep["law"] and comp["chosen_by"].startswith("held-out RMS")
    other = next(k for k in T.LAWS if k != law)
    assert (comp["candidates"][law]["validation_score"]
            < comp["candidates"][other]["validation_score"])
    assert f"dashpot law: {law}, chosen by held-out RMS" in text
    for name in (law, other):
        rp = resolve(None, out / f"fitted_{name}.toml")
        assert rp.tensile_law == name
    rp = resolve(None, out / "fitted.toml")
    assert rp.tensile_law == law and rp.params.to_mapping() == rep["params"]
    # `tensile --params fitted.toml` runs on the fitted set with its law, and says so
    assert main(["tensile", "--params", str(out / "fitted.toml"), "--data", val,
                 "--out", str(tmp_path / "pred.csv")]) == 0
    err = capsys.readouterr().err
    assert f"[{out / 'fitted.toml'} (on vhb4910), {law} law]" in err
    pred = np.loadtxt(tmp_path / "pred.csv", delimiter=",", skiprows=1)[:, 2]
    meas = read_dataset(val).measured / 1e3
    rms = float(np.sqrt(np.mean((pred - meas) ** 2)))
    assert rms == pytest.approx(rep["files"][-1]["rms"], rel=1e-9)
    assert f"RMS vs v.csv: {rms:.4g} kPa" in err
    # one named law fits once and writes no per-law files
    out2 = tmp_path / "out2"
    assert main(["fit", *files, "--law", other, "--starts", "1", "--no-plots",
                 "--out", str(out2)]) == 0
    rep2 = json.loads((out2 / "report.json").read_text())
    assert rep2["law"] == other and rep2["law_comparison"]["chosen_by"] == "given (--law)"
    assert {p.name for p in out2.iterdir()} == {"fitted.toml", "report.json"}


def test_simulate_names_the_parameter_file_it_runs_on(tmp_path, capsys):
    f = tmp_path / "mine.toml"
    f.write_text('base = "vhb4910"\n[params]\neta_alpha_Ns_m = 2.0\n')
    assert main(["simulate", "--params", str(f), "--duration", "0.01",
                 "--out", str(tmp_path / "s.csv")]) == 0
    assert f"[{f} (on vhb4910)]" in capsys.readouterr().err
    assert main(["simulate", "--duration", "0.01", "--out", str(tmp_path / "s.csv")]) == 0
    assert "[vhb4910]" in capsys.readouterr().err


def test_actuator_jacobian_is_the_same_on_one_thread_and_on_several(tmp_path, base):
    """Forward differences (jac="fd"): the Jacobian's columns run on threads, the same
    computations, so the same bits; and the residuals the solver just had at the centre are
    reused, not recomputed. (Sensitivities: tests/test_sensitivity.py.)"""
    f = synthetic_actuator(tmp_path, base, "step:level=3000", 1.0, "a.csv", 4)
    sets = [read_dataset(f)]
    free = F.make_free(["electrostatic_factor", "eta_alpha_Ns_m", "tau_beta_s[0]"], base, sets)
    one, four = (F.Problem(base, sets, free, threads=n, jac="fd") for n in (1, 4))
    z = one.z_of(base) + 0.1
    r1, r4 = one.residuals(z), four.residuals(z)
    J1, J4 = one.jacobian(z), four.jacobian(z)
    assert np.array_equal(r1, r4) and np.array_equal(J1, J4)
    assert one.n_runs == four.n_runs == 1 + len(free)     # the centre once, one run per column
    fresh = F.Problem(base, sets, free, threads=1, jac="fd")
    assert np.array_equal(fresh.jacobian(z), J1) and fresh.n_runs == 1 + len(free)


# every kernel reported as uncached (faked: the cache index decides, and a real cold compile
# takes minutes), then the fit as the CLI runs it
_FIT_COLD = """
import sys
import dea_twin.jitcache as j
j.uncached = lambda ds: [d.py_func.__qualname__ for d in ds if getattr(d, "py_func", None)]
from dea_twin.cli import main
sys.exit(main(["fit", sys.argv[1], "--free", "electrostatic_factor", "--starts", "1",
               "--out", sys.argv[2]]))
"""


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_an_actuator_fit_says_it_compiles_its_kernels_before_it_starts(tmp_path, base):
    import subprocess
    import sys
    f = synthetic_actuator(tmp_path, base, "step:level=3000", 0.5, "a.csv", 6)
    r = subprocess.run([sys.executable, "-c", _FIT_COLD, f, str(tmp_path / "cal")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = [t.split("\r")[-1] for t in r.stderr.splitlines()]
    i = next(k for k, t in enumerate(lines) if "compiling the numba kernels" in t)
    # one free parameter: forward differences (jac="auto"), so the twin's kernel alone
    assert lines[i].startswith("dea-twin fit: compiling the numba kernels (run), once: ~20 s"), lines
    assert lines[i + 1].startswith("dea-twin fit: compiled in "), lines
    assert (tmp_path / "cal" / "fitted.toml").exists()


@pytest.mark.skipif(not kernel.NUMBA, reason="numba is not in use")
def test_a_fit_with_sensitivities_names_their_kernel_in_its_compile_notice(monkeypatch, base):
    import dea_twin.jitcache as J
    from dea_twin.calibration.commands import _warm_actuator_kernels
    monkeypatch.setattr(J, "uncached", lambda ds: [d.py_func.__qualname__ for d in ds
                                                   if getattr(d, "py_func", None)])
    lines = []
    _warm_actuator_kernels("dea-twin fit", base, True,
                           print_fn=lambda text, flush=False: lines.append(text))
    assert lines[0].startswith("dea-twin fit: compiling the numba kernels (run, run_held), "
                               "once: ~38 s") and lines[1].startswith("dea-twin fit: compiled in ")
