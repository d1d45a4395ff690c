"""Forward sensitivities of actuator runs (dea_twin.calibration.sensitivity).

The sensitivity kernel carries a copy of the membrane's right-hand side (numba compiles
what its module holds) and the right-hand side's partial derivatives. Here the copy is held
to the kernel bit for bit, the partials to dea_twin.model.jacobian and to difference
quotients in the packed parameters, the stretch of a sensitivity pass to the plain run bit
for bit, and the whole Jacobian ∂λ(t_k)/∂ln p to Richardson-extrapolated central differences
of the discrete run, for every fittable parameter and both initial states.
"""
from __future__ import annotations

import numpy as np
import pytest

from dea_twin import kernel as K
from dea_twin import model as M
from dea_twin.calibration import fit as F
from dea_twin.calibration import sensitivity as S
from dea_twin.calibration.data import Dataset
from dea_twin.config import resolve
from dea_twin.signals import parse_waveform
from dea_twin.simulate import simulate

ALL_FITTABLE = ["mu_alpha_Pa", "J_alpha", "mu_beta_Pa", "tau_beta_s", "J_beta", "eta_alpha_Ns_m",
                "electrostatic_factor", "permittivity_F_m", "density_kg_m3", "lambda0"]


def _bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


def _states(n=150, seed=7):
    rng = np.random.default_rng(seed)
    lam = rng.uniform(1.2, 5.0, n)
    Y = np.column_stack([lam, rng.normal(0, 5, n), lam[:, None] * rng.uniform(0.8, 1.2, (n, 3))])
    return Y, rng.uniform(0, 6000, n)


def _params():
    return [resolve("vhb4910").params, resolve("seed-paper-trends").params,
            resolve("vhb4910").params.replace(J_beta=60.0, electrostatic_factor=2.0)]


def test_slots_and_status_codes_are_the_model_s_and_the_kernel_s():
    for name in ("MASS", "ETA_A", "ELEC", "TWO_MU_A", "J_A", "TWO_MU_B", "J_B", "TWO_SIGMA",
                 "RATE_B", "THICK", "BD_COEF", "BD_EXP", "BD_FLOOR", "SIZE"):
        assert getattr(S, f"_P_{name}") == getattr(M, f"P_{name}"), name
    for name in ("OK", "GENT_LOCK", "NON_FINITE", "NON_PHYSICAL", "DIELECTRIC_BREAKDOWN"):
        assert getattr(S, name) == getattr(K, name), name


def test_the_right_hand_side_copy_is_the_kernel_s_bit_for_bit():
    Y, U = _states()
    for p in _params():
        P = M.pack(p)
        for y, u in zip(Y, U):
            want = K.rhs5(*y.tolist(), float(u), P)
            got = S.rhs5_partials(*y.tolist(), float(u), P)[:6]
            assert (_bits(got) == _bits(want)).all()
            assert len(S.rhs5_partials(*y.tolist(), float(u), P)) == 6 + S.N_PARTIALS


def _jac_from_partials(D):
    """∂f/∂y (5 × 5) assembled from the partials tuple."""
    J = np.zeros((5, 5))
    J[0, 1] = 1.0
    J[1, 0], J[1, 1], J[1, 2:] = D[0], D[1], D[2:5]
    for i in range(3):
        J[2 + i, 0] = D[5 + i]
        J[2 + i, 2 + i] = D[8 + i]
    return J


def test_state_partials_are_the_model_s_analytic_jacobian():
    Y, U = _states()
    for p in _params():
        P = M.pack(p)
        for y, u in zip(Y, U):
            D = S.rhs5_partials(*y.tolist(), float(u), P)[6:]
            want = M.jacobian(y, u, P)
            got = _jac_from_partials(D)
            scale = np.maximum(np.abs(want), 1e-12 * np.max(np.abs(want)))
            assert np.all(np.abs(got - want) <= 1e-9 * scale), np.max(np.abs(got - want) / scale)


# (rate row, slot, index into the partials) of every parameter partial
_PARAM_PARTIALS = ([(1, M.P_MASS, 11), (1, M.P_ETA_A, 12), (1, M.P_ELEC, 13), (1, M.P_TWO_MU_A, 14),
                    (1, M.P_J_A, 15), (1, M.P_J_B, 19), (1, M.P_TWO_SIGMA, 20)]
                   + [(1, M.P_TWO_MU_B + i, 16 + i) for i in range(3)]
                   + [(2 + i, M.P_RATE_B + i, 21 + i) for i in range(3)]
                   + [(2 + i, M.P_J_B, 24 + i) for i in range(3)])


