"""Compiled linear algebra of the observer: augmented Jacobian, covariance step, update.

Plain scalar loops over small dense matrices (n = 5 + number of tracked
parameters, at most 9), compiled by numba when the twin's kernel is (same
switch, ``DEA_TWIN_DISABLE_NUMBA=1`` turns both off). No BLAS call: the loops
fix the order of every operation, so the result is the same bit for bit on
every call with the same inputs.

Covariance over an interval of ``N`` steps of ``h`` with a constant system
matrix ``A`` and a diagonal continuous process-noise density ``q``:

* one step by Van Loan's method: ``expm([[-A, Q], [0, A^T]] h)`` gives
  ``Phi_h = E22^T`` and ``Q_h = Phi_h E12``. The exponential is a Taylor
  series with scaling and squaring on the block upper-triangular matrix
  (only its blocks are multiplied). The step ``h`` is the integrator's, within
  the explicit stability bound, so |mu h| <= 3.3 for every eigenvalue mu and
  the ``exp(+A h)`` block stays small: no cancellation in ``Q_h`` (over a long
  interval the ``-A`` block would grow like exp(1.5e4 T) on the fast
  Kelvin–Voigt mode);
* ``N`` steps by binary powering of the pair (Phi, Q):
  ``(Phi_2, Q_2) o (Phi_1, Q_1) = (Phi_2 Phi_1, Phi_2 Q_1 Phi_2^T + Q_2)``.
"""
import math
import os

_PURE = os.environ.get("DEA_TWIN_DISABLE_NUMBA", "") == "1"
try:
    if _PURE:
        raise ImportError
    import numba as _numba
except ImportError:  # pragma: no cover
    _numba = None

import numpy as np

NUMBA = _numba is not None


def _jit(fn):
    if _numba is None:
        return fn
    return _numba.njit(cache=True, fastmath=False, nogil=True)(fn)


# packed parameter slots of dea_twin.model, literal for numba's cached compilation;
# tests/test_physics_copies.py holds them to dea_twin.model
_P_MASS = 0
_P_ETA_A = 1
_P_ELEC = 2
_P_TWO_MU_A = 3
_P_J_A = 4
_P_TWO_MU_B = 5
_P_J_B = 8
_P_RATE_B = 10

# parameter codes of the augmented state (dea_twin.observer.filter.PARAM_NAMES order)
PAR_MU_ALPHA = 0
PAR_ETA_BETA = 1
PAR_ETA_ALPHA = 2
PAR_ELECTROSTATIC = 3


@_jit
def matmul(A, B, out):
    n = A.shape[0]
    m = B.shape[1]
    p = A.shape[1]
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(p):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc


@_jit
def matmul_bt(A, B, out):
    """out = A @ B.T"""
    n = A.shape[0]
    m = B.shape[0]
    p = A.shape[1]
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(p):
                acc += A[i, k] * B[j, k]
            out[i, j] = acc


@_jit
def symmetrize(P):
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v


