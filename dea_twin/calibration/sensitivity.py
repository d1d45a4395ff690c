"""Forward sensitivities of an actuator run: the stretch and its derivatives in one pass.

The fit needs the Jacobian ∂λ(t_k)/∂z of the modelled stretch at every sample with
respect to the free parameters z (natural logarithms). Instead of one perturbed run
per parameter, :func:`run_held` integrates the state y together with its tangents
S_d = ∂y/∂z_d, one per free parameter, in the same fixed-step pass:

    y' = f(y, U, P),        S_d' = (∂f/∂y) S_d + (∂f/∂P) q_d,   S_d(0) = ∂y0/∂z_d,

where q_d = ∂P/∂z_d is the derivative of the packed parameters
(:func:`dea_twin.model.pack`). The tangents are stepped with the same explicit
Runge–Kutta stages as the state (each stage's tangent is the tangent of that stage),
so S_d is the exact derivative of the *discrete* solution that the fit compares with
the data: the derivative of what the residuals are, to rounding, not an approximation
of the continuous one.

The state part is the loop of :func:`dea_twin.kernel.run` in held mode without
sub-steps (``refine_factor=1``, what the fit runs): the same operations in the same
order, so the stretch it returns is the plain run's to the last bit
(tests/test_sensitivity.py holds it, and :func:`rhs5_partials` to the kernel's
right-hand side and to :func:`dea_twin.model.jacobian`).

numba compiles the kernels here as :mod:`dea_twin.kernel`'s (``cache=True``,
``nogil=True``: tangents can be split over threads; each thread integrates the
state again with its share of the tangents).
"""
from __future__ import annotations

import math

import numpy as np

from .. import kernel as _K
from ..model import P_SIZE, Params, pack

__all__ = ["run_held", "rhs5_partials", "N_PARTIALS", "param_tangents"]

_numba = None if not _K.NUMBA else __import__("numba")


def _jit(fn):
    if _numba is None:
        return fn
    return _numba.njit(cache=True, fastmath=False, nogil=True)(fn)


