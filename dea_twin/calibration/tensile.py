"""The KV-GM material law in quasi-static uniaxial tension: a virtual tensile test.

The membrane twin uses the law in equi-biaxial kinematics (the project's model
specification, eqs. (1) and (2)). The same law, written for any principal
stretches (:func:`principal_response`), is specialised here to a film pulled in
one direction with both lateral faces free: stretch λ, lateral stretches λ^-1/2,
and in each Maxwell branch a viscous stretch ξ_i (lateral ξ_i^-1/2). The
derivation is in ``msgs_doc/calibration.md``; the result, per unit reference
area (nominal stress, Pa)::

    s(t) = μ_α (λ − λ⁻²) / D_α                                  equilibrium Gent spring
         + Σ_i μ_βi (λ ξ_i⁻² − λ⁻² ξ_i) / D_βi                  Maxwell springs
         + η_α λ̇ m(λ) / (4 H λ²)                                Kelvin–Voigt dashpot

    dξ_i/dt = (4 H μ_βi / η_βi) (λ² ξ_i⁻¹ − ξ_i² λ⁻¹) / (m(ξ_i) D_βi)

    D_α = 1 − (λ² + 2/λ − 3)/J_α,   D_βi = 1 − (r² + 2/r − 3)/J_β,  r = λ/ξ_i

with m(x) = x^k the dashpot's stretch factor (k = 1/2 for the ``film`` law,
k = −1 for the ``isotropic`` one; both reduce exactly to eq. (2) in equi-biaxial
kinematics, see :data:`LAWS`). Linearised at λ = ξ = 1 the branch relaxes with
τ_i = η_βi/(12 H μ_βi), the *small-strain* relaxation time; the twin's
``tau_beta_s`` (the time at λ = ξ = λ0 of the membrane) is λ0² τ_i.

The stretch history λ(t) is prescribed: piecewise linear through the samples
of a data file (or a :func:`parse_history` spec). The three ξ_i are integrated
by fixed-step Dormand–Prince in a compiled loop; each sample interval is cut
into equal sub-steps from the local stiffness of the branches, so the outputs
land on the samples. Pure physics: no ROS, no I/O.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ..model import N_BRANCHES, Params
from ..tableau import DORMAND_PRINCE

__all__ = ["LAWS", "DEFAULT_LAW", "TensileResult", "TensileError", "pack_uniaxial",
           "small_strain_tau_s", "twin_tau_s", "equilibrium_stress", "relaxation_modulus",
           "simulate_tensile", "reference_tensile", "principal_response",
           "parse_history", "HISTORY_KINDS"]

#: Dashpot laws: the exponent k of the stretch factor m(x) = x^k in uniaxial tension.
#: ``film``: viscosity η/(12 h) with h the film thickness in the dashpot's own
#: deformation, m = H/h = 1/λ_3 (uniaxially λ^(1/2)). ``isotropic``: m = middle
#: principal value of the dashpot's right Cauchy–Green tensor (uniaxially λ^-1).
LAWS = {"film": 0.5, "isotropic": -1.0}
#: The law used where none is named: ``isotropic``, which predicted held-out cycles of a real
#: VHB 4910 data set better than ``film`` (see msgs_doc/calibration.md, "Which law").
DEFAULT_LAW = "isotropic"

# packed slots of the uniaxial parameter array
_Q_MU_A, _Q_J_A, _Q_MU_B, _Q_J_B, _Q_RATE_B, _Q_KV, _Q_K = 0, 1, 2, 5, 6, 9, 10
_Q_SIZE = 11

# status codes of the kernel
OK, GENT_LOCK, NON_FINITE = 0, 1, 2
_STATUS = {GENT_LOCK: "a Gent denominator reached 0 (the stretch passes the locking stretch)",
           NON_FINITE: "the viscous stretches became non-finite or non-positive"}


class TensileError(ValueError):
    """A virtual tensile test cannot be run (bad history, lock, bad parameters)."""


def _numba():
    if os.environ.get("DEA_TWIN_DISABLE_NUMBA", "") == "1":
        return None
    try:
        import numba
    except ImportError:  # pragma: no cover
        return None
    return numba


_nb = _numba()


def _jit(fn):
    if _nb is None:
        return fn
    return _nb.njit(cache=True, fastmath=False, nogil=True)(fn)


@_jit
def _state_rates(lam, x1, x2, x3, Q, out):
    """dξ_i/dt into out[0:3]; returns the smallest Maxwell Gent denominator."""
    Jb = Q[_Q_J_B]
    k = Q[_Q_K]
    dmin = 1.0
    for i in range(3):
        if i == 0:
            x = x1
        elif i == 1:
            x = x2
        else:
            x = x3
        r = lam / x
        d = 1.0 - (r * r + 2.0 / r - 3.0) / Jb
        if d < dmin:
            dmin = d
        out[i] = Q[_Q_RATE_B + i] * (lam * lam / x - x * x / lam) / (_mfac(x, k) * d)
    return dmin


@_jit
def _stress(lam, ldot, x1, x2, x3, Q):
    """Nominal stress (Pa) and the smallest Gent denominator at one instant."""
    l2 = lam * lam
    il2 = 1.0 / l2
    d_a = 1.0 - (l2 + 2.0 / lam - 3.0) / Q[_Q_J_A]
    s = Q[_Q_MU_A] * (lam - il2) / d_a
    dmin = d_a
    Jb = Q[_Q_J_B]
    for i in range(3):
        if i == 0:
            x = x1
        elif i == 1:
            x = x2
        else:
            x = x3
        r = lam / x
        d = 1.0 - (r * r + 2.0 / r - 3.0) / Jb
        if d < dmin:
            dmin = d
        s += Q[_Q_MU_B + i] * (lam / (x * x) - il2 * x) / d
    s += Q[_Q_KV] * _mfac(lam, Q[_Q_K]) * il2 * ldot
    return s, dmin


@_jit
def _mfac(x, k):
    """The dashpot's stretch factor m = x^k (exact sqrt and reciprocal for the two laws)."""
    if k == 0.5:
        return math.sqrt(x)
    if k == -1.0:
        return 1.0 / x
    return math.pow(x, k)


