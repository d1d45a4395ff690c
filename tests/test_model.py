"""The model: derived values, equilibria, Jacobian and parameter validation."""
import math

import numpy as np
import pytest

from dea_twin.model import (ParameterError, Params, gent_denominators, initial_state, jacobian,
                            lock_stretch, relaxed_equilibrium, rhs, static_residual, stresses)


def test_dead_load_and_derived_dashpots(vhb, seed):
    p = vhb.params
    assert p.sigma_Pa == pytest.approx(53724.455, rel=1e-7)
    assert p.eta_beta_Ns_m == pytest.approx((21.105, 232.05, 884.45), rel=1e-4)
    assert seed.params.eta_beta_Ns_m == pytest.approx((1.05526, 11.6025, 44.2225), rel=1e-5)
    assert p.mass_factor_kg_m == pytest.approx(2 * 960 * 0.01 ** 2 / 3)
    assert lock_stretch(p.J_alpha) == pytest.approx(7.336, abs=1e-3)


def test_rest_state_is_equilibrium(vhb):
    f = rhs(0.0, initial_state(vhb.params), 0.0, vhb.params)
    assert np.max(np.abs(f)) < 1e-9


def test_rhs_matches_the_equations_written_out(vhb):
    # an independent transcription of the balance of forces and the flow rule
    p = vhb.params
    y = np.array([3.21, -0.7, 3.05, 3.12, 2.98])
    U = 3100.0
    lam, v, *xi = y
    H = p.thickness_m
    m = 2 * p.density_kg_m3 * p.side_length_m ** 2 / 3
    gent_a = 2 * p.mu_alpha_Pa * (lam - lam ** -5) / (1 - (2 * lam ** 2 + lam ** -4 - 3) / p.J_alpha)
    branch = 0.0
    rates = []
    for mu, eta, x in zip(p.mu_beta_Pa, p.eta_beta_Ns_m, xi):
        d = 1 - (2 * lam ** 2 * x ** -2 + lam ** -4 * x ** 4 - 3) / p.J_beta
        branch += 2 * mu * (lam * x ** -2 - lam ** -5 * x ** 4) / d
        rates.append(2 * H * mu / eta * (lam ** 2 * x ** -3 - lam ** -4 * x ** 3) / d)
    acc = (p.permittivity_F_m * (U / H) ** 2 * lam ** 3 - p.eta_alpha_Ns_m / H * v - gent_a
           - branch + 2 * p.sigma_Pa) / m
    expected = np.array([v, acc, *rates])
    np.testing.assert_allclose(rhs(0.0, y, U, p), expected, rtol=1e-12, atol=1e-9)


def test_jacobian_eigenvalues_at_rest(vhb, seed):
    ev = np.sort(np.linalg.eigvals(jacobian(initial_state(vhb.params), 0.0, vhb.params)).real)
    np.testing.assert_allclose(ev, [-15489, -136.7, -1.235, -0.0990, -0.0125], rtol=2e-3)
    ev = np.sort(np.linalg.eigvals(jacobian(initial_state(seed.params), 0.0, seed.params)).real)
    np.testing.assert_allclose(ev, [-156236, -37.7, -10.1, -1.76, -0.247], rtol=3e-3)


def test_jacobian_matches_finite_differences(vhb):
    p = vhb.params
    y = np.array([3.3, 1.5, 3.1, 3.2, 3.05])
    U = 3500.0
    J = jacobian(y, U, p)
    for j in range(5):
        h = 1e-6 * max(1.0, abs(y[j]))
        yp, ym = y.copy(), y.copy()
        yp[j] += h
        ym[j] -= h
        col = (rhs(0, yp, U, p) - rhs(0, ym, U, p)) / (2 * h)
        np.testing.assert_allclose(J[:, j], col, rtol=1e-6, atol=1e-6 * np.abs(J).max())


def test_relaxed_equilibria(vhb):
    for u, lam in [(2000, 3.095), (3000, 3.238), (4000, 3.510)]:
        got = relaxed_equilibrium(u, vhb.params)
        assert got == pytest.approx(lam, abs=1e-3)
        assert abs(static_residual(got, u, vhb.params)) < 1e-6
    assert relaxed_equilibrium(0.0, vhb.params) == pytest.approx(3.0, abs=1e-12)


def test_relaxed_equilibrium_continuation_costs_log_u(vhb, monkeypatch):
    # the root is continued from 0 V; a fixed 50 V step cost u / 50 solves (1e7 V ran for
    # minutes), the adaptive one a few hundred residuals at any voltage, on the same branch
    import warnings

    import dea_twin.model as M
    calls = [0]
    real = M.static_residual

    def counted(lam, u, params):
        calls[0] += 1
        return real(lam, u, params)

    monkeypatch.setattr(M, "static_residual", counted)
    p = vhb.params
    for u in (1e5, 1e7, 1e9):
        calls[0] = 0
        lam = relaxed_equilibrium(u, p)
        assert calls[0] < 5000, (u, calls[0])
        assert lam == pytest.approx(_first_root_right_of(3.0, u, p), rel=1e-12)
        assert 7.33 < lam < lock_stretch(p.J_alpha)
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no overflow on the way: U² itself overflows here
        for u in (1e12, 1e200, -1e300):
            calls[0] = 0
            assert math.isnan(relaxed_equilibrium(u, p))   # pressed against the lock
            assert calls[0] < 5000, (u, calls[0])
    # past a snap-through (a limit point) a coarse step is retried finer: same roots as the
    # direct scan. The residual grows with U² at every stretch, so the branch through the
    # rest state is, at any U, the first root right of it.
    q = p.replace(J_alpha=400.0)
    lam0 = relaxed_equilibrium(0.0, q)
    for u in (1000.0, 3000.0, 3600.0, 4500.0, 9000.0, 2e4):
        assert relaxed_equilibrium(u, q) == pytest.approx(_first_root_right_of(lam0, u, q),
                                                          rel=1e-12), u