@_jit
def aug_jacobian(y, u, P, codes, theta, out):
    """Jacobian of the augmented right-hand side [f(y; theta), 0], shape (5+p, 5+p).

    `P` is the packed parameter vector already scaled by `theta` (what the mean
    propagation uses); `codes[j]` says which parameter scale `theta[j]` is.
    The columns of the scales: mu_alpha_scale enters the alpha spring force
    linearly, eta_beta_scale divides every flow-rule rate, eta_alpha_scale
    multiplies the Kelvin–Voigt dashpot force, electrostatic_scale the
    electrostatic stress. The dead load stays that of the nominal parameters.
    """
    n = out.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
    lam = y[0]
    v = y[1]
    m = P[_P_MASS]
    out[0, 1] = 1.0
    Ja = P[_P_J_A]
    l2 = lam * lam
    lm4 = 1.0 / (l2 * l2)
    lm5 = lm4 / lam
    lm6 = lm5 / lam
    d_a = 1.0 - (2.0 * l2 + lm4 - 3.0) / Ja
    dd_a = -(4.0 * lam - 4.0 * lm5) / Ja
    num_a = lam - lm5
    dg_a = P[_P_TWO_MU_A] * ((1.0 + 5.0 * lm6) * d_a - num_a * dd_a) / (d_a * d_a)
    dacc = 3.0 * P[_P_ELEC] * u * u * l2 - dg_a
    Jb = P[_P_J_B]
    rates = np.zeros(3)
    for i in range(3):
        x = y[2 + i]
        x2 = x * x
        ix2 = 1.0 / x2
        ix3 = ix2 / x
        ix4 = ix2 * ix2
        x3 = x2 * x
        x4 = x2 * x2
        d = 1.0 - (2.0 * l2 * ix2 + lm4 * x4 - 3.0) / Jb
        dd_dl = -(4.0 * lam * ix2 - 4.0 * lm5 * x4) / Jb
        dd_dx = -(-4.0 * l2 * ix3 + 4.0 * lm4 * x3) / Jb
        n_s = lam * ix2 - lm5 * x4
        dn_s_dl = ix2 + 5.0 * lm6 * x4
        dn_s_dx = -2.0 * lam * ix3 - 4.0 * lm5 * x3
        two_mu = P[_P_TWO_MU_B + i]
        dd2 = d * d
        ds_dl = two_mu * (dn_s_dl * d - n_s * dd_dl) / dd2
        ds_dx = two_mu * (dn_s_dx * d - n_s * dd_dx) / dd2
        dacc -= ds_dl
        out[1, 2 + i] = -ds_dx / m
        n_r = l2 * ix3 - lm4 * x3
        dn_r_dl = 2.0 * lam * ix3 + 4.0 * lm5 * x3
        dn_r_dx = -3.0 * l2 * ix4 - 3.0 * lm4 * x2
        c = P[_P_RATE_B + i]
        out[2 + i, 0] = c * (dn_r_dl * d - n_r * dd_dl) / dd2
        out[2 + i, 2 + i] = c * (dn_r_dx * d - n_r * dd_dx) / dd2
        rates[i] = c * n_r / d
    out[1, 0] = dacc / m
    out[1, 1] = -P[_P_ETA_A] / m
    for j in range(codes.shape[0]):
        col = 5 + j
        code = codes[j]
        th = theta[j]
        if code == PAR_MU_ALPHA:
            # the spring term is P[2mu_a] * g(lam) with P already scaled by th
            out[1, col] = -(P[_P_TWO_MU_A] / th) * (num_a / d_a) / m
        elif code == PAR_ETA_BETA:
            for i in range(3):
                out[2 + i, col] = -rates[i] / th
        elif code == PAR_ETA_ALPHA:
            out[1, col] = -(P[_P_ETA_A] / th) * v / m
        elif code == PAR_ELECTROSTATIC:
            out[1, col] = (P[_P_ELEC] / th) * u * u * l2 * lam / m


@_jit
def _bmul(F, G, H, E11, E12, E22, O11, O12, O22, T):
    """Blocks of [[F, G], [0, H]] @ [[E11, E12], [0, E22]] into O11, O12, O22."""
    n = F.shape[0]
    matmul(F, E11, O11)
    matmul(F, E12, O12)
    matmul(G, E22, T)
    for i in range(n):
        for j in range(n):
            O12[i, j] += T[i, j]
    matmul(H, E22, O22)


@_jit
def van_loan_step(A, q, h, Phi, Qd):
    """One step: ``Phi = expm(A h)``, ``Qd = int_0^h expm(A s) diag(q) expm(A s)^T ds``.

    Returns the number of squarings used.
    """
    n = A.shape[0]
    F = np.empty((n, n))
    G = np.zeros((n, n))
    H = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            F[i, j] = -A[i, j] * h
            H[i, j] = A[j, i] * h
        G[i, i] = q[i] * h
    nrm = 0.0
    for i in range(n):
        s1 = 0.0
        s2 = 0.0
        for j in range(n):
            s1 += abs(F[i, j]) + abs(G[i, j])
            s2 += abs(H[i, j])
        if s1 > nrm:
            nrm = s1
        if s2 > nrm:
            nrm = s2
    s = 0
    if nrm > 0.5:
        s = int(math.ceil(math.log2(nrm / 0.5)))
    scale = 1.0 / (2.0 ** s)
    for i in range(n):
        for j in range(n):
            F[i, j] *= scale
            G[i, j] *= scale
            H[i, j] *= scale
    E11 = np.zeros((n, n))
    E12 = np.zeros((n, n))
    E22 = np.zeros((n, n))
    for i in range(n):
        E11[i, i] = 1.0
        E22[i, i] = 1.0
    O11 = np.empty((n, n))
    O12 = np.empty((n, n))
    O22 = np.empty((n, n))
    T = np.empty((n, n))
    # Horner: E <- I + X E / k, k = order .. 1  (||X|| <= 0.5: error < 0.5**15/15! ~ 2e-17)
    for kk in range(14, 0, -1):
        _bmul(F, G, H, E11, E12, E22, O11, O12, O22, T)
        inv = 1.0 / kk
        for i in range(n):
            for j in range(n):
                E11[i, j] = O11[i, j] * inv
                E12[i, j] = O12[i, j] * inv
                E22[i, j] = O22[i, j] * inv
            E11[i, i] += 1.0
            E22[i, i] += 1.0
    for _ in range(s):
        # E <- E E
        matmul(E11, E11, O11)
        matmul(E11, E12, O12)
        matmul(E12, E22, T)
        for i in range(n):
            for j in range(n):
                O12[i, j] += T[i, j]
        matmul(E22, E22, O22)
        for i in range(n):
            for j in range(n):
                E11[i, j] = O11[i, j]
                E12[i, j] = O12[i, j]
                E22[i, j] = O22[i, j]
    for i in range(n):
        for j in range(n):
            Phi[i, j] = E22[j, i]
    # Qd = Phi @ E12
    matmul(Phi, E12, Qd)
    symmetrize(Qd)
    return s