@_jit
def _local_rate(lam, x, i, Q):
    """|∂ξ̇_i/∂ξ_i| at (λ, ξ_i): the stiffness that limits the explicit sub-step."""
    k = Q[_Q_K]
    Jb = Q[_Q_J_B]
    r = lam / x
    d = 1.0 - (r * r + 2.0 / r - 3.0) / Jb
    if not (d > 0.0):
        return math.inf
    m = _mfac(x, k)
    g = lam * lam / x - x * x / lam
    dg = -lam * lam / (x * x) - 2.0 * x / lam
    dm_m = k / x
    dd = (2.0 * r - 2.0 / (r * r)) * lam / (Jb * x * x)
    return abs(Q[_Q_RATE_B + i] * (dg - g * (dm_m + dd / d)) / (m * d))


@_jit
def _run(t, lam, ldot, Q, accuracy, nsub_arr, adapt, A, B, C, NS, out_s, out_x, K, Z):
    """Integrate ξ over the samples; returns (status, samples done).

    With `adapt`, interval j is cut into ``nsub_arr[j]`` = ceil(Δt·rate/accuracy)
    sub-steps, rate = the largest |∂ξ̇_i/∂ξ_i| at the interval's two end stretches
    and the current ξ, and the counts are written to `nsub_arr`; otherwise the
    counts are read from it (so a finite-difference Jacobian sees one grid).
    """
    n = t.shape[0]
    x1 = lam[0]
    x2 = lam[0]
    x3 = lam[0]
    for j in range(n):
        if j > 0:
            dt = t[j] - t[j - 1]
            slope = (lam[j] - lam[j - 1]) / dt
            if adapt:
                rate = 0.0
                for i in range(3):
                    if i == 0:
                        x = x1
                    elif i == 1:
                        x = x2
                    else:
                        x = x3
                    ra = _local_rate(lam[j - 1], x, i, Q)
                    rb = _local_rate(lam[j], x, i, Q)
                    if ra > rate:
                        rate = ra
                    if rb > rate:
                        rate = rb
                if not (rate < 1e300):
                    return GENT_LOCK, j
                nsub = int(math.ceil(dt * rate / accuracy - 1e-9))
                if nsub < 1:
                    nsub = 1
                nsub_arr[j] = nsub
            else:
                nsub = nsub_arr[j]
            h = dt / nsub
            for m in range(nsub):
                ts0 = m * h
                for s in range(NS):
                    y1 = x1
                    y2 = x2
                    y3 = x3
                    if s == NS - 1:
                        # the FSAL stage's state is the new 5th-order solution
                        for r in range(s):
                            y1 += h * B[r] * K[r * 3]
                            y2 += h * B[r] * K[r * 3 + 1]
                            y3 += h * B[r] * K[r * 3 + 2]
                        Z[0] = y1
                        Z[1] = y2
                        Z[2] = y3
                        break
                    for r in range(s):
                        a = A[s * NS + r]
                        if a != 0.0:
                            y1 += h * a * K[r * 3]
                            y2 += h * a * K[r * 3 + 1]
                            y3 += h * a * K[r * 3 + 2]
                    lt = lam[j - 1] + slope * (ts0 + C[s] * h)
                    dmin = _state_rates(lt, y1, y2, y3, Q, Z)
                    if not (dmin > 0.0):
                        return GENT_LOCK, j
                    K[s * 3] = Z[0]
                    K[s * 3 + 1] = Z[1]
                    K[s * 3 + 2] = Z[2]
                x1 = Z[0]
                x2 = Z[1]
                x3 = Z[2]
                tot = x1 + x2 + x3
                if not (tot - tot == 0.0) or not (x1 > 0.0 and x2 > 0.0 and x3 > 0.0):
                    return NON_FINITE, j
        s_j, dmin = _stress(lam[j], ldot[j], x1, x2, x3, Q)
        if not (dmin > 0.0):
            return GENT_LOCK, j
        out_s[j] = s_j
        out_x[j * 3] = x1
        out_x[j * 3 + 1] = x2
        out_x[j * 3 + 2] = x3
    return OK, n


