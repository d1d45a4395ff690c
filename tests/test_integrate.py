"""Fixed-step Dormand–Prince: accuracy against scipy, order, determinism, guards, failures."""
import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import linregress

from dea_twin import kernel
from dea_twin.integrate import (FixedStepDP5, StepSizeError, check_dt, numba_available,
                                stability_bound)
from dea_twin.model import gent_denominators
from dea_twin.reference import reference_held, reference_waveform
from dea_twin.signals import parse_waveform
from dea_twin.simulate import simulate
from support.compiled import NUMBA_OFF, needs_numba

SINE_01 = "sine:offset=2000,amplitude=2000,freq=0.1"
SINE_1 = "sine:offset=2000,amplitude=2000,freq=1"
STEP_3K = "step:level=3000,at=0"


# --- accuracy against the scipy reference ------------------------------------------
@pytest.mark.parametrize("preset,spec,duration,dt", [
    ("vhb4910", SINE_01, 10.0, 1e-4),
    ("vhb4910", SINE_1, 2.0, 1e-4),
    ("vhb4910", STEP_3K, 1.0, 1e-4),
    ("seed-paper-trends", SINE_01, 1.5, 1e-5),
    ("seed-paper-trends", SINE_1, 1.0, 1e-5),
    ("seed-paper-trends", STEP_3K, 0.5, 1e-5),
])
def test_fixed_step_matches_reference(request, preset, spec, duration, dt):
    rp = request.getfixturevalue("vhb" if preset == "vhb4910" else "seed")
    w = parse_waveform(spec)
    fixed = simulate(rp.params, w, duration, dt, 0.005)
    ref = reference_waveform(rp.params, w, fixed.t_s)
    err = np.abs(fixed.y - ref).max(axis=0)
    assert err[0] < 1e-8, err          # stretch λ
    assert err[2:].max() < 1e-8, err   # viscous stretches
    assert err[1] < 1e-6, err          # stretch rate
    assert fixed.failure is None


def test_convergence_order_is_five(vhb):
    w = parse_waveform(SINE_1)
    T, sample = 0.1, 1e-3  # the start transient, where the error is largest

    def run(dt):
        return simulate(vhb.params, w, T, dt, sample).y

    truth = run(1.5625e-6)
    # h·|μ_fast| ≤ 0.8: the asymptotic range (at 1e-4 s the stiff mode, h·μ ≈ −1.5, still
    # adds a faster-decaying error on top, and the apparent order is above 6)
    dts = np.array([5e-5, 2.5e-5, 1.25e-5])
    errs = [np.abs(run(dt) - truth)[:, 1].max() for dt in dts]  # stretch rate, the worst state
    slope = linregress(np.log(dts), np.log(errs)).slope
    assert 4.6 < slope < 5.4, (slope, errs)


def test_held_square_wave_against_reference_split_at_edges(vhb):
    dt = 1e-4
    w = parse_waveform("square:offset=2000,amplitude=1000,freq=5")  # edges every 0.1 s
    n = 10_000
    k = np.arange(n)
    u = np.array([w((i + 0.5) * dt) for i in k])
    assert set(np.unique(u)) == {1000.0, 3000.0}
    ig = FixedStepDP5(vhb.params, dt)
    res = ig.advance_held(u, stride=50)
    t = res.sample_steps * dt
    ref = reference_held(vhb.params, dt, u, t)
    err = np.abs(res.samples_y - ref).max(axis=0)
    assert err[0] < 1e-8 and err[1] < 1e-6, err
    # the same square wave as a waveform (edges on step boundaries keep full order)
    fw = simulate(vhb.params, w, 1.0, dt, 0.005)
    err_w = np.abs(fw.y - reference_waveform(vhb.params, w, fw.t_s)).max(axis=0)
    assert err_w[0] < 1e-8, err_w


