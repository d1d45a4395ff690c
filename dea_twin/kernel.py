"""The hot loop: fixed-step explicit Runge–Kutta on the KV-GM model, scalar code.

This one source is executed two ways:

* imported normally, its functions are compiled by numba (``fastmath=False``,
  ``cache=True``), unless numba is missing or ``DEA_TWIN_DISABLE_NUMBA=1``;
* loaded a second time by :func:`dea_twin.integrate.pure_kernel` under the name
  ``dea_twin._kernel_pure``, it stays plain Python.

Both run the same operations in the same order, with only ``+ - * /`` and
``math.sin``, so they agree to the last bit. Arrays are indexed with a single
integer everywhere, so the pure-Python path can be handed plain lists (much
faster than numpy scalars) and the numba path numpy arrays.

The loop for a 7-stage tableau (:func:`_run7`) is the generic one unrolled by hand
on local scalars: stages in registers rather than scratch arrays, the tableau read
once per call, :func:`rates` inlined, a sine evaluated from its slots read once.
Each value is still computed by the same operations on the same operands in the
same order (sums start from 0.0 and keep the tableau's zero entries), so it gives
the generic loop's bits; ``tests/test_integrate.py`` checks both against each other.
The price is compile time (once per change of this file; ``cache=True`` keeps it on
disk): numba's typing of the calls it inlines is most of it, so only :func:`rates` is
inlined by numba (as an ordinary call it made the loop 5–10 % slower; the small helpers
are ordinary calls, which LLVM inlines: the same speed), and a node's batch call
:func:`run_held_ws7` compiles the unrolled loop alone, about 6 s with a cold cache on the
project's machine (12 s when every helper was inlined and the generic loop compiled beside
it).

Nothing here knows about parameters objects or waveforms objects: the caller
passes the packed parameter array (:func:`dea_twin.model.pack`), the tableau
arrays and a waveform code with its parameter array.
"""
import math
import os

import numpy as np

_PURE = __name__.endswith("_kernel_pure") or os.environ.get("DEA_TWIN_DISABLE_NUMBA", "") == "1"

if not _PURE:
    try:
        import numba as _numba
    except ImportError:  # pragma: no cover - exercised only without numba
        _numba = None
else:
    _numba = None

NUMBA = _numba is not None


def _jit(fn):
    if _numba is None:
        return fn
    return _numba.njit(cache=True, fastmath=False, nogil=True)(fn)