_TAB = DORMAND_PRINCE.arrays()          # (A flat, b, c, e)
_A = np.ascontiguousarray(_TAB[0])
_B = np.ascontiguousarray(_TAB[1])
_C = np.ascontiguousarray(_TAB[2])
_NS = DORMAND_PRINCE.n_stages


# --- parameters ---------------------------------------------------------------------------
def small_strain_tau_s(p: Params) -> tuple[float, float, float]:
    """Small-strain relaxation times τ_i = η_βi/(12 H μ_βi) of the law (s)."""
    H = p.thickness_m
    return tuple(eta / (12.0 * H * mu) for eta, mu in zip(p.eta_beta_Ns_m, p.mu_beta_Pa))


def twin_tau_s(tau_small_s, lambda0: float) -> tuple[float, ...]:
    """The twin's ``tau_beta_s`` (relaxation at λ = ξ = λ0 of the membrane) for small-strain τ_i."""
    return tuple(float(t) * lambda0 * lambda0 for t in tau_small_s)


def _law_k(law: str) -> float:
    if law not in LAWS:
        raise TensileError(f"unknown dashpot law {law!r}; use one of {', '.join(LAWS)}")
    return LAWS[law]


def pack_uniaxial(p: Params, law: str = DEFAULT_LAW) -> np.ndarray:
    """The flat float64 array read by the uniaxial kernel (from a twin :class:`Params`)."""
    H = p.thickness_m
    Q = np.empty(_Q_SIZE)
    Q[_Q_MU_A] = p.mu_alpha_Pa
    Q[_Q_J_A] = p.J_alpha
    Q[_Q_J_B] = p.J_beta
    for i in range(N_BRANCHES):
        Q[_Q_MU_B + i] = p.mu_beta_Pa[i]
        Q[_Q_RATE_B + i] = 4.0 * H * p.mu_beta_Pa[i] / p.eta_beta_Ns_m[i]   # = 1/(3 τ_i)
    Q[_Q_KV] = p.eta_alpha_Ns_m / (4.0 * H)
    Q[_Q_K] = _law_k(law)
    return Q


