"""The bank's hot loop: N actuators stepped together, structure of arrays, stage-major.

The method is exactly the one of the scalar kernel :func:`dea_twin.kernel.run` in
held mode (Dormand–Prince 5(4) with FSAL, stage 1 re-evaluated when the held
voltage changes, a step whose embedded estimate exceeds ``refine_tol`` redone in
sub-steps from the same start, as many as :func:`dea_twin.kernel.refine_subs` says
(at most ``refine_factor``), failures leave the step not taken). Every actuator
("lane") goes through the same operations in the same order as the scalar kernel,
only ``+ - * /`` on float64, so each lane is bit for bit the trajectory of a
single-actuator :class:`~dea_twin.integrate.FixedStepDP5` fed the same voltages,
whatever the number of lanes, their order or the batching.

Layout: every per-lane quantity is a row of length >= N (lanes along the last
axis), so the innermost loops run over lanes with unit stride and LLVM
vectorises them (4 lanes per AVX2 instruction, 8 per AVX-512 one; lane indices are
unsigned so that numba's negative-index wraparound does not stop it). :func:`run_bank` advances a
range of lanes, a block of them at a time through the whole batch; calls on
disjoint ranges touch disjoint columns, so :class:`~dea_twin.bank.BankIntegrator`
runs them on several threads (the kernel releases the GIL). Per step of a block:

1. lanes whose held voltage differs from the one their FSAL derivative was
   taken with re-evaluate stage 1 (a scalar pass over those lanes);
2. the full step for all lanes, stage by stage over all lanes (:func:`attempt7`, the
   7-stage form with each stage's sums, rates and checks fused into one pass over the
   lanes, the last stage fused with the solution and the estimate; :func:`attempt`,
   the same operations with loops over the tableau, for other stage counts);
3. lanes whose estimate exceeds ``refine_tol`` (or that failed the full step) are
   gathered into compact rows, those of one sub-step count (2, 4, ... up to
   ``refine_factor``, from each lane's own estimate) together, stepped again in
   that many sub-steps, then scattered back;
4. accepted lanes commit; a lane that fails is frozen at its last valid state
   with its status code and the failing step index.

Where the time goes (AMD EPYC with AVX-512, 8 lanes per instruction; no FMA:
contraction would change the bits): per 8 lanes a step is 535 multiplications,
336 additions and subtractions and 53 divisions, in the scalar kernel's order. The
fused loop runs at about 30 ns per lane-step, as it did with kernel arithmetic 1
(125 divisions, 421 multiplications: the divisions it saves are paid for in
multiplications on this machine); the same loop with its divisions turned into
multiplications (wrong numbers, the same data flow) runs at about 24, and two
512-bit multiply pipes at the 2.6 GHz base clock bound it at about 13 ns.

A lane computed past its own failure produces garbage that nothing reads; the
compiled kernel uses numba's ``error_model='numpy'`` so that garbage cannot raise.
(On a valid lane a division by zero needs an exactly zero or underflowing
stretch at a stage, where the scalar kernel raises ZeroDivisionError.)

This one source is executed two ways, like :mod:`dea_twin.kernel`: imported
normally it is compiled by numba (``fastmath=False``, ``cache=True``,
``nogil=True``) unless numba is missing or ``DEA_TWIN_DISABLE_NUMBA=1``; loaded
a second time by :func:`dea_twin.bank.integrator.pure_bank_kernel` under a name
ending in ``_pure`` it stays plain Python (rows are then lists, faster than
numpy scalars), skipping lanes that are already bad. Rows are taken once as
views (``K[r]``) and indexed with the lane, so numpy 2-D arrays and lists of
lists both work.
"""
import math
import os

import numpy as np

_PURE = __name__.endswith("_pure") or os.environ.get("DEA_TWIN_DISABLE_NUMBA", "") == "1"

if not _PURE:
    try:
        import numba as _numba
    except ImportError:  # pragma: no cover - exercised only without numba
        _numba = None
else:
    _numba = None

NUMBA = _numba is not None

if NUMBA:
    # The stage loop reads ~26 rows and writes 7: LLVM's loop vectoriser gives up past
    # 8 run-time alias checks by default ("too many memory checks needed") and leaves
    # it scalar. Raise the limits (process-wide LLVM options: they change which loops
    # are vectorised, never the arithmetic - no fast-math flags, so no reassociation).
    try:
        import llvmlite.binding as _llvm

        _llvm.set_option("dea_twin", "-runtime-memory-check-threshold=1024")
        _llvm.set_option("dea_twin", "-vectorize-memory-check-threshold=1024")
    except Exception:  # pragma: no cover - an llvmlite without these options: slower, same bits
        pass

# a plain-Python run skips lanes that already failed (their garbage could raise)
_SKIP_BAD = _numba is None


def _jit(fn):
    if _numba is None:
        return fn
    return _numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy")(fn)