def _first_root_right_of(lam, u, p):
    """Independent of the continuation: the first sign change of the static residual right
    of `lam` on a grid whose distances to the lock shrink by 1e-5 a point (down to 1e-12 of
    it), then bisection."""
    from scipy.optimize import brentq
    lock = lock_stretch(p.J_alpha)
    n = int(math.log(1e-12 * lock / (lock - lam)) / math.log1p(-1e-5))
    grid = lock - (lock - lam) * (1.0 - 1e-5) ** np.arange(n)
    r = static_residual(grid, u, p)
    k = int(np.argmax(r <= 0.0))
    assert r[k] <= 0.0 < r[k - 1]
    return brentq(static_residual, grid[k - 1], grid[k], args=(u, p), xtol=1e-14, rtol=1e-15)


def test_stresses(vhb):
    p = vhb.params
    y = initial_state(p)
    s = stresses(y, 2000.0, p)
    assert s[0] == pytest.approx(p.permittivity_F_m * (2000 / 1e-3) ** 2 * 27)
    assert np.all(s[1:] == 0.0)  # relaxed branches carry no stress
    assert np.all(gent_denominators(y, p)[1:] == 1.0)


# --- validation ----------------------------------------------------------------------
@pytest.mark.parametrize("change,match", [
    ({"mu_alpha_Pa": 0.0}, "`mu_alpha_Pa` must be positive"),
    ({"mu_alpha_Pa": -5.0}, "`mu_alpha_Pa` must be positive"),
    ({"thickness_m": -1e-3}, "`thickness_m` must be positive"),
    ({"side_length_m": float("nan")}, "`side_length_m` must be finite"),
    ({"density_kg_m3": float("inf")}, "`density_kg_m3` must be finite"),
    ({"mu_beta_Pa": [1.0, 0.0, 2.0]}, r"`mu_beta_Pa\[1\]` must be positive"),
    ({"mu_beta_Pa": [1.0, 2.0]}, "must have 3 entries"),
    ({"tau_beta_s": [1.0, -2.0, 3.0]}, r"`tau_beta_s\[1\]` must be positive"),
    ({"eta_alpha_Ns_m": -1.0}, "`eta_alpha_Ns_m` must be finite and non-negative"),
    ({"J_alpha": 10.0}, "`J_alpha` = 10.0 is too small for `lambda0`"),
    ({"J_beta": -1.0}, "`J_beta` must be positive"),
    ({"lambda0": 0.5}, "`lambda0` must be >= 1"),
    ({"mu_alpha_Pa": "soft"}, "`mu_alpha_Pa` must be a number"),
    ({"eta_beta_Ns_m": [0.0, 1.0, 1.0]}, r"`eta_beta_Ns_m\[0\]` must be positive"),
])
def test_invalid_parameters_are_rejected(vhb, change, match):
    with pytest.raises(ParameterError, match=match):
        vhb.params.replace(**change)


def test_unknown_and_missing_keys(vhb):
    base = vhb.params.to_mapping()
    with pytest.raises(ParameterError, match="unknown parameter `mu_alfa_Pa`; did you mean `mu_alpha_Pa`"):
        Params.from_mapping({**base, "mu_alfa_Pa": 1.0})
    del base["J_beta"]
    with pytest.raises(ParameterError, match="missing parameter.*`J_beta`"):
        Params.from_mapping(base)


def test_tau_and_eta_exclusive(vhb):
    m = vhb.params.to_mapping()
    m["eta_beta_Ns_m"] = [1.0, 2.0, 3.0]
    with pytest.raises(ParameterError, match="exactly one of `tau_beta_s`"):
        Params.from_mapping(m)
    # overriding eta on top of a tau-based preset replaces tau
    p = vhb.params.replace(eta_beta_Ns_m=[21.105125333333337, 232.04906666666668, 884.45])
    assert p.tau_beta_s == pytest.approx(vhb.params.tau_beta_s, rel=1e-12)


def test_params_are_frozen(vhb):
    with pytest.raises(Exception):
        vhb.params.mu_alpha_Pa = 1.0
    assert math.isfinite(vhb.params.sigma_Pa)


def test_mass_factor_keeps_its_operations(vhb):
    # recorded bags check the packed parameters bit for bit: 2ρL²/3 must stay computed as
    # 2.0 * ρ * L**2 / 3.0 (L*L differs from L**2 in the last bit for some L)
    import random
    rnd = random.Random(5)
    for _ in range(300):
        L = rnd.uniform(1e-3, 0.1)
        p = vhb.params.replace(side_length_m=L)
        assert p.mass_factor_kg_m == 2.0 * p.density_kg_m3 * L ** 2 / 3.0
    with pytest.raises(Exception, match="mass_factor_kg_m"):
        vhb.params.replace(side_length_m=1e200)