def equilibrium_stress(p: Params, stretch) -> np.ndarray:
    """Fully relaxed nominal stress μ_α(λ − λ⁻²)/D_α (Pa) at the given stretch(es)."""
    lam = np.asarray(stretch, dtype=np.float64)
    d = 1.0 - (lam ** 2 + 2.0 / lam - 3.0) / p.J_alpha
    return p.mu_alpha_Pa * (lam - lam ** -2) / d


def relaxation_modulus(p: Params, t_s) -> np.ndarray:
    """Small-strain Young's relaxation modulus E(t) = 3μ_α + Σ 3μ_βi exp(−t/τ_i) (Pa)."""
    t = np.asarray(t_s, dtype=np.float64)
    out = 3.0 * p.mu_alpha_Pa + 0.0 * t
    for mu, tau in zip(p.mu_beta_Pa, small_strain_tau_s(p)):
        out = out + 3.0 * mu * np.exp(-t / tau)
    return out


@dataclass
class TensileResult:
    """A virtual tensile test.

    Attributes
    ----------
    t_s, stretch : ndarray, shape (n,)
        The prescribed history.
    stress_Pa : ndarray, shape (n,)
        Nominal stress (force over undeformed cross-section).
    xi : ndarray, shape (n, 3)
        Viscous stretches of the Maxwell branches.
    n_substeps : int
        Dormand–Prince steps taken.
    nsub : ndarray of int, shape (n,)
        Sub-steps of each sample interval (entry j: from sample j − 1 to j).
    """

    t_s: np.ndarray
    stretch: np.ndarray
    stress_Pa: np.ndarray
    xi: np.ndarray
    n_substeps: int
    nsub: np.ndarray | None = None


