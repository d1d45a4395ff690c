"""The bank kernel: each actuator bit for bit a single-actuator FixedStepDP5, whatever N,
order, batching or backend; per-actuator FSAL, refinement and freezing; the API."""
import dataclasses

import numpy as np
import pytest

from dea_twin import kernel
from dea_twin.bank import BankIntegrator
from dea_twin.integrate import FixedStepDP5
from support.compiled import NUMBA_OFF, needs_numba

DT = 1e-4


def bits(a):
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def same(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and np.array_equal(bits(a), bits(b))


def perturbed(base, seed):
    """`base` with its moduli, dashpots and relaxation times perturbed (heterogeneous bank).

    Its breakdown field is out of reach, so that the voltages of :func:`lock_lane` reach
    the Gent lock (they would break a vhb4910 membrane down first).
    """
    r = np.random.default_rng(seed)
    return dataclasses.replace(
        base, breakdown_field_V_m=1e12, mu_alpha_Pa=base.mu_alpha_Pa * r.uniform(0.8, 1.2),
        eta_alpha_Ns_m=base.eta_alpha_Ns_m * r.uniform(0.5, 2.0),
        mu_beta_Pa=tuple(m * r.uniform(0.8, 1.2) for m in base.mu_beta_Pa),
        tau_beta_s=tuple(t * r.uniform(0.5, 2.0) for t in base.tau_beta_s), eta_beta_Ns_m=None)


def schedule(n, N, seed, *, u_max=4500.0, mean_hold=60):
    """Per-actuator held voltages, shape (n, N): each actuator jumps at its own random steps."""
    r = np.random.default_rng(seed)
    u = np.empty((n, N))
    for a in range(N):
        k = 0
        while k < n:
            hold = int(r.integers(1, 2 * mean_hold))
            u[k:k + hold, a] = r.choice([0.0, u_max]) if r.random() < 0.3 else r.uniform(0.0, u_max)
            k += hold
    return u


def bank_params(vhb, N, seed=0):
    return [perturbed(vhb.params, seed * 1000 + i) for i in range(N)]


def lock_lane(u, a, at):
    """Drive actuator `a` to a Gent lock from step `at` on."""
    u[at:, a] = 60_000.0


def unphysical_lane(vhb):
    """Parameters and start state whose first step gives a negative stretch (NON_PHYSICAL)."""
    p = dataclasses.replace(vhb.params, J_alpha=1e12, J_beta=1e12, eta_beta_Ns_m=None)
    return p, [1.0, -1e5, 3.0, 3.0, 3.0]


def reference(params, u, *, stride, y0=None, refine_factor=8, backend="auto", dt=DT):
    """One FixedStepDP5 per actuator, fed its column of `u`."""
    out = []
    for a, p in enumerate(params):
        ig = FixedStepDP5(p, dt, y0=None if y0 is None else y0[a], refine_factor=refine_factor,
                          backend=backend)
        r = ig.advance_held(u[:, a], stride=stride)
        out.append((ig, r))
    return out


def assert_matches(bank, res, refs, n):
    """Bank state, samples, monitors and failures equal the single-actuator runs, bit for bit."""
    for a, (ig, r) in enumerate(refs):
        assert same(bank.get_full_state(a)[:11], ig.get_full_state()[:11]), a
        assert same(bank.max_error_estimate[a], ig.max_error_estimate), a
        assert same(bank.min_gent_denominator[a], ig.min_gent_denominator), a
        assert res.n_done[a] == r.n_done, a
        m = len(r.sample_steps)
        assert same(res.samples_y[:m, a], r.samples_y), a
        assert same(res.samples_u[:m, a], r.samples_u), a
        assert np.array_equal(res.sample_steps[:m], r.sample_steps)
        if r.failure is None:
            assert bank.failures[a] is None and a not in res.failures and r.n_done == n
            assert bank.status[a] == 0
        else:
            f = bank.failures[a]
            assert f is not None and res.failures[a] == f, a
            assert (f.step, f.code, f.reason) == (r.failure.step, r.failure.code, r.failure.reason)
            assert same(f.state, r.failure.state) and same(f.voltage_V, r.failure.voltage_V)
            assert bank.status[a] == f.code
            # frozen: later samples repeat the last valid state
            assert same(res.samples_y[m:, a], np.broadcast_to(f.state, res.samples_y[m:, a].shape))


def assert_same_banks(x, y):
    """Two (bank, result, result) triples agree bit for bit."""
    assert same(x[0].y, y[0].y) and same(x[0].f, y[0].f) and same(x[0].u_f, y[0].u_f)
    assert same(x[0].max_error_estimate, y[0].max_error_estimate)
    assert same(x[0].min_gent_denominator, y[0].min_gent_denominator)
    for rx, ry in ((x[1], y[1]), (x[2], y[2])):
        assert same(rx.samples_y, ry.samples_y) and same(rx.samples_u, ry.samples_u)
        assert np.array_equal(rx.n_done, ry.n_done) and rx.failures == ry.failures


# --- determinism against single-actuator runs -------------------------------------
@needs_numba
@pytest.mark.parametrize("route", ["soa", "scalar"])
@pytest.mark.parametrize("N", [1, 2, 7, 64])
def test_each_actuator_is_a_single_twin(vhb, N, route):
    n = 1500
    params = bank_params(vhb, N, seed=N)
    u = schedule(n, N, seed=N)
    y0 = None
    if N >= 7:
        lock_lane(u, 3, 700)             # a Gent lock mid-run, inside a step
        u[1100:1140, 5] = 60_000.0       # ... and a dielectric breakdown in a short spike
        params[5] = params[5].replace(breakdown_field_V_m=51e6)
        params[6], y6 = unphysical_lane(vhb)  # a negative stretch on the first step
        y0 = BankIntegrator(params, DT).y  # each actuator's rest state ...
        y0[6] = y6                         # ... but the unphysical one's
    refs = reference(params, u, stride=7, y0=y0)
    bank = BankIntegrator(params, DT, y0=y0)
    assert bank.route == ("scalar" if N == 1 else "soa")
    bank.route = route
    res = bank.advance_held(u, stride=7)
    assert res.n_steps == n and bank.k == n
    assert_matches(bank, res, refs, n)
    if N >= 7:
        codes = {a: f.code for a, f in res.failures.items()}
        assert codes == {3: kernel.GENT_LOCK, 5: kernel.DIELECTRIC_BREAKDOWN,
                         6: kernel.NON_PHYSICAL}
    # the refinement was exercised: without it the trajectories differ
    plain = BankIntegrator(params, DT, y0=y0, refine_factor=1)
    plain.advance_held(u)
    assert not same(plain.y[0], bank.y[0])


@pytest.mark.parametrize("mod", ["kernel", "bank"])
def test_a_refined_step_takes_as_many_sub_steps_as_its_estimate_needs(mod):
    """The fewest of 2, 4, 8 whose summed estimate (est/n⁴) is within the tolerance; a failed
    full step, or an estimate beyond what the most sub-steps reach, gets them all. The bank's
    copy decides as the scalar kernel does."""
    from dea_twin.bank import kernel as BK
    fn = kernel.refine_subs if mod == "kernel" else BK.refine_subs1
    tol = 1e-7
    cases = [(1.5e-7, False, 8, 2), (16e-7, False, 8, 2), (16.1e-7, False, 8, 4),
             (256e-7, False, 8, 4), (257e-7, False, 8, 8), (1.0, False, 8, 8),
             (0.0, True, 8, 8), (1.0, False, 5, 5), (2e-6, False, 5, 4), (2e-6, False, 3, 3),
             (1.0, False, 2, 2), (1.0, False, 16, 16), (1e-4, False, 16, 8)]
    for est, bad, factor, want in cases:
        assert fn(est, bad, tol, factor) == want, (est, bad, factor)
    for est in np.geomspace(1e-7, 1.0, 200):
        for factor in (2, 3, 8, 16):
            assert BK.refine_subs1(est, False, tol, factor) == kernel.refine_subs(est, False, tol,
                                                                                  factor)


@needs_numba
def test_lanes_refined_in_different_sub_step_counts_in_one_block_are_single_twins(vhb):
    """Jumps of different sizes at one step: their lanes' steps after it are taken again in
    8, 4 or 2 sub-steps, gathered by count, and each lane stays its single twin."""
    jumps = [3000.0, 400.0, 60.0, 3000.0, 10.0, 150.0]
    N, n = len(jumps), 40
    params = bank_params(vhb, N, seed=5)
    u = np.full((n, N), 2000.0)
    u[10:] += np.array(jumps)
    counts = set()
    for a, p in enumerate(params):   # the sub-step counts the lanes' steps get
        ig = FixedStepDP5(p, DT, refine_factor=1)
        est = ig.advance_held(u[:, a], store_err=True).err_steps
        counts |= {kernel.refine_subs(e, False, 1e-7, 8) for e in est if e > 1e-7}
    assert counts == {2, 4, 8}
    refs = reference(params, u, stride=1)
    bank = BankIntegrator(params, DT)
    bank.route = "soa"
    assert_matches(bank, bank.advance_held(u, stride=1), refs, n)


@needs_numba
def test_without_refinement_matches_plain_single_twins(vhb):
    N, n = 7, 800
    params = bank_params(vhb, N, seed=3)
    u = schedule(n, N, seed=3)
    refs = reference(params, u, stride=5, refine_factor=1)
    bank = BankIntegrator(params, DT, refine_factor=1)
    assert_matches(bank, bank.advance_held(u, stride=5), refs, n)


@needs_numba
def test_stiff_preset_at_its_step(seed):
    N, n, dt = 7, 2000, 1e-5
    params = [perturbed(seed.params, 50 + i) for i in range(N)]
    u = schedule(n, N, seed=5, mean_hold=200)
    refs = reference(params, u, stride=100, dt=dt)
    bank = BankIntegrator(params, dt)
    assert_matches(bank, bank.advance_held(u, stride=100), refs, n)


@needs_numba
def test_order_and_batching_do_not_change_any_bit(vhb):
    N, n = 7, 1200
    params = bank_params(vhb, N, seed=7)
    u = schedule(n, N, seed=7)
    lock_lane(u, 2, 500)
    whole = BankIntegrator(params, DT)
    rw = whole.advance_held(u, stride=10)
    rng = np.random.default_rng(11)
    for trial in range(3):
        perm = rng.permutation(N)
        bank = BankIntegrator([params[a] for a in perm], DT)
        cuts = np.sort(rng.choice(np.arange(1, n), size=9, replace=False))
        cuts = np.concatenate([[0], cuts, [cuts[-1]], [n]])  # includes an empty batch
        ys, us, steps, failures = [], [], [], {}
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            r = bank.advance_held(u[lo:hi][:, perm], stride=10)
            ys.append(r.samples_y)
            us.append(r.samples_u)
            steps.append(r.sample_steps)
            failures.update(r.failures)
        inv = np.argsort(perm)
        assert same(np.concatenate(ys)[:, inv], rw.samples_y)
        assert same(np.concatenate(us)[:, inv], rw.samples_u)
        assert np.array_equal(np.concatenate(steps), rw.sample_steps)
        assert same(bank.y[inv], whole.y) and same(bank.f[inv], whole.f)
        assert same(bank.max_error_estimate[inv], whole.max_error_estimate)
        assert same(bank.min_gent_denominator[inv], whole.min_gent_denominator)
        assert {int(perm[a]): f for a, f in failures.items()} == rw.failures


@needs_numba
def test_python_backend_is_bit_identical(vhb):
    N, n = 7, 250
    params = bank_params(vhb, N, seed=9)
    u = schedule(n, N, seed=9, mean_hold=25)
    lock_lane(u, 1, 120)
    params[4], y4 = unphysical_lane(vhb)
    y0 = BankIntegrator(params, DT).y
    y0[4] = y4
    out = {}
    for backend, route in (("numba", "soa"), ("python", "soa"), ("python", "scalar")):
        bank = BankIntegrator(params, DT, y0=y0, backend=backend)
        assert bank.backend == backend
        bank.route = route
        res = bank.advance_held(u[:100], stride=3)
        res2 = bank.advance_held(u[100:], stride=3)
        out[backend, route] = (bank, res, res2)
    nb = out["numba", "soa"]
    for py in (out["python", "soa"], out["python", "scalar"]):
        assert_same_banks(nb, py)
    py = out["python", "soa"]
    assert set(nb[0].failures[a] is not None for a in (1, 4)) == {True}
    # and both are the single twins (pure-Python scalar kernel too)
    refs = reference(params, u, stride=3, y0=y0, backend="python")
    for a, (ig, _) in enumerate(refs):
        assert same(py[0].get_full_state(a)[:11], ig.get_full_state()[:11]), a


@pytest.mark.parametrize("route", ["soa", "scalar"])
def test_pure_python_bank_is_the_pure_python_single_twins(vhb, route):
    """The no-numba fallback on its own: bank and single twins both in plain Python."""
    N, n = 3, 150
    params = bank_params(vhb, N, seed=29)
    u = schedule(n, N, seed=29, mean_hold=20)
    lock_lane(u, 2, 60)
    bank = BankIntegrator(params, DT, backend="python")
    bank.route = route
    res = bank.advance_held(u, stride=4)
    assert_matches(bank, res, reference(params, u, stride=4, backend="python"), n)
    assert res.failures[2].code == kernel.GENT_LOCK


# --- per-actuator state handling ------------------------------------------------------
@needs_numba
def test_held_vector_equals_repeated_rows_and_fsal_is_per_actuator(vhb):
    N = 3
    params = bank_params(vhb, N, seed=13)
    a = BankIntegrator(params, DT)
    b = BankIntegrator(params, DT)
    levels = np.array([1000.0, 2000.0, 3000.0])
    a.advance_held(levels, 40)
    b.advance_held(np.tile(levels, (40, 1)))
    assert same(a.y, b.y) and same(a.f, b.f)
    # only actuator 1 changes: the others keep their FSAL derivative and voltage
    f_before, uf_before = a.f, a.u_f
    new = levels.copy()
    new[1] = 3500.0
    a.advance_held(new, 1)
    assert same(a.u_f, new)
    single = FixedStepDP5(params[1], DT)
    single.advance_held(levels[1], 40)
    single.advance_held(3500.0, 1)
    assert same(a.get_full_state(1), single.get_full_state())
    assert not same(f_before[1], a.f[1]) and same(uf_before[[0, 2]], levels[[0, 2]])


@needs_numba
def test_reset_one_actuator_and_continue_as_a_single_twin(vhb):
    N, n = 4, 600
    params = bank_params(vhb, N, seed=17)
    u = schedule(n, N, seed=17)
    lock_lane(u, 2, 100)
    bank = BankIntegrator(params, DT)
    bank.advance_held(u[:300])
    assert bank.status[2] == kernel.GENT_LOCK and bank.failures[2].step >= 100
    frozen = bank.y[2]
    bank.advance_held(u[300:400])
    assert same(bank.y[2], frozen)  # stays frozen
    # reset the failed one only: it restarts from rest at the current k, others untouched
    others = bank.get_full_state(0)
    bank.reset(2)
    assert bank.status[2] == 0 and bank.failures[2] is None
    assert np.isnan(bank.u_f[2]) and bank.min_gent_denominator[2] == np.inf
    assert same(bank.get_full_state(0), others)
    twin = FixedStepDP5(params[2], DT, k0=bank.k)
    u2 = u[400:].copy()
    u2[:, 2] = 1500.0
    # hand actuator 0 to a single twin and let both run on
    single0 = bank.single(0)
    bank.advance_held(u2)
    twin.advance_held(u2[:, 2])
    single0.advance_held(u2[:, 0])
    assert same(bank.get_full_state(2), twin.get_full_state())
    assert same(bank.get_full_state(0), single0.get_full_state())
    # set_full_state takes a single twin's state back into the bank
    bank.set_full_state(3, twin.get_full_state())
    assert same(bank.get_full_state(3), twin.get_full_state())
    # freeze() (a fault found outside the kernel) stops an actuator without a step failure
    held = bank.y[1]
    bank.freeze(1)
    r = bank.advance_held(np.full(N, 1000.0), 30)
    assert r.failures == {} and r.n_done[1] == 0 and r.n_done[0] == 30
    assert same(bank.y[1], held)
    bank.reset(k0=0)
    assert bank.k == 0 and same(bank.y, BankIntegrator(params, DT).y)
    assert all(f is None for f in bank.failures) and np.all(np.isnan(bank.u_f))


@needs_numba
def test_monitor_reset_per_actuator(vhb):
    params = bank_params(vhb, 2, seed=19)
    bank = BankIntegrator(params, DT)
    bank.advance_held(np.array([3000.0, 3000.0]), 50)
    assert np.all(bank.max_error_estimate > 0) and np.all(bank.min_gent_denominator < 1)
    bank.monitor_reset(1)
    assert bank.max_error_estimate[1] == 0.0 and bank.min_gent_denominator[1] == np.inf
    assert bank.max_error_estimate[0] > 0
    bank.monitor_reset()
    assert np.all(bank.max_error_estimate == 0.0)


def test_bad_arguments(vhb):
    p = vhb.params
    with pytest.raises(ValueError, match="`params_list`"):
        BankIntegrator([], DT)
    with pytest.raises(TypeError, match=r"`params_list\[1\]`"):
        BankIntegrator([p, "x"], DT)
    with pytest.raises(ValueError, match="`dt_s`"):
        BankIntegrator([p], -1.0)
    with pytest.raises(ValueError, match="`backend`"):
        BankIntegrator([p], DT, backend="gpu")
    with pytest.raises(ValueError, match="`refine_factor`"):
        BankIntegrator([p], DT, refine_factor=0)
    with pytest.raises(ValueError, match="`refine_tol`"):
        BankIntegrator([p], DT, refine_tol=float("nan"))
    with pytest.raises(ValueError, match="`y0`"):
        BankIntegrator([p, p], DT, y0=np.ones((3, 5)))
    bank = BankIntegrator([p, p], DT, backend="python")
    with pytest.raises(ValueError, match="`u_V`"):
        bank.advance_held(np.ones(3), 4)
    with pytest.raises(ValueError, match="`n` is required"):
        bank.advance_held(np.ones(2))
    with pytest.raises(ValueError, match="`n` = 3"):
        bank.advance_held(np.ones((4, 2)), 3)
    with pytest.raises(ValueError, match="finite"):
        bank.advance_held(np.array([1.0, np.nan]), 2)
    with pytest.raises(ValueError, match="`stride`"):
        bank.advance_held(np.ones(2), 2, stride=-1)
    with pytest.raises(IndexError, match="`i`"):
        bank.reset(2)
    with pytest.raises(ValueError, match="`k0`"):
        bank.reset(0, k0=3)
    with pytest.raises(ValueError, match="`full`"):
        bank.set_full_state(0, np.zeros(11))
    with pytest.raises(ValueError, match="at step 5"):
        bank.set_full_state(0, np.r_[np.ones(11), 5.0])
    assert bank.advance_held(np.ones(2), 0).n_steps == 0 and bank.k == 0


@pytest.mark.parametrize("backend", ["numba", "python"])
def test_thread_count_changes_no_bit(vhb, backend):
    """1, 2 and 3 threads (lane ranges split unevenly, on multiples of 8), and blocks smaller
    than a range: every actuator is its single twin, bit for bit."""
    if backend == "numba" and NUMBA_OFF:
        pytest.skip("DEA_TWIN_DISABLE_NUMBA=1 turns the compiled kernels off for this run")
    import dea_twin.bank.integrator as integrator
    N, n = 45, 400
    params = bank_params(vhb, N, seed=45)
    u = schedule(n, N, seed=45)
    lock_lane(u, 20, 150)
    refs = reference(params, u, stride=9, backend=backend)
    runs = []
    for threads, block in ((1, integrator.BLOCK), (2, integrator.BLOCK), (3, integrator.BLOCK),
                           (3, 5)):
        bank = BankIntegrator(params, DT, backend=backend, threads=threads)
        assert bank.threads == threads and len(bank._ranges) == threads
        old_block, integrator.BLOCK = integrator.BLOCK, block
        try:
            res = bank.advance_held(u[:250], stride=9)
            res2 = bank.advance_held(u[250:], stride=9)
        finally:
            integrator.BLOCK = old_block
        runs.append((bank, res, res2))
        whole = dataclasses.replace(
            res, n_steps=n, n_done=res.n_done + res2.n_done, failures={**res.failures, **res2.failures},
            samples_y=np.concatenate([res.samples_y, res2.samples_y]),
            samples_u=np.concatenate([res.samples_u, res2.samples_u]),
            sample_steps=np.concatenate([res.sample_steps, res2.sample_steps]))
        assert_matches(bank, whole, refs, n)
    for other in runs[1:]:
        assert_same_banks(runs[0], other)


def test_lane_ranges_and_the_thread_setting(vhb, monkeypatch):
    from dea_twin.bank.integrator import THREADS_ENV, default_threads, lane_ranges
    assert lane_ranges(45, 3) == [(0, 16), (16, 32), (32, 45)]
    assert lane_ranges(1000, 2) == [(0, 504), (504, 1000)]
    assert lane_ranges(5, 4) == [(0, 5)]           # fewer lanes than a cache line each
    for N, t in ((1, 1), (7, 3), (1000, 7), (4096, 16)):
        r = lane_ranges(N, t)
        assert r[0][0] == 0 and r[-1][1] == N and all(a < b for a, b in r)
        assert all(b0 == a1 for (_, b0), (a1, _) in zip(r[:-1], r[1:]))
        assert all(a % 8 == 0 for a, _ in r)
    monkeypatch.delenv(THREADS_ENV, raising=False)
    assert default_threads(10) == 1
    monkeypatch.setenv(THREADS_ENV, "3")
    assert default_threads(10) == 3 and BankIntegrator([vhb.params] * 2, DT).threads == 3
    monkeypatch.setenv(THREADS_ENV, "two")
    with pytest.raises(ValueError, match=THREADS_ENV):
        default_threads(10)
    monkeypatch.delenv(THREADS_ENV)
    bank = BankIntegrator([vhb.params] * 2, DT, threads=2)
    for bad in (0, 1.5, True, "2"):
        with pytest.raises(ValueError, match="`threads` must be an integer >= 1"):
            bank.threads = bad
    with pytest.raises(ValueError, match="`threads`"):
        BankIntegrator([vhb.params], DT, threads=0)


# --- the kernel itself ------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["numba", "python"])
def test_fused_seven_stage_attempt_equals_the_tableau_loops(vhb, backend):
    """attempt7 (written-out stages) and attempt (loops over A) agree bit for bit, garbage too."""
    if backend == "numba" and NUMBA_OFF:
        pytest.skip("DEA_TWIN_DISABLE_NUMBA=1 turns the compiled kernels off for this run")
    from dea_twin.bank import kernel as compiled
    from dea_twin.bank import pure_bank_kernel
    from dea_twin.bank.integrator import _kernel_rows
    from dea_twin.model import pack
    from dea_twin.tableau import DORMAND_PRINCE
    mod = compiled if backend == "numba" else pure_bank_kernel()
    A, B, _, E = DORMAND_PRINCE.arrays()
    r = np.random.default_rng(23)
    M = 37
    params = bank_params(vhb, M, seed=23)
    PT = np.stack([pack(p) for p in params], axis=1)
    PT[[4, 8], 6] = 1e12  # no lock, and a stretch rate that overshoots zero
    PT = _kernel_rows(PT)
    Y0 = np.array([3.0, 0.0, 3.0, 3.0, 3.0])[:, None] * r.uniform(0.85, 1.3, (5, M))
    Y0[1] = r.uniform(-200.0, 200.0, M)
    K1 = r.normal(0.0, 5.0, (5, M))
    Y0[0, 3] = 7.2       # past the Gent lock: a stage fails
    K1[4, 5] = np.nan    # a NaN stage derivative
    Y0[:, 6] = [1.0, -1e5, 3.0, 3.0, 3.0]
    U = r.uniform(0.0, 6000.0, M)
    codes = set()
    for nsub in (1, 8):
        out = []
        for fused in (True, False):
            K = np.full((35, M), 7.0)
            K[:5] = K1
            S = np.zeros((5, M))
            EST = np.zeros(M)
            BAD = np.zeros(M, dtype=np.int64)
            BAD[7] = -1  # a lane left alone
            MON1 = np.full(M, np.inf)
            Z, SE = np.zeros((5, M)), np.zeros((5, M))
            args = [Y0, K, U, PT, S, EST, BAD, MON1, Z, SE, A, B, E]
            if backend == "python":
                args = [x.tolist() for x in args]
            Y0_, K_, U_, PT_, S_, EST_, BAD_, MON1_, Z_, SE_, A_, B_, E_ = args
            if fused:
                mod.attempt7(0, M, nsub, 1e-4 / nsub, Y0_, K_, U_, PT_, S_, EST_, BAD_, MON1_,
                             A_, B_, E_)
            else:
                mod.attempt(0, M, nsub, 1e-4 / nsub, Y0_, K_, U_, PT_, Z_, S_, SE_, EST_, BAD_,
                            MON1_, A_, B_, E_, 7)
            args = args[:8]
            out.append([np.array(x) for x in args[1:]])
        bad = out[0][5]  # K, U, PT, S, EST, BAD, MON1
        codes |= set(bad.tolist())
        good = bad == 0
        for x, y in zip(out[0], out[1]):
            if x.ndim == 2:
                x, y = x[:, good], y[:, good]
            else:
                x, y = x[good], y[good]
            assert same(x, y)
        assert np.array_equal(out[0][5], out[1][5])   # the failure codes
        assert same(out[0][6], out[1][6])             # the monitors, failed lanes too
    assert codes >= {0, -1, kernel.GENT_LOCK, kernel.NON_PHYSICAL}
