"""The uniaxial form of the KV-GM law: reductions, limits, and an independent integration."""
import math

import numpy as np
import pytest

from dea_twin.calibration import tensile as T
from dea_twin.cli import main
from dea_twin.config import load_preset
from dea_twin.kernel import rhs5
from dea_twin.model import pack, stresses

LAWS = sorted(T.LAWS)


@pytest.fixture(scope="module")
def wang():
    """vhb4910 with Wang et al.'s relaxation times used as small-strain times of the film."""
    p = load_preset("vhb4910").params
    return p.replace(tau_beta_s=list(T.twin_tau_s((0.6074, 6.56, 61.25), p.lambda0)),
                     eta_alpha_Ns_m=5.0)


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("lam, xi", [(3.0, (3.0, 3.0, 3.0)), (3.4, (3.1, 2.7, 3.6)),
                                     (1.2, (1.0, 1.5, 0.9))])
def test_equibiaxial_reduction_is_the_membrane_model(wang, law, lam, xi):
    """In equi-biaxial kinematics the 3-D law gives eq. (1)'s terms and eq. (2) exactly."""
    stretches = np.array([lam, lam, lam ** -2])
    viscous = np.array([[x, x, x ** -2] for x in xi])
    rate = 0.37
    out = T.principal_response(wang, stretches, viscous, [rate, rate, -2 * rate * lam ** -3],
                               law=law)
    y = np.array([lam, rate, *xi])
    P = pack(wang)
    # the membrane's balance holds 2× the nominal stress (two in-plane directions)
    branch = stresses(y, 0.0, P)[1:]
    np.testing.assert_allclose(2.0 * out["beta"][:, 0], branch, rtol=1e-13)
    d_a = 1.0 - (2 * lam ** 2 + lam ** -4 - 3.0) / wang.J_alpha
    np.testing.assert_allclose(2.0 * out["alpha"][0],
                               2 * wang.mu_alpha_Pa * (lam - lam ** -5) / d_a, rtol=1e-13)
    np.testing.assert_allclose(2.0 * out["kv"][0], wang.eta_alpha_Ns_m / wang.thickness_m * rate,
                               rtol=1e-13)
    # flow rule: the kernel's dξ_i/dt (eq. (2) with its factor 2Hμ/η)
    f = rhs5(lam, rate, xi[0], xi[1], xi[2], 0.0, P)
    np.testing.assert_allclose(out["xi_rate"][:, 0], f[2:5], rtol=1e-12)
    # the viscous flow stays equi-biaxial and isochoric
    np.testing.assert_allclose(out["xi_rate"][:, 2],
                               -2 * np.array(xi) ** -3 * out["xi_rate"][:, 0], rtol=1e-12)
    assert np.all(out["beta"][:, 2] == 0.0)


@pytest.mark.parametrize("law", LAWS)
def test_equibiaxial_linearisation_gives_the_spec_relaxation_time(wang, law):
    """Linearised at λ = ξ = s, eq. (2) relaxes with τ = η s²/(12 H μ)."""
    s, eps = 3.0, 1e-7
    for i in range(3):
        xi = np.full((3, 3), 1.0)
        xi[:, :] = [s, s, s ** -2]
        lam_v = np.array([s, s, s ** -2])
        hi, lo = xi.copy(), xi.copy()
        hi[i] = [s * (1 + eps), s * (1 + eps), (s * (1 + eps)) ** -2]
        lo[i] = [s * (1 - eps), s * (1 - eps), (s * (1 - eps)) ** -2]
        d = (T.principal_response(wang, lam_v, hi, law=law)["xi_rate"][i, 0]
             - T.principal_response(wang, lam_v, lo, law=law)["xi_rate"][i, 0]) / (2 * s * eps)
        tau = wang.eta_beta_Ns_m[i] * s * s / (12 * wang.thickness_m * wang.mu_beta_Pa[i])
        assert math.isclose(-1.0 / d, tau, rel_tol=1e-6)
        assert math.isclose(tau, wang.tau_beta_s[i], rel_tol=1e-12)


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("lam, xi", [(2.5, (1.3, 2.0, 2.9)), (1.0, (1.0, 1.0, 1.0)),
                                     (1.7, (0.95, 1.7, 2.2))])