def test_parameter_partials_agree_with_difference_quotients_in_the_packed_parameters():
    """P·∂f/∂P against central differences in ln P (steps 1e-4 and 5e-5, Richardson): to 1e-7
    of itself, or to the differences' rounding (~1e-12 of the rate itself, taken 1e-10) where
    the rate hardly depends on the slot (J_β at small branch strains)."""
    Y, U = _states(40)
    worst = 0.0
    for p in _params():
        P = M.pack(p)
        for y, u in zip(Y, U):
            D = S.rhs5_partials(*y.tolist(), float(u), P)[6:]
            for row, slot, k in _PARAM_PARTIALS:
                def f(rel):
                    Q = P.copy()
                    Q[slot] *= 1.0 + rel
                    return K.rhs5(*y.tolist(), float(u), Q)[row]
                h = 1e-4
                c1 = (f(h) - f(-h)) / (2 * h)
                c2 = (f(h / 2) - f(-h / 2)) / h
                fd = (4 * c2 - c1) / 3                 # P·∂f/∂P
                got = D[k] * P[slot]
                err = abs(got - fd) / (1e-7 * abs(fd) + 1e-10 * abs(f(0.0)) + 1e-300)
                worst = max(worst, err)
    assert worst < 1.0, worst


def _actuator(seconds=3.0, wave="sine:offset=2000,amplitude=2000,freq=0.5"):
    base = resolve("vhb4910").params
    truth = base.replace(electrostatic_factor=1.3, eta_alpha_Ns_m=2.0, tau_beta_s=[1.2, 6.56, 61.25])
    tr = simulate(truth, parse_waveform(wave), seconds, 1e-4, 0.005)
    lam = tr.y[:, 0] + np.random.default_rng(5).normal(0.0, 2e-4, tr.t_s.size)
    return base, Dataset("a.csv", "actuator", tr.t_s, tr.u_V, lam, "–", 1.0)


@pytest.mark.parametrize("initial", ["rest", "equilibrium"])
def test_run_sensitivities_are_the_derivatives_of_the_discrete_run(initial):
    """Every fittable parameter: the pass's stretch is the plain run's bit for bit, and
    ∂λ/∂ln p agrees with central differences of the plain run (steps 1e-3 and 5e-4 in ln p,
    Richardson-extrapolated: truncation ~1e-12 of a column; the runs' rounding, ~1e-13 in λ,
    gives the differences ~1e-10 absolute) to 1e-7 of each column's largest entry plus 2e-9
    (what the differences can resolve in the smallest columns, J_β and ρ, ~1e-4)."""
    base, ds = _actuator()
    free = F.make_free(ALL_FITTABLE, base, [ds])
    prob = F.Problem(base, [ds], free, initial=initial)
    z = prob.z_of(base) + 0.03
    p = prob.params_at(z)
    dt = prob.actuator_dt(p)
    u_first = F._actuator_grid(ds, dt)[1][:1]
    dP, dy0 = S.param_tangents(z, prob.params_at, lambda q: F._actuator_y0(q, u_first, initial))
    lam, dlam = F._run_actuator_sens(p, ds, dt, initial, dP, dy0)
    assert np.array_equal(_bits(lam), _bits(F._run_actuator(p, ds, dt, initial)))
    worst = {}
    for j, label in enumerate(prob.labels):
        def run(h):
            zz = z.copy()
            zz[j] += h
            return F._run_actuator(prob.params_at(zz), ds, dt, initial)
        h = 1e-3
        c1 = (run(h) - run(-h)) / (2 * h)
        c2 = (run(h / 2) - run(-h / 2)) / h
        fd = (4 * c2 - c1) / 3
        col = np.max(np.abs(dlam[:, j]))
        assert col > 0, label
        worst[label] = float(np.max(np.abs(dlam[:, j] - fd)) / (1e-7 * col + 2e-9))
    assert max(worst.values()) < 1.0, worst


def test_problem_jacobian_sensitivity_and_forward_differences_agree():
    """The solver's Jacobian both ways (forward differences, step 1e-6 in ln p: truncation
    ~1e-6 of a column, rounding ~1e-6 of the largest), the same bits on one thread and on
    several, and one model pass for the sensitivities instead of one per column."""
    base, ds = _actuator(2.0)
    free = F.make_free(["electrostatic_factor", "eta_alpha_Ns_m", "tau_beta_s", "mu_alpha_Pa"],
                       base, [ds])
    fd = F.Problem(base, [ds], free, jac="fd", threads=1)
    one = F.Problem(base, [ds], free, threads=1, jac="sensitivity")
    many = F.Problem(base, [ds], free, threads=3, jac="sensitivity")
    z = one.z_of(base) + 0.05
    J_fd, J1, J3 = fd.jacobian(z), one.jacobian(z), many.jacobian(z)
    assert np.array_equal(J1, J3)
    assert one.n_runs == 2 and fd.n_runs == 1 + len(free)
    col = np.max(np.abs(J1), axis=0)
    err = np.max(np.abs(J1 - J_fd), axis=0) / (2e-5 * col + 2e-6 * col.max())
    assert np.all(err < 1.0), err


