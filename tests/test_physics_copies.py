"""Every copy of the physics agrees with its source, bit for bit.

numba compiles (and caches) what a kernel module holds, so the parameter-slot table
and the Gent/branch algebra are written out again where numba needs them: in
`dea_twin.kernel` (the source of `dea_twin.model.rhs`), `dea_twin.bank.kernel` (also a
bank's message arrays: the state stresses and the electrical channels), the observer's
kernels and the C transcription of the benchmark. Here every copy is
evaluated on the same random states and compared with its source bit for bit;
the slot tables are compared with `dea_twin.model`'s. (The uniaxial copies of
`dea_twin.calibration.tensile` are other kinematics; tests/test_tensile.py holds them
to the 3-D law and that law's equibiaxial reduction to the membrane model.)
"""
from __future__ import annotations

import ctypes
import os
import shutil
import subprocess

import numpy as np
import pytest

from dea_twin import kernel as K
from dea_twin import model as M
from dea_twin.bank import kernel as BK
from dea_twin.config import resolve
from dea_twin.observer import _kernels as OK

SLOTS = ("MASS", "ETA_A", "ELEC", "TWO_MU_A", "J_A", "TWO_MU_B", "J_B", "TWO_SIGMA", "RATE_B",
         "CAP", "THICK", "BD_COEF", "BD_EXP", "BD_FLOOR", "LEAK")


def _bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


@pytest.mark.parametrize("mod", [K, BK, OK], ids=["kernel", "bank.kernel", "observer._kernels"])
def test_slot_tables_are_the_model_s(mod):
    for name in SLOTS:
        if hasattr(mod, f"_P_{name}") or mod is not OK:
            assert getattr(mod, f"_P_{name}") == getattr(M, f"P_{name}"), name
    assert BK.P_ROWS == M.P_SIZE


def test_the_pack_fills_every_slot_once():
    P = M.pack(resolve("vhb4910").params)
    assert P.shape == (M.P_SIZE,) and np.isfinite(P).all()
    slots = sorted([getattr(M, f"P_{n}") for n in SLOTS]
                   + [M.P_TWO_MU_B + 1, M.P_TWO_MU_B + 2, M.P_RATE_B + 1, M.P_RATE_B + 2])
    assert slots == list(range(M.P_SIZE))


def _states(n=200, seed=3):
    """Random states near and far from rest (stretches 1.2..6, rates, voltages)."""
    rng = np.random.default_rng(seed)
    lam = rng.uniform(1.2, 6.0, n)
    Y = np.column_stack([lam, rng.normal(0, 5, n), lam[:, None] * rng.uniform(0.7, 1.3, (n, 3))])
    U = rng.uniform(0, 8000, n)
    return Y, U


def _params():
    return [resolve("vhb4910").params, resolve("seed-paper-trends").params,
            resolve("vhb4910").params.replace(J_beta=60.0, electrostatic_factor=2.0)]


def _rhs_all(fn, Y, U, P):
    return np.array([fn(*Y[i].tolist(), float(U[i]), P)[:6] for i in range(len(U))])


def test_bank_rhs_is_the_kernel_rhs_bit_for_bit():
    """rhs1 on the bank's parameter rows (the mechanics, with the reciprocals of the mass,
    J_α and J_β in their slots) is rhs5 on the packed parameters."""
    from dea_twin.bank.integrator import _kernel_rows
    Y, U = _states()
    for p in _params():
        P = M.pack(p)
        rows = _kernel_rows(P.reshape(-1, 1))[:, 0]
        args = P[:M.P_MECH_SIZE].copy()
        for slot, inv in ((BK._P_MASS, BK._P_INV_MASS), (BK._P_J_A, BK._P_INV_J_A),
                          (BK._P_J_B, BK._P_INV_J_B)):
            args[slot] = rows[inv]
        want = _rhs_all(K.rhs5, Y, U, P)
        got = np.array([BK.rhs1(*Y[i].tolist(), float(U[i]), *args.tolist())[:6]
                        for i in range(len(U))])
        assert (_bits(got) == _bits(want)).all()
        assert (rows[:M.P_SIZE] == P).all()


def test_pure_python_kernel_is_the_compiled_one_bit_for_bit():
    from dea_twin.integrate import pure_kernel
    Y, U = _states(50)
    P = M.pack(_params()[0])
    pk = pure_kernel()
    want = _rhs_all(K.rhs5, Y, U, P)
    got = np.array([pk.rhs5(*Y[i].tolist(), float(U[i]), P.tolist())[:6] for i in range(len(U))])
    assert (_bits(got) == _bits(want)).all()


def _only(P, keep):
    """P with mass 1 and every force term but those in `keep` zero: the kernel's
    acceleration is then that term alone (adding and subtracting zeros is exact)."""
    Q = P.copy()
    for s in (M.P_ETA_A, M.P_ELEC, M.P_TWO_MU_A, M.P_TWO_SIGMA, M.P_TWO_MU_B, M.P_TWO_MU_B + 1,
              M.P_TWO_MU_B + 2):
        if s not in keep:
            Q[s] = 0.0
    Q[M.P_MASS] = 1.0
    return Q


def test_model_stresses_are_the_kernel_s_branch_stresses_bit_for_bit():
    """The published branch stresses (`model.stresses`, and so the state message's effort)
    are the kernel's own terms of the force balance."""
    Y, U = _states()
    for p in _params():
        P = M.pack(p)
        for i in range(3):
            Q = _only(P, (M.P_TWO_MU_B + i,))
            acc = _rhs_all(K.rhs5, Y, U, Q)[:, 1]
            s = np.array([M.stresses(Y[j], U[j], P)[1 + i] for j in range(len(U))])
            assert (_bits(-acc) == _bits(s)).all(), i