def test_uniaxial_kernel_is_the_3d_law_in_uniaxial_kinematics(wang, law, lam, xi):
    stretches = np.array([lam, lam ** -0.5, lam ** -0.5])
    viscous = np.array([[x, x ** -0.5, x ** -0.5] for x in xi])
    rate = 0.05
    out = T.principal_response(wang, stretches, viscous,
                               [rate, -0.5 * rate * lam ** -1.5, -0.5 * rate * lam ** -1.5],
                               law=law)
    # both lateral faces are free
    assert np.allclose(out["beta"][:, 1], 0.0, atol=1e-9)
    assert abs(out["alpha"][1]) < 1e-9 and abs(out["kv"][1]) < 1e-12
    Q = T.pack_uniaxial(wang, law)
    s, _ = T._stress(lam, rate, xi[0], xi[1], xi[2], Q)
    total = out["alpha"][0] + out["kv"][0] + out["beta"][:, 0].sum()
    assert math.isclose(s, total, rel_tol=1e-12, abs_tol=1e-9)
    rates = np.zeros(3)
    T._state_rates(lam, xi[0], xi[1], xi[2], Q, rates)
    np.testing.assert_allclose(rates, out["xi_rate"][:, 0], rtol=1e-12, atol=1e-15)
    # lateral viscous stretches follow ξ^-1/2
    np.testing.assert_allclose(out["xi_rate"][:, 1], -0.5 * np.array(xi) ** -1.5 * rates,
                               rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize("law", LAWS)
def test_small_strain_limit_is_linear_viscoelasticity(wang, law):
    """A slow small-strain ramp: σ(t) = ε̇ ∫0^t E(s) ds with E = 3μ_α + Σ 3μ_i e^{−t/τ_i}."""
    rate = 1e-5
    t = np.linspace(0.0, 10.0, 201)
    lam = 1.0 + rate * t
    res = T.simulate_tensile(wang, t, lam, law=law, accuracy=0.1)
    taus = T.small_strain_tau_s(wang)
    assert np.allclose(taus, (0.6074, 6.56, 61.25), rtol=1e-12)
    lin = rate * (3 * wang.mu_alpha_Pa * t + sum(3 * mu * tau * (1 - np.exp(-t / tau))
                                                 for mu, tau in zip(wang.mu_beta_Pa, taus)))
    lin += wang.eta_alpha_Ns_m / (4 * wang.thickness_m) * rate  # Kelvin–Voigt dashpot, 3η_v ε̇
    # nonlinear corrections are O(strain) = 1e-4
    np.testing.assert_allclose(res.stress_Pa[1:], lin[1:], rtol=3e-4)
    # and the relaxation modulus helper is the same E(t)
    E = T.relaxation_modulus(wang, t)
    assert math.isclose(E[0], 3 * (wang.mu_alpha_Pa + sum(wang.mu_beta_Pa)), rel_tol=1e-14)


def test_relaxation_ends_on_the_equilibrium_curve(wang):
    t, lam = T.parse_history("relax:to=2.5,rate=1,hold=3000,dt=10")
    res = T.simulate_tensile(wang.replace(eta_alpha_Ns_m=0.0), t, lam)
    eq = T.equilibrium_stress(wang, 2.5)
    # the slowest branch relaxes with 61 s × 2.5^(1/2) ≈ 97 s at this stretch (film law):
    # e^(-3000/97) ≈ 4e-14 of its initial stress is left
    assert math.isclose(res.stress_Pa[-1], eq, rel_tol=1e-10)
    assert res.stress_Pa[np.argmax(t >= 1.5)] > 1.5 * eq
    np.testing.assert_allclose(res.xi[-1], 2.5, rtol=1e-9)


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("spec", ["cycle:max=3,rate=0.05,dt=0.5", "relax:to=4,rate=0.5,hold=60,dt=0.25"])
def test_agrees_with_an_independent_solve_ivp_integration(wang, law, spec):
    t, lam = T.parse_history(spec)
    ref = T.reference_tensile(wang, t, lam, law=law)
    fine = T.simulate_tensile(wang, t, lam, law=law, accuracy=0.1)
    assert np.max(np.abs(fine.stress_Pa - ref.stress_Pa)) < 1e-4       # Pa, on peaks of ~1e5
    np.testing.assert_allclose(fine.xi, ref.xi, rtol=1e-9)
    default = T.simulate_tensile(wang, t, lam, law=law)
    assert np.max(np.abs(default.stress_Pa - ref.stress_Pa)) < 1.0
    # a frozen grid reproduces the adaptive run bit for bit
    again = T.simulate_tensile(wang, t, lam, law=law, nsub=default.nsub)
    assert np.array_equal(again.stress_Pa, default.stress_Pa)


def test_laws_agree_at_small_strain_and_differ_at_large(wang):
    t, lam = T.parse_history("cycle:max=1.001,rate=0.0001,dt=0.5")
    a = T.simulate_tensile(wang, t, lam, law="film").stress_Pa
    b = T.simulate_tensile(wang, t, lam, law="isotropic").stress_Pa
    assert np.max(np.abs(a - b)) < 1e-3 * np.max(np.abs(a))
    t, lam = T.parse_history("cycle:max=3,rate=0.05,dt=0.5")
    a = T.simulate_tensile(wang, t, lam, law="film").stress_Pa
    b = T.simulate_tensile(wang, t, lam, law="isotropic").stress_Pa
    assert np.max(np.abs(a - b)) > 0.02 * np.max(np.abs(a))


def test_gent_lock_and_bad_histories_are_refused(wang):
    with pytest.raises(T.TensileError, match="Gent lock"):
        T.simulate_tensile(wang, [0.0, 1.0], [1.0, 11.0])
    with pytest.raises(T.TensileError, match="increase strictly"):
        T.simulate_tensile(wang, [0.0, 1.0, 1.0], [1.0, 1.1, 1.2])
    for spec, msg in [("square:max=2", "unknown history"), ("cycle:max=2", "needs `rate`"),
                      ("cycle:max=0.5,rate=1", "must exceed"), ("relax:to=2,rate=x,hold=1", "number")]:
        with pytest.raises(T.TensileError, match=msg):
            T.parse_history(spec)
    t, lam = T.parse_history("cycle:max=2,rate=0.1,cycles=2,dt=0.3")
    assert lam.max() == 2.0 and t[-1] == 40.0 and np.count_nonzero(lam == 2.0) == 2


def test_tensile_command_writes_the_prediction(tmp_path, capsys):
    out = tmp_path / "pred.csv"
    assert main(["tensile", "--history", "cycle:max=2,rate=0.05,dt=1", "--out", str(out)]) == 0
    rows = out.read_text().splitlines()
    assert rows[0] == "t_s,stretch,nominal_stress_kPa" and len(rows) == 42
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    p = load_preset("vhb4910").params
    ref = T.simulate_tensile(p, data[:, 0], data[:, 1]).stress_Pa / 1e3
    np.testing.assert_array_equal(data[:, 2], ref)
    # replaying a data file's history, with the RMS against its stress
    src = tmp_path / "meas.csv"
    src.write_text("time_s,stretch,stress_MPa\n" + "".join(
        f"{a!r},{b!r},{c / 1e3!r}\n" for a, b, c in data.tolist()))
    out2 = tmp_path / "pred2.csv"
    assert main(["tensile", "--data", str(src), "--out", str(out2)]) == 0
    err = capsys.readouterr().err
    rms = float(err.split("RMS vs meas.csv: ")[1].split()[0])
    assert rms < 1e-12
    assert np.array_equal(np.loadtxt(out2, delimiter=",", skiprows=1), data)


@pytest.mark.parametrize("args, msg", [
    (["--history", "cycle:max=2"], "needs `rate`"),
    ([], "exactly one of"),
    (["--data", "nope.csv"], "no such file"),
])
def test_tensile_command_errors_are_one_line(args, msg, capsys):
    assert main(["tensile"] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dea-twin tensile: error:") and msg in err[0]


def test_tensile_command_replays_a_history_without_stress(tmp_path, capsys):
    src = tmp_path / "h.csv"
    src.write_text("t_s,stretch\n0,1\n1,1.1\n2,1.2\n3,1.1\n")
    assert main(["tensile", "--data", str(src)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "t_s,stretch,nominal_stress_kPa" and len(lines) == 5
    assert main(["fit", f"{src}:kind=tensile", "--out", str(tmp_path / "o")]) == 2
    assert "no stress or force column" in capsys.readouterr().err