def test_tensile_and_actuator_files_together():
    """Tensile rows by differences, actuator rows by sensitivities: the same Jacobian as
    forward differences of everything."""
    from dea_twin.calibration import tensile as T
    base, ds = _actuator(2.0)
    t, lam = T.parse_history("cycle:max=3,rate=0.05,dt=0.5")
    s = T.simulate_tensile(base, t, lam).stress_Pa + np.random.default_rng(1).normal(0, 200, t.size)
    ts = Dataset("t.csv", "tensile", t, lam, s, "kPa", 1e3)
    free = F.make_free(["mu_alpha_Pa", "J_alpha", "electrostatic_factor", "tau_beta_s[0]"], base,
                       [ts, ds])
    z = F.Problem(base, [ts, ds], free, jac="sensitivity").z_of(base) + 0.02
    J_s = F.Problem(base, [ts, ds], free, jac="sensitivity").jacobian(z)
    J_fd = F.Problem(base, [ts, ds], free, jac="fd").jacobian(z)
    n_t = int(ts.used.sum())
    assert np.array_equal(J_s[:n_t], J_fd[:n_t])
    col = np.max(np.abs(J_s[n_t:]), axis=0)
    err = np.max(np.abs(J_s[n_t:] - J_fd[n_t:]), axis=0) / (2e-5 * col + 2e-6 * col.max())
    assert np.all(err < 1.0), err


def test_a_bad_jacobian_mode_is_refused():
    base, ds = _actuator(0.2)
    free = F.make_free(["electrostatic_factor"], base, [ds])
    with pytest.raises(F.FitError, match="`jac` must be one of auto, sensitivity, fd"):
        F.Problem(base, [ds], free, jac="complex")


@pytest.mark.parametrize("n_free, threads, mode", [
    (3, 1, "fd"), (4, 1, "sensitivity"), (5, 1, "sensitivity"), (5, 2, "fd"), (7, 2, "sensitivity"),
    (11, 2, "sensitivity"), (11, 4, "fd"), (11, 3, "sensitivity")])
def test_auto_takes_sensitivities_from_four_difference_runs_per_thread_on(n_free, threads, mode):
    base, ds = _actuator(0.2)
    names = ["electrostatic_factor", "eta_alpha_Ns_m", "mu_alpha_Pa", "J_alpha", "J_beta",
             "mu_beta_Pa", "tau_beta_s"]
    free = F.make_free(names, base, [ds])[:n_free]
    assert len(free) == n_free
    prob = F.Problem(base, [ds], free, threads=threads)
    assert prob.jac == "auto" and prob.jacobian_mode() == mode
    assert F.Problem(base, [ds], free, threads=threads, jac="fd").jacobian_mode() == "fd"
    # tensile files alone: differences (their runs take milliseconds)
    from dea_twin.calibration import tensile as T
    t, lam = T.parse_history("cycle:max=2,rate=0.05,dt=0.5")
    ts = Dataset("t.csv", "tensile", t, lam, T.simulate_tensile(base, t, lam).stress_Pa, "kPa", 1e3)
    assert F.Problem(base, [ts], free, threads=threads, jac="sensitivity").jacobian_mode() == "fd"


def test_starts_side_by_side_are_the_starts_one_after_another_bit_for_bit():
    """With two threads the starts of an actuator fit run side by side, one thread each,
    costliest first; every start's result, the best one and the run count are those of the
    same fit on one thread, where the starts run one after another."""
    base, ds = _actuator(1.0)
    free = F.make_free(["electrostatic_factor", "eta_alpha_Ns_m"], base, [ds])
    seq = F.Problem(base, [ds], free, threads=1)
    par = F.Problem(base, [ds], free, threads=2)
    assert F.start_plan(seq, 3) == (1, 1) and F.start_plan(par, 3) == (2, 1)
    assert F.start_plan(par, 1) == (1, 2)            # one start: both threads in its Jacobian
    a = F.fit(seq, n_starts=3, outlier_sigma=0)
    notes = []
    b = F.fit(par, n_starts=3, outlier_sigma=0, progress=lambda f, note: notes.append((f, note)))
    assert a.starts == b.starts
    assert np.array_equal(_bits(a.z), _bits(b.z)) and np.array_equal(_bits(a.jac), _bits(b.jac))
    assert seq.n_runs == par.n_runs > 0
    assert any("side by side" in n for _, n in notes) and notes[-1][0] == 1.0
    fractions = [f for f, _ in notes]
    assert fractions == sorted(fractions)


def test_a_failing_start_side_by_side_stops_the_others_and_is_raised():
    """A start that raises (here: a broken forward model) ends the fit with that error, and
    the other start stops at its next model run instead of running on to its optimum."""
    base, ds = _actuator(1.0)
    free = F.make_free(["electrostatic_factor", "eta_alpha_Ns_m"], base, [ds])
    z_base = F.Problem(base, [ds], free).z_of(base)
    after = []

    class Broken(F.Problem):
        def _evaluate(self, z, grid, measured):
            if not hasattr(self, "first"):
                self.first = np.array(z)
            if np.array_equal(self.first, z_base):        # start 0: runs on
                if after:
                    after.append(self.n_runs)
            elif self.n_runs >= 3:                        # start 1 breaks at its third run
                after.append(self.n_runs)
                raise RuntimeError("a broken model")
            return super()._evaluate(z, grid, measured)

    with pytest.raises(RuntimeError, match="a broken model"):
        F.fit(Broken(base, [ds], free, threads=2), n_starts=2, outlier_sigma=0)
    assert 1 <= len(after) <= 2, after          # start 0 made at most the run it was in