def test_model_electrostatic_stress_is_the_kernel_s_to_rounding():
    """The kernel forms e·ε/H²·U²·λ³ as (λ²)·λ, the message as λ·λ·λ: equal to an ulp or two."""
    Y, U = _states()
    P = M.pack(_params()[0])
    acc = _rhs_all(K.rhs5, Y, U, _only(P, (M.P_ELEC,)))[:, 1]
    s = np.array([M.stresses(Y[j], U[j], P)[0] for j in range(len(U))])
    np.testing.assert_allclose(acc, s, rtol=1e-15, atol=0)   # a few ulp


def test_gent_denominators_are_the_kernel_s():
    Y, U = _states()
    for p in _params():
        P = M.pack(p)
        dmin = _rhs_all(K.rhs5, Y, U, P)[:, 5]
        d = np.array([M.gent_denominators(Y[j], P).min() for j in range(len(U))])
        assert (_bits(dmin) == _bits(d)).all()


def test_layout_bank_stresses_are_model_stresses_bit_for_bit():
    from dea_twin.runtime.layout import bank_state_arrays
    Y, U = _states()
    for p in _params():
        P = M.pack(p)
        _, _, eff = bank_state_arrays(Y, np.zeros_like(Y), U, np.repeat(P.reshape(-1, 1), len(U), 1))
        want = np.array([M.stresses(Y[j], U[j], P) for j in range(len(U))])
        assert (_bits(eff) == _bits(want)).all()


def test_bank_message_rows_are_the_layout_s_arrays_bit_for_bit():
    """`bank.kernel.message_rows` (a bank's state arrays and electrical topic in one pass)
    against `bank_state_arrays` and the electrical topic's `output_values`, for mixed
    parameters, a negative voltage, derivatives with NaN and ±inf, rows without a previous
    step, and no previous step at all; through `bank_message_arrays` and called directly."""
    from dea_twin.runtime import layout as L
    Y, U = _states()
    n = len(U)
    rng = np.random.default_rng(11)
    F = rng.normal(0, 3, (n, 5))
    F[3, 2], F[7, 0], F[9, 4] = np.nan, np.inf, -np.inf
    U[5] = -3000.0
    PT = np.column_stack([M.pack(_params()[j % 3]) for j in range(n)])
    lam_prev = Y[:, 0] * rng.uniform(0.99, 1.01, n)
    lam_prev[4] = np.nan
    u_prev = U * 0.9
    u_prev[6] = np.nan
    for prev in ((lam_prev, u_prev, 1e-4), None):
        want = (*L.bank_state_arrays(Y, F, U, PT),
                L.output_values(L.ELECTRICAL_TOPIC_ROLE, Y, U, PT, F, prev=prev))
        pos, vel, eff, by_topic = L.bank_message_arrays(np.asfortranarray(Y), F, U, PT, prev)
        assert set(by_topic) == set(L.output_topics())
        for got, w in zip((pos, vel, eff, by_topic[L.ELECTRICAL_TOPIC_ROLE]), want):
            assert got.shape == w.shape and (_bits(got) == _bits(w)).all()
    # called as bank_message_arrays calls it, with no step before (`want`: the last loop's)
    out = [np.empty((n, 4)) for _ in range(3)] + [np.empty((n, 7))]
    lp, up = (np.full(n, np.nan),) * 2
    BK.message_rows(np.ascontiguousarray(Y.T), np.ascontiguousarray(F.T), U, PT, lp, up, 0.0,
                    *out)
    for got, w in zip(out, want):
        assert (_bits(got) == _bits(w)).all()


def test_observer_state_jacobian_is_the_model_s():
    """The observer's compiled Jacobian (state block) against `model.jacobian`."""
    Y, U = _states(40)
    P = M.pack(_params()[0])
    codes = np.zeros(0, dtype=np.int64)
    for j in range(len(U)):
        A = np.zeros((5, 5))
        OK.aug_jacobian(Y[j], float(U[j]), P, codes, np.zeros(0), A)
        np.testing.assert_allclose(A, M.jacobian(Y[j], U[j], P), rtol=1e-9, atol=1e-9)


_HARNESS = r"""
double rhs5_c(double lam, double v, double x1, double x2, double x3, double u, const double *P,
              double *o) { return rhs5(lam, v, x1, x2, x3, u, P, o); }
"""


@pytest.mark.skipif(shutil.which(os.environ.get("CC", "cc")) is None and shutil.which("gcc") is None,
                    reason="no C compiler (the benchmark's C variant is optional too)")
def test_bench_c_transcription_is_the_kernel_rhs_bit_for_bit(tmp_path):
    from dea_twin.bench import C_SOURCE
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    src, lib = tmp_path / "k.c", tmp_path / "k.so"
    src.write_text(C_SOURCE + _HARNESS)
    r = subprocess.run([cc, "-O3", "-fPIC", "-shared", "-o", str(lib), str(src), "-lm"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    so = ctypes.CDLL(str(lib))
    dp = ctypes.POINTER(ctypes.c_double)
    so.rhs5_c.argtypes = [ctypes.c_double] * 6 + [dp, dp]
    so.rhs5_c.restype = ctypes.c_double
    Y, U = _states()
    for p in _params():
        P = np.ascontiguousarray(M.pack(p))
        want = _rhs_all(K.rhs5, Y, U, P)[:, :5]
        got = np.empty_like(want)
        o = np.empty(5)
        for i in range(len(U)):
            so.rhs5_c(*Y[i].tolist(), float(U[i]), P.ctypes.data_as(dp), o.ctypes.data_as(dp))
            got[i] = o
        assert (_bits(got) == _bits(want)).all()