def _jit_inline(fn):
    """:func:`_jit`, inlined into its callers by numba (the same operations)."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(fn)


OK = 0
GENT_LOCK = 1
NON_FINITE = 2
NON_PHYSICAL = 3
DIELECTRIC_BREAKDOWN = 4

# Packed parameter slots of dea_twin.model, literal for numba's cached compilation;
# tests/test_sensitivity.py holds them (and the status codes) to dea_twin.model / kernel.
_P_MASS = 0
_P_ETA_A = 1
_P_ELEC = 2
_P_TWO_MU_A = 3
_P_J_A = 4
_P_TWO_MU_B = 5
_P_J_B = 8
_P_TWO_SIGMA = 9
_P_RATE_B = 10
_P_THICK = 14
_P_BD_COEF = 15
_P_BD_EXP = 16
_P_BD_FLOOR = 17
_P_SIZE = 19

#: Length of the partials array of :func:`rhs5_partials`.
N_PARTIALS = 27


@_jit_inline
def _branch_partials(lam, ilam, l2, lm4, lm5, x, i2, d, id_, s, r, two_mu, c, iJ_b):
    """Partials of Maxwell branch stress s and flow r at stretch λ (1/λ = `ilam`) and viscous
    stretch ξ = x (1/ξ² = `i2`), with D = d the branch's Gent denominator (1/D = `id_`, the
    reciprocal the rates took) and `iJ_b` = 1/J_β: (∂s/∂λ, ∂s/∂ξ, ∂r/∂λ, ∂r/∂ξ, ∂s/∂(2μ),
    ∂s/∂J_β, ∂r/∂c, ∂r/∂J_β). No division."""
    xx = x * x
    ix = x * i2
    ix2 = i2
    ix3 = ix2 * ix
    x3 = xx * x
    x4 = xx * xx
    idd = id_ * id_
    # D = 1 − (2λ²ξ⁻² + λ⁻⁴ξ⁴ − 3)/J_β
    dd_l = -(4.0 * lam * ix2 - 4.0 * lm5 * x4) * iJ_b
    dd_x = -(-4.0 * l2 * ix3 + 4.0 * lm4 * x3) * iJ_b
    # stress 2μ (λξ⁻² − λ⁻⁵ξ⁴)/D
    n_s = lam * ix2 - lm5 * x4
    dn_s_l = ix2 + 5.0 * lm5 * ilam * x4
    dn_s_x = -2.0 * lam * ix3 - 4.0 * lm5 * x3
    # flow rule c (λ²ξ⁻³ − λ⁻⁴ξ³)/D
    n_r = l2 * ix3 - lm4 * x3
    dn_r_l = 2.0 * lam * ix3 + 4.0 * lm5 * x3
    dn_r_x = -3.0 * l2 * ix2 * ix2 - 3.0 * lm4 * xx
    inv_j = (1.0 - d) * iJ_b          # invariant / J_β² = −∂D/∂J_β
    return (two_mu * (dn_s_l * d - n_s * dd_l) * idd,
            two_mu * (dn_s_x * d - n_s * dd_x) * idd,
            c * (dn_r_l * d - n_r * dd_l) * idd,
            c * (dn_r_x * d - n_r * dd_x) * idd,
            n_s * id_,
            s * id_ * inv_j,
            n_r * id_,
            -r * id_ * inv_j)


@_jit
def rhs5_partials(lam, v, x1, x2, x3, u, P):
    """:func:`_partials` with the reciprocals of P_MASS, P_J_A and P_J_B taken here (the run
    takes them once)."""
    return _partials(lam, v, x1, x2, x3, u, P, 1.0 / P[_P_MASS], 1.0 / P[_P_J_A],
                     1.0 / P[_P_J_B])


@_jit_inline
def _partials(lam, v, x1, x2, x3, u, P, im, iJ_a, iJ_b):
    """:func:`dea_twin.kernel.rates` (the same operations: the same bits) and its partial
    derivatives: a tuple of the 5 rates, the smallest Gent denominator, then (with acc =
    d²λ/dt², r_i = dξ_i/dt; dλ/dt = v has the partials 0 and 1) the :data:`N_PARTIALS`

        0  ∂acc/∂λ        1  ∂acc/∂v        2 + i  ∂acc/∂ξ_i
        5 + i  ∂r_i/∂λ    8 + i  ∂r_i/∂ξ_i
        11 ∂acc/∂P_MASS   12 ∂acc/∂P_ETA_A  13 ∂acc/∂P_ELEC  14 ∂acc/∂P_TWO_MU_A
        15 ∂acc/∂P_J_A    16 + i ∂acc/∂P_TWO_MU_B[i]         19 ∂acc/∂P_J_B
        20 ∂acc/∂P_TWO_SIGMA
        21 + i ∂r_i/∂P_RATE_B[i]           24 + i ∂r_i/∂P_J_B
    """
    il = 1.0 / lam
    l2 = lam * lam
    il2 = il * il
    lm4 = il2 * il2
    lm5 = lm4 * il
    d_a = 1.0 - (2.0 * l2 + lm4 - 3.0) * iJ_a
    spring_a = P[_P_TWO_MU_A] * (lam - lm5) / d_a

    i_1 = 1.0 / x1
    i2_1 = i_1 * i_1
    x2_1 = x1 * x1
    x4_1 = x2_1 * x2_1
    d_1 = 1.0 - (2.0 * l2 * i2_1 + lm4 * x4_1 - 3.0) * iJ_b
    id_1 = 1.0 / d_1
    s_1 = P[_P_TWO_MU_B] * (lam * i2_1 - lm5 * x4_1) * id_1
    r_1 = P[_P_RATE_B] * (l2 * i2_1 * i_1 - lm4 * x2_1 * x1) * id_1

    i_2 = 1.0 / x2
    i2_2 = i_2 * i_2
    x2_2 = x2 * x2
    x4_2 = x2_2 * x2_2
    d_2 = 1.0 - (2.0 * l2 * i2_2 + lm4 * x4_2 - 3.0) * iJ_b
    id_2 = 1.0 / d_2
    s_2 = P[_P_TWO_MU_B + 1] * (lam * i2_2 - lm5 * x4_2) * id_2
    r_2 = P[_P_RATE_B + 1] * (l2 * i2_2 * i_2 - lm4 * x2_2 * x2) * id_2

    i_3 = 1.0 / x3
    i2_3 = i_3 * i_3
    x2_3 = x3 * x3
    x4_3 = x2_3 * x2_3
    d_3 = 1.0 - (2.0 * l2 * i2_3 + lm4 * x4_3 - 3.0) * iJ_b
    id_3 = 1.0 / d_3
    s_3 = P[_P_TWO_MU_B + 2] * (lam * i2_3 - lm5 * x4_3) * id_3
    r_3 = P[_P_RATE_B + 2] * (l2 * i2_3 * i_3 - lm4 * x2_3 * x3) * id_3

    electro = P[_P_ELEC] * u * u * l2 * lam
    acc = (electro - P[_P_ETA_A] * v - spring_a - ((s_1 + s_2) + s_3) + P[_P_TWO_SIGMA]) * im

    d_min = d_a
    if d_1 < d_min:
        d_min = d_1
    if d_2 < d_min:
        d_min = d_2
    if d_3 < d_min:
        d_min = d_3

    # --- partial derivatives (the values above untouched; `im`, `iJ_a`, `iJ_b`: 1/m, 1/J_α,
    # 1/J_β; the branches' 1/D from the rates above; one division) ---
    ilam = lm4 * l2 * lam
    id_a = 1.0 / d_a
    # Kelvin–Voigt spring 2μ_α (λ − λ⁻⁵)/D_α, D_α = 1 − (2λ² + λ⁻⁴ − 3)/J_α
    num_a = lam - lm5
    dd_a = -(4.0 * lam - 4.0 * lm5) * iJ_a
    ds_a = P[_P_TWO_MU_A] * ((1.0 + 5.0 * lm5 * ilam) * d_a - num_a * dd_a) * (id_a * id_a)
    sl1, sx1, rl1, rx1, sm1, sj1, rc1, rj1 = _branch_partials(
        lam, ilam, l2, lm4, lm5, x1, i2_1, d_1, id_1, s_1, r_1, P[_P_TWO_MU_B], P[_P_RATE_B],
        iJ_b)
    sl2, sx2, rl2, rx2, sm2, sj2, rc2, rj2 = _branch_partials(
        lam, ilam, l2, lm4, lm5, x2, i2_2, d_2, id_2, s_2, r_2, P[_P_TWO_MU_B + 1], P[_P_RATE_B + 1],
        iJ_b)
    sl3, sx3, rl3, rx3, sm3, sj3, rc3, rj3 = _branch_partials(
        lam, ilam, l2, lm4, lm5, x3, i2_3, d_3, id_3, s_3, r_3, P[_P_TWO_MU_B + 2], P[_P_RATE_B + 2],
        iJ_b)
    return (v, acc, r_1, r_2, r_3, d_min,
            (3.0 * P[_P_ELEC] * u * u * l2 - ds_a - sl1 - sl2 - sl3) * im,
            -P[_P_ETA_A] * im,
            -sx1 * im, -sx2 * im, -sx3 * im,
            rl1, rl2, rl3,
            rx1, rx2, rx3,
            -acc * im,
            -v * im,
            u * u * l2 * lam * im,
            -(num_a * id_a) * im,
            spring_a * id_a * ((1.0 - d_a) * iJ_a) * im,
            -sm1 * im, -sm2 * im, -sm3 * im,
            (sj1 + sj2 + sj3) * im,
            im,
            rc1, rc2, rc3,
            rj1, rj2, rj3)


@_jit_inline
def _broke_down(lam, u, P):
    """:func:`dea_twin.kernel.broke_down` (the same decision)."""
    e = abs(u) * (lam * lam) / P[_P_THICK]
    if e >= P[_P_BD_FLOOR] or lam < 1.0:
        return e / (P[_P_BD_COEF] * lam ** P[_P_BD_EXP]) >= 1.0
    return False


@_jit
def run_held(y, S, u_steps, dt, P, Q, nd, A, B, E, stride, out_lam, out_dlam):
    """Advance state `y` (5) and tangents `S` over ``len(u_steps)`` steps from t = 0, with
    U = u_steps[i] held over step i, in place (a 7-stage FSAL tableau: Dormand–Prince).

    ``S[c*nd + d]`` = ∂y_c/∂z_d (component-major, so the loops over the directions d run
    over contiguous memory); ``Q[d*P_SIZE + k]`` = ∂P_k/∂z_d. `A`, `B`, `E`: the tableau,
    flattened. After every step whose end index is a multiple of `stride`, λ goes to
    ``out_lam[j]`` and ∂λ/∂z_d to ``out_dlam[j*nd + d]``. The state steps as
    :func:`dea_twin.kernel.run`'s held loop without sub-steps, the same operations in the
    same order (its stretch bit for bit), with its failure checks and codes. Returns
    (steps done, status, samples).
    """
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
    b0 = B[0]
    b1 = B[1]
    b2 = B[2]
    b3 = B[3]
    b4 = B[4]
    b5 = B[5]
    b6 = B[6]
    e0 = E[0]
    e1 = E[1]
    e2 = E[2]
    e3 = E[3]
    e4 = E[4]
    e5 = E[5]
    e6 = E[6]
    n = len(u_steps)
    ncd = max(nd, 1)
    im = 1.0 / P[_P_MASS]
    iJ_a = 1.0 / P[_P_J_A]
    iJ_b = 1.0 / P[_P_J_B]
    # the directions on the 13 slots the mechanics reads, slot-major
    Qc = np.zeros(13 * ncd)
    for d in range(nd):
        b = d * _P_SIZE
        Qc[0 * nd + d] = Q[b + _P_MASS]
        Qc[1 * nd + d] = Q[b + _P_ETA_A]
        Qc[2 * nd + d] = Q[b + _P_ELEC]
        Qc[3 * nd + d] = Q[b + _P_TWO_MU_A]
        Qc[4 * nd + d] = Q[b + _P_J_A]
        Qc[5 * nd + d] = Q[b + _P_TWO_MU_B]
        Qc[6 * nd + d] = Q[b + _P_TWO_MU_B + 1]
        Qc[7 * nd + d] = Q[b + _P_TWO_MU_B + 2]
        Qc[8 * nd + d] = Q[b + _P_J_B]
        Qc[9 * nd + d] = Q[b + _P_TWO_SIGMA]
        Qc[10 * nd + d] = Q[b + _P_RATE_B]
        Qc[11 * nd + d] = Q[b + _P_RATE_B + 1]
        Qc[12 * nd + d] = Q[b + _P_RATE_B + 2]
    # stage tangents: KS2[s*5 + c, d]; 2-D views, indexed by literals and the loop
    # variable (no negative-index wrap-around in the loops over the directions)
    KS2 = np.zeros((7 * 5, nd))
    S2 = S.reshape((5, nd))
    Qc2 = Qc.reshape((13, ncd))
    y0 = y[0]
    y1 = y[1]
    y2 = y[2]
    y3 = y[3]
    y4 = y[4]
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    f3 = 0.0
    f4 = 0.0
    uf = math.nan
    status = OK
    done = 0
    n_out = 0
    h = dt
    for i in range(n):
        u1 = u_steps[i]
        if not (u1 == uf):
            (g0, g1, g2, g3, g4, dmin, D0, D1, D2, D3, D4, D5, D6, D7, D8, D9, D10, D11, D12,
             D13, D14, D15, D16, D17, D18, D19, D20, D21, D22, D23, D24, D25,
             D26) = _partials(y0, y1, y2, y3, y4, u1, P, im, iJ_a, iJ_b)
            if not (dmin > 0.0):
                status = GENT_LOCK
                break
            f0 = g0
            f1 = g1
            f2 = g2
            f3 = g3
            f4 = g4
            uf = u1
            for d in range(nd):
                t0 = S2[0, d]
                t1 = S2[1, d]
                t2 = S2[2, d]
                t3 = S2[3, d]
                t4 = S2[4, d]
                KS2[0, d] = t1
                KS2[1, d] = (D0 * t0 + D1 * t1 + D2 * t2 + D3 * t3 + D4 * t4 + D11 * Qc2[0, d] + D12 * Qc2[1, d] + D13 * Qc2[2, d] + D14 * Qc2[3, d] + D15 * Qc2[4, d] + D16 * Qc2[5, d] + D17 * Qc2[6, d] + D18 * Qc2[7, d] + D19 * Qc2[8, d] + D20 * Qc2[9, d])
                KS2[2, d] = D5 * t0 + D8 * t2 + D21 * Qc2[10, d] + D24 * Qc2[8, d]
                KS2[3, d] = D6 * t0 + D9 * t3 + D22 * Qc2[11, d] + D25 * Qc2[8, d]
                KS2[4, d] = D7 * t0 + D10 * t4 + D23 * Qc2[12, d] + D26 * Qc2[8, d]
        k00 = f0
        k01 = f1
        k02 = f2
        k03 = f3
        k04 = f4
        # stage 2
        (k10, k11, k12, k13, k14, dmin, D0, D1, D2, D3, D4, D5, D6, D7, D8, D9, D10,
         D11, D12, D13, D14, D15, D16, D17, D18, D19, D20, D21, D22, D23, D24, D25,
         D26) = _partials(
            y0 + h * (0.0 + a10 * k00),
            y1 + h * (0.0 + a10 * k01),
            y2 + h * (0.0 + a10 * k02),
            y3 + h * (0.0 + a10 * k03),
            y4 + h * (0.0 + a10 * k04),
            u1, P, im, iJ_a, iJ_b)
        if not (dmin > 0.0):
            status = GENT_LOCK
            break
        for d in range(nd):
            t0 = S2[0, d] + h * (0.0 + a10 * KS2[0, d])
            t1 = S2[1, d] + h * (0.0 + a10 * KS2[1, d])
            t2 = S2[2, d] + h * (0.0 + a10 * KS2[2, d])
            t3 = S2[3, d] + h * (0.0 + a10 * KS2[3, d])
            t4 = S2[4, d] + h * (0.0 + a10 * KS2[4, d])
            KS2[5, d] = t1
            KS2[6, d] = (D0 * t0 + D1 * t1 + D2 * t2 + D3 * t3 + D4 * t4 + D11 * Qc2[0, d] + D12 * Qc2[1, d] + D13 * Qc2[2, d] + D14 * Qc2[3, d] + D15 * Qc2[4, d] + D16 * Qc2[5, d] + D17 * Qc2[6, d] + D18 * Qc2[7, d] + D19 * Qc2[8, d] + D20 * Qc2[9, d])
            KS2[7, d] = D5 * t0 + D8 * t2 + D21 * Qc2[10, d] + D24 * Qc2[8, d]
            KS2[8, d] = D6 * t0 + D9 * t3 + D22 * Qc2[11, d] + D25 * Qc2[8, d]
            KS2[9, d] = D7 * t0 + D10 * t4 + D23 * Qc2[12, d] + D26 * Qc2[8, d]
        # stage 3
        (k20, k21, k22, k23, k24, dmin, D0, D1, D2, D3, D4, D5, D6, D7, D8, D9, D10,
         D11, D12, D13, D14, D15, D16, D17, D18, D19, D20, D21, D22, D23, D24, D25,
         D26) = _partials(
            y0 + h * (0.0 + a20 * k00 + a21 * k10),
            y1 + h * (0.0 + a20 * k01 + a21 * k11),
            y2 + h * (0.0 + a20 * k02 + a21 * k12),
            y3 + h * (0.0 + a20 * k03 + a21 * k13),
            y4 + h * (0.0 + a20 * k04 + a21 * k14),
            u1, P, im, iJ_a, iJ_b)
        if not (dmin > 0.0):
            status = GENT_LOCK
            break
        for d in range(nd):
            t0 = S2[0, d] + h * (0.0 + a20 * KS2[0, d] + a21 * KS2[5, d])
            t1 = S2[1, d] + h * (0.0 + a20 * KS2[1, d] + a21 * KS2[6, d])
            t2 = S2[2, d] + h * (0.0 + a20 * KS2[2, d] + a21 * KS2[7, d])
            t3 = S2[3, d] + h * (0.0 + a20 * KS2[3, d] + a21 * KS2[8, d])
            t4 = S2[4, d] + h * (0.0 + a20 * KS2[4, d] + a21 * KS2[9, d])
            KS2[10, d] = t1
            KS2[11, d] = (D0 * t0 + D1 * t1 + D2 * t2 + D3 * t3 + D4 * t4 + D11 * Qc2[0, d] + D12 * Qc2[1, d] + D13 * Qc2[2, d] + D14 * Qc2[3, d] + D15 * Qc2[4, d] + D16 * Qc2[5, d] + D17 * Qc2[6, d] + D18 * Qc2[7, d] + D19 * Qc2[8, d] + D20 * Qc2[9, d])
            KS2[12, d] = D5 * t0 + D8 * t2 + D21 * Qc2[10, d] + D24 * Qc2[8, d]
            KS2[13, d] = D6 * t0 + D9 * t3 + D22 * Qc2[11, d] + D25 * Qc2[8, d]
            KS2[14, d] = D7 * t0 + D10 * t4 + D23 * Qc2[12, d] + D26 * Qc2[8, d]
        # stage 4
        (k30, k31, k32, k33, k34, dmin, D0, D1, D2, D3, D4, D5, D6, D7, D8, D9, D10,
         D11, D12, D13, D14, D15, D16, D17, D18, D19, D20, D21, D22, D23, D24, D25,
         D26) = _partials(
            y0 + h * (0.0 + a30 * k00 + a31 * k10 + a32 * k20),
            y1 + h * (0.0 + a30 * k01 + a31 * k11 + a32 * k21),
            y2 + h * (0.0 + a30 * k02 + a31 * k12 + a32 * k22),
            y3 + h * (0.0 + a30 * k03 + a31 * k13 + a32 * k23),
            y4 + h * (0.0 + a30 * k04 + a31 * k14 + a32 * k24),
            u1, P, im, iJ_a, iJ_b)
        if not (dmin > 0.0):
            status = GENT_LOCK
            break
        for d in range(nd):
            t0 = S2[0, d] + h * (0.0 + a30 * KS2[0, d] + a31 * KS2[5, d] + a32 * KS2[10, d])
            t1 = S2[1, d] + h * (0.0 + a30 * KS2[1, d] + a31 * KS2[6, d] + a32 * KS2[11, d])
            t2 = S2[2, d] + h * (0.0 + a30 * KS2[2, d] + a31 * KS2[7, d] + a32 * KS2[12, d])
            t3 = S2[3, d] + h * (0.0 + a30 * KS2[3, d] + a31 * KS2[8, d] + a32 * KS2[13, d])
            t4 = S2[4, d] + h * (0.0 + a30 * KS2[4, d] + a31 * KS2[9, d] + a32 * KS2[14, d])
            KS2[15, d] = t1
            KS2[16, d] = (D0 * t0 + D1 * t1 + D2 * t2 + D3 * t3 + D4 * t4 + D11 * Qc2[0, d] + D12 * Qc2[1, d] + D13 * Qc2[2, d] + D14 * Qc2[3, d] + D15 * Qc2[4, d] + D16 * Qc2[5, d] + D17 * Qc2[6, d] + D18 * Qc2[7, d] + D19 * Qc2[8, d] + D20 * Qc2[9, d])
            KS2[17, d] = D5 * t0 + D8 * t2 + D21 * Qc2[10, d] + D24 * Qc2[8, d]
            KS2[18, d] = D6 * t0 + D9 * t3 + D22 * Qc2[11, d] + D25 * Qc2[8, d]
            KS2[19, d] = D7 * t0 + D10 * t4 + D23 * Qc2[12, d] + D26 * Qc2[8, d]
        # stage 5
        (k40, k41, k42, k43, k44, dmin, D0, D1, D2, D3, D4, D5, D6, D7, D8, D9, D10,
         D11, D12, D13, D14, D15, D16, D17, D18, D19, D20, D21, D22, D23, D24, D25,
         D26) = _partials(
            y0 + h * (0.0 + a40 * k00 + a41 * k10 + a42 * k20 + a43 * k30),
            y1 + h * (0.0 + a40 * k01 + a41 * k11 + a42 * k21 + a43 * k31),
            y2 + h * (0.0 + a40 * k02 + a41 * k12 + a42 * k22 + a43 * k32),
            y3 + h * (0.0 + a40 * k03 + a41 * k13 + a42 * k23 + a43 * k33),
            y4 + h * (0.0 + a40 * k04 + a41 * k14 + a42 * k24 + a43 * k34),
            u1, P, im, iJ_a, iJ_b)
        if not (dmin > 0.0):
            status = GENT_LOCK
            break
        for d in range(nd):
            t0 = S2[0, d] + h * (0.0 + a40 * KS2[0, d] + a41 * KS2[5, d] + a42 * KS2[10, d] + a43 * KS2[15, d])
            t1 = S2[1, d] + h * (0.0 + a40 * KS2[1, d] + a41 * KS2[6, d] + a42 * KS2[11, d] + a43 * KS2[16, d])
            t2 = S2[2, d] + h * (0.0 + a40 * KS2[2, d] + a41 * KS2[7, d] + a42 * KS2[12, d] + a43 * KS2[17, d])
            t3 = S2[3, d] + h * (0.0 + a40 * KS2[3, d] + a41 * KS2[8, d] + a42 * KS2[13, d] + a43 * KS2[18, d])
            t4 = S2[4, d] + h * (0.0 + a40 * KS2[4, d] + a41 * KS2[9, d] + a42 * KS2[14, d] + a43 * KS2[19, d])
            KS2[20, d] = t1
            KS2[21, d] = (D0 * t0 + D1 * t1 + D2 * t2 + D3 * t3 + D4 * t4 + D11 * Qc2[0, d] + D12 * Qc2[1, d] + D13 * Qc2[2, d] + D14 * Qc2[3, d] + D15 * Qc2[4, d] + D16 * Qc2[5, d] + D17 * Qc2[6, d] + D18 * Qc2[7, d] + D19 * Qc2[8, d] + D20 * Qc2[9, d])
            KS2[22, d] = D5 * t0 + D8 * t2 + D21 * Qc2[10, d] + D24 * Qc2[8, d]
            KS2[23, d] = D6 * t0 + D9 * t3 + D22 * Qc2[11, d] + D25 * Qc2[8, d]
            KS2[24, d] = D7 * t0 + D10 * t4 + D23 * Qc2[12, d] + D26 * Qc2[8, d]
        # stage 6
        (k50, k51, k52, k53, k54, dmin, D0, D1, D2, D3, D4, D5, D6, D7, D8, D9, D10,
         D11, D12, D13, D14, D15, D16, D17, D18, D19, D20, D21, D22, D23, D24, D25,
         D26) = _partials(
            y0 + h * (0.0 + a50 * k00 + a51 * k10 + a52 * k20 + a53 * k30 + a54 * k40),
            y1 + h * (0.0 + a50 * k01 + a51 * k11 + a52 * k21 + a53 * k31 + a54 * k41),
            y2 + h * (0.0 + a50 * k02 + a51 * k12 + a52 * k22 + a53 * k32 + a54 * k42),
            y3 + h * (0.0 + a50 * k03 + a51 * k13 + a52 * k23 + a53 * k33 + a54 * k43),
            y4 + h * (0.0 + a50 * k04 + a51 * k14 + a52 * k24 + a53 * k34 + a54 * k44),
            u1, P, im, iJ_a, iJ_b)
        if not (dmin > 0.0):
            status = GENT_LOCK
            break
        for d in range(nd):
            t0 = S2[0, d] + h * (0.0 + a50 * KS2[0, d] + a51 * KS2[5, d] + a52 * KS2[10, d] + a53 * KS2[15, d] + a54 * KS2[20, d])
            t1 = S2[1, d] + h * (0.0 + a50 * KS2[1, d] + a51 * KS2[6, d] + a52 * KS2[11, d] + a53 * KS2[16, d] + a54 * KS2[21, d])
            t2 = S2[2, d] + h * (0.0 + a50 * KS2[2, d] + a51 * KS2[7, d] + a52 * KS2[12, d] + a53 * KS2[17, d] + a54 * KS2[22, d])
            t3 = S2[3, d] + h * (0.0 + a50 * KS2[3, d] + a51 * KS2[8, d] + a52 * KS2[13, d] + a53 * KS2[18, d] + a54 * KS2[23, d])
            t4 = S2[4, d] + h * (0.0 + a50 * KS2[4, d] + a51 * KS2[9, d] + a52 * KS2[14, d] + a53 * KS2[19, d] + a54 * KS2[24, d])
            KS2[25, d] = t1
            KS2[26, d] = (D0 * t0 + D1 * t1 + D2 * t2 + D3 * t3 + D4 * t4 + D11 * Qc2[0, d] + D12 * Qc2[1, d] + D13 * Qc2[2, d] + D14 * Qc2[3, d] + D15 * Qc2[4, d] + D16 * Qc2[5, d] + D17 * Qc2[6, d] + D18 * Qc2[7, d] + D19 * Qc2[8, d] + D20 * Qc2[9, d])
            KS2[27, d] = D5 * t0 + D8 * t2 + D21 * Qc2[10, d] + D24 * Qc2[8, d]
            KS2[28, d] = D6 * t0 + D9 * t3 + D22 * Qc2[11, d] + D25 * Qc2[8, d]
            KS2[29, d] = D7 * t0 + D10 * t4 + D23 * Qc2[12, d] + D26 * Qc2[8, d]
        # stage 7
        (k60, k61, k62, k63, k64, dmin, D0, D1, D2, D3, D4, D5, D6, D7, D8, D9, D10,
         D11, D12, D13, D14, D15, D16, D17, D18, D19, D20, D21, D22, D23, D24, D25,
         D26) = _partials(
            y0 + h * (0.0 + a60 * k00 + a61 * k10 + a62 * k20 + a63 * k30 + a64 * k40 + a65 * k50),
            y1 + h * (0.0 + a60 * k01 + a61 * k11 + a62 * k21 + a63 * k31 + a64 * k41 + a65 * k51),
            y2 + h * (0.0 + a60 * k02 + a61 * k12 + a62 * k22 + a63 * k32 + a64 * k42 + a65 * k52),
            y3 + h * (0.0 + a60 * k03 + a61 * k13 + a62 * k23 + a63 * k33 + a64 * k43 + a65 * k53),
            y4 + h * (0.0 + a60 * k04 + a61 * k14 + a62 * k24 + a63 * k34 + a64 * k44 + a65 * k54),
            u1, P, im, iJ_a, iJ_b)
        if not (dmin > 0.0):
            status = GENT_LOCK
            break
        for d in range(nd):
            t0 = S2[0, d] + h * (0.0 + a60 * KS2[0, d] + a61 * KS2[5, d] + a62 * KS2[10, d] + a63 * KS2[15, d] + a64 * KS2[20, d] + a65 * KS2[25, d])
            t1 = S2[1, d] + h * (0.0 + a60 * KS2[1, d] + a61 * KS2[6, d] + a62 * KS2[11, d] + a63 * KS2[16, d] + a64 * KS2[21, d] + a65 * KS2[26, d])
            t2 = S2[2, d] + h * (0.0 + a60 * KS2[2, d] + a61 * KS2[7, d] + a62 * KS2[12, d] + a63 * KS2[17, d] + a64 * KS2[22, d] + a65 * KS2[27, d])
            t3 = S2[3, d] + h * (0.0 + a60 * KS2[3, d] + a61 * KS2[8, d] + a62 * KS2[13, d] + a63 * KS2[18, d] + a64 * KS2[23, d] + a65 * KS2[28, d])
            t4 = S2[4, d] + h * (0.0 + a60 * KS2[4, d] + a61 * KS2[9, d] + a62 * KS2[14, d] + a63 * KS2[19, d] + a64 * KS2[24, d] + a65 * KS2[29, d])
            KS2[30, d] = t1
            KS2[31, d] = (D0 * t0 + D1 * t1 + D2 * t2 + D3 * t3 + D4 * t4 + D11 * Qc2[0, d] + D12 * Qc2[1, d] + D13 * Qc2[2, d] + D14 * Qc2[3, d] + D15 * Qc2[4, d] + D16 * Qc2[5, d] + D17 * Qc2[6, d] + D18 * Qc2[7, d] + D19 * Qc2[8, d] + D20 * Qc2[9, d])
            KS2[32, d] = D5 * t0 + D8 * t2 + D21 * Qc2[10, d] + D24 * Qc2[8, d]
            KS2[33, d] = D6 * t0 + D9 * t3 + D22 * Qc2[11, d] + D25 * Qc2[8, d]
            KS2[34, d] = D7 * t0 + D10 * t4 + D23 * Qc2[12, d] + D26 * Qc2[8, d]
        n0 = y0 + h * (0.0 + b0 * k00 + b1 * k10 + b2 * k20 + b3 * k30 + b4 * k40 + b5 * k50 + b6 * k60)
        n1 = y1 + h * (0.0 + b0 * k01 + b1 * k11 + b2 * k21 + b3 * k31 + b4 * k41 + b5 * k51 + b6 * k61)
        n2 = y2 + h * (0.0 + b0 * k02 + b1 * k12 + b2 * k22 + b3 * k32 + b4 * k42 + b5 * k52 + b6 * k62)
        n3 = y3 + h * (0.0 + b0 * k03 + b1 * k13 + b2 * k23 + b3 * k33 + b4 * k43 + b5 * k53 + b6 * k63)
        n4 = y4 + h * (0.0 + b0 * k04 + b1 * k14 + b2 * k24 + b3 * k34 + b4 * k44 + b5 * k54 + b6 * k64)
        q0 = h * (0.0 + e0 * k00 + e1 * k10 + e2 * k20 + e3 * k30 + e4 * k40 + e5 * k50 + e6 * k60)
        q1 = h * (0.0 + e0 * k01 + e1 * k11 + e2 * k21 + e3 * k31 + e4 * k41 + e5 * k51 + e6 * k61)
        q2 = h * (0.0 + e0 * k02 + e1 * k12 + e2 * k22 + e3 * k32 + e4 * k42 + e5 * k52 + e6 * k62)
        q3 = h * (0.0 + e0 * k03 + e1 * k13 + e2 * k23 + e3 * k33 + e4 * k43 + e5 * k53 + e6 * k63)
        q4 = h * (0.0 + e0 * k04 + e1 * k14 + e2 * k24 + e3 * k34 + e4 * k44 + e5 * k54 + e6 * k64)
        total = n0 + n1 + n2 + n3 + n4 + q0 + q1 + q2 + q3 + q4
        if not (total - total == 0.0):
            status = NON_FINITE
            break
        if not (n0 > 0.0 and n2 > 0.0 and n3 > 0.0 and n4 > 0.0):
            status = NON_PHYSICAL
            break
        if _broke_down(n0, u1, P):
            status = DIELECTRIC_BREAKDOWN
            break
        for d in range(nd):
            S2[0, d] = S2[0, d] + h * (0.0 + b0 * KS2[0, d] + b1 * KS2[5, d] + b2 * KS2[10, d] + b3 * KS2[15, d] + b4 * KS2[20, d] + b5 * KS2[25, d] + b6 * KS2[30, d])
            S2[1, d] = S2[1, d] + h * (0.0 + b0 * KS2[1, d] + b1 * KS2[6, d] + b2 * KS2[11, d] + b3 * KS2[16, d] + b4 * KS2[21, d] + b5 * KS2[26, d] + b6 * KS2[31, d])
            S2[2, d] = S2[2, d] + h * (0.0 + b0 * KS2[2, d] + b1 * KS2[7, d] + b2 * KS2[12, d] + b3 * KS2[17, d] + b4 * KS2[22, d] + b5 * KS2[27, d] + b6 * KS2[32, d])
            S2[3, d] = S2[3, d] + h * (0.0 + b0 * KS2[3, d] + b1 * KS2[8, d] + b2 * KS2[13, d] + b3 * KS2[18, d] + b4 * KS2[23, d] + b5 * KS2[28, d] + b6 * KS2[33, d])
            S2[4, d] = S2[4, d] + h * (0.0 + b0 * KS2[4, d] + b1 * KS2[9, d] + b2 * KS2[14, d] + b3 * KS2[19, d] + b4 * KS2[24, d] + b5 * KS2[29, d] + b6 * KS2[34, d])
            KS2[0, d] = KS2[30, d]
            KS2[1, d] = KS2[31, d]
            KS2[2, d] = KS2[32, d]
            KS2[3, d] = KS2[33, d]
            KS2[4, d] = KS2[34, d]
        y0 = n0
        y1 = n1
        y2 = n2
        y3 = n3
        y4 = n4
        f0 = k60
        f1 = k61
        f2 = k62
        f3 = k63
        f4 = k64
        done += 1
        if stride > 0 and (i + 1) % stride == 0:
            out_lam[n_out] = y0
            for d in range(nd):
                out_dlam[n_out * nd + d] = S2[0, d]
            n_out += 1
    y[0] = y0
    y[1] = y1
    y[2] = y2
    y[3] = y3
    y[4] = y4
    return done, status, n_out


#: Log-space step of the derivatives of the packed parameters and the initial state
#: (central differences, Richardson-extrapolated: error O(h⁴) ≈ 1e-12, rounding ≈ 1e-13).
TANGENT_STEP = 1e-3


def param_tangents(z: np.ndarray, params_at, y0_of) -> tuple[np.ndarray, np.ndarray]:
    """(∂P/∂z, ∂y0/∂z), shape (nz, P_SIZE) and (nz, 5), at `z`.

    `params_at(z)` gives the :class:`Params` of a parameter vector and `y0_of(params)` the
    initial state of the run. Both maps are smooth algebra of a few operations (the
    packing, the rest state, or the relaxed equilibrium, a root solved to 1e-14): central
    differences extrapolated in the step (Richardson) give their derivatives to about 1e-11
    relative without copying the packing's formulas here.
    """
    z = np.asarray(z, dtype=np.float64)
    nz = z.size
    dP = np.zeros((nz, P_SIZE))
    dy = np.zeros((nz, 5))

    def at(j: int, h: float):
        zz = z.copy()
        zz[j] += h
        p: Params = params_at(zz)
        return pack(p), np.asarray(y0_of(p), dtype=np.float64)

    for j in range(nz):
        cols = []
        for h in (TANGENT_STEP, 0.5 * TANGENT_STEP):
            (pp, yp), (pm, ym) = at(j, h), at(j, -h)
            cols.append(((pp - pm) / (2.0 * h), (yp - ym) / (2.0 * h)))
        (p1, y1), (p2, y2) = cols
        dP[j] = (4.0 * p2 - p1) / 3.0
        dy[j] = (4.0 * y2 - y1) / 3.0
    return dP, dy