@_jit
def _compose(Pa, Qa, Pb, Qb, Po, Qo, T):
    """(Po, Qo) = (Pb, Qb) o (Pa, Qa): first a, then b."""
    n = Pa.shape[0]
    matmul(Pb, Pa, Po)
    matmul(Pb, Qa, T)
    matmul_bt(T, Pb, Qo)
    for i in range(n):
        for j in range(n):
            Qo[i, j] += Qb[i, j]
    symmetrize(Qo)


@_jit
def propagate_cov(A, q, h, nsteps, C):
    """Covariance ``C`` (in place) over `nsteps` steps of `h` with constant `A` and noise `q`."""
    n = A.shape[0]
    Pb = np.empty((n, n))
    Qb = np.empty((n, n))
    van_loan_step(A, q, h, Pb, Qb)
    Pr = np.zeros((n, n))
    Qr = np.zeros((n, n))
    for i in range(n):
        Pr[i, i] = 1.0
    Po = np.empty((n, n))
    Qo = np.empty((n, n))
    T = np.empty((n, n))
    N = nsteps
    first = True
    while N > 0:
        if N & 1:
            if first:
                for i in range(n):
                    for j in range(n):
                        Pr[i, j] = Pb[i, j]
                        Qr[i, j] = Qb[i, j]
                first = False
            else:
                _compose(Pr, Qr, Pb, Qb, Po, Qo, T)
                for i in range(n):
                    for j in range(n):
                        Pr[i, j] = Po[i, j]
                        Qr[i, j] = Qo[i, j]
        N >>= 1
        if N > 0:
            _compose(Pb, Qb, Pb, Qb, Po, Qo, T)
            for i in range(n):
                for j in range(n):
                    Pb[i, j] = Po[i, j]
                    Qb[i, j] = Qo[i, j]
    # C <- Pr C Pr^T + Qr
    matmul(Pr, C, T)
    matmul_bt(T, Pr, Po)
    for i in range(n):
        for j in range(n):
            C[i, j] = Po[i, j] + Qr[i, j]
    symmetrize(C)


@_jit
def joseph_update(x, C, z, r):
    """Scalar measurement of x[0] with variance `r`: x, C updated in place (Joseph form).

    Returns (innovation, its predicted variance S).
    """
    n = x.shape[0]
    nu = z - x[0]
    S = C[0, 0] + r
    K = np.empty(n)
    for i in range(n):
        K[i] = C[i, 0] / S
    for i in range(n):
        x[i] += K[i] * nu
    # Joseph form, as products so that each term stays positive semi-definite:
    # C <- D C D^T + r K K^T,  D = I - K e0^T
    D = np.zeros((n, n))
    for i in range(n):
        D[i, i] = 1.0
        D[i, 0] -= K[i]
    T = np.empty((n, n))
    O = np.empty((n, n))
    matmul(D, C, T)
    matmul_bt(T, D, O)
    for i in range(n):
        for j in range(n):
            C[i, j] = O[i, j] + r * K[i] * K[j]
    symmetrize(C)
    return nu, S


@_jit
def is_spd(C):
    """True when the symmetric `C` has a Cholesky factor with positive pivots."""
    n = C.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = C[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0):
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = C[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return True