def _rates_at_samples(t: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """λ̇ at the samples: centred differences inside, one-sided at the ends."""
    n = t.size
    if n < 2:
        return np.zeros(n)
    out = np.empty(n)
    out[0] = (lam[1] - lam[0]) / (t[1] - t[0])
    out[-1] = (lam[-1] - lam[-2]) / (t[-1] - t[-2])
    if n > 2:
        out[1:-1] = (lam[2:] - lam[:-2]) / (t[2:] - t[:-2])
    return out


def check_history(t_s, stretch) -> tuple[np.ndarray, np.ndarray]:
    """Validated float64 copies of a stretch history (strictly increasing time, λ > 0)."""
    t = np.ascontiguousarray(t_s, dtype=np.float64)
    lam = np.ascontiguousarray(stretch, dtype=np.float64)
    if t.ndim != 1 or t.shape != lam.shape:
        raise TensileError(f"`t_s` and `stretch` must be 1-D of one length, got shapes "
                           f"{t.shape} and {lam.shape}")
    if t.size < 2:
        raise TensileError(f"a stretch history needs at least 2 samples, got {t.size}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(lam))):
        raise TensileError("`t_s` and `stretch` must be finite")
    if np.any(np.diff(t) <= 0):
        i = int(np.nonzero(np.diff(t) <= 0)[0][0])
        raise TensileError(f"time must increase strictly: sample {i + 1} at t = {t[i + 1]!r} s "
                           f"follows t = {t[i]!r} s")
    if np.any(lam <= 0):
        raise TensileError("stretches must be positive")
    return t, lam


def simulate_tensile(params: Params, t_s, stretch, *, law: str = DEFAULT_LAW,
                     accuracy: float = 0.5, Q: np.ndarray | None = None,
                     nsub: np.ndarray | None = None) -> TensileResult:
    """Nominal stress of a film driven through the stretch history (t_s, stretch).

    Parameters
    ----------
    params : Params
        The material (μ_α, J_α, μ_βi, J_β, η_βi, η_α and H for the dashpots; the
        membrane's geometry and electrostatics play no part).
    t_s, stretch : array_like, shape (n,)
        Prescribed history, piecewise linear between samples; the branches start
        relaxed at the first sample (ξ_i = λ(t_0)).
    law : {"film", "isotropic"}
        Dashpot law (see :data:`LAWS`).
    accuracy : float
        Sub-step h times the local stiffness |∂ξ̇/∂ξ| (Dormand–Prince is stable to
        about 3.3 on the negative real axis). At 0.5 a loading–unloading cycle to λ = 3
        on the Wang et al. material agrees with a solve_ivp solution at rtol 1e-10 to
        about 0.01 Pa; use 0.1 for 1e-5 Pa.
    Q : ndarray, optional
        A packed array from :func:`pack_uniaxial` (skips packing in loops).
    nsub : ndarray of int, optional
        Sub-steps per sample interval, from an earlier result's ``nsub`` (the same grid
        for nearby parameters); chosen from the local stiffness when omitted.

    Raises
    ------
    TensileError
        For a bad history, or a stretch that reaches a Gent lock.
    """
    if Q is None:
        Q = pack_uniaxial(params, law)
    return simulate_history(prepare_history(t_s, stretch), Q, accuracy, nsub)


def prepare_history(t_s, stretch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, λ, λ̇ at the samples) of a stretch history, checked (:func:`check_history`): what
    :func:`simulate_history` takes, prepared once for the many runs of a fit."""
    t, lam = check_history(t_s, stretch)
    return t, lam, _rates_at_samples(t, lam)


def simulate_history(history: tuple, Q: np.ndarray, accuracy: float = 0.5,
                     nsub: np.ndarray | None = None) -> TensileResult:
    """:func:`simulate_tensile` of a history from :func:`prepare_history` with packed
    parameters `Q` (:func:`pack_uniaxial`): the same result, without checking and
    differentiating the history again."""
    t, lam, ldot = history
    hi = float(lam.max())
    inv = hi * hi + 2.0 / hi - 3.0
    if inv >= Q[_Q_J_A]:
        raise TensileError(f"stretch {hi:.6g} passes the Gent lock of the equilibrium spring "
                           f"(λ² + 2/λ − 3 = {inv:.6g} ≥ J_alpha = {Q[_Q_J_A]:.6g})")
    if not (math.isfinite(accuracy) and 0 < accuracy <= 3.0):
        raise TensileError(f"`accuracy` must lie in (0, 3], got {accuracy!r}")
    return _integrate(t, lam, ldot, Q, accuracy, nsub)


def _integrate(t: np.ndarray, lam: np.ndarray, ldot: np.ndarray, Q: np.ndarray,
               accuracy: float, nsub: np.ndarray | None) -> TensileResult:
    n = t.size
    out_s = np.zeros(n)
    out_x = np.zeros(3 * n)
    adapt = nsub is None
    arr = np.zeros(n, dtype=np.int64) if adapt else np.ascontiguousarray(nsub, dtype=np.int64)
    if arr.shape != (n,):
        raise TensileError(f"`nsub` must have one entry per sample ({n}), got {arr.shape}")
    status, done = _run(t, lam, ldot, Q, float(accuracy), arr, adapt, _A, _B, _C, _NS, out_s,
                        out_x, np.zeros(3 * _NS), np.zeros(3))
    if status != OK:
        raise TensileError(f"virtual tensile test stopped at t = {t[min(done, n - 1)]:.6g} s "
                           f"(stretch {lam[min(done, n - 1)]:.6g}): {_STATUS[status]}")
    return TensileResult(t, lam, out_s, out_x.reshape(n, 3), int(arr[1:].sum()), arr)


def reference_tensile(params: Params, t_s, stretch, *, law: str = DEFAULT_LAW,
                      rtol: float = 1e-10, atol: float = 1e-12, method: str = "Radau"
                      ) -> TensileResult:
    """The same uniaxial equations integrated independently by ``scipy.integrate.solve_ivp``.

    Written out again in numpy (not through the compiled kernel), solved interval by
    interval (λ is linear on each), for tests and the benchmark's baseline.
    """
    from scipy.integrate import solve_ivp
    t, lam = check_history(t_s, stretch)
    k = _law_k(law)
    H = params.thickness_m
    mu_b = np.array(params.mu_beta_Pa)
    c = 4.0 * H * mu_b / np.array(params.eta_beta_Ns_m)
    Jb = params.J_beta

    def f(tt, x, l0, slope, t0):
        lt = l0 + slope * (tt - t0)
        r = lt / x
        d = 1.0 - (r ** 2 + 2.0 / r - 3.0) / Jb
        return c * (lt ** 2 / x - x ** 2 / lt) / (x ** k * d)

    xs = np.empty((t.size, 3))
    xs[0] = lam[0]
    x = xs[0].copy()
    for j in range(1, t.size):
        slope = (lam[j] - lam[j - 1]) / (t[j] - t[j - 1])
        sol = solve_ivp(f, (t[j - 1], t[j]), x, method=method, rtol=rtol, atol=atol,
                        args=(lam[j - 1], slope, t[j - 1]))
        if not sol.success:
            raise TensileError(f"solve_ivp failed on [{t[j - 1]}, {t[j]}] s: {sol.message}")
        x = sol.y[:, -1]
        xs[j] = x
    ldot = _rates_at_samples(t, lam)
    L = lam[:, None]
    r = L / xs
    d_b = 1.0 - (r ** 2 + 2.0 / r - 3.0) / Jb
    s = (equilibrium_stress(params, lam)
         + np.sum(mu_b * (L / xs ** 2 - xs / L ** 2) / d_b, axis=1)
         + params.eta_alpha_Ns_m / (4.0 * H) * lam ** k / lam ** 2 * ldot)
    return TensileResult(t, lam, s, xs, 0)


# --- the law for any principal stretches ---------------------------------------------------
def principal_response(params: Params, stretches, viscous, rates=None, *, law: str = DEFAULT_LAW,
                       free_axis: int = 2) -> dict:
    """The 3-D law at principal stretches, with the normal traction of `free_axis` zero.

    Parameters
    ----------
    stretches : array_like, shape (3,)
        Principal stretches λ_1, λ_2, λ_3 (product 1); axis 3 (index 2) is the film normal.
    viscous : array_like, shape (3, 3)
        Principal viscous stretches of each Maxwell branch (row i: branch i, product 1),
        coaxial with the total stretch.
    rates : array_like, shape (3,), optional
        Stretch rates dλ_k/dt (for the Kelvin–Voigt dashpot; zero by default).
    law : {"film", "isotropic"}
        How the dashpot viscosity depends on its deformation (see :data:`LAWS`).
    free_axis : int
        The principal direction whose nominal stress is zero (fixes the pressure of
        each branch).

    Returns
    -------
    dict
        ``alpha`` (3,), ``kv`` (3,), ``beta`` (3, 3): nominal stresses (force per
        reference area) of each element along each axis; ``xi_rate`` (3, 3): dξ_k/dt
        of each branch from the flow rule D_v = dev(M_e)/(2 η_v).
    """
    _law_k(law)
    lam = np.asarray(stretches, dtype=np.float64)
    xi = np.asarray(viscous, dtype=np.float64).reshape(N_BRANCHES, 3)
    lr = np.zeros(3) if rates is None else np.asarray(rates, dtype=np.float64)
    H = params.thickness_m

    def gent(stretch_e, mu, J):
        """Principal Kirchhoff-like stresses μ λe²/D (before the pressure) and D."""
        d = 1.0 - (np.sum(stretch_e ** 2) - 3.0) / J
        return mu * stretch_e ** 2 / d, d

    def nominal(kirch, total):
        # Cauchy σ_k = kirch_k − p (J = 1), zero on the free axis; nominal P_k = σ_k/λ_k
        sig = kirch - kirch[free_axis]
        return sig / total

    def viscosity_factor(c_eig):
        """m: H/h of the dashpot's deformation (film) or middle eigenvalue (isotropic)."""
        if law == "film":
            return 1.0 / math.sqrt(c_eig[2])
        return float(np.sort(c_eig)[1])

    k_a, d_a = gent(lam, params.mu_alpha_Pa, params.J_alpha)
    out = {"alpha": nominal(k_a, lam), "D_alpha": d_a}
    # Kelvin–Voigt dashpot: σ = 2 η_v D − p I, η_v = η_α m(C)/(12 H), D_k = λ̇_k/λ_k
    eta_v = params.eta_alpha_Ns_m * viscosity_factor(lam ** 2) / (12.0 * H)
    out["kv"] = nominal(2.0 * eta_v * lr / lam, lam)
    beta = np.zeros((N_BRANCHES, 3))
    rate = np.zeros((N_BRANCHES, 3))
    dens = np.zeros(N_BRANCHES)
    for i in range(N_BRANCHES):
        lam_e = lam / xi[i]
        k_b, d_b = gent(lam_e, params.mu_beta_Pa[i], params.J_beta)
        beta[i] = nominal(k_b, lam)
        dens[i] = d_b
        # Mandel stress of the elastic part (coaxial, isotropic): M_k = μ λe_k²/D; flow rule
        # ξ̇_k/ξ_k = dev(M)_k / (2 η_v), η_v = η_βi m(C_v)/(12 H)
        dev = k_b - k_b.mean()
        eta_vb = params.eta_beta_Ns_m[i] * viscosity_factor(xi[i] ** 2) / (12.0 * H)
        rate[i] = xi[i] * dev / (2.0 * eta_vb)
    out["beta"] = beta
    out["D_beta"] = dens
    out["xi_rate"] = rate
    return out


# --- stretch histories ---------------------------------------------------------------------
HISTORY_KINDS = {
    "cycle": (("max", None), ("rate", None), ("cycles", 1.0), ("dt", 0.5), ("start", 1.0)),
    "relax": (("to", None), ("rate", None), ("hold", None), ("dt", 0.25), ("start", 1.0)),
}
_HISTORY_HELP = ("cycle:max=LAMBDA,rate=PER_S[,cycles=N][,dt=S][,start=LAMBDA] or "
                 "relax:to=LAMBDA,rate=PER_S,hold=S[,dt=S][,start=LAMBDA]")


def parse_history(spec: str) -> tuple[np.ndarray, np.ndarray]:
    """A stretch history (t_s, stretch) from a spec string.

    ``cycle``: loading–unloading at a constant stretch rate between `start` and
    `max`, `cycles` times. ``relax``: a ramp at `rate` from `start` to `to`, then held
    for `hold` seconds. Samples every `dt` seconds, plus every corner of the history.

    Raises
    ------
    TensileError
        For an unknown kind or key, a missing key, or a value out of range.
    """
    kind, _, body = (spec or "").strip().partition(":")
    kind = kind.strip().lower()
    if kind not in HISTORY_KINDS:
        raise TensileError(f"unknown history kind {kind!r}; use {_HISTORY_HELP}")
    keys = dict(HISTORY_KINDS[kind])
    vals: dict[str, float] = {}
    for item in filter(None, (s.strip() for s in body.split(","))):
        key, eq, text = item.partition("=")
        key = key.strip().lower()
        if not eq or key not in keys:
            raise TensileError(f"bad item {item!r} in {kind} history; keys: {', '.join(keys)}")
        try:
            vals[key] = float(text)
        except ValueError:
            raise TensileError(f"`{key}` of {kind} history must be a number, got {text!r}") from None
        if not math.isfinite(vals[key]) or vals[key] <= 0:
            raise TensileError(f"`{key}` of {kind} history must be positive, got {text!r}")
    for key, default in keys.items():
        if key not in vals:
            if default is None:
                raise TensileError(f"{kind} history needs `{key}` ({_HISTORY_HELP})")
            vals[key] = default
    start = vals["start"]
    if kind == "cycle":
        top = vals["max"]
        if top <= start:
            raise TensileError(f"`max` = {top:g} must exceed `start` = {start:g}")
        n = int(round(vals["cycles"]))
        if n < 1 or abs(n - vals["cycles"]) > 1e-9:
            raise TensileError(f"`cycles` must be a whole number >= 1, got {vals['cycles']:g}")
        half = (top - start) / vals["rate"]
        corners_t = [j * half for j in range(2 * n + 1)]
        corners_l = [start if j % 2 == 0 else top for j in range(2 * n + 1)]
    else:
        ramp = abs(vals["to"] - start) / vals["rate"]
        corners_t = [0.0, ramp, ramp + vals["hold"]]
        corners_l = [start, vals["to"], vals["to"]]
    t_end = corners_t[-1]
    grid = np.arange(0.0, t_end + 0.5 * vals["dt"], vals["dt"])
    grid = grid[grid < t_end - 1e-9 * max(1.0, t_end)]
    t = np.union1d(np.round(grid, 12), np.array(corners_t))
    lam = np.interp(t, corners_t, corners_l)
    return t, lam
