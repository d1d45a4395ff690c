"""`dea-twin plan`: smoothed targets, the inversion against the twin, infeasible and bad targets."""
import json
import subprocess
import sys

import numpy as np
import pytest

from dea_twin.cli import main
from dea_twin.control.plan import RigLimits, check_plan, invert, make_plan
from dea_twin.control.reference import (LeadIn, SetpointTransition, parse_target,
                                        smoothstep5, smoothstep7)
from dea_twin.signals import parse_waveform
from dea_twin.simulate import simulate

SINE = "sine:offset=3.1,amplitude=0.05,freq=1"


def _fd(ref, t, h=1e-6):
    """Central differences of λ and λ' (the test's check of the analytic derivatives)."""
    lp, dp, _ = ref.eval(t + h)
    lm, dm, _ = ref.eval(t - h)
    return (lp - lm) / (2 * h), (dp - dm) / (2 * h)


@pytest.mark.parametrize("spec", [SINE, "chirp:offset=3.1,amplitude=0.05,f0=0.5,f1=3,t1=2",
                                  "step:level=3.2,at=1,base=3.05",
                                  "square:offset=3.1,amplitude=0.05,freq=2,duty=0.3",
                                  "triangle:offset=3.1,amplitude=0.05,freq=3"])
def test_reference_derivatives_are_those_of_the_reference(spec):
    ref, _ = parse_target(spec, transition_s=0.1, t0_s=0.0, t1_s=3.0)
    ref = LeadIn(ref, 3.0, 0.5)
    t = np.linspace(0.013, 2.9, 997)
    lam, dl, ddl = ref.eval(t)
    fd1, fd2 = _fd(ref, t)
    scale = max(1.0, np.abs(ddl).max())
    assert np.abs(fd1 - dl).max() < 1e-6 * max(1.0, np.abs(dl).max())
    assert np.abs(fd2 - ddl).max() < 1e-5 * scale
    # C²: no jumps in λ, λ', λ'' anywhere (fine grid, increments bounded by the next derivative)
    tf = np.linspace(0.0, 3.0, 300_001)
    l, d, dd = ref.eval(tf)
    h = tf[1] - tf[0]
    assert np.abs(np.diff(l)).max() <= 1.01 * np.abs(d).max() * h + 1e-15
    assert np.abs(np.diff(d)).max() <= 1.01 * np.abs(dd).max() * h + 1e-15
    assert np.abs(np.diff(dd)).max() < 0.01 * scale


def test_a_step_becomes_the_minimum_jerk_transition_centred_on_its_edge():
    ref, _ = parse_target("step:level=3.2,at=1,base=3", transition_s=0.2, t0_s=0, t1_s=2)
    x = np.linspace(0, 1, 101)
    lam, dl, ddl = ref.eval(0.9 + 0.2 * x)
    s, s1, s2 = smoothstep5(x)
    np.testing.assert_allclose(lam, 3.0 + 0.2 * s, rtol=0, atol=1e-14)
    np.testing.assert_allclose(dl, 0.2 * s1 / 0.2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ddl, 0.2 * s2 / 0.04, rtol=0, atol=1e-10)
    assert ref.value(0.5) == 3.0 and ref.value(1.5) == pytest.approx(3.2, abs=1e-15)


def test_lead_in_starts_at_rest_and_setpoint_transition_is_c2_at_both_ends():
    s, s1, s2 = smoothstep7(np.array([0.0, 1.0]))
    assert s.tolist() == [0.0, 1.0] and s1.tolist() == [0.0, 0.0] and s2.tolist() == [0.0, 0.0]
    ref, _ = parse_target(SINE)
    li = LeadIn(ref, 3.0, 0.5)
    lam, dl, ddl = li.eval(np.array([0.0, 0.5, 0.7]))
    assert (lam[0], dl[0], ddl[0]) == (3.0, 0.0, 0.0)
    np.testing.assert_array_equal(np.array(li.eval(np.array([0.7]))),
                                  np.array(ref.eval(np.array([0.7]))))
    tr = SetpointTransition(1.0, 3.1, 0.2, -1.5, 3.2, 0.1)
    l0, d0, dd0 = tr.eval(np.array([1.0, 1.1, 1.5]))
    assert (l0[0], d0[0], dd0[0]) == (3.1, 0.2, -1.5)
    assert l0[1] == pytest.approx(3.2, abs=1e-15) and abs(d0[1]) < 1e-12 and abs(dd0[1]) < 1e-9
    assert l0[2] == 3.2 and d0[2] == 0.0 and dd0[2] == 0.0