def _jit_inline(fn):
    """:func:`_jit`, and inlined into its callers by numba (the same operations)."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, fastmath=False, nogil=True, inline="always")(fn)


# Status codes returned by run(); messages live in dea_twin.integrate.
OK = 0
GENT_LOCK = 1
NON_FINITE = 2
NON_PHYSICAL = 3
DIELECTRIC_BREAKDOWN = 4
#: run_held_ws's answer to a voltage that is not finite (nothing stepped; not a failure)
NOT_FINITE_INPUT = -1

# Waveform codes (see dea_twin.signals for the meaning of each parameter slot).
W_HELD = -1
W_CONSTANT = 0
W_STEP = 1
W_SINE = 2
W_SQUARE = 3
W_TRIANGLE = 4
W_CHIRP = 5
W_PWL = 6

# Packed parameter slots of dea_twin.model, literal for numba's cached compilation;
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

_TWO_PI = 6.283185307179586

#: Revision of the kernels' arithmetic: which operations, in which order, give a trajectory's
#: bits. It is recorded in every bag (`kernel_arithmetic`), and a replay that finds a bag of
#: another revision says why its states differ in the last bits. 1: until 2026-12; 2: the
#: right-hand side with 8 divisions instead of 20 (:func:`rates`), and a step after a jump
#: taken again in as few sub-steps as its estimate needs (:func:`refine_subs`), not always 8.
ARITHMETIC = 2


@_jit
def rates(lam, v, x1, x2, x3, u, P, i_mass, i_j_a, i_j_b):
    """dy/dt at y = (lam, v, x1, x2, x3) and voltage u, given the reciprocals of the packed
    mass, J_α and J_β (``1.0 / P[...]``, taken once per run by the kernels); returns 5
    rates and the min Gent denominator.

    Written for few divisions (a division costs several multiplications' throughput):
    1/λ gives λ⁻⁴ and λ⁻⁵, 1/ξ gives ξ⁻² and ξ⁻³, one reciprocal of each branch's Gent
    denominator serves its stress and its rate, and J and the mass enter as reciprocals:
    8 divisions instead of 20.
    """
    il = 1.0 / lam
    l2 = lam * lam
    il2 = il * il
    lm4 = il2 * il2
    lm5 = lm4 * il
    d_a = 1.0 - (2.0 * l2 + lm4 - 3.0) * i_j_a
    spring_a = P[_P_TWO_MU_A] * (lam - lm5) / d_a

    i_1 = 1.0 / x1
    i2_1 = i_1 * i_1
    x2_1 = x1 * x1
    x4_1 = x2_1 * x2_1
    d_1 = 1.0 - (2.0 * l2 * i2_1 + lm4 * x4_1 - 3.0) * i_j_b
    id_1 = 1.0 / d_1
    s_1 = P[_P_TWO_MU_B] * (lam * i2_1 - lm5 * x4_1) * id_1
    r_1 = P[_P_RATE_B] * (l2 * i2_1 * i_1 - lm4 * x2_1 * x1) * id_1

    i_2 = 1.0 / x2
    i2_2 = i_2 * i_2
    x2_2 = x2 * x2
    x4_2 = x2_2 * x2_2
    d_2 = 1.0 - (2.0 * l2 * i2_2 + lm4 * x4_2 - 3.0) * i_j_b
    id_2 = 1.0 / d_2
    s_2 = P[_P_TWO_MU_B + 1] * (lam * i2_2 - lm5 * x4_2) * id_2
    r_2 = P[_P_RATE_B + 1] * (l2 * i2_2 * i_2 - lm4 * x2_2 * x2) * id_2

    i_3 = 1.0 / x3
    i2_3 = i_3 * i_3
    x2_3 = x3 * x3
    x4_3 = x2_3 * x2_3
    d_3 = 1.0 - (2.0 * l2 * i2_3 + lm4 * x4_3 - 3.0) * i_j_b
    id_3 = 1.0 / d_3
    s_3 = P[_P_TWO_MU_B + 2] * (lam * i2_3 - lm5 * x4_3) * id_3
    r_3 = P[_P_RATE_B + 2] * (l2 * i2_3 * i_3 - lm4 * x2_3 * x3) * id_3

    electro = P[_P_ELEC] * u * u * l2 * lam
    acc = (electro - P[_P_ETA_A] * v - spring_a - ((s_1 + s_2) + s_3) + P[_P_TWO_SIGMA]) * i_mass

    d_min = d_a
    if d_1 < d_min:
        d_min = d_1
    if d_2 < d_min:
        d_min = d_2
    if d_3 < d_min:
        d_min = d_3
    return v, acc, r_1, r_2, r_3, d_min


@_jit
def rhs5(lam, v, x1, x2, x3, u, P):
    """dy/dt at y = (lam, v, x1, x2, x3) and voltage u; returns 5 rates and min Gent denominator
    (:func:`rates`, with the reciprocals taken here)."""
    return rates(lam, v, x1, x2, x3, u, P, 1.0 / P[_P_MASS], 1.0 / P[_P_J_A], 1.0 / P[_P_J_B])


@_jit
def broke_down(lam, u, P):
    """True when the breakdown margin |U|·λ²/H / E_B(λ) is >= 1 (:func:`dea_twin.electrical.breakdown_margin`).

    Below P[_P_BD_FLOOR] the field cannot reach E_B (E_B >= the floor for λ >= 1), and
    the power is not taken: the same decision at no cost in normal operation.
    """
    e = abs(u) * (lam * lam) / P[_P_THICK]
    if e >= P[_P_BD_FLOOR] or lam < 1.0:
        return e / (P[_P_BD_COEF] * lam ** P[_P_BD_EXP]) >= 1.0
    return False


@_jit
def pow_each(x, e, out):
    """``out[i] = x[i] ** e[i]`` over 1-D float64 arrays: the C library's pow, which
    :func:`broke_down` takes; :func:`dea_twin.electrical.breakdown_margin` of many rows
    (a bank's electrical topic) calls this rather than numpy's power, whose SIMD loops
    round differently on some CPUs."""
    for i in range(x.shape[0]):
        out[i] = x[i] ** e[i]


@_jit
def refine_subs(est, bad, refine_tol, refine_factor):
    """Sub-steps for a step taken again: the fewest of 2, 4, 8, ... (at most `refine_factor`)
    whose summed local error, est/n⁴ for an error ∝ h⁵, is within `refine_tol`; a full step
    that failed gets `refine_factor`.

    Right after a jump the estimate falls about fivefold per step as the fast mode decays:
    the first steps still take all `refine_factor` sub-steps (they bound the accuracy), the
    last ones before the estimate is back under `refine_tol` take 2 or 4.
    """
    if bad:
        return refine_factor
    n = 2
    while n < refine_factor and est > refine_tol * (n * n * n * n):
        n *= 2
    return n if n < refine_factor else refine_factor


@_jit
def wave_piece(code, WP, TT, nT, tref):
    """Index of the smooth piece of the waveform that contains time `tref` (s)."""
    if code == W_STEP:
        if tref >= WP[1]:
            return 1
        return 0
    if code == W_SQUARE:
        s = WP[2] * tref
        n = math.floor(s)
        frac = s - n
        if frac < WP[3]:
            return 2 * n + 1
        return 2 * n
    if code == W_TRIANGLE:
        s = WP[2] * tref
        n = math.floor(s)
        frac = s - n
        if frac < 0.25:
            return 3 * n
        if frac < 0.75:
            return 3 * n + 1
        return 3 * n + 2
    if code == W_PWL:
        if tref < TT[0]:
            return -1
        if tref >= TT[nT - 1]:
            return nT - 1
        lo = 0
        hi = nT - 1
        while hi - lo > 1:  # invariant: TT[lo] <= tref < TT[hi]
            mid = (lo + hi) // 2
            if TT[mid] <= tref:
                lo = mid
            else:
                hi = mid
        return lo
    return 0


@_jit
def wave_eval(code, WP, TT, TU, nT, piece, t):
    """Voltage (V) of the waveform at time `t` (s) on a given smooth piece."""
    if code == W_CONSTANT:
        return WP[0]
    if code == W_STEP:
        if piece == 1:
            return WP[0]
        return WP[2]
    if code == W_SINE:
        return WP[0] + WP[1] * math.sin(_TWO_PI * WP[2] * t + WP[3])
    if code == W_SQUARE:
        if piece % 2 == 1:
            return WP[0] + WP[1]
        return WP[0] - WP[1]
    if code == W_TRIANGLE:
        n = piece // 3
        r = piece - 3 * n
        s = WP[2] * t - n
        if r == 0:
            return WP[0] + WP[1] * (4.0 * s)
        if r == 1:
            return WP[0] + WP[1] * (2.0 - 4.0 * s)
        return WP[0] + WP[1] * (4.0 * s - 4.0)
    if code == W_CHIRP:
        # f(t) rises linearly from f0 (t = 0) to f1 (t = t1)
        k = (WP[3] - WP[2]) / WP[4]
        return WP[0] + WP[1] * math.sin(_TWO_PI * (WP[2] * t + 0.5 * k * t * t))
    if code == W_PWL:
        if piece < 0:
            return TU[0]
        if piece >= nT - 1:
            return TU[nT - 1]
        t0 = TT[piece]
        return TU[piece] + (TU[piece + 1] - TU[piece]) * ((t - t0) / (TT[piece + 1] - t0))
    return 0.0


# rates inlined into the unrolled kernel (numba's IR inliner: the same operations)
_rhs = rates if _numba is None else _jit_inline(rates.py_func)


@_jit
def _stage_time(c, j, nsub, tk, t1, ts0, h):
    """Time of a stage with node `c` in sub-step `j` of `nsub` (the rule of :func:`run`)."""
    if c == 1.0:
        if j == nsub - 1:
            return t1
        return tk + (j + 1) * h
    if c == 0.0:
        return ts0
    return ts0 + c * h


@_jit
def _run7(state, k0, n, dt, P, A, B, C, E, code, WP, TT, TU, nT, u_steps,
          stride, out_y, out_u, mon, err_steps, refine_factor, refine_tol):
    """:func:`run` for a 7-stage FSAL tableau, unrolled on scalars.

    The same operations on the same operands in the same order as :func:`_run_generic`
    (sums from 0.0, every coefficient of the tableau, zeros included, taken from the
    arrays), so the same bits; one sum is not taken again: the 5th-order solution is the
    last stage's state (FSAL: the weights B are that stage's row of A, then a 0); the stages live in local scalars instead of the scratch
    arrays (left untouched), the coefficients are read once per call, and the monitors
    are kept in locals (written through to `mon` as they change, as the loop does).

    A sine is evaluated here from its slots, read once (and 2π·f, a product the loop
    takes again at every evaluation, once: the same value); other waveforms call
    :func:`wave_eval`. Not inlining wave_eval matters: numba's inliner takes a
    reference on each array argument, an atomic increment and decrement per stage.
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
    e0 = E[0]
    e1 = E[1]
    e2 = E[2]
    e3 = E[3]
    e4 = E[4]
    e5 = E[5]
    e6 = E[6]
    c1 = C[1]
    c2 = C[2]
    c3 = C[3]
    c4 = C[4]
    c5 = C[5]
    c6 = C[6]
    # the reciprocals rates() takes, once per call (the same values at every stage)
    im = 1.0 / P[_P_MASS]
    ija = 1.0 / P[_P_J_A]
    ijb = 1.0 / P[_P_J_B]
    y0 = state[0]
    y1 = state[1]
    y2 = state[2]
    y3 = state[3]
    y4 = state[4]
    # f = dy/dt at y (FSAL), stage 1 of the next step
    f0 = state[5]
    f1 = state[6]
    f2 = state[7]
    f3 = state[8]
    f4 = state[9]
    uf = state[10]
    mon0 = mon[0]
    mon1 = mon[1]
    n_out = 0
    status = OK
    done = 0
    store_err = len(err_steps) >= n
    # stride < 0: record the step before each multiple of -stride too (pairs)
    pair = stride < 0
    if pair:
        stride = -stride
    # the sine's slots, read once (the operands of wave_eval's sine, with its invariant
    # product _TWO_PI * f taken once: the same value every time)
    ws0 = 0.0
    ws1 = 0.0
    ws2 = 0.0
    ws3 = 0.0
    if code == W_SINE:
        ws0 = WP[0]
        ws1 = WP[1]
        ws2 = _TWO_PI * WP[2]
        ws3 = WP[3]
    t_memo = math.nan
    p_memo = -1
    u_memo = 0.0
    for i in range(n):
        k = k0 + i
        tk = k * dt
        t1 = (k + 1) * dt
        piece = 0
        if code < 0:
            u1 = u_steps[i]
        else:
            if code != W_SINE:  # a sine is one smooth piece: wave_piece gives 0
                piece = wave_piece(code, WP, TT, nT, tk + 0.5 * dt)
            if tk == t_memo and piece == p_memo:
                u1 = u_memo
            else:
                if code == W_SINE:
                    u1 = ws0 + ws1 * math.sin(ws2 * tk + ws3)
                else:
                    u1 = wave_eval(code, WP, TT, TU, nT, piece, tk)
                t_memo = tk
                p_memo = piece
                u_memo = u1
        if not (u1 == uf):
            g0, g1, g2, g3, g4, dmin = _rhs(y0, y1, y2, y3, y4, u1, P, im, ija, ijb)
            if not (dmin > 0.0):
                status = GENT_LOCK
                break
            f0 = g0
            f1 = g1
            f2 = g2
            f3 = g3
            f4 = g4
            uf = u1
        nsub = 1
        while True:
            h = dt / nsub
            z0 = y0
            z1 = y1
            z2 = y2
            z3 = y3
            z4 = y4
            k00 = f0
            k01 = f1
            k02 = f2
            k03 = f3
            k04 = f4
            us = u1
            est = 0.0
            bad = False
            for j in range(nsub):
                ts0 = tk + j * h
                # stage 2
                if code >= 0:
                    ts = _stage_time(c1, j, nsub, tk, t1, ts0, h)
                    if ts == t_memo and piece == p_memo:
                        us = u_memo
                    else:
                        if code == W_SINE:
                            us = ws0 + ws1 * math.sin(ws2 * ts + ws3)
                        else:
                            us = wave_eval(code, WP, TT, TU, nT, piece, ts)
                        t_memo = ts
                        p_memo = piece
                        u_memo = us
                k10, k11, k12, k13, k14, dmin = _rhs(
                    z0 + h * (0.0 + a10 * k00),
                    z1 + h * (0.0 + a10 * k01),
                    z2 + h * (0.0 + a10 * k02),
                    z3 + h * (0.0 + a10 * k03),
                    z4 + h * (0.0 + a10 * k04),
                    us, P, im, ija, ijb)
                if not (dmin > 0.0):
                    bad = True
                    status = GENT_LOCK
                    break
                if dmin < mon1:
                    mon1 = dmin
                    mon[1] = dmin
                # stage 3
                if code >= 0:
                    ts = _stage_time(c2, j, nsub, tk, t1, ts0, h)
                    if ts == t_memo and piece == p_memo:
                        us = u_memo
                    else:
                        if code == W_SINE:
                            us = ws0 + ws1 * math.sin(ws2 * ts + ws3)
                        else:
                            us = wave_eval(code, WP, TT, TU, nT, piece, ts)
                        t_memo = ts
                        p_memo = piece
                        u_memo = us
                k20, k21, k22, k23, k24, dmin = _rhs(
                    z0 + h * (0.0 + a20 * k00 + a21 * k10),
                    z1 + h * (0.0 + a20 * k01 + a21 * k11),
                    z2 + h * (0.0 + a20 * k02 + a21 * k12),
                    z3 + h * (0.0 + a20 * k03 + a21 * k13),
                    z4 + h * (0.0 + a20 * k04 + a21 * k14),
                    us, P, im, ija, ijb)
                if not (dmin > 0.0):
                    bad = True
                    status = GENT_LOCK
                    break
                if dmin < mon1:
                    mon1 = dmin
                    mon[1] = dmin
                # stage 4
                if code >= 0:
                    ts = _stage_time(c3, j, nsub, tk, t1, ts0, h)
                    if ts == t_memo and piece == p_memo:
                        us = u_memo
                    else:
                        if code == W_SINE:
                            us = ws0 + ws1 * math.sin(ws2 * ts + ws3)
                        else:
                            us = wave_eval(code, WP, TT, TU, nT, piece, ts)
                        t_memo = ts
                        p_memo = piece
                        u_memo = us
                k30, k31, k32, k33, k34, dmin = _rhs(
                    z0 + h * (0.0 + a30 * k00 + a31 * k10 + a32 * k20),
                    z1 + h * (0.0 + a30 * k01 + a31 * k11 + a32 * k21),
                    z2 + h * (0.0 + a30 * k02 + a31 * k12 + a32 * k22),
                    z3 + h * (0.0 + a30 * k03 + a31 * k13 + a32 * k23),
                    z4 + h * (0.0 + a30 * k04 + a31 * k14 + a32 * k24),
                    us, P, im, ija, ijb)
                if not (dmin > 0.0):
                    bad = True
                    status = GENT_LOCK
                    break
                if dmin < mon1:
                    mon1 = dmin
                    mon[1] = dmin
                # stage 5
                if code >= 0:
                    ts = _stage_time(c4, j, nsub, tk, t1, ts0, h)
                    if ts == t_memo and piece == p_memo:
                        us = u_memo
                    else:
                        if code == W_SINE:
                            us = ws0 + ws1 * math.sin(ws2 * ts + ws3)
                        else:
                            us = wave_eval(code, WP, TT, TU, nT, piece, ts)
                        t_memo = ts
                        p_memo = piece
                        u_memo = us
                k40, k41, k42, k43, k44, dmin = _rhs(
                    z0 + h * (0.0 + a40 * k00 + a41 * k10 + a42 * k20 + a43 * k30),
                    z1 + h * (0.0 + a40 * k01 + a41 * k11 + a42 * k21 + a43 * k31),
                    z2 + h * (0.0 + a40 * k02 + a41 * k12 + a42 * k22 + a43 * k32),
                    z3 + h * (0.0 + a40 * k03 + a41 * k13 + a42 * k23 + a43 * k33),
                    z4 + h * (0.0 + a40 * k04 + a41 * k14 + a42 * k24 + a43 * k34),
                    us, P, im, ija, ijb)
                if not (dmin > 0.0):
                    bad = True
                    status = GENT_LOCK
                    break
                if dmin < mon1:
                    mon1 = dmin
                    mon[1] = dmin
                # stage 6
                if code >= 0:
                    ts = _stage_time(c5, j, nsub, tk, t1, ts0, h)
                    if ts == t_memo and piece == p_memo:
                        us = u_memo
                    else:
                        if code == W_SINE:
                            us = ws0 + ws1 * math.sin(ws2 * ts + ws3)
                        else:
                            us = wave_eval(code, WP, TT, TU, nT, piece, ts)
                        t_memo = ts
                        p_memo = piece
                        u_memo = us
                k50, k51, k52, k53, k54, dmin = _rhs(
                    z0 + h * (0.0 + a50 * k00 + a51 * k10 + a52 * k20 + a53 * k30 + a54 * k40),
                    z1 + h * (0.0 + a50 * k01 + a51 * k11 + a52 * k21 + a53 * k31 + a54 * k41),
                    z2 + h * (0.0 + a50 * k02 + a51 * k12 + a52 * k22 + a53 * k32 + a54 * k42),
                    z3 + h * (0.0 + a50 * k03 + a51 * k13 + a52 * k23 + a53 * k33 + a54 * k43),
                    z4 + h * (0.0 + a50 * k04 + a51 * k14 + a52 * k24 + a53 * k34 + a54 * k44),
                    us, P, im, ija, ijb)
                if not (dmin > 0.0):
                    bad = True
                    status = GENT_LOCK
                    break
                if dmin < mon1:
                    mon1 = dmin
                    mon[1] = dmin
                # stage 7
                if code >= 0:
                    ts = _stage_time(c6, j, nsub, tk, t1, ts0, h)
                    if ts == t_memo and piece == p_memo:
                        us = u_memo
                    else:
                        if code == W_SINE:
                            us = ws0 + ws1 * math.sin(ws2 * ts + ws3)
                        else:
                            us = wave_eval(code, WP, TT, TU, nT, piece, ts)
                        t_memo = ts
                        p_memo = piece
                        u_memo = us
                # FSAL: the last stage is taken at the 5th-order solution (its row of A is
                # the weights B and the last weight is 0, so the solution's sum is this
                # stage's sum plus 0·k6: the same value), so that solution is this state
                n0 = z0 + h * (0.0 + a60 * k00 + a61 * k10 + a62 * k20 + a63 * k30 + a64 * k40 + a65 * k50)
                n1 = z1 + h * (0.0 + a60 * k01 + a61 * k11 + a62 * k21 + a63 * k31 + a64 * k41 + a65 * k51)
                n2 = z2 + h * (0.0 + a60 * k02 + a61 * k12 + a62 * k22 + a63 * k32 + a64 * k42 + a65 * k52)
                n3 = z3 + h * (0.0 + a60 * k03 + a61 * k13 + a62 * k23 + a63 * k33 + a64 * k43 + a65 * k53)
                n4 = z4 + h * (0.0 + a60 * k04 + a61 * k14 + a62 * k24 + a63 * k34 + a64 * k44 + a65 * k54)
                k60, k61, k62, k63, k64, dmin = _rhs(n0, n1, n2, n3, n4, us, P, im, ija, ijb)
                if not (dmin > 0.0):
                    bad = True
                    status = GENT_LOCK
                    break
                if dmin < mon1:
                    mon1 = dmin
                    mon[1] = dmin
                # embedded error estimate
                q0 = h * (0.0 + e0 * k00 + e1 * k10 + e2 * k20 + e3 * k30 + e4 * k40 + e5 * k50 + e6 * k60)
                q1 = h * (0.0 + e0 * k01 + e1 * k11 + e2 * k21 + e3 * k31 + e4 * k41 + e5 * k51 + e6 * k61)
                q2 = h * (0.0 + e0 * k02 + e1 * k12 + e2 * k22 + e3 * k32 + e4 * k42 + e5 * k52 + e6 * k62)
                q3 = h * (0.0 + e0 * k03 + e1 * k13 + e2 * k23 + e3 * k33 + e4 * k43 + e5 * k53 + e6 * k63)
                q4 = h * (0.0 + e0 * k04 + e1 * k14 + e2 * k24 + e3 * k34 + e4 * k44 + e5 * k54 + e6 * k64)
                total = n0 + n1 + n2 + n3 + n4 + q0 + q1 + q2 + q3 + q4
                if not (total - total == 0.0):
                    bad = True
                    status = NON_FINITE
                    break
                if not (n0 > 0.0 and n2 > 0.0 and n3 > 0.0 and n4 > 0.0):
                    bad = True
                    status = NON_PHYSICAL
                    break
                est = max(est, abs(q0) / max(1.0, abs(n0)))
                est = max(est, abs(q1) / max(1.0, abs(n1)))
                est = max(est, abs(q2) / max(1.0, abs(n2)))
                est = max(est, abs(q3) / max(1.0, abs(n3)))
                est = max(est, abs(q4) / max(1.0, abs(n4)))
                z0 = n0
                z1 = n1
                z2 = n2
                z3 = n3
                z4 = n4
                # the last stage was evaluated at the new state (FSAL): the next stage 1
                k00 = k60
                k01 = k61
                k02 = k62
                k03 = k63
                k04 = k64
            if nsub == 1 and refine_factor > 1 and (bad or est > refine_tol):
                # take the step again in sub-steps, from the same start and stage 1
                nsub = refine_subs(est, bad, refine_tol, refine_factor)
                status = OK
            else:
                break
        if not bad and broke_down(z0, us, P):
            # the end state's field reached the breakdown field: the step is the failure
            bad = True
            status = DIELECTRIC_BREAKDOWN
        if bad:
            # the step is not taken: keep f = dy/dt at the unchanged start
            break
        if est > mon0:
            mon0 = est
            mon[0] = est
        if store_err:
            err_steps[i] = est
        y0 = z0
        y1 = z1
        y2 = z2
        y3 = z3
        y4 = z4
        f0 = k00
        f1 = k01
        f2 = k02
        f3 = k03
        f4 = k04
        uf = us
        done += 1
        if stride > 0 and ((k + 1) % stride == 0 or (pair and (k + 2) % stride == 0)):
            o = n_out * 5
            out_y[o] = y0
            out_y[o + 1] = y1
            out_y[o + 2] = y2
            out_y[o + 3] = y3
            out_y[o + 4] = y4
            if code < 0:
                out_u[n_out] = u1
            else:
                p2 = wave_piece(code, WP, TT, nT, t1 + 0.5 * dt)
                out_u[n_out] = wave_eval(code, WP, TT, TU, nT, p2, t1)
            n_out += 1
    state[0] = y0
    state[1] = y1
    state[2] = y2
    state[3] = y3
    state[4] = y4
    state[5] = f0
    state[6] = f1
    state[7] = f2
    state[8] = f3
    state[9] = f4
    state[10] = uf
    return done, status, n_out

@_jit
def run(state, k0, n, dt, P, A, B, C, E, NS, code, WP, TT, TU, nT, u_steps,
        stride, out_y, out_u, mon, err_steps, refine_factor, refine_tol, K, Y):
    """Advance `n` fixed steps from step index `k0`, in place.

    Parameters
    ----------
    state : array, shape (11,)
        [y (5), f (5) = dy/dt at y from the last step (FSAL), u_f = the voltage
        `f` was computed with (NaN: unknown, recompute)]. Updated on return.
    k0, n : int
        First step index (t = k0·dt) and number of steps.
    dt : float
        Step (s).
    P : array
        Packed parameters.
    A, B, C, E : arrays
        Tableau, flattened: A[s*NS + r], solution weights B, nodes C, error weights E.
    NS : int
        Number of stages (last one FSAL).
    code, WP, TT, TU, nT : waveform
        ``code = -1`` holds ``u_steps[i]`` constant over step i; otherwise the
        waveform is evaluated at the stage times on the piece of the step midpoint.
    stride : int
        Record the state after every step whose end index is a multiple of `stride`
        (0: never) into ``out_y[j*5 + c]`` and the voltage into ``out_u[j]``; a negative
        `stride` records the step before each multiple of ``-stride`` as well (pairs).
    mon : array, shape (2,)
        Monitors, updated: [max local error estimate, min Gent denominator].
    err_steps : array
        Per-step local error estimates when its length is at least `n`.
    refine_factor, refine_tol : int, float
        A step whose embedded error estimate exceeds `refine_tol` is taken again in
        equal sub-steps, at most `refine_factor` (1: never; :func:`refine_subs` says how
        many). This happens right after a jump of the input, where the fast Kelvin–Voigt
        mode is excited and a full step resolves it poorly; the outputs stay on the grid
        t = k·dt.
    K, Y : scratch of length NS*5 and 15 (used by the generic loop only).

    A 7-stage tableau (Dormand–Prince) goes to :func:`_run7`, the same loop unrolled on
    local scalars, with the same operations in the same order: the same bits, in about
    half the time. Other stage counts run the generic loop below.

    Returns
    -------
    n_done, status, n_samples : int
    """
    if NS == 7:
        return _run7(state, k0, n, dt, P, A, B, C, E, code, WP, TT, TU, nT, u_steps,
                     stride, out_y, out_u, mon, err_steps, refine_factor, refine_tol)
    return _run_generic(state, k0, n, dt, P, A, B, C, E, NS, code, WP, TT, TU, nT, u_steps,
                        stride, out_y, out_u, mon, err_steps, refine_factor, refine_tol, K, Y)


#: Slots of the float64 workspace of :func:`run_ws` before the arrays; the int64 one holds
#: [NS, refine_factor, then the offsets and lengths of P, A, B, C, E, K, Y].
WS_STATE = 0      # 11: the state of run()
WS_MON = 11       # 2: the monitors
WS_DT = 13        # the step (s)
WS_TOL = 14       # refine_tol
WS_ARRAYS = 15    # P, A, B, C, E, K, Y from here


@_jit
def run_ws(ws, iw, k0, n, code, nT, stride, u_steps, WP, TT, TU, out_y, out_u, err):
    """:func:`run` with the state, monitors, parameters, tableau and scratch in one workspace.

    ``ws`` (float64) holds the slots WS_* and then the arrays at the offsets ``iw`` gives
    (int64: [NS, refine_factor, oP, nP, oA, oB, oC, oE, oK, oY]); the arrays are views of
    it, so this is :func:`run` on the same arrays. It exists for the call: numba's
    dispatcher checks the type of every argument, and fourteen cost much less than 25
    (:class:`~dea_twin.integrate.FixedStepDP5` calls it once per batch).
    """
    NS = iw[0]
    P, A, B, C, E = _ws_tableau(ws, iw, NS)
    oK = iw[8]
    oY = iw[9]
    return run(ws[WS_STATE:WS_STATE + 11], k0, n, ws[WS_DT], P, A, B, C, E, NS, code,
               WP, TT, TU, nT, u_steps, stride, out_y, out_u, ws[WS_MON:WS_MON + 2], err,
               iw[1], ws[WS_TOL], ws[oK:oK + NS * 5], ws[oY:oY + 15])


@_jit
def _ws_tableau(ws, iw, NS):
    """The parameters and the tableau of `NS` stages in a :func:`run_ws` workspace: the
    views P, A, B, C, E."""
    oP = iw[2]
    oA = iw[4]
    oB = iw[5]
    oC = iw[6]
    oE = iw[7]
    return (ws[oP:oP + iw[3]], ws[oA:oA + NS * NS], ws[oB:oB + NS], ws[oC:oC + NS],
            ws[oE:oE + NS])


@_jit
def _all_finite(u_steps, n):
    """Whether the first `n` held voltages are finite (the held calls' check)."""
    for i in range(n):
        x = u_steps[i]
        if not (x - x == 0.0):
            return False
    return True


@_jit
def run_held_ws(ws, iw, k0, n, u_steps):
    """:func:`run_ws` in held mode recording nothing (no samples, no error record): the
    call a node makes once per batch, with five arguments.

    Refuses a voltage that is not finite before any step: returns (0, NOT_FINITE_INPUT, 0).
    """
    if not _all_finite(u_steps, n):
        return 0, NOT_FINITE_INPUT, 0
    none = ws[0:0]
    # literal constants on purpose: numba compiles run_ws and run for them with the
    # waveform and recording branches pruned, a node's whole path for a tableau other than
    # Dormand–Prince's (run_held_ws7); a process that also records compiles the general one
    return run_ws(ws, iw, k0, n, W_HELD, 1, 0, u_steps, ws[0:1], ws[0:1], ws[0:1], none, none,
                  none)


@_jit
def run_held_ws7(ws, iw, k0, n, u_steps):
    """:func:`run_held_ws` for a 7-stage tableau (``iw[0] == 7``), calling :func:`_run7`
    with the arguments :func:`run` would pass it: numba then compiles the unrolled loop
    alone, not also the generic one that this call never takes (6 s instead of 12 s
    cold for the node's path here)."""
    if not _all_finite(u_steps, n):
        return 0, NOT_FINITE_INPUT, 0
    none = ws[0:0]
    P, A, B, C, E = _ws_tableau(ws, iw, 7)
    return _run7(ws[WS_STATE:WS_STATE + 11], k0, n, ws[WS_DT], P, A, B, C, E, W_HELD,
                 ws[0:1], ws[0:1], ws[0:1], 1, u_steps, 0, none, none,
                 ws[WS_MON:WS_MON + 2], none, iw[1], ws[WS_TOL])


@_jit
def _run_generic(state, k0, n, dt, P, A, B, C, E, NS, code, WP, TT, TU, nT, u_steps,
                 stride, out_y, out_u, mon, err_steps, refine_factor, refine_tol, K, Y):
    """:func:`run` for any number of stages, on the scratch arrays `K` and `Y` (same arguments)."""
    im = 1.0 / P[_P_MASS]
    ija = 1.0 / P[_P_J_A]
    ijb = 1.0 / P[_P_J_B]
    y0 = state[0]
    y1 = state[1]
    y2 = state[2]
    y3 = state[3]
    y4 = state[4]
    uf = state[10]
    K[0] = state[5]
    K[1] = state[6]
    K[2] = state[7]
    K[3] = state[8]
    K[4] = state[9]
    n_out = 0
    status = OK
    done = 0
    store_err = len(err_steps) >= n
    pair = stride < 0
    if pair:
        stride = -stride
    last = NS - 1
    # memo of the last waveform evaluation: stages with equal times share it, and the
    # end of one step is the start of the next
    t_memo = math.nan
    p_memo = -1
    u_memo = 0.0
    for i in range(n):
        k = k0 + i
        tk = k * dt
        t1 = (k + 1) * dt
        piece = 0
        if code < 0:
            u1 = u_steps[i]
        else:
            piece = wave_piece(code, WP, TT, nT, tk + 0.5 * dt)
            if tk == t_memo and piece == p_memo:
                u1 = u_memo
            else:
                u1 = wave_eval(code, WP, TT, TU, nT, piece, tk)
                t_memo = tk
                p_memo = piece
                u_memo = u1
        if not (u1 == uf):
            # FSAL would carry the derivative of the old voltage: re-evaluate stage 1.
            f0, f1, f2, f3, f4, dmin = rates(y0, y1, y2, y3, y4, u1, P, im, ija, ijb)
            if not (dmin > 0.0):
                status = GENT_LOCK
                break
            K[0] = f0
            K[1] = f1
            K[2] = f2
            K[3] = f3
            K[4] = f4
            uf = u1
        # keep stage 1 of this step, in case the step is taken again in sub-steps
        for c5 in range(5):
            Y[10 + c5] = K[c5]
        nsub = 1
        while True:
            h = dt / nsub
            z0 = y0
            z1 = y1
            z2 = y2
            z3 = y3
            z4 = y4
            us = u1
            est = 0.0
            bad = False
            for j in range(nsub):
                ts0 = tk + j * h
                for s in range(1, NS):
                    for c5 in range(5):
                        acc = 0.0
                        for r in range(s):
                            acc += A[s * NS + r] * K[r * 5 + c5]
                        Y[c5] = acc
                    if code >= 0:
                        c = C[s]
                        if c == 1.0:
                            ts = t1 if j == nsub - 1 else tk + (j + 1) * h
                        elif c == 0.0:
                            ts = ts0
                        else:
                            ts = ts0 + c * h
                        if ts == t_memo and piece == p_memo:
                            us = u_memo
                        else:
                            us = wave_eval(code, WP, TT, TU, nT, piece, ts)
                            t_memo = ts
                            p_memo = piece
                            u_memo = us
                    g0, g1, g2, g3, g4, dmin = rates(z0 + h * Y[0], z1 + h * Y[1], z2 + h * Y[2],
                                                     z3 + h * Y[3], z4 + h * Y[4], us, P,
                                                     im, ija, ijb)
                    if not (dmin > 0.0):
                        bad = True
                        status = GENT_LOCK
                        break
                    if dmin < mon[1]:
                        mon[1] = dmin
                    b = s * 5
                    K[b] = g0
                    K[b + 1] = g1
                    K[b + 2] = g2
                    K[b + 3] = g3
                    K[b + 4] = g4
                if bad:
                    break
                # 5th-order solution and embedded error estimate
                for c5 in range(5):
                    acc = 0.0
                    err = 0.0
                    for r in range(NS):
                        acc += B[r] * K[r * 5 + c5]
                        err += E[r] * K[r * 5 + c5]
                    Y[c5] = acc
                    Y[5 + c5] = h * err
                n0 = z0 + h * Y[0]
                n1 = z1 + h * Y[1]
                n2 = z2 + h * Y[2]
                n3 = z3 + h * Y[3]
                n4 = z4 + h * Y[4]
                e0 = Y[5]
                e1 = Y[6]
                e2 = Y[7]
                e3 = Y[8]
                e4 = Y[9]
                total = n0 + n1 + n2 + n3 + n4 + e0 + e1 + e2 + e3 + e4
                if not (total - total == 0.0):
                    bad = True
                    status = NON_FINITE
                    break
                if not (n0 > 0.0 and n2 > 0.0 and n3 > 0.0 and n4 > 0.0):
                    bad = True
                    status = NON_PHYSICAL
                    break
                est = max(est, abs(e0) / max(1.0, abs(n0)))
                est = max(est, abs(e1) / max(1.0, abs(n1)))
                est = max(est, abs(e2) / max(1.0, abs(n2)))
                est = max(est, abs(e3) / max(1.0, abs(n3)))
                est = max(est, abs(e4) / max(1.0, abs(n4)))
                z0 = n0
                z1 = n1
                z2 = n2
                z3 = n3
                z4 = n4
                # the last stage was evaluated at the new state (FSAL): the next stage 1
                b = last * 5
                K[0] = K[b]
                K[1] = K[b + 1]
                K[2] = K[b + 2]
                K[3] = K[b + 3]
                K[4] = K[b + 4]
            if nsub == 1 and refine_factor > 1 and (bad or est > refine_tol):
                # take the step again in sub-steps, from the same start and stage 1
                nsub = refine_subs(est, bad, refine_tol, refine_factor)
                status = OK
            else:
                break
            for c5 in range(5):
                K[c5] = Y[10 + c5]
        if not bad and broke_down(z0, us, P):
            # the end state's field reached the breakdown field: the step is the failure
            bad = True
            status = DIELECTRIC_BREAKDOWN
        if bad:
            # the step is not taken: keep f = dy/dt at the unchanged start
            for c5 in range(5):
                K[c5] = Y[10 + c5]
            break
        if est > mon[0]:
            mon[0] = est
        if store_err:
            err_steps[i] = est
        y0 = z0
        y1 = z1
        y2 = z2
        y3 = z3
        y4 = z4
        uf = us
        done += 1
        if stride > 0 and ((k + 1) % stride == 0 or (pair and (k + 2) % stride == 0)):
            o = n_out * 5
            out_y[o] = y0
            out_y[o + 1] = y1
            out_y[o + 2] = y2
            out_y[o + 3] = y3
            out_y[o + 4] = y4
            if code < 0:
                out_u[n_out] = u1
            else:
                p2 = wave_piece(code, WP, TT, nT, t1 + 0.5 * dt)
                out_u[n_out] = wave_eval(code, WP, TT, TU, nT, p2, t1)
            n_out += 1
    state[0] = y0
    state[1] = y1
    state[2] = y2
    state[3] = y3
    state[4] = y4
    state[5] = K[0]
    state[6] = K[1]
    state[7] = K[2]
    state[8] = K[3]
    state[9] = K[4]
    state[10] = uf
    return done, status, n_out


@_jit_inline
def amp_step(u_prev, u_cmd, cap, d_slew, q_max):
    """The amplifier over one step: (U_k, 0 free | 1 slew-limited | 2 current-limited).

    The operations of :func:`dea_twin.electrical._amp`: Δ = min(S·dt, I_max·dt / C),
    U_k = U_{k−1} ± Δ where the command lies beyond, else the command itself.
    """
    d_cur = q_max / cap
    d = d_slew if d_slew <= d_cur else d_cur
    why = 1 if d_slew <= d_cur else 2
    diff = u_cmd - u_prev
    if diff > d:
        return u_prev + d, why
    if diff < -d:
        return u_prev - d, why
    return u_cmd, 0


@_jit
def run_amp(state, k0, n, dt, P, A, B, C, E, NS, u_cmd, amp, cnt, stride, out_y, out_u, u_out,
            mon, err_steps, refine_factor, refine_tol, K, Y, ub, yb, ob, eb):
    """:func:`run` in held mode behind an amplifier: `u_cmd[i]` is the command of step i.

    Step by step, the voltage the membrane gets is :func:`amp_step` of the previous
    applied voltage ``amp[2]`` (updated), the command and the capacitance at the
    step's start, with ``amp[0]`` = S·dt (V) and ``amp[1]`` = I_max·dt (C) (``inf``:
    unlimited); the step is then :func:`run` with that voltage held. ``u_out[i]`` gets
    the applied voltage of step i (also of a failed step), ``cnt[0]``/``cnt[1]`` count
    the steps taken slew-/current-limited. ``ub``, ``ob`` (1), ``yb`` (5) and ``eb``
    (1) are scratch. Samples and the return value as :func:`run`'s.
    """
    n_out = 0
    done = 0
    status = OK
    store_err = len(err_steps) >= n
    for i in range(n):
        lam = state[0]
        l2 = lam * lam
        u, why = amp_step(amp[2], u_cmd[i], P[_P_CAP] * (l2 * l2), amp[0], amp[1])
        u_out[i] = u
        ub[0] = u
        # int64, not literal, arguments: this is then the general run() that run_ws compiles
        # for recorded batches (shared within a process), not a third specialisation of it
        # for these constants (16 s more to compile cold, and slower: 0.7 against 0.55 µs a step)
        d1, status, m = run(state, k0 + i, np.int64(1), dt, P, A, B, C, E, NS, np.int64(W_HELD),
                            ub, ub, ub, np.int64(1), ub, np.int64(stride), yb, ob, mon, eb,
                            np.int64(refine_factor), refine_tol, K, Y)
        if status != OK:
            break
        amp[2] = u
        if why == 1:
            cnt[0] += 1
        elif why == 2:
            cnt[1] += 1
        if store_err:
            err_steps[i] = eb[0]
        if m > 0:
            o = n_out * 5
            out_y[o] = yb[0]
            out_y[o + 1] = yb[1]
            out_y[o + 2] = yb[2]
            out_y[o + 3] = yb[3]
            out_y[o + 4] = yb[4]
            out_u[n_out] = ob[0]
            n_out += 1
        done += 1
    return done, status, n_out


@_jit
def wave_commands(code, WP, TT, TU, nT, k0, n, dt, out):
    """``out[i]`` = the waveform at the start of step k0 + i (on the piece of its midpoint).

    The value the loop holds for that step's first stage: the command an amplifier sees.
    """
    for i in range(n):
        tk = (k0 + i) * dt
        piece = wave_piece(code, WP, TT, nT, tk + 0.5 * dt)
        out[i] = wave_eval(code, WP, TT, TU, nT, piece, tk)
