"""The electrical side: formulas against hand computations and an independent scipy
integration, the kernels' copies of the breakdown check and the amplifier held to
dea_twin.electrical, breakdown as a failure status, the amplifier in the stepping."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from support.compiled import NUMBA_OFF
from support.engine_bag import engine_bag

from dea_twin import electrical as el
from dea_twin import kernel
from dea_twin.bank.integrator import BankIntegrator
from dea_twin.integrate import STATUS_NAMES, FixedStepDP5, pure_kernel
from dea_twin.model import P_BD_COEF, P_BD_EXP, P_THICK, ParameterError, pack
from dea_twin.signals import parse_waveform
from dea_twin.simulate import csv_header, simulate

EPS, L, H = 4.11e-11, 0.01, 0.001     # vhb4910, written out


def _eb_huang(lam):
    """Huang et al. 2012 as published: 51 MV/m · (h / mm)^-0.25 · λ^0.63, h = H/λ²."""
    h_mm = (H / lam ** 2) / 1e-3
    return 51e6 * h_mm ** -0.25 * lam ** 0.63


# --- formulas -------------------------------------------------------------------------
def test_formulas_by_hand(vhb):
    p = vhb.params
    assert el.capacitance(3.0, p) == pytest.approx(EPS * L * L * 81 / H, rel=1e-15)
    assert el.capacitance(3.0, p) == pytest.approx(3.33e-10, rel=2e-3)   # MODEL.md: 0.33 nF
    assert p.derived()["capacitance_rest_F"] == pytest.approx(3.3291e-10, rel=1e-12)
    lam, u = 3.4, 2500.0
    c = EPS * L * L * lam ** 4 / H
    assert el.charge(lam, u, p) == pytest.approx(c * u, rel=1e-15)
    assert el.stored_energy(lam, u, p) == pytest.approx(0.5 * c * u * u, rel=1e-15)
    assert el.field(lam, u, p) == pytest.approx(u * lam ** 2 / H, rel=1e-15)
    assert el.field(lam, -u, p) == -el.field(lam, u, p)
    for x in (1.0, 3.0, 5.5, 7.0):
        assert el.breakdown_field(x, p) == pytest.approx(_eb_huang(x), rel=1e-13)
    assert el.breakdown_margin(lam, u, p) == pytest.approx(u * lam ** 2 / H / _eb_huang(lam),
                                                           rel=1e-13)
    assert el.breakdown_margin(lam, -u, p) == el.breakdown_margin(lam, u, p)
    # at rest the instantaneous breakdown voltage is E_B(λ0)·H/λ0²
    assert el.breakdown_voltage_at(3.0, p) == pytest.approx(_eb_huang(3.0) * H / 9, rel=1e-13)


def test_current_and_power(vhb):
    p = vhb.params
    dt = 1e-4
    q0 = el.charge(3.0, 1000.0, p)
    q1 = el.charge(3.01, 1100.0, p)
    i = el.current(3.01, 1100.0, 3.0, 1000.0, dt, p)
    assert i == pytest.approx((q1 - q0) / dt, rel=1e-12)
    assert el.current(3.0, 1000.0, None, None, dt, p) == 0.0   # no leakage: I_0 = 0
    leaky = p.replace(leakage_resistance_Ohm=1e9)
    assert el.current(3.0, 1000.0, None, None, dt, leaky) == pytest.approx(1e-6, rel=1e-15)
    assert el.current(3.01, 1100.0, 3.0, 1000.0, dt, leaky) == pytest.approx(
        (q1 - q0) / dt + 1100.0 / 1e9, rel=1e-12)
    assert el.power(1100.0, i) == 1100.0 * i
    rows = el.electrical_rows([3.0, 3.01], [1000.0, 1100.0], [math.nan, 3.0],
                              [math.nan, 1000.0], dt, leaky)
    assert rows.current[0] == pytest.approx(1e-6, rel=1e-15)
    assert rows.current[1] == el.current(3.01, 1100.0, 3.0, 1000.0, dt, leaky)
    assert [n for n, _, _ in el.CHANNELS] == ["capacitance", "charge", "current", "power",
                                             "energy", "field", "breakdown_margin"]


def test_the_electrical_topic_computed_at_once_is_each_channel_bit_for_bit(vhb):
    from dea_twin.runtime.layout import ELECTRICAL_TOPIC_ROLE, output_values
    rng = np.random.default_rng(5)
    n = 40
    PT = np.stack([pack(vhb.params.replace(leakage_resistance_Ohm=r)) for r in
                   rng.uniform(1e8, 1e10, n)], axis=1)
    Y = np.column_stack([rng.uniform(2.9, 3.6, n), rng.normal(0, 5, n), rng.uniform(2.9, 3.6, (n, 3))])
    U = rng.uniform(-4000, 4000, n)
    lam_prev, u_prev = Y[:, 0] + rng.normal(0, 1e-3, n), U + rng.normal(0, 10, n)
    lam_prev[3] = u_prev[7] = math.nan   # no step before these rows
    for prev in ((lam_prev, u_prev, 1e-4), None):
        joint = output_values(ELECTRICAL_TOPIC_ROLE, Y, U, PT, prev=prev)
        each = output_values(ELECTRICAL_TOPIC_ROLE, Y, U, PT, prev=prev, topic_compute=False)
        assert joint.shape == each.shape == (n, len(el.CHANNELS))
        assert (joint.view(np.uint64) == each.view(np.uint64)).all()


@pytest.mark.parametrize("change,match", [
    ({"breakdown_field_V_m": 0.0}, "`breakdown_field_V_m` must be positive"),
    ({"breakdown_stretch_exponent": math.inf}, "`breakdown_stretch_exponent` must be finite"),
    ({"breakdown_warn_margin": 1.5}, r"`breakdown_warn_margin` must lie in \(0, 1\]"),
    ({"amplifier_slew_V_s": -1.0}, "`amplifier_slew_V_s` must be a slew-rate limit in V/s"),
    ({"amplifier_current_A": 0.0}, "`amplifier_current_A` must be a current limit in A"),
    ({"leakage_resistance_Ohm": "1e9"}, "`leakage_resistance_Ohm` must be a number"),
])
def test_rig_parameters_validated(vhb, change, match):
    with pytest.raises(ParameterError, match=match):
        vhb.params.replace(**change)


def test_rig_parameters_round_trip(vhb):
    p = vhb.params.replace(amplifier_current_A=2e-4, leakage_resistance_Ohm=1e12)
    m = p.to_mapping()
    assert m["amplifier_current_A"] == 2e-4 and "amplifier_slew_V_s" not in m
    assert type(p).from_mapping(m) == p
    assert "amplifier_current_A" not in vhb.params.to_mapping()   # unset: left out
    assert vhb.params.breakdown_warn_margin == 0.8


# --- independent figures (scipy, the equations written out here) --------------------------
def _rhs_independent(t, y, u_of_t):
    """MODEL.md's equations with vhb4910's values, written out (not the twin's code)."""
    lam, v, *xi = y
    mu_a, J, eta_a, rho = 15.36e3, 104.64, 1.0, 960.0
    mu_b = (26.06e3, 26.53e3, 10.83e3)
    tau = (0.6074, 6.56, 61.25)
    eta_b = [12 * H * m * t_ / 9.0 for m, t_ in zip(mu_b, tau)]
    lam0 = 3.0
    sigma = mu_a * (lam0 - lam0 ** -5) / (1 - (2 * lam0 ** 2 + lam0 ** -4 - 3) / J)
    u = u_of_t(t)
    f = (EPS * (u / H) ** 2 * lam ** 3
         - 2 * mu_a * (lam - lam ** -5) / (1 - (2 * lam ** 2 + lam ** -4 - 3) / J) + 2 * sigma
         - (eta_a / H) * v)
    dxi = []
    for m, e, x in zip(mu_b, eta_b, xi):
        d = 1 - (2 * lam ** 2 / x ** 2 + x ** 4 / lam ** 4 - 3) / J
        f -= 2 * m * (lam / x ** 2 - x ** 4 / lam ** 5) / d
        dxi.append(2 * H * m / e * (lam ** 2 / x ** 3 - x ** 3 / lam ** 4) / d)
    return [v, f / (2 * rho * L * L / 3), *dxi]


def _independent_ramp_breakdown():
    def margin(t, y, _u):
        lam = y[0]
        return 1000.0 * t * lam ** 2 / H / _eb_huang(lam) - 1.0
    margin.terminal = True
    margin.direction = 1
    sol = solve_ivp(_rhs_independent, (0.0, 12.0), [3.0, 0.0, 3.0, 3.0, 3.0],
                    args=(lambda t: 1000.0 * t,), method="LSODA", rtol=1e-9, atol=1e-11,
                    events=margin)
    # rtol 1e-9: the event agrees with rtol 1e-10's to 4e-11 s and 3e-11 in λ, eight orders
    # inside what the test compares, in 5 s instead of 30 (LSODA needs 1e6 evaluations there)
    t_b = float(sol.t_events[0][0])
    lam_b = float(sol.y_events[0][0][0])
    return t_b, lam_b


def test_ramp_breaks_down_where_an_independent_integration_says(vhb):
    """1 kV/s from rest: MODEL.md says t ≈ 9.73 s, U ≈ 9.7 kV, λ ≈ 6.72, E ≈ 439 MV/m."""
    t_b, lam_b = _independent_ramp_breakdown()
    assert t_b == pytest.approx(9.73, abs=0.01) and lam_b == pytest.approx(6.72, abs=0.01)
    assert 1000.0 * t_b * lam_b ** 2 / H == pytest.approx(439e6, rel=2e-3)
    w = parse_waveform("triangle:amplitude=10000,freq=0.025")   # 1 kV/s up to 10 kV at 10 s
    tr = simulate(vhb.params, w, 10.0, 1e-4, 0.01, check_step=False)
    f = tr.failure
    assert f is not None and f.status == "dielectric_breakdown" and "breakdown" in str(f)
    assert abs(f.t_s - t_b) < 2e-3                           # within a few ms
    assert f.state[0] == pytest.approx(lam_b, abs=1e-3)
    # the failing step is not taken: the state reported is the last valid one, below breakdown
    assert el.breakdown_margin(f.state[0], f.voltage_V, vhb.params) < 1.0
    assert tr.electrical.breakdown_margin.max() < 1.0
    assert tr.electrical.breakdown_margin[-1] > 0.99


def test_margin_relaxed_at_4kv(vhb):
    """MODEL.md: at 4 kV relaxed m ≈ 0.23; the relaxed stretch from scipy's own root."""
    from scipy.optimize import brentq

    def resid(lam):
        J, mu_a = 104.64, 15.36e3
        sigma = mu_a * (3 - 3.0 ** -5) / (1 - (2 * 9 + 3.0 ** -4 - 3) / J)
        return (EPS * (4000 / H) ** 2 * lam ** 3
                - 2 * mu_a * (lam - lam ** -5) / (1 - (2 * lam ** 2 + lam ** -4 - 3) / J)
                + 2 * sigma)
    lam = brentq(resid, 3.0, 5.0, xtol=1e-14)
    assert lam == pytest.approx(3.510, abs=1e-3)
    m_ind = 4000 * lam ** 2 / H / _eb_huang(lam)
    assert m_ind == pytest.approx(0.23, abs=0.005)
    from dea_twin.model import relaxed_equilibrium
    assert el.breakdown_margin(relaxed_equilibrium(4000.0, vhb.params), 4000.0,
                               vhb.params) == pytest.approx(m_ind, rel=1e-9)
    tr = simulate(vhb.params, parse_waveform("constant:value=4000"), 600.0, 1e-4, 10.0)
    assert tr.failure is None
    assert tr.electrical.breakdown_margin[-1] == pytest.approx(m_ind, rel=2e-3)


# --- the kernels' copies ------------------------------------------------------------------
def test_kernel_breakdown_check_is_the_margin_function(vhb):
    """broke_down (numba and plain) decides exactly where breakdown_margin reaches 1."""
    P = pack(vhb.params)
    pk = pure_kernel()
    rng = np.random.default_rng(7)
    lam = rng.uniform(0.9, 7.3, 4000)
    u_b = el.breakdown_field(lam, P) * H / lam ** 2
    u = u_b * rng.uniform(0.995, 1.005, lam.size)
    # and values right at the threshold, one ulp either side
    lam = np.concatenate([lam, lam[:200], lam[:200]])
    u = np.concatenate([u, np.nextafter(u_b[:200], 0), np.nextafter(u_b[:200], np.inf)])
    for x, v in zip(lam.tolist(), u.tolist()):
        want = el.breakdown_margin(x, v, P) >= 1.0
        assert pk.broke_down(x, v, P.tolist()) == want
        assert kernel.broke_down(x, v, P) == want
    m = el.breakdown_margin(lam, u, P)
    assert m.min() < 1.0 < m.max()
    # the packed law is Huang's E_B0·(h/1 mm)^a·λ^b with h = H/λ²
    assert P[P_BD_COEF] == pytest.approx(51e6, rel=1e-15) and P[P_BD_EXP] == 0.63 + 0.5


def test_margin_of_rows_is_the_margin_of_each_row(vhb):
    """On arrays (the published rows, a bank's per-lane exponents) the margin is the scalar
    margin of each element bit for bit: λ^b by the C library's pow, the kernels' and
    Python's, not numpy's power loop, whose SIMD variant on AVX-512 CPUs (SVML) differs in
    the last bit, so bags recorded there failed replay on other machines."""
    P = pack(vhb.params)
    rng = np.random.default_rng(11)
    lam = rng.uniform(0.9, 7.3, 3000)
    u = rng.uniform(-9000.0, 9000.0, lam.size)
    m = el.breakdown_margin(lam, u, P)
    assert m.dtype == np.float64 and m.shape == lam.shape
    for x, v, got in zip(lam.tolist(), u.tolist(), m.tolist()):
        assert got == el.breakdown_margin(x, v, P)
        assert got == abs(v) * (x * x) / P[P_THICK] / (P[P_BD_COEF] * math.pow(x, P[P_BD_EXP]))
    # a bank: one exponent per lane (rows of PT), broadcast against (steps, lanes)
    b = rng.uniform(0.5, 1.5, 7)
    lam2 = rng.uniform(1.0, 6.0, (5, 7))
    got = el._pow(lam2, b)
    assert got.shape == (5, 7)
    assert [[math.pow(x, e) for x, e in zip(row, b.tolist())] for row in lam2.tolist()] \
        == got.tolist()
    # where the C library raises, numpy's own answers (NaN, infinity), no exception
    with np.errstate(all="ignore"):
        edge = np.array([0.0, -1.0, np.nan, np.inf, 1e300])
        want = [np.float64(x) ** np.float64(e) for x, e in zip(edge, [-0.6, 0.5, 0.0, -0.6, 5.0])]
    got = el._pow(edge, np.array([-0.6, 0.5, 0.0, -0.6, 5.0]))
    assert np.array_equal(got, want, equal_nan=True)
    assert isinstance(el._pow(2.0, 0.5), np.float64)
    # read-only, strided, byte-swapped and broadcast rows: one compiled loop, no new signature
    # (a compile mid-run would stall a node's electrical message)
    frozen = lam2.copy()
    frozen.flags.writeable = False
    c_pow = np.frompyfunc(math.pow, 2, 1)       # math.pow of each pair, as Python floats
    for x, e in ((frozen, b), (lam2[:, ::2], b[::2]), (lam2.astype(">f8"), b), (lam2[0], 1.13)):
        assert el._pow(x, e).tolist() == c_pow(x, e).astype(np.float64).tolist()
    if kernel.NUMBA:
        assert len(kernel.pow_each.signatures) == 1


def test_kernel_amplifier_is_amplifier_step(vhb):
    p = vhb.params.replace(amplifier_slew_V_s=5e5, amplifier_current_A=2e-4)
    P = pack(p)
    pk = pure_kernel()
    dt = 1e-4
    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(3000):
        lam = rng.uniform(3.0, 6.0)
        prev = rng.uniform(0, 8000)
        cmd = prev + rng.normal(0, 120)
        want = el.amplifier_step(prev, cmd, lam, dt, p)
        cap = el.capacitance(lam, P)
        got = kernel.amp_step(prev, cmd, cap, 5e5 * dt, 2e-4 * dt)
        assert got == want == pk.amp_step(prev, cmd, cap, 5e5 * dt, 2e-4 * dt)
        seen.add(want[1])
    assert seen == {el.AMP_FREE, el.AMP_SLEW, el.AMP_CURRENT}


# --- breakdown is a failure status ----------------------------------------------------------
@pytest.mark.parametrize("backend", ["numba", "python"])
def test_breakdown_step_is_a_failure_not_taken(vhb, backend):
    if backend == "numba" and NUMBA_OFF:
        pytest.skip("DEA_TWIN_DISABLE_NUMBA=1 turns the compiled kernels off for this run")
    ig = FixedStepDP5(vhb.params, 1e-4, backend=backend)
    r = ig.advance_held(25_000.0, 100)      # 25 kV from rest: E = 225 MV/m > E_B(3) ≈ 177 MV/m
    f = r.failure
    assert f.code == kernel.DIELECTRIC_BREAKDOWN and STATUS_NAMES[f.code] == "dielectric_breakdown"
    assert f.status == "dielectric_breakdown" and f.step == 0 and r.n_done == 0
    assert f.voltage_V == 25_000.0 and np.array_equal(ig.y, [3.0, 0.0, 3.0, 3.0, 3.0])
    with pytest.raises(RuntimeError, match="failed integrator"):
        ig.advance_held(0.0, 1)


def test_bank_breaks_down_like_the_scalar_kernel(vhb):
    """A bank lane breaks down at the same step with the same state as a single twin."""
    strong = vhb.params.replace(breakdown_field_V_m=80e6)
    ps = [vhb.params, strong, vhb.params]
    n = 3000
    u = np.zeros((n, 3))
    u[:, 0] = np.linspace(0, 16_000, n)        # breaks down mid-run
    u[:, 1] = np.linspace(0, 16_000, n)        # a stronger membrane: later, or not at all
    u[:, 2] = 3000.0
    singles = []
    for a, p in enumerate(ps):
        ig = FixedStepDP5(p, 1e-4)
        ig.advance_held(u[:, a])
        singles.append(ig)
    assert singles[0].failure.code == kernel.DIELECTRIC_BREAKDOWN
    for route in ("soa", "scalar"):
        bank = BankIntegrator(ps, 1e-4)
        bank.route = route
        for lo in range(0, n, 700):
            bank.advance_held(u[lo:lo + 700])
        for a, ig in enumerate(singles):
            assert np.array_equal(bank.y[a], ig.y), (route, a)
            fb, fs = bank.failures[a], ig.failure
            assert (fb is None) == (fs is None)
            if fs is not None:
                assert (fb.code, fb.step) == (fs.code, fs.step)


# --- the amplifier in the stepping ---------------------------------------------------------
def test_current_limit_turns_a_step_into_a_ramp(vhb):
    """amplifier_current_A = 2e-4: a 3 kV step reaches the membrane in increments I·dt/C(λ)."""
    p = vhb.params.replace(amplifier_current_A=2e-4)
    dt = 1e-4
    ig = FixedStepDP5(p, dt)
    r = ig.advance_held(3000.0, 200, stride=1)
    u = r.applied_u
    lam_start = np.concatenate([[3.0], r.samples_y[:-1, 0]])   # λ_k at each step's start
    inc = np.diff(np.concatenate([[0.0], u]))
    ramp = u < 3000.0
    n_ramp = int(ramp.sum())
    assert 45 <= n_ramp <= 55                     # 3 kV / (2e-4·1e-4 / 0.333 nF ≈ 60 V)
    want = 2e-4 * dt / (EPS * L * L * lam_start[ramp] ** 4 / H)
    np.testing.assert_allclose(inc[ramp], want, rtol=1e-12)
    assert np.all(u[n_ramp:] == 3000.0) and inc[n_ramp] <= want[-1] * 1.01
    assert ig.current_limited_steps == n_ramp and ig.slew_limited_steps == 0
    # the step-averaged current through the membrane is the limit plus U·ΔC/dt, which the
    # limit ignores (MODEL.md): row j (λ_{j+1}, U_{j+1}) gets I_max + U_j·(C_{j+1} − C_j)/dt
    rows = el.electrical_rows(r.samples_y[:, 0], np.concatenate([u[1:], [3000.0]]),
                              lam_start, u, dt, p)
    j = np.arange(n_ramp - 1)
    c_next, c_now = rows.capacitance[j], el.capacitance(lam_start[j], p)
    np.testing.assert_allclose(rows.current[j], 2e-4 + u[j] * (c_next - c_now) / dt,
                               rtol=1e-6, atol=1e-12)


def test_slew_limit_and_unlimited_bits(vhb):
    dt = 1e-4
    slow = vhb.params.replace(amplifier_slew_V_s=1e6)      # 100 V per step
    ig = FixedStepDP5(slow, dt)
    r = ig.advance_held(2000.0, 30)
    assert r.applied_u[:19].tolist() == [100.0 * (i + 1) for i in range(19)]
    assert np.all(r.applied_u[19:] == 2000.0) and ig.slew_limited_steps == 19
    # limits far above what the step asks for: the commanded voltage exactly, and without
    # limits set the results are those of the plain path, bit for bit
    u = np.concatenate([np.full(50, 3000.0), np.linspace(3000, 0, 50)])
    plain = FixedStepDP5(vhb.params, dt)
    rp = plain.advance_held(u, stride=1)
    wide = FixedStepDP5(vhb.params.replace(amplifier_slew_V_s=1e12), dt)
    rw = wide.advance_held(u, stride=1)
    assert np.array_equal(rw.applied_u, u)
    assert np.array_equal(rw.samples_y, rp.samples_y) and np.array_equal(wide.f, plain.f)
    # the python backend gives the same bits behind the amplifier
    py = FixedStepDP5(slow, dt, backend="python")
    rpy = py.advance_held(2000.0, 30)
    assert np.array_equal(rpy.applied_u, r.applied_u) and np.array_equal(py.y, ig.y)


def test_simulate_behind_the_amplifier(vhb):
    p = vhb.params.replace(amplifier_current_A=2e-4)
    tr = simulate(p, parse_waveform("step:level=3000"), 0.02, 1e-4, 1e-4)
    assert tr.u_V[0] == pytest.approx(2e-4 * 1e-4 / el.capacitance(3.0, p), rel=1e-12)
    assert tr.current_limited_steps > 40
    assert np.all(np.diff(tr.u_V) >= 0) and tr.u_V[-1] == 3000.0
    # the batch split does not change the bits (the amplifier state carries across)
    import dea_twin.simulate as S
    old = S.CHUNK_STEPS
    try:
        S.CHUNK_STEPS = 7
        tr7 = simulate(p, parse_waveform("step:level=3000"), 0.02, 1e-4, 1e-4)
    finally:
        S.CHUNK_STEPS = old
    assert np.array_equal(tr7.y, tr.y) and np.array_equal(tr7.u_V, tr.u_V)
    assert np.array_equal(tr7.electrical.current, tr.electrical.current)
    # rows every 10 steps, chunks that end between rows: the same rows as every step
    for prm in (p, vhb.params):
        wave = parse_waveform("sine:offset=2000,amplitude=2000,freq=20")
        every = simulate(prm, wave, 0.05, 1e-4, 1e-4)
        try:
            S.CHUNK_STEPS = 7
            rows = simulate(prm, wave, 0.05, 1e-4, 1e-3)
        finally:
            S.CHUNK_STEPS = old
        assert np.array_equal(rows.y, every.y[::10]) and np.array_equal(rows.u_V, every.u_V[::10])
        for name in ("current", "capacitance", "breakdown_margin"):
            assert np.array_equal(getattr(rows.electrical, name),
                                  getattr(every.electrical, name)[::10]), name
    with pytest.raises(ValueError, match="reference .* has no amplifier"):
        simulate(p, parse_waveform("step:level=3000"), 0.02, 1e-4, 1e-4, solver="reference")


def test_simulate_electrical_columns_match_the_formulas(vhb):
    tr = simulate(vhb.params, parse_waveform("sine:offset=2000,amplitude=2000,freq=1"), 0.5,
                  1e-4, 0.01)
    p = vhb.params
    lam, u = tr.y[:, 0], tr.u_V
    np.testing.assert_allclose(tr.electrical.capacitance, EPS * L * L * lam ** 4 / H,
                               rtol=1e-14, atol=0)
    np.testing.assert_allclose(tr.electrical.field, u * lam ** 2 / H, rtol=1e-14)
    np.testing.assert_allclose(tr.electrical.breakdown_margin,
                               np.abs(u) * lam ** 2 / H / _eb_huang(lam), rtol=1e-12)
    # the current is the step-averaged ΔQ/dt over the step before each row: the same bits
    # as from a run that keeps every step
    fine = simulate(p, parse_waveform("sine:offset=2000,amplitude=2000,freq=1"), 0.5, 1e-4,
                    1e-4)
    q = fine.electrical.charge
    np.testing.assert_array_equal(tr.electrical.current[1:], ((q[100::100] - q[99:-1:100]) / 1e-4))
    assert list(csv_header()[7:]) == [n for n, _, _ in el.CHANNELS]


# --- the envelope -------------------------------------------------------------------------------
def test_envelope_against_an_independent_static_solve(vhb):
    """Relaxed curve U(λ) = H·sqrt((2μ(λ − λ⁻⁵)/D − 2σ)/(ελ³)) written out; breakdown where
    U(λ)λ²/H = E_B(λ); at rest U = E_B(3)·H/9."""
    from scipy.optimize import brentq
    J, mu_a = 104.64, 15.36e3
    sigma = mu_a * (3 - 3.0 ** -5) / (1 - (2 * 9 + 3.0 ** -4 - 3) / J)

    def u_of(lam):
        d = 1 - (2 * lam ** 2 + lam ** -4 - 3) / J
        return H * math.sqrt((2 * mu_a * (lam - lam ** -5) / d - 2 * sigma) / (EPS * lam ** 3))
    lam_b = brentq(lambda x: u_of(x) * x ** 2 / H - _eb_huang(x), 4.0, 7.3, xtol=1e-13)
    env = el.envelope(vhb.params)
    assert env.breakdown_stretch_relaxed == pytest.approx(lam_b, rel=1e-9)
    assert env.breakdown_voltage_relaxed_V == pytest.approx(u_of(lam_b), rel=1e-9)
    assert env.breakdown_voltage_rest_V == pytest.approx(_eb_huang(3.0) * H / 9, rel=1e-12)
    assert math.isnan(env.limit_point_voltage_V)          # vhb4910: no pull-in
    soft = el.envelope(vhb.params.replace(J_alpha=300.0))  # a limit point appears for J ≳ 235
    assert 3000 < soft.limit_point_voltage_V < 5000


def test_params_statics_and_map_show_the_envelope(vhb, tmp_path):
    import json
    import subprocess
    import sys
    run = [sys.executable, "-m", "dea_twin"]
    r = subprocess.run(run + ["params"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "breakdown voltage at rest (λ0 = 3): 19609.9 V" in r.stdout
    assert "breakdown voltage, relaxed (quasi-static): 9697" in r.stdout
    assert "limit point (pull-in): none" in r.stdout
    assert "amplifier_current_A      unlimited (unset)" in r.stdout
    r = subprocess.run(run + ["params", "--json"], capture_output=True, text=True)
    env = json.loads(r.stdout)["envelope"]
    assert env["limit_point_voltage_V"] is None and env["breakdown_voltage_rest_V"] > 19_000
    r = subprocess.run(run + ["statics", "--json"], capture_output=True, text=True)
    assert json.loads(r.stdout)["breakdown_voltage_relaxed_V"] == pytest.approx(9697.0, abs=1.0)
    # a map cell whose run from rest breaks down is marked with the failure's status
    from dea_twin.analysis.dmap import MAP_KEYS, analyse_case
    assert MAP_KEYS[-2:] == ("breakdown_margin_max", "failure")
    row = analyse_case(vhb.params, 10.0, 12_000.0, 12_000.0, 1e-4)
    assert row["failure"] == "dielectric_breakdown"
    ok = analyse_case(vhb.params, 10.0, 1000.0, 2000.0, 1e-4)
    assert ok["failure"] == "" and 0.05 < ok["breakdown_margin_max"] < 0.3


def test_recorded_electrical_messages_follow_model_md(vhb, tmp_path):
    """The engine records `electrical` beside `state` under a 3 kV step: capacitance to 1e-12,
    field and margin to 1e-9 of MODEL.md's formulas at the recorded state and voltage."""
    from dea_twin.bag.cdr import decode_joint_state
    from dea_twin.bag.reader import scan
    from dea_twin.bag.replay import load_run
    from dea_twin.runtime import layout
    bag = tmp_path / "run.mcap"
    engine_bag(bag)
    msgs = [decode_joint_state(m[2])
            for m in scan(bag, keep_topics=("/dea/electrical",)).messages["/dea/electrical"]]
    assert msgs and all(m.name == tuple(n for n, _, _ in el.CHANNELS) for m in msgs)
    run = load_run(bag)
    y = {int(k): row for k, row in zip(run.state_steps, run.state_y)}
    rows = ([r.step for r in run.applied], [r.voltage_V for r in run.applied])
    seen_3kv = 0
    for m in msgs:
        k = m.stamp_ns // 100_000
        lam = y[k][0]
        c, q, i, pw, w, e, mg = m.position
        assert c == pytest.approx(EPS * L * L * lam ** 4 / H, rel=1e-12)
        # the voltage in force at k (in lockstep a command may be taken right after the state)
        for u in {float(layout.held_voltages(*rows, [k])[0]), float(layout.held_voltages(*rows, [k - 1])[0])}:
            if e == pytest.approx(u * lam ** 2 / H, rel=1e-9, abs=1e-9):
                break
        else:
            raise AssertionError(f"field {e} at step {k} matches no held voltage")
        assert mg == pytest.approx(abs(u) * lam ** 2 / H / _eb_huang(lam), rel=1e-9, abs=1e-15)
        assert w == pytest.approx(0.5 * c * u * u, rel=1e-12, abs=1e-30)
        assert q == pytest.approx(c * u, rel=1e-12, abs=1e-30) and math.isfinite(i)
        assert pw == pytest.approx(u * i, rel=1e-12, abs=1e-30)
        seen_3kv += u == 3000.0
    assert seen_3kv > 10


def test_a_margin_off_in_its_last_bit_fails_replay_with_a_note(tmp_path, monkeypatch):
    """A bag whose breakdown margins differ from the replay's by an ulp (what numpy's SIMD
    power recorded on AVX-512 machines) fails, names the channel and says why."""
    from dea_twin.bag.commands import _fmt_report
    from dea_twin.bag.replay import replay
    bag = tmp_path / "run.mcap"
    engine_bag(bag)
    assert replay(bag)["passed"]
    exact = el._pow
    monkeypatch.setattr(el, "_pow", lambda x, e: np.nextafter(exact(x, e), np.inf))
    rep = replay(bag)
    out = rep["outputs"]["electrical"]
    assert not rep["passed"] and rep["bitwise_equal"]
    assert out["mismatched_channels"] == ["breakdown_margin"] and 1 <= out["max_ulps"] <= 2
    assert any("only the breakdown margin differs" in n for n in rep["notes"]), rep["notes"]
    assert "MISMATCH on electrical" in _fmt_report(rep)


def test_states_caught_up_in_one_batch_replay_their_current(tmp_path):
    """A late wake-up makes the engine step across several publish boundaries in one batch
    and publish their states after it: each keeps the λ and U of its own step before, so the
    step-averaged current and power of every state replay bit for bit."""
    from dea_twin.bag.replay import replay
    bag = tmp_path / "late.mcap"
    stats = engine_bag(bag, late_wakeup_s=0.01)      # 10 ms: about five 2 ms boundaries a batch
    assert stats.published >= 2 * stats.iterations   # most batches published several states
    rep = replay(bag)
    assert rep["passed"], rep
    el_rep = rep["outputs"]["electrical"]
    assert el_rep["bitwise_equal"] and el_rep["messages_compared"] >= 60, el_rep