def _u2_by_hand(p, lam, dlam, ddlam, xi):
    """Eq. (1) solved for U², written out from the model specification (not the kernel)."""
    H, L = p.thickness_m, p.side_length_m
    m = 2 * p.density_kg_m3 * L ** 2 / 3
    Ia = 2 * lam ** 2 + lam ** -4 - 3
    force = m * ddlam + p.eta_alpha_Ns_m / H * dlam
    force += 2 * p.mu_alpha_Pa * (lam - lam ** -5) / (1 - Ia / p.J_alpha)
    for mu, x in zip(p.mu_beta_Pa, xi):
        Ib = 2 * lam ** 2 * x ** -2 + lam ** -4 * x ** 4 - 3
        force += 2 * mu * (lam * x ** -2 - lam ** -5 * x ** 4) / (1 - Ib / p.J_beta)
    force -= 2 * p.sigma_Pa
    return force / (p.electrostatic_factor * p.permittivity_F_m / H ** 2 * lam ** 3)


def test_inversion_is_eq1_solved_for_u2(vhb):
    p = vhb.params
    ref = LeadIn(parse_target(SINE)[0], p.lambda0, 0.5)
    t = 1e-4 * np.arange(20001)
    lam, dl, ddl, xi, u2, dmin = invert(p, ref, t)
    for j in (0, 3000, 7000, 12345, 20000):
        want = _u2_by_hand(p, lam[j], dl[j], ddl[j], xi[j])
        assert u2[j] == pytest.approx(want, rel=1e-11, abs=1e-3)
    # the ξ along λ* against scipy, from the flow rule as written in the specification
    from scipy.integrate import solve_ivp

    def flow(tt, x):
        lm = ref.value(tt)
        out = []
        for mu, eta, xx in zip(p.mu_beta_Pa, p.eta_beta_Ns_m, x):
            Ib = 2 * lm ** 2 * xx ** -2 + lm ** -4 * xx ** 4 - 3
            out.append(2 * p.thickness_m * mu / eta * (lm ** 2 * xx ** -3 - lm ** -4 * xx ** 3)
                       / (1 - Ib / p.J_beta))
        return out
    sol = solve_ivp(flow, (0, 2.0), list(p.xi0), method="DOP853", rtol=1e-12, atol=1e-14,
                    t_eval=[1.0, 2.0])
    np.testing.assert_allclose(xi[[10000, 20000]], sol.y.T, rtol=0, atol=1e-11)


def _twin_rms(rp, plan_file, duration, from_s=1.0):
    """RMS of λ − λ* of `simulate` under the plan file (as a user feeds it), from `from_s`."""
    wave = parse_waveform(f"csv:path={plan_file}")
    traj = simulate(rp.params, wave, duration, rp.recommended_dt_s, 1e-3)
    return traj


@pytest.mark.parametrize("preset,spec", [("vhb4910", SINE),
                                         ("seed-paper-trends", "sine:offset=3.15,amplitude=0.05,freq=1")])