def _jit_inline(fn):
    """:func:`_jit`, and inlined into its callers by numba (the same operations): the lane
    loops that call it stay free of calls, so LLVM vectorises them."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, fastmath=False, nogil=True, error_model="numpy",
                       inline="always")(fn)


# Status codes, the same as dea_twin.kernel's (literal for numba).
OK = 0
GENT_LOCK = 1
NON_FINITE = 2
NON_PHYSICAL = 3
DIELECTRIC_BREAKDOWN = 4
#: BAD value of a lane that takes no part in an attempt (frozen before it).
INACTIVE = -1

# Packed parameter rows (dea_twin.model.P_*), literal for numba's cached compilation;
# tests/test_physics_copies.py holds them to dea_twin.model.
_P_MASS = 0
_P_ETA_A = 1
_P_ELEC = 2
_P_TWO_MU_A = 3
_P_J_A = 4
_P_TWO_MU_B = 5
_P_J_B = 8
_P_TWO_SIGMA = 9
_P_RATE_B = 10
_P_CAP = 13
_P_THICK = 14
_P_BD_COEF = 15
_P_BD_EXP = 16
_P_BD_FLOOR = 17
_P_LEAK = 18
P_ROWS = 19
# The bank's own rows after the packed ones: the reciprocals that rhs1 takes (BankIntegrator
# fills them with 1.0 / the packed value, the numbers dea_twin.kernel.run takes once per call).
_P_INV_MASS = 19
_P_INV_J_A = 20
_P_INV_J_B = 21
PX_ROWS = 22


@_jit
def broke_down1(lam, u, thick, coef, expo, floor):
    """:func:`dea_twin.kernel.broke_down` of one lane (its packed rows as scalars), same operations."""
    e = abs(u) * (lam * lam) / thick
    if e >= floor or lam < 1.0:
        return e / (coef * lam ** expo) >= 1.0
    return False


@_jit_inline
def refine_subs1(est, bad, refine_tol, refine_factor):
    """:func:`dea_twin.kernel.refine_subs` (the same decision)."""
    if bad:
        return refine_factor
    n = 2
    while n < refine_factor and est > refine_tol * (n * n * n * n):
        n *= 2
    return n if n < refine_factor else refine_factor


@_jit_inline
def rhs1(lam, v, x1, x2, x3, u, i_mass, p_eta_a, p_elec, p_two_mu_a, i_j_a, p_mu_b1, p_mu_b2,
         p_mu_b3, i_j_b, p_two_sigma, p_rate_b1, p_rate_b2, p_rate_b3):
    """dy/dt of one lane; the operations of :func:`dea_twin.kernel.rates`, in its order.

    The packed rows as scalars, with the reciprocals of the mass, J_α and J_β in their
    places (rows :data:`_P_INV_MASS`, :data:`_P_INV_J_A`, :data:`_P_INV_J_B`). Returns the 5
    rates and the smallest Gent denominator.
    """
    il = 1.0 / lam
    l2 = lam * lam
    il2 = il * il
    lm4 = il2 * il2
    lm5 = lm4 * il
    d_a = 1.0 - (2.0 * l2 + lm4 - 3.0) * i_j_a
    spring_a = p_two_mu_a * (lam - lm5) / d_a

    i_1 = 1.0 / x1
    i2_1 = i_1 * i_1
    x2_1 = x1 * x1
    x4_1 = x2_1 * x2_1
    d_1 = 1.0 - (2.0 * l2 * i2_1 + lm4 * x4_1 - 3.0) * i_j_b
    id_1 = 1.0 / d_1
    s_1 = p_mu_b1 * (lam * i2_1 - lm5 * x4_1) * id_1
    r_1 = p_rate_b1 * (l2 * i2_1 * i_1 - lm4 * x2_1 * x1) * id_1

    i_2 = 1.0 / x2
    i2_2 = i_2 * i_2
    x2_2 = x2 * x2
    x4_2 = x2_2 * x2_2
    d_2 = 1.0 - (2.0 * l2 * i2_2 + lm4 * x4_2 - 3.0) * i_j_b
    id_2 = 1.0 / d_2
    s_2 = p_mu_b2 * (lam * i2_2 - lm5 * x4_2) * id_2
    r_2 = p_rate_b2 * (l2 * i2_2 * i_2 - lm4 * x2_2 * x2) * id_2

    i_3 = 1.0 / x3
    i2_3 = i_3 * i_3
    x2_3 = x3 * x3
    x4_3 = x2_3 * x2_3
    d_3 = 1.0 - (2.0 * l2 * i2_3 + lm4 * x4_3 - 3.0) * i_j_b
    id_3 = 1.0 / d_3
    s_3 = p_mu_b3 * (lam * i2_3 - lm5 * x4_3) * id_3
    r_3 = p_rate_b3 * (l2 * i2_3 * i_3 - lm4 * x2_3 * x3) * id_3

    electro = p_elec * u * u * l2 * lam
    acc = (electro - p_eta_a * v - spring_a - ((s_1 + s_2) + s_3) + p_two_sigma) * i_mass

    d_min = d_a
    d_min = d_1 if d_1 < d_min else d_min
    d_min = d_2 if d_2 < d_min else d_min
    d_min = d_3 if d_3 < d_min else d_min
    return v, acc, r_1, r_2, r_3, d_min


@_jit
def attempt(lo, hi, nsub, h, Y0, K, U, PT, Z, S, SE, EST, BAD, MON1, A, B, E, NS):
    """One step of `nsub` sub-steps of size `h` for lanes lo..hi-1, stage-major.

    Parameters
    ----------
    lo, hi : int
        The lanes (columns of every row) to step.
    nsub : int
        Sub-steps; ``h`` = dt / nsub (s).
    Y0 : rows (5, >=hi)
        Start state (read only).
    K : rows (NS*5, >=hi)
        Stages, row ``s*5 + c``; rows 0..4 hold stage 1 at the start on entry. On
        return rows ``(NS-1)*5 ..`` hold the FSAL derivative at the new state.
    U : row (>=hi,)
        Held voltage of each lane (V).
    PT : rows (PX_ROWS, >=hi)
        Packed parameters (:func:`dea_twin.model.pack`) of each lane.
    Z, S, SE : rows (5, >=hi)
        Scratch; on return S holds the new state.
    EST : row (>=hi,)
        Out: the step's error estimate (max over the sub-steps).
    BAD : row (>=hi,) int
        In: 0 for a lane to step, nonzero for a lane to leave alone. Out: the
        first failure code of a lane (GENT_LOCK, NON_FINITE, NON_PHYSICAL) or 0.
    MON1 : row (>=hi,)
        Min Gent denominator monitor, updated with every stage a lane evaluates
        before its failure.
    A, B, E, NS : tableau (A flattened ``A[s*NS + r]``), number of stages.
    """
    last = NS - 1
    lo = np.uint64(lo)
    hi = np.uint64(hi)
    for c in range(5):
        sr = S[c]
        yr = Y0[c]
        for j in range(lo, hi):
            sr[j] = yr[j]
    for j in range(lo, hi):
        EST[j] = 0.0
    p_imass = PT[_P_INV_MASS]
    p_eta_a = PT[_P_ETA_A]
    p_elec = PT[_P_ELEC]
    p_two_mu_a = PT[_P_TWO_MU_A]
    p_ija = PT[_P_INV_J_A]
    p_mu_b1 = PT[_P_TWO_MU_B]
    p_mu_b2 = PT[_P_TWO_MU_B + 1]
    p_mu_b3 = PT[_P_TWO_MU_B + 2]
    p_ijb = PT[_P_INV_J_B]
    p_two_sigma = PT[_P_TWO_SIGMA]
    p_rate_b1 = PT[_P_RATE_B]
    p_rate_b2 = PT[_P_RATE_B + 1]
    p_rate_b3 = PT[_P_RATE_B + 2]
    s0 = S[0]
    s1 = S[1]
    s2 = S[2]
    s3 = S[3]
    s4 = S[4]
    z0 = Z[0]
    z1 = Z[1]
    z2 = Z[2]
    z3 = Z[3]
    z4 = Z[4]
    e0r = SE[0]
    e1r = SE[1]
    e2r = SE[2]
    e3r = SE[3]
    e4r = SE[4]
    for jsub in range(nsub):
        for s in range(1, NS):
            # stage state offsets, summed as the scalar kernel does: 0.0 + a_s0 k_0 + ...
            for c in range(5):
                zr = Z[c]
                for j in range(lo, hi):
                    zr[j] = 0.0
                for r in range(s):
                    a = A[s * NS + r]
                    kr = K[r * 5 + c]
                    for j in range(lo, hi):
                        zr[j] += a * kr[j]
            k0r = K[s * 5]
            k1r = K[s * 5 + 1]
            k2r = K[s * 5 + 2]
            k3r = K[s * 5 + 3]
            k4r = K[s * 5 + 4]
            for j in range(lo, hi):
                b = BAD[j]
                if _SKIP_BAD and b != 0:
                    continue
                g0, g1, g2, g3, g4, dmin = rhs1(
                    s0[j] + h * z0[j], s1[j] + h * z1[j], s2[j] + h * z2[j],
                    s3[j] + h * z3[j], s4[j] + h * z4[j], U[j],
                    p_imass[j], p_eta_a[j], p_elec[j], p_two_mu_a[j], p_ija[j], p_mu_b1[j],
                    p_mu_b2[j], p_mu_b3[j], p_ijb[j], p_two_sigma[j], p_rate_b1[j],
                    p_rate_b2[j], p_rate_b3[j])
                k0r[j] = g0
                k1r[j] = g1
                k2r[j] = g2
                k3r[j] = g3
                k4r[j] = g4
                ok = dmin > 0.0
                m = MON1[j]
                MON1[j] = dmin if ((b == 0) & ok & (dmin < m)) else m
                BAD[j] = b if ((b != 0) | ok) else GENT_LOCK
        # 5th-order solution and embedded error estimate
        for c in range(5):
            zr = Z[c]
            er = SE[c]
            for j in range(lo, hi):
                zr[j] = 0.0
                er[j] = 0.0
            for r in range(NS):
                bw = B[r]
                ew = E[r]
                kr = K[r * 5 + c]
                for j in range(lo, hi):
                    kv = kr[j]
                    zr[j] += bw * kv
                    er[j] += ew * kv
        for j in range(lo, hi):
            b = BAD[j]
            if _SKIP_BAD and b != 0:
                continue
            n0 = s0[j] + h * z0[j]
            n1 = s1[j] + h * z1[j]
            n2 = s2[j] + h * z2[j]
            n3 = s3[j] + h * z3[j]
            n4 = s4[j] + h * z4[j]
            e0 = h * e0r[j]
            e1 = h * e1r[j]
            e2 = h * e2r[j]
            e3 = h * e3r[j]
            e4 = h * e4r[j]
            total = n0 + n1 + n2 + n3 + n4 + e0 + e1 + e2 + e3 + e4
            finite = total - total == 0.0
            physical = (n0 > 0.0) & (n2 > 0.0) & (n3 > 0.0) & (n4 > 0.0)
            code = OK if physical else NON_PHYSICAL
            code = code if finite else NON_FINITE
            BAD[j] = b if b != 0 else code
            est = EST[j]
            a0 = abs(n0)
            v = abs(e0) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n1)
            v = abs(e1) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n2)
            v = abs(e2) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n3)
            v = abs(e3) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n4)
            v = abs(e4) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            EST[j] = est
            s0[j] = n0
            s1[j] = n1
            s2[j] = n2
            s3[j] = n3
            s4[j] = n4
        if jsub < nsub - 1:
            # the last stage was evaluated at the new state (FSAL): the next stage 1
            for c in range(5):
                dst = K[c]
                src = K[last * 5 + c]
                for j in range(lo, hi):
                    dst[j] = src[j]


@_jit
def attempt7(lo, hi, nsub, h, Y0, K, U, PT, S, EST, BAD, MON1, A, B, E):
    """:func:`attempt` for a 7-stage FSAL tableau (Dormand–Prince), each stage one pass over the lanes.

    The stage sums, the rates, the solution and the estimate of a lane are formed in
    registers in the order of the scalar kernel's unrolled loop
    (:func:`dea_twin.kernel._run7`): every term ``a_sr k_r`` of a row, zero
    coefficients included, added to ``0.0`` left to right; the last stage is taken at
    the solution and fused with the estimate. Same arguments as :func:`attempt`
    without the scratch rows Z and SE and NS.
    """
    # unsigned lane indices: numba then adds no negative-index wraparound to the loads and
    # stores below, which would keep LLVM from vectorising the lane loops
    lo = np.uint64(lo)
    hi = np.uint64(hi)
    a10 = A[7]
    a20 = A[14]
    a21 = A[15]
    a30 = A[21]
    a31 = A[22]
    a32 = A[23]
    a40 = A[28]
    a41 = A[29]
    a42 = A[30]
    a43 = A[31]
    a50 = A[35]
    a51 = A[36]
    a52 = A[37]
    a53 = A[38]
    a54 = A[39]
    a60 = A[42]
    a61 = A[43]
    a62 = A[44]
    a63 = A[45]
    a64 = A[46]
    a65 = A[47]
    e0 = E[0]
    e1 = E[1]
    e2 = E[2]
    e3 = E[3]
    e4 = E[4]
    e5 = E[5]
    e6 = E[6]
    k00 = K[0]
    k01 = K[1]
    k02 = K[2]
    k03 = K[3]
    k04 = K[4]
    k10 = K[5]
    k11 = K[6]
    k12 = K[7]
    k13 = K[8]
    k14 = K[9]
    k20 = K[10]
    k21 = K[11]
    k22 = K[12]
    k23 = K[13]
    k24 = K[14]
    k30 = K[15]
    k31 = K[16]
    k32 = K[17]
    k33 = K[18]
    k34 = K[19]
    k40 = K[20]
    k41 = K[21]
    k42 = K[22]
    k43 = K[23]
    k44 = K[24]
    k50 = K[25]
    k51 = K[26]
    k52 = K[27]
    k53 = K[28]
    k54 = K[29]
    k60 = K[30]
    k61 = K[31]
    k62 = K[32]
    k63 = K[33]
    k64 = K[34]
    p_imass = PT[_P_INV_MASS]
    p_eta_a = PT[_P_ETA_A]
    p_elec = PT[_P_ELEC]
    p_two_mu_a = PT[_P_TWO_MU_A]
    p_ija = PT[_P_INV_J_A]
    p_mu_b1 = PT[_P_TWO_MU_B]
    p_mu_b2 = PT[_P_TWO_MU_B + 1]
    p_mu_b3 = PT[_P_TWO_MU_B + 2]
    p_ijb = PT[_P_INV_J_B]
    p_two_sigma = PT[_P_TWO_SIGMA]
    p_rate_b1 = PT[_P_RATE_B]
    p_rate_b2 = PT[_P_RATE_B + 1]
    p_rate_b3 = PT[_P_RATE_B + 2]
    s0 = S[0]
    s1 = S[1]
    s2 = S[2]
    s3 = S[3]
    s4 = S[4]
    y0 = Y0[0]
    y1 = Y0[1]
    y2 = Y0[2]
    y3 = Y0[3]
    y4 = Y0[4]
    for j in range(lo, hi):
        s0[j] = y0[j]
        s1[j] = y1[j]
        s2[j] = y2[j]
        s3[j] = y3[j]
        s4[j] = y4[j]
        EST[j] = 0.0
    for jsub in range(nsub):
        # stage 2
        for j in range(lo, hi):
            b = BAD[j]
            if _SKIP_BAD and b != 0:
                continue
            q0 = 0.0 + a10 * k00[j]
            q1 = 0.0 + a10 * k01[j]
            q2 = 0.0 + a10 * k02[j]
            q3 = 0.0 + a10 * k03[j]
            q4 = 0.0 + a10 * k04[j]
            g0, g1, g2, g3, g4, dmin = rhs1(
                s0[j] + h * q0, s1[j] + h * q1, s2[j] + h * q2, s3[j] + h * q3, s4[j] + h * q4,
                U[j], p_imass[j], p_eta_a[j], p_elec[j], p_two_mu_a[j], p_ija[j], p_mu_b1[j],
                p_mu_b2[j], p_mu_b3[j], p_ijb[j], p_two_sigma[j], p_rate_b1[j], p_rate_b2[j],
                p_rate_b3[j])
            k10[j] = g0
            k11[j] = g1
            k12[j] = g2
            k13[j] = g3
            k14[j] = g4
            ok = dmin > 0.0
            m = MON1[j]
            MON1[j] = dmin if ((b == 0) & ok & (dmin < m)) else m
            BAD[j] = b if ((b != 0) | ok) else GENT_LOCK
        # stage 3
        for j in range(lo, hi):
            b = BAD[j]
            if _SKIP_BAD and b != 0:
                continue
            q0 = 0.0 + a20 * k00[j] + a21 * k10[j]
            q1 = 0.0 + a20 * k01[j] + a21 * k11[j]
            q2 = 0.0 + a20 * k02[j] + a21 * k12[j]
            q3 = 0.0 + a20 * k03[j] + a21 * k13[j]
            q4 = 0.0 + a20 * k04[j] + a21 * k14[j]
            g0, g1, g2, g3, g4, dmin = rhs1(
                s0[j] + h * q0, s1[j] + h * q1, s2[j] + h * q2, s3[j] + h * q3, s4[j] + h * q4,
                U[j], p_imass[j], p_eta_a[j], p_elec[j], p_two_mu_a[j], p_ija[j], p_mu_b1[j],
                p_mu_b2[j], p_mu_b3[j], p_ijb[j], p_two_sigma[j], p_rate_b1[j], p_rate_b2[j],
                p_rate_b3[j])
            k20[j] = g0
            k21[j] = g1
            k22[j] = g2
            k23[j] = g3
            k24[j] = g4
            ok = dmin > 0.0
            m = MON1[j]
            MON1[j] = dmin if ((b == 0) & ok & (dmin < m)) else m
            BAD[j] = b if ((b != 0) | ok) else GENT_LOCK
        # stage 4
        for j in range(lo, hi):
            b = BAD[j]
            if _SKIP_BAD and b != 0:
                continue
            q0 = 0.0 + a30 * k00[j] + a31 * k10[j] + a32 * k20[j]
            q1 = 0.0 + a30 * k01[j] + a31 * k11[j] + a32 * k21[j]
            q2 = 0.0 + a30 * k02[j] + a31 * k12[j] + a32 * k22[j]
            q3 = 0.0 + a30 * k03[j] + a31 * k13[j] + a32 * k23[j]
            q4 = 0.0 + a30 * k04[j] + a31 * k14[j] + a32 * k24[j]
            g0, g1, g2, g3, g4, dmin = rhs1(
                s0[j] + h * q0, s1[j] + h * q1, s2[j] + h * q2, s3[j] + h * q3, s4[j] + h * q4,
                U[j], p_imass[j], p_eta_a[j], p_elec[j], p_two_mu_a[j], p_ija[j], p_mu_b1[j],
                p_mu_b2[j], p_mu_b3[j], p_ijb[j], p_two_sigma[j], p_rate_b1[j], p_rate_b2[j],
                p_rate_b3[j])
            k30[j] = g0
            k31[j] = g1
            k32[j] = g2
            k33[j] = g3
            k34[j] = g4
            ok = dmin > 0.0
            m = MON1[j]
            MON1[j] = dmin if ((b == 0) & ok & (dmin < m)) else m
            BAD[j] = b if ((b != 0) | ok) else GENT_LOCK
        # stage 5
        for j in range(lo, hi):
            b = BAD[j]
            if _SKIP_BAD and b != 0:
                continue
            q0 = 0.0 + a40 * k00[j] + a41 * k10[j] + a42 * k20[j] + a43 * k30[j]
            q1 = 0.0 + a40 * k01[j] + a41 * k11[j] + a42 * k21[j] + a43 * k31[j]
            q2 = 0.0 + a40 * k02[j] + a41 * k12[j] + a42 * k22[j] + a43 * k32[j]
            q3 = 0.0 + a40 * k03[j] + a41 * k13[j] + a42 * k23[j] + a43 * k33[j]
            q4 = 0.0 + a40 * k04[j] + a41 * k14[j] + a42 * k24[j] + a43 * k34[j]
            g0, g1, g2, g3, g4, dmin = rhs1(
                s0[j] + h * q0, s1[j] + h * q1, s2[j] + h * q2, s3[j] + h * q3, s4[j] + h * q4,
                U[j], p_imass[j], p_eta_a[j], p_elec[j], p_two_mu_a[j], p_ija[j], p_mu_b1[j],
                p_mu_b2[j], p_mu_b3[j], p_ijb[j], p_two_sigma[j], p_rate_b1[j], p_rate_b2[j],
                p_rate_b3[j])
            k40[j] = g0
            k41[j] = g1
            k42[j] = g2
            k43[j] = g3
            k44[j] = g4
            ok = dmin > 0.0
            m = MON1[j]
            MON1[j] = dmin if ((b == 0) & ok & (dmin < m)) else m
            BAD[j] = b if ((b != 0) | ok) else GENT_LOCK
        # stage 6
        for j in range(lo, hi):
            b = BAD[j]
            if _SKIP_BAD and b != 0:
                continue
            q0 = 0.0 + a50 * k00[j] + a51 * k10[j] + a52 * k20[j] + a53 * k30[j] + a54 * k40[j]
            q1 = 0.0 + a50 * k01[j] + a51 * k11[j] + a52 * k21[j] + a53 * k31[j] + a54 * k41[j]
            q2 = 0.0 + a50 * k02[j] + a51 * k12[j] + a52 * k22[j] + a53 * k32[j] + a54 * k42[j]
            q3 = 0.0 + a50 * k03[j] + a51 * k13[j] + a52 * k23[j] + a53 * k33[j] + a54 * k43[j]
            q4 = 0.0 + a50 * k04[j] + a51 * k14[j] + a52 * k24[j] + a53 * k34[j] + a54 * k44[j]
            g0, g1, g2, g3, g4, dmin = rhs1(
                s0[j] + h * q0, s1[j] + h * q1, s2[j] + h * q2, s3[j] + h * q3, s4[j] + h * q4,
                U[j], p_imass[j], p_eta_a[j], p_elec[j], p_two_mu_a[j], p_ija[j], p_mu_b1[j],
                p_mu_b2[j], p_mu_b3[j], p_ijb[j], p_two_sigma[j], p_rate_b1[j], p_rate_b2[j],
                p_rate_b3[j])
            k50[j] = g0
            k51[j] = g1
            k52[j] = g2
            k53[j] = g3
            k54[j] = g4
            ok = dmin > 0.0
            m = MON1[j]
            MON1[j] = dmin if ((b == 0) & ok & (dmin < m)) else m
            BAD[j] = b if ((b != 0) | ok) else GENT_LOCK
        # stage 7 at the 5th-order solution, fused with the estimate and the checks: FSAL,
        # the weights B are this stage's row of A and then a 0, so the solution's sum
        # is this stage's sum plus 0·k_6 (the same value)
        for j in range(lo, hi):
            b = BAD[j]
            if _SKIP_BAD and b != 0:
                continue
            n0 = s0[j] + h * (0.0 + a60 * k00[j] + a61 * k10[j] + a62 * k20[j] + a63 * k30[j] + a64 * k40[j] + a65 * k50[j])
            n1 = s1[j] + h * (0.0 + a60 * k01[j] + a61 * k11[j] + a62 * k21[j] + a63 * k31[j] + a64 * k41[j] + a65 * k51[j])
            n2 = s2[j] + h * (0.0 + a60 * k02[j] + a61 * k12[j] + a62 * k22[j] + a63 * k32[j] + a64 * k42[j] + a65 * k52[j])
            n3 = s3[j] + h * (0.0 + a60 * k03[j] + a61 * k13[j] + a62 * k23[j] + a63 * k33[j] + a64 * k43[j] + a65 * k53[j])
            n4 = s4[j] + h * (0.0 + a60 * k04[j] + a61 * k14[j] + a62 * k24[j] + a63 * k34[j] + a64 * k44[j] + a65 * k54[j])
            g0, g1, g2, g3, g4, dmin = rhs1(
                n0, n1, n2, n3, n4, U[j], p_imass[j], p_eta_a[j], p_elec[j], p_two_mu_a[j],
                p_ija[j], p_mu_b1[j], p_mu_b2[j], p_mu_b3[j], p_ijb[j], p_two_sigma[j],
                p_rate_b1[j], p_rate_b2[j], p_rate_b3[j])
            k60[j] = g0
            k61[j] = g1
            k62[j] = g2
            k63[j] = g3
            k64[j] = g4
            ok = dmin > 0.0
            m = MON1[j]
            MON1[j] = dmin if ((b == 0) & ok & (dmin < m)) else m
            b = b if ((b != 0) | ok) else GENT_LOCK
            d0 = h * (0.0 + e0 * k00[j] + e1 * k10[j] + e2 * k20[j] + e3 * k30[j] + e4 * k40[j] + e5 * k50[j] + e6 * g0)
            d1 = h * (0.0 + e0 * k01[j] + e1 * k11[j] + e2 * k21[j] + e3 * k31[j] + e4 * k41[j] + e5 * k51[j] + e6 * g1)
            d2 = h * (0.0 + e0 * k02[j] + e1 * k12[j] + e2 * k22[j] + e3 * k32[j] + e4 * k42[j] + e5 * k52[j] + e6 * g2)
            d3 = h * (0.0 + e0 * k03[j] + e1 * k13[j] + e2 * k23[j] + e3 * k33[j] + e4 * k43[j] + e5 * k53[j] + e6 * g3)
            d4 = h * (0.0 + e0 * k04[j] + e1 * k14[j] + e2 * k24[j] + e3 * k34[j] + e4 * k44[j] + e5 * k54[j] + e6 * g4)
            total = n0 + n1 + n2 + n3 + n4 + d0 + d1 + d2 + d3 + d4
            finite = total - total == 0.0
            physical = (n0 > 0.0) & (n2 > 0.0) & (n3 > 0.0) & (n4 > 0.0)
            code = OK if physical else NON_PHYSICAL
            code = code if finite else NON_FINITE
            BAD[j] = b if b != 0 else code
            est = EST[j]
            a0 = abs(n0)
            v = abs(d0) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n1)
            v = abs(d1) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n2)
            v = abs(d2) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n3)
            v = abs(d3) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            a0 = abs(n4)
            v = abs(d4) / (a0 if a0 > 1.0 else 1.0)
            est = v if v > est else est
            EST[j] = est
            s0[j] = n0
            s1[j] = n1
            s2[j] = n2
            s3[j] = n3
            s4[j] = n4
        if jsub < nsub - 1:
            # the last stage was evaluated at the new state (FSAL): the next stage 1
            for j in range(lo, hi):
                k00[j] = k60[j]
                k01[j] = k61[j]
                k02[j] = k62[j]
                k03[j] = k63[j]
                k04[j] = k64[j]


@_jit
def run_bank(lo, hi, block, k0, n, dt, Y, F, UF, ST, FK, ND, MON0, MON1, PT, U, per_step,
             A, B, E, NS, stride, out_y, out_u, refine_factor, refine_tol,
             K, Z, S, SE, EST, BAD, Yc, Uc, PTc, MON1c, BADc, R, RS):
    """Advance lanes lo..hi-1 `n` steps from step index `k0` with held voltages, in place.

    The lanes are taken `block` at a time, each block through all `n` steps before the
    next (its rows stay in the core's cache). Every row is indexed by lane and a call
    reads and writes only the columns lo..hi-1, so calls on disjoint lane ranges may run
    at once on different threads; no lane's arithmetic depends on the range, the block
    or the other lanes.

    Parameters
    ----------
    lo, hi, block : int
        The lanes to advance, and how many are stepped together.
    k0, n : int
        First global step index (t = k0·dt) and number of steps.
    dt : float
        Step (s).
    Y, F : rows (5, N)
        State y and FSAL derivative f of each lane, updated.
    UF : row (N,)
        Voltage `F` was computed with (NaN: unknown), updated.
    ST, FK : rows (N,) int
        Status of each lane (0 OK, else its failure code: frozen) and the step
        index at which it failed; a lane failing in this call gets both set.
    ND : row (N,) int
        Steps taken by each lane in this call (added to).
    MON0, MON1 : rows (N,)
        Monitors: max error estimate of the taken steps, min Gent denominator.
    PT : rows (PX_ROWS, N)
        Packed parameters of each lane.
    U : rows (n or 1, N)
        Held voltage per step and lane (``U[i][a]``), or one row for all steps
        when `per_step` is false.
    A, B, E, NS : tableau as in :func:`dea_twin.kernel.run` (FSAL).
    stride : int
        After every step whose end index is a multiple of `stride` (0: never),
        record Y into ``out_y[m*5 + c][a]`` and the step's voltage into ``out_u[m][a]``.
    refine_factor, refine_tol : int, float
        As in :func:`dea_twin.kernel.run`.
    K, Z, S, SE, EST, BAD : scratch rows (NS*5, N), (5, N) x3, (N,), (N,) int.
    Yc, Uc, PTc, MON1c, BADc, R, RS : scratch for the refined lanes: rows (5, N), (N,),
        (PX_ROWS, N), (N,), (N,) int, (N,) int, (N,) int.

    Returns
    -------
    n_samples, n_failed : int
        Samples recorded; lanes that failed in this call.
    """
    last = NS - 1
    n_out = 0
    n_failed = 0
    one = np.int64(1)
    for b0 in range(lo, hi, block):
        b1 = b0 + block if b0 + block < hi else hi
        ub0 = np.uint64(b0)   # unsigned: the copy loops vectorise (see attempt7)
        ub1 = np.uint64(b1)
        n_out = 0
        for i in range(n):
            k = k0 + i
            ur = U[i] if per_step else U[0]
            # 1. stage 1 again where the held voltage changed (FSAL is for the old one)
            for a in range(b0, b1):
                if ST[a] != OK:
                    continue
                u = ur[a]
                if not (u == UF[a]):
                    f0, f1, f2, f3, f4, dmin = rhs1(
                        Y[0][a], Y[1][a], Y[2][a], Y[3][a], Y[4][a], u,
                        PT[_P_INV_MASS][a], PT[_P_ETA_A][a], PT[_P_ELEC][a], PT[_P_TWO_MU_A][a],
                        PT[_P_INV_J_A][a], PT[_P_TWO_MU_B][a], PT[_P_TWO_MU_B + 1][a],
                        PT[_P_TWO_MU_B + 2][a], PT[_P_INV_J_B][a], PT[_P_TWO_SIGMA][a],
                        PT[_P_RATE_B][a], PT[_P_RATE_B + 1][a], PT[_P_RATE_B + 2][a])
                    if not (dmin > 0.0):
                        ST[a] = GENT_LOCK
                        FK[a] = k
                        n_failed += 1
                    else:
                        F[0][a] = f0
                        F[1][a] = f1
                        F[2][a] = f2
                        F[3][a] = f3
                        F[4][a] = f4
                        UF[a] = u
            # 2. the full step, all lanes of the block
            for c in range(5):
                dst = K[c]
                src = F[c]
                for a in range(ub0, ub1):
                    dst[a] = src[a]
            for a in range(ub0, ub1):
                BAD[a] = OK if ST[a] == OK else INACTIVE
            # one sub-step as np.int64, not a literal: numba would compile attempt7 (and
            # attempt) once more for the constant, on a cold cache
            if NS == 7:
                attempt7(b0, b1, one, dt, Y, K, ur, PT, S, EST, BAD, MON1, A, B, E)
            else:
                attempt(b0, b1, one, dt, Y, K, ur, PT, Z, S, SE, EST, BAD, MON1, A, B, E, NS)
            # 3. commit, fail, or queue for sub-steps (with their number)
            M = 0
            for a in range(b0, b1):
                if ST[a] != OK:
                    continue
                b = BAD[a]
                if refine_factor > 1 and (b != OK or EST[a] > refine_tol):
                    R[b0 + M] = a
                    RS[b0 + M] = refine_subs1(EST[a], b != OK, refine_tol, refine_factor)
                    M += 1
                elif b != OK:
                    ST[a] = b
                    FK[a] = k
                    n_failed += 1
                elif broke_down1(S[0][a], ur[a], PT[_P_THICK][a], PT[_P_BD_COEF][a],
                                 PT[_P_BD_EXP][a], PT[_P_BD_FLOOR][a]):
                    ST[a] = DIELECTRIC_BREAKDOWN
                    FK[a] = k
                    n_failed += 1
                else:
                    for c in range(5):
                        Y[c][a] = S[c][a]
                        F[c][a] = K[last * 5 + c][a]
                    if EST[a] > MON0[a]:
                        MON0[a] = EST[a]
                    ND[a] += 1
            # 4. the queued lanes again in sub-steps, from the same start and stage 1: those
            # of each sub-step count (2, 4, ..., refine_factor) gathered into columns b0.. of
            # the scratch rows, stepped together, scattered back
            m = 2
            while M > 0:
                if m > refine_factor:
                    m = refine_factor
                Mm = 0
                for q in range(b0, b0 + M):
                    if RS[q] != m:
                        continue
                    a = R[q]
                    j = b0 + Mm
                    for c in range(5):
                        Yc[c][j] = Y[c][a]
                        K[c][j] = F[c][a]
                    for p in range(PX_ROWS):
                        PTc[p][j] = PT[p][a]
                    Uc[j] = ur[a]
                    MON1c[j] = MON1[a]
                    BADc[j] = OK
                    Mm += 1
                if Mm > 0:
                    if NS == 7:
                        attempt7(b0, b0 + Mm, m, dt / m, Yc, K, Uc, PTc, S, EST, BADc, MON1c,
                                 A, B, E)
                    else:
                        attempt(b0, b0 + Mm, m, dt / m, Yc, K, Uc, PTc, Z, S, SE, EST, BADc,
                                MON1c, A, B, E, NS)
                    j = b0
                    for q in range(b0, b0 + M):
                        if RS[q] != m:
                            continue
                        a = R[q]
                        MON1[a] = MON1c[j]
                        b = BADc[j]
                        if b == OK and broke_down1(S[0][j], Uc[j], PT[_P_THICK][a],
                                                   PT[_P_BD_COEF][a], PT[_P_BD_EXP][a],
                                                   PT[_P_BD_FLOOR][a]):
                            b = DIELECTRIC_BREAKDOWN
                        if b != OK:
                            ST[a] = b
                            FK[a] = k
                            n_failed += 1
                        else:
                            # step 3's commit, from column j: written out, as a shared
                            # inlined helper made the whole kernel ~20 % slower (measured)
                            for c in range(5):
                                Y[c][a] = S[c][j]
                                F[c][a] = K[last * 5 + c][j]
                            if EST[j] > MON0[a]:
                                MON0[a] = EST[j]
                            ND[a] += 1
                        j += 1
                if m >= refine_factor:
                    break
                m *= 2
            if stride > 0 and (k + 1) % stride == 0:
                for c in range(5):
                    dst = out_y[n_out * 5 + c]
                    src = Y[c]
                    for a in range(ub0, ub1):
                        dst[a] = src[a]
                dst = out_u[n_out]
                for a in range(ub0, ub1):
                    dst[a] = ur[a]
                n_out += 1
    return n_out, n_failed


@_jit
def message_rows(Y, F, U, PT, lam_prev, u_prev, dt_s, pos, vel, eff, elec):
    """A bank's message arrays in one pass over the lanes: what
    :func:`dea_twin.runtime.layout.bank_state_arrays` makes of the rows (`pos`, `vel`, `eff`,
    each (N, 4)) and the electrical topic's channels (`elec`, (N, 7), the columns of
    :func:`dea_twin.electrical.electrical_rows`), written out per lane with the same
    operations on the same operands in the same order, so the same bits
    (tests/test_physics_copies.py holds it to both).

    `Y`, `F` the states and their derivatives as rows (5, N), `U` (N,) the voltages in force,
    `PT` the packed parameters (at least P_ROWS, N), `lam_prev`/`u_prev` (N,) λ and U one step
    before (NaN: none, the current is then U/R_leak) and `dt_s` that step. The rows of
    numpy's versions cost a few dozen array operations per message, each with its own call;
    at N = 300 and 500 messages a second that was ~15 % of a core."""
    nan = np.nan
    for a in range(U.shape[0]):
        lam = Y[0][a]
        u = U[a]
        pos[a, 0] = lam
        vel[a, 0] = Y[1][a]
        ok = True   # the derivative is unknown (NaN) unless all of f is finite
        for c in range(5):
            if not math.isfinite(F[c][a]):
                ok = False
        eff[a, 0] = PT[_P_ELEC][a] * u * u * lam * lam * lam
        il = 1.0 / lam
        l2 = lam * lam
        il2 = il * il
        lm4 = il2 * il2
        lm5 = lm4 * il
        inv_j = 1.0 / PT[_P_J_B][a]
        for b in range(3):
            x = Y[2 + b][a]
            pos[a, 1 + b] = x
            vel[a, 1 + b] = F[2 + b][a] if ok else nan
            ix = 1.0 / x
            ix2 = ix * ix
            x2 = x * x
            x4 = x2 * x2
            d = 1.0 - (2.0 * l2 * ix2 + lm4 * x4 - 3.0) * inv_j
            eff[a, 1 + b] = PT[_P_TWO_MU_B + b][a] * (lam * ix2 - lm5 * x4) * (1.0 / d)
        # the electrical channels (dea_twin.electrical's functions, in their order)
        cap = PT[_P_CAP][a]
        leak = PT[_P_LEAK][a]
        c_k = cap * (l2 * l2)
        lp = lam_prev[a]
        up = u_prev[a]
        if lp != lp or up != up:       # no step before: I_0 = U_0/R_leak
            i_k = u * leak + 0.0 * u
        else:
            lp2 = lp * lp
            i_k = (c_k * u - cap * (lp2 * lp2) * up) / dt_s + u * leak
        elec[a, 0] = c_k
        elec[a, 1] = c_k * u
        elec[a, 2] = i_k
        elec[a, 3] = u * i_k
        elec[a, 4] = 0.5 * c_k * u * u
        elec[a, 5] = u * l2 / PT[_P_THICK][a]
        e = abs(u) * l2 / PT[_P_THICK][a]
        elec[a, 6] = e / (PT[_P_BD_COEF][a] * lam ** PT[_P_BD_EXP][a])