def test_changed_held_value_reevaluates_first_stage(vhb):
    u = np.array([2000.0] * 7 + [3500.0] * 7)
    a = FixedStepDP5(vhb.params, 1e-4)
    a.advance_held(u)
    # fresh integrator from the mid state: it has no FSAL derivative and must evaluate stage 1
    b = FixedStepDP5(vhb.params, 1e-4)
    b.advance_held(u[:7])
    c = FixedStepDP5(vhb.params, 1e-4, y0=b.y, k0=7)
    c.advance_held(u[7:])
    assert np.array_equal(a.y, c.y)
    # a stepper that wrongly reused the old derivative would differ measurably
    assert not np.array_equal(b.f, FixedStepDP5(vhb.params, 1e-4, y0=b.y).f)


# --- determinism ----------------------------------------------------------------------
def _chunked(params, w, sizes, backend="auto"):
    ig = FixedStepDP5(params, 1e-4, backend=backend)
    ys = []
    for n in sizes:
        r = ig.advance_waveform(w, n, stride=100)
        ys.append(r.samples_y)
    return ig.y, np.concatenate(ys)


def test_bit_identical_across_runs_and_chunkings(vhb, paper_sine):
    n = 20_000
    y_one, s_one = _chunked(vhb.params, paper_sine, [n])
    y_two, s_two = _chunked(vhb.params, paper_sine, [n])
    assert np.array_equal(y_one, y_two) and np.array_equal(s_one, s_two)
    rng = np.random.default_rng(7)
    sizes = []
    while sum(sizes) < n:
        sizes.append(int(min(rng.integers(1, 900), n - sum(sizes))))
    for chunks in ([1] * 500 + [n - 500], [37] * (n // 37) + [n % 37], sizes):
        y_c, s_c = _chunked(vhb.params, paper_sine, chunks)
        assert np.array_equal(y_c, y_one)
        assert np.array_equal(s_c, s_one)


@needs_numba
def test_the_compiled_kernels_are_in_use():
    """A broken numba install fails here (the package would fall back to plain Python)."""
    import numba  # noqa: F401  (its own ImportError, if any)

    from dea_twin.bank import kernel as bank_kernel
    from dea_twin.observer import _kernels as observer_kernels
    assert numba_available() and kernel.NUMBA and bank_kernel.NUMBA and observer_kernels.NUMBA


@needs_numba
def test_numba_and_pure_python_bit_identical(vhb, paper_sine):
    n = 6_000
    y_nb, s_nb = _chunked(vhb.params, paper_sine, [n], backend="numba")
    y_py, s_py = _chunked(vhb.params, paper_sine, [n], backend="python")
    assert np.array_equal(y_nb, y_py) and np.array_equal(s_nb, s_py)
    u = np.repeat([0.0, 2500.0, 4000.0, 1000.0], n // 4)
    a = FixedStepDP5(vhb.params, 1e-4, backend="numba")
    b = FixedStepDP5(vhb.params, 1e-4, backend="python")
    ra, rb = a.advance_held(u, stride=7, store_err=True), b.advance_held(u, stride=7, store_err=True)
    assert np.array_equal(a.y, b.y) and np.array_equal(a.f, b.f)
    assert np.array_equal(ra.samples_y, rb.samples_y)
    assert np.array_equal(ra.err_steps, rb.err_steps)
    assert a.max_error_estimate == b.max_error_estimate


def _kernel_outputs(mod, fn, params, dt, n, code, wp, tt, tu, nT, u, refine_factor):
    """Everything `fn` (a kernel entry point of `mod`) writes, from rest, in two batches."""
    from dea_twin.model import initial_state, pack
    from dea_twin.tableau import DORMAND_PRINCE
    conv = (lambda a: a.tolist()) if mod is not kernel or not kernel.NUMBA else (lambda a: a)
    A, B, C, E = (conv(x) for x in DORMAND_PRINCE.arrays())
    state = conv(np.concatenate([initial_state(params), np.zeros(5), [np.nan]]))
    mon, P = conv(np.array([0.0, np.inf])), conv(pack(params))
    outs = []
    for k0, m in ((0, n // 3), (n // 3, n - n // 3)):
        oy, ou, err = conv(np.zeros(m * 5)), conv(np.zeros(m)), conv(np.zeros(m))
        ret = fn(state, k0, m, dt, P, A, B, C, E, 7, code, conv(wp), conv(tt), conv(tu), nT,
                 conv(u[k0:k0 + m]), 1, oy, ou, mon, err, refine_factor, 1e-7,
                 conv(np.zeros(35)), conv(np.zeros(15)))
        outs.append((ret, np.array(oy), np.array(ou), np.array(err)))
        if ret[1] != kernel.OK:
            break
    return np.array(state), np.array(mon), outs


@pytest.mark.parametrize("pure", [False, True])
def test_unrolled_kernel_matches_generic_loop(vhb, seed, pure):
    """`run` takes a 7-stage tableau to the unrolled `_run7`: the generic loop's bits, always."""
    if not pure and NUMBA_OFF:
        pytest.skip("DEA_TWIN_DISABLE_NUMBA=1 turns the compiled kernels off for this run")
    from dea_twin.integrate import pure_kernel
    mod = pure_kernel() if pure else kernel
    n = 600 if pure else 6000
    rng = np.random.default_rng(3)
    stair = np.repeat(rng.uniform(0.0, 4500.0, n // 20 + 1), 20)[:n]
    lock = stair.copy()
    lock[n // 2:] = 60_000.0
    d = np.zeros(1)
    cases = [(kernel.W_HELD, d, d, d, 1, u) for u in (stair, lock, np.full(n, 3000.0))]
    for spec in (SINE_1, "sine:offset=2500,amplitude=2000,freq=40,phase=0.3", STEP_3K,
                 "square:offset=2500,amplitude=2000,freq=40,duty=0.3",
                 "triangle:offset=2000,amplitude=2000,freq=30",
                 "chirp:offset=2000,amplitude=1500,f0=1,f1=80,t1=0.2"):
        w = parse_waveform(spec)
        cases.append((w.code, w.wp, w.table_t_s, w.table_u_V, w.n_table, np.zeros(n)))
    for rp, dt in ((vhb, 1e-4), (seed, 1e-5)):
        for case in cases:
            for rf in (1, 8):
                a = _kernel_outputs(mod, mod.run, rp.params, dt, n, *case, rf)
                b = _kernel_outputs(mod, mod._run_generic, rp.params, dt, n, *case, rf)
                assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
                assert len(a[2]) == len(b[2])
                for (ra, *xa), (rb, *xb) in zip(a[2], b[2]):
                    assert tuple(ra) == tuple(rb)
                    assert all(x.tobytes() == y.tobytes() for x, y in zip(xa, xb))


def test_pure_python_fallback_when_numba_disabled(vhb):
    code = ("import dea_twin.kernel as k, sys; from dea_twin.integrate import FixedStepDP5;"
            "from dea_twin.config import load_preset; p = load_preset('vhb4910').params;"
            "i = FixedStepDP5(p, 1e-4); i.advance_held(3000.0, 300);"
            "print(k.NUMBA, i.backend, repr(i.y.tolist()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={"DEA_TWIN_DISABLE_NUMBA": "1", "PATH": ""}).stdout.split(" ", 2)
    assert out[:2] == ["False", "python"]
    ig = FixedStepDP5(vhb.params, 1e-4)
    ig.advance_held(3000.0, 300)
    assert out[2].strip() == repr(ig.y.tolist())


def test_time_is_step_count_times_dt(vhb, paper_sine):
    ig = FixedStepDP5(vhb.params, 1e-4, k0=5)
    r = ig.advance_waveform(paper_sine, 1000, stride=250)
    assert ig.k == 1005 and ig.t_s == 1005 * 1e-4
    assert r.sample_steps.tolist() == [250, 500, 750, 1000]


# --- step-size guard -----------------------------------------------------------------
def test_stability_bound_values(vhb, seed):
    b = stability_bound(vhb.params, 4000.0)
    assert 2.12e-4 < b.dt_max_s < 2.14e-4
    bs = stability_bound(seed.params, 4000.0)
    assert 2.095e-5 < bs.dt_max_s < 2.12e-5


def test_no_bound_where_no_equilibrium_or_below_a_nanosecond(vhb):
    from dea_twin.integrate import default_dt
    # pressed against the Gent lock (no equilibrium, ~1e10 V here) no step is stable
    with pytest.raises(StepSizeError, match=r"no equilibrium at U = 1\.25e\+11 V .* Gent lock "
                                            r"λ = 7\.336.*lower the voltage range"):
        stability_bound(vhb.params, 1e12)
    # a bound exists at 10 MV, but below the 1 ns that whole-nanosecond stamps allow
    b = stability_bound(vhb.params, 1e7)
    assert 0.0 < b.dt_max_s < 1e-9
    with pytest.raises(StepSizeError, match=r"below the finest step the twin takes \(1e-09 s"):
        default_dt(vhb.params, 1e-4, 1e7)
    c = default_dt(vhb.params, 1e-4, 1e5)   # 100 kV: stiffer, and still a whole-ns step
    assert c.note and 1e-9 <= c.dt_s <= 0.9 * c.bound.dt_max_s
    assert round(c.dt_s * 1e9) == c.dt_s * 1e9


def test_dt_beyond_bound_refused(vhb, seed, paper_sine):
    with pytest.raises(StepSizeError, match=r"stability bound 0\.0002129.* use dt <= 0\.000213"):
        check_dt(vhb.params, 2.2e-4, 4000.0)
    with pytest.raises(StepSizeError, match="beyond"):
        simulate(seed.params, paper_sine, 1.0, 1e-4, 0.01)
    check_dt(vhb.params, 2.1e-4, 4000.0)


def test_bound_is_where_the_method_goes_unstable(vhb):
    w = parse_waveform("step:level=4000")
    b = stability_bound(vhb.params, 4000.0).dt_max_s
    below = FixedStepDP5(vhb.params, 0.995 * b)
    below.advance_waveform(w, int(2.0 / below.dt_s))
    assert abs(below.y[1]) < 1.0  # settled
    # the bound is a property of the plain method (refinement would rescue the step)
    above = FixedStepDP5(vhb.params, 1.01 * b, refine_factor=1)
    above.advance_waveform(w, int(2.0 / above.dt_s))
    assert above.failure is not None or abs(above.y[1]) > 10.0


# --- failures are statuses, not integrated through ----------------------------------
def test_gent_lock_crossing_reported(vhb):
    # a membrane that does not break down first (30 kV breaks vhb4910 down at once)
    ig = FixedStepDP5(vhb.params.replace(breakdown_field_V_m=1e12), 1e-4)
    r = ig.advance_held(30_000.0, 10_000)
    assert r.failure is not None and r.n_done < 10_000
    f = r.failure
    assert f.code == kernel.GENT_LOCK and "Gent lock" in f.reason
    assert f.step == ig.k == r.n_done and f.t_s == f.step * 1e-4
    assert f.voltage_V == 30_000.0
    assert np.all(gent_denominators(np.array(f.state), vhb.params) > 0)  # last valid state kept
    assert np.array_equal(np.array(f.state), ig.y)
    assert "not taken" in str(f)
    with pytest.raises(RuntimeError, match="failed integrator"):
        ig.advance_held(0.0, 1)
    ig.reset()
    assert ig.failure is None and ig.advance_held(0.0, 10).n_done == 10


def test_bad_arguments(vhb, paper_sine):
    with pytest.raises(ValueError, match="`dt_s` must be positive"):
        FixedStepDP5(vhb.params, 0.0)
    ig = FixedStepDP5(vhb.params, 1e-4)
    with pytest.raises(ValueError, match="must be finite"):
        ig.advance_held([1.0, float("nan")])
    with pytest.raises(ValueError, match="`n` is required"):
        ig.advance_held(1.0)
    with pytest.raises(ValueError, match="whole multiple of dt"):
        simulate(vhb.params, paper_sine, 1.0, 1e-4, 0.00015)


def test_reference_held_accepts_sample_times_rounded_past_the_end(vhb):
    dt = 1e-4
    k0, n = 37, 200
    u = np.full(n, 2500.0)
    t_end_ns = (k0 + n) * 100_000
    t = np.array([(k0 + 100) * dt, t_end_ns * 1e-9])  # the ns-based time may round past (k0+n)·dt
    ig = FixedStepDP5(vhb.params, dt, k0=k0)
    ig.advance_held(u)
    ref = reference_held(vhb.params, dt, u, t, k0=k0)
    assert np.all(np.isfinite(ref))
    assert np.abs(ref[-1] - ig.y).max() < 1e-6


def test_steps_after_a_jump_are_refined_to_full_accuracy(vhb):
    w = parse_waveform(STEP_3K)
    t = np.arange(501) * 1e-4   # every step of the first 50 ms, where the fast mode rings
    ref = reference_waveform(vhb.params, w, t, rtol=1e-12, atol=1e-14)

    def run(**kw):
        ig = FixedStepDP5(vhb.params, 1e-4, **kw)
        r = ig.advance_waveform(w, 500, stride=1, store_err=True)
        return np.vstack([ig._y_init, r.samples_y]), r.err_steps

    y, err = run()
    assert np.abs(y - ref)[:, 0].max() < 1e-9
    assert np.abs(y - ref)[:, 1].max() < 1e-5
    # the plain method at the same dt: stable, but the first steps miss the fast mode
    y_plain, err_plain = run(refine_factor=1)
    assert np.abs(y_plain - ref)[:, 0].max() > 1e-6
    assert err_plain[0] > 1e-7 >= err_plain[-1]   # only the first steps are refined


def test_refinement_arguments_checked(vhb):
    with pytest.raises(ValueError, match="`refine_factor` must be an integer >= 1"):
        FixedStepDP5(vhb.params, 1e-4, refine_factor=0)
    with pytest.raises(ValueError, match="`refine_tol` must be positive"):
        FixedStepDP5(vhb.params, 1e-4, refine_tol=float("nan"))


@pytest.mark.parametrize("kind", ["single", "bank"])
def test_single_and_bank_integrators_check_arguments_alike(vhb, kind):
    from dea_twin.bank.integrator import BankIntegrator

    def make(**kw):
        if kind == "single":
            return FixedStepDP5(vhb.params, kw.pop("dt_s", 1e-4), **kw)
        return BankIntegrator([vhb.params], kw.pop("dt_s", 1e-4), **kw)

    assert make(refine_factor=np.int64(4)).refine_factor == 4
    assert make(dt_s=np.float64(1e-4), refine_tol=np.float32(1e-7), k0=np.int64(3)).k == 3
    for kw, msg in (({"refine_factor": True}, "`refine_factor` must be an integer >= 1"),
                    ({"refine_factor": 2.0}, "`refine_factor` must be an integer >= 1"),
                    ({"refine_factor": 0}, "`refine_factor` must be an integer >= 1"),
                    ({"refine_tol": "1e-7"}, "`refine_tol` must be positive and finite"),
                    ({"refine_tol": math.nan}, "`refine_tol` must be positive and finite"),
                    ({"dt_s": True}, "`dt_s` must be positive and finite"),
                    ({"k0": 1.0}, "`k0` must be an integer"),
                    ({"backend": "gpu"}, "`backend` must be 'auto', 'numba' or 'python'")):
        with pytest.raises(ValueError, match=msg):
            make(**kw)


def _bogacki_shampine():
    """Bogacki–Shampine 3(2), FSAL with 4 stages: a tableau for the generic loop."""
    from fractions import Fraction as Fr

    from dea_twin.tableau import ButcherTableau
    return ButcherTableau("bogacki-shampine-3(2)", 3, 2,
                          c=(Fr(0), Fr(1, 2), Fr(3, 4), Fr(1)),
                          a=((), (Fr(1, 2),), (Fr(0), Fr(3, 4)), (Fr(2, 9), Fr(1, 3), Fr(4, 9))),
                          b=(Fr(2, 9), Fr(1, 3), Fr(4, 9), Fr(0)),
                          b_hat=(Fr(7, 24), Fr(1, 4), Fr(1, 3), Fr(1, 8)))


@pytest.mark.parametrize("backend", ["auto", "python"])
@pytest.mark.parametrize("stages", [7, 4])
def test_the_unrecorded_held_call_is_the_recorded_one(vhb, backend, stages):
    """advance_held without samples (one compiled call of few arguments on numba: the
    unrolled loop's own for Dormand–Prince, the general one for another tableau) steps the
    same bits as with samples and the error record, fails the same way, and refuses a
    non-finite voltage before stepping."""
    from dea_twin.tableau import DORMAND_PRINCE
    tab = DORMAND_PRINCE if stages == 7 else _bogacki_shampine()
    assert tab.n_stages == stages
    u = np.concatenate([np.full(40, 3000.0), np.linspace(3000.0, 500.0, 60), np.full(30, 70_000.0)])
    fast, full = (FixedStepDP5(vhb.params, 1e-4, tableau=tab, backend=backend) for _ in "ab")
    assert fast.held_kernel is (kernel.run_held_ws7 if stages == 7 else kernel.run_held_ws)
    r_fast, r_full = [], []
    for i in range(0, u.size, 10):
        r_fast.append(fast.advance_held(u[i:i + 10]))
        r_full.append(full.advance_held(u[i:i + 10], stride=3, store_err=True))
        if r_full[-1].failure is not None:
            break
    assert np.array_equal(fast.get_full_state().view(np.uint64), full.get_full_state().view(np.uint64))
    assert fast.max_error_estimate == full.max_error_estimate
    assert fast.min_gent_denominator == full.min_gent_denominator
    assert [r.n_done for r in r_fast] == [r.n_done for r in r_full]
    assert r_fast[-1].samples_y.shape == (0, 5) and r_fast[-1].err_steps is None
    fails = [(r.failure.step, r.failure.code, r.failure.state) for r in r_fast if r.failure]
    assert fails and fails == [(r.failure.step, r.failure.code, r.failure.state)
                               for r in r_full if r.failure]
    tw = FixedStepDP5(vhb.params, 1e-4, backend=backend)
    tw.advance_held(2000.0, 5)
    before = tw.get_full_state()
    with pytest.raises(ValueError, match="must be finite"):
        tw.advance_held(np.array([2000.0, 2000.0, math.inf]))
    assert np.array_equal(tw.get_full_state(), before) and tw.k == 5


def test_held_voltages_of_any_layout_step_the_same_bits(vhb):
    """Native, byte-swapped, strided and read-only voltage arrays (the last three through a
    native copy: no other signature of the compiled call, whose compile would stall a node
    mid-run) step the same bits, and batches that record nothing report their own step
    counts whichever lengths come in turn (their results are shared per count)."""
    u = np.linspace(500.0, 3000.0, 40)
    FixedStepDP5(vhb.params, 1e-4).advance_held(u[:2])
    signatures = list(getattr(kernel.run_held_ws7, "signatures", []))
    swapped = u.astype(u.dtype.newbyteorder())
    strided = np.repeat(u, 2)[::2]
    frozen = u.copy()
    frozen.flags.writeable = False
    states = []
    for arr in (u, swapped, strided, frozen):
        tw = FixedStepDP5(vhb.params, 1e-4)
        done = [tw.advance_held(arr[i:i + n]).n_done for i, n in ((0, 10), (10, 5), (15, 10),
                                                                   (25, 15))]
        assert done == [10, 5, 10, 15]
        states.append(tw.get_full_state().view(np.uint64))
    assert all(np.array_equal(states[0], s) for s in states[1:])
    assert list(getattr(kernel.run_held_ws7, "signatures", [])) == signatures
    with pytest.raises(dataclasses.FrozenInstanceError):
        tw.advance_held(u[:3]).n_done = 4