def test_plan_fed_back_to_the_twin_tracks_the_target(tmp_path, preset, spec):
    from dea_twin.config import resolve
    rp = resolve(preset)
    out = tmp_path / "plan.csv"
    detail = tmp_path / "detail.csv"
    assert main(["plan", "--preset", preset, "--target", spec, "--duration", "4", "--out", str(out),
                 "--detail", str(detail)]) == 0
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert open(out).readline() == "t,U\n" and rows.shape == (4001, 2)
    wave = parse_waveform(f"csv:path={out}")   # what simulate and drive read
    np.testing.assert_array_equal(wave.table_t_s, rows[:, 0])
    traj = simulate(rp.params, wave, 4.0, rp.recommended_dt_s, 1e-3)
    target, _ = parse_target(spec)
    t = traj.t_s
    err = traj.y[:, 0] - target.eval(t)[0]
    rms = float(np.sqrt(np.mean(err[t >= 1.0] ** 2)))
    assert rms <= 1e-6          # the bound
    assert rms <= 2e-8          # measured: 5.6e-10 (vhb4910), 1.6e-11 (seed-paper-trends)
    d = np.genfromtxt(detail, delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert set(d["status"]) == {"feasible"}
    np.testing.assert_allclose(d["lambda_twin"], traj.y[:, 0], rtol=0, atol=1e-15)


def test_rows_holding_u_itself_are_second_order_and_the_plan_removes_it(vhb):
    """The limit of the table: linear interpolation of U between rows (h²), not the twin."""
    p = vhb.params
    plan = make_plan(p, SINE, 3.0)
    c = check_plan(plan, p, 1e-4, from_s=1.0)
    # the same rows without the mean correction: U(t_j) itself
    raw = make_plan(p, SINE, 3.0)
    raw.u_V = np.sqrt(np.clip(raw.u2_V2, 0, None))
    c_raw = check_plan(raw, p, 1e-4, from_s=1.0)
    every_step = make_plan(p, SINE, 3.0, row_period_s=1e-4)
    every_step.u_V = np.sqrt(np.clip(every_step.u2_V2, 0, None))
    c_step = check_plan(every_step, p, 1e-4, from_s=1.0)
    assert 5e-8 < c_raw["rms_error"] < 5e-7                 # ~1.3e-7 at 1 ms
    assert c_step["rms_error"] < c_raw["rms_error"] / 50    # h² : 10× denser, ~100× smaller
    assert c["rms_error"] < c_raw["rms_error"] / 50


def test_infeasible_target_is_reported_with_what_the_twin_achieves(tmp_path, capsys):
    """On seed-paper-trends the 1 Hz ±0.05 sine retracts faster than the membrane can at 0 V."""
    out = tmp_path / "plan.csv"
    rc = main(["plan", "--preset", "seed-paper-trends", "--target", SINE, "--duration", "3",
               "--out", str(out), "--json"])
    assert rc == 1
    cap = capsys.readouterr()
    assert "not feasible" in cap.err and len(cap.err.strip().splitlines()) == 1
    s = json.loads(cap.out)
    bad = [iv for iv in s["intervals"] if iv["status"] == "infeasible"]
    assert len(bad) >= 2 and all(iv["u_needed_min_V"] < 0 for iv in bad)
    assert not s["feasible"] and s["check"]["max_error_all"] > 1e-3
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    for iv in bad:   # the plan holds 0 V there ...
        m = (rows[:, 0] > iv["t0_s"] + 1e-3) & (rows[:, 0] < iv["t1_s"] - 1e-3)
        assert np.all(rows[m, 1] == 0.0)
    # ... and even at 0 V the twin stays above the target: the deviation is real, not the plan's
    from dea_twin.config import resolve
    rp = resolve("seed-paper-trends")
    plan = make_plan(rp.params, SINE, 3.0)
    check_plan(plan, rp.params, 1e-5)
    for iv in plan.intervals:
        m = (plan.t_s > iv.t0_s + 5e-3) & (plan.t_s < iv.t1_s)
        if iv.status == "infeasible":
            assert np.all(plan.twin_lam[m] > plan.lam[m]) and iv.max_deviation > 1e-4
        elif iv.t1_s < 1.59:   # feasible and before the first infeasible interval: exact
            assert iv.max_deviation < 1e-7


def test_voltage_limit_and_breakdown_hook(vhb):
    p = vhb.params
    plan = make_plan(p, "step:level=3.2,at=1,base=3", 2.0, limits=RigLimits(u_max_V=3000.0))
    st = [iv.status for iv in plan.intervals]
    assert st == ["feasible", "voltage_limited"] and plan.u_V.max() == 3000.0
    margin = RigLimits(breakdown_margin=lambda lam, u: u / 2500.0)
    plan = make_plan(p, "step:level=3.2,at=1,base=3", 2.0, limits=margin)
    assert "beyond_breakdown" in [iv.status for iv in plan.intervals]


def test_csv_target_with_t_lambda_rows(tmp_path, vhb):
    f = tmp_path / "target.csv"
    f.write_text("t,lambda\n0,3.0\n1,3.0\n2,3.1\n4,3.1\n")
    plan = make_plan(vhb.params, f"csv:path={f}", 4.0)
    assert plan.feasible and plan.transition_s == 0.1
    c = check_plan(plan, vhb.params, 1e-4, from_s=0.0)
    assert c["max_error_all"] < 1e-7
    # the smoothed corners: the target itself away from them, blended within T/2 of them
    assert plan.lam[plan.t_s == 1.5][0] == pytest.approx(3.05, abs=1e-12)
    assert plan.lam[plan.t_s == 3.0][0] == pytest.approx(3.1, abs=1e-12)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "dea_twin", "plan", *args], capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize("args,needle", [
    (["--target", "sine:offset=3.1", "--duration", "1"], "needs `amplitude`"),
    (["--target", "sine:offset=0,amplitude=0.05,freq=1", "--duration", "1"], "positive"),
    (["--target", "constant:value=8", "--duration", "1"], "Gent lock"),
    (["--target", "csv:path=/nonexistent/t.csv", "--duration", "1"], "cannot read"),
    (["--target", SINE, "--duration", "1.0005"], "whole number"),
    (["--target", SINE, "--duration", "0.003", "--row-period", "0.00015"], "whole multiple"),
    (["--target", "sine:offset=3.1,amplitude=0.05,freq=-1", "--duration", "1"], "positive"),
])
def test_bad_targets_are_one_line_errors(tmp_path, args, needle):
    r = _cli(*args, "--out", str(tmp_path / "p.csv"))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dea-twin plan: error: ") and needle in lines[0]
    assert "Traceback" not in r.stderr
