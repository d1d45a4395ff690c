"""The model inversion's scalar loops, compiled with numba like the kernel (pure, ROS-free).

Both evaluate the twin's own right-hand side, :func:`dea_twin.kernel.rhs5`, so the
inversion solves exactly the equations the twin integrates:

* the flow rules (eq. (2)) are rates ``r_i(λ, ξ_i)``, the entries 2..4 of rhs5; along a
  known λ*(t) they are three independent scalar ODEs, integrated here with the classical
  4th-order Runge–Kutta method (stages at t, t + h/2, t + h);
* the force balance (eq. (1)) is affine in U²: rhs5's acceleration at U = 0 is
  a0 = (−η_α/H·λ' − springs + 2σ)/m, and the voltage adds e·ε/H²·U²·λ³/m, so
  U² = m (λ*'' − a0) / (e·ε/H² λ*³).
"""
from __future__ import annotations

from ..kernel import _jit, rhs5
from ..model import P_ELEC, P_MASS

__all__ = ["xi_rk4_step", "u2_required", "xi_along", "u2_along"]

_PE = P_ELEC
_PM = P_MASS


@_jit
def xi_rk4_step(l0, lh, l1, x1, x2, x3, h, P):
    """ξ after one RK4 step of length `h` along λ* = l0 (t), lh (t + h/2), l1 (t + h)."""
    a = rhs5(l0, 0.0, x1, x2, x3, 0.0, P)
    b = rhs5(lh, 0.0, x1 + 0.5 * h * a[2], x2 + 0.5 * h * a[3], x3 + 0.5 * h * a[4], 0.0, P)
    c = rhs5(lh, 0.0, x1 + 0.5 * h * b[2], x2 + 0.5 * h * b[3], x3 + 0.5 * h * b[4], 0.0, P)
    d = rhs5(l1, 0.0, x1 + h * c[2], x2 + h * c[3], x3 + h * c[4], 0.0, P)
    w = h / 6.0
    return (x1 + w * (a[2] + 2.0 * b[2] + 2.0 * c[2] + d[2]),
            x2 + w * (a[3] + 2.0 * b[3] + 2.0 * c[3] + d[3]),
            x3 + w * (a[4] + 2.0 * b[4] + 2.0 * c[4] + d[4]))


@_jit
def u2_required(lam, dlam, ddlam, x1, x2, x3, P):
    """U² (V²) that eq. (1) needs for (λ, λ', λ'') with branches at ξ; and the min Gent denominator."""
    r = rhs5(lam, dlam, x1, x2, x3, 0.0, P)
    return P[_PM] * (ddlam - r[1]) / (P[_PE] * lam * lam * lam), r[5]


@_jit
def xi_along(lam_half, x1, x2, x3, h, P, out):
    """ξ at the grid points t_j = j·h, j = 0..n, along λ* sampled every h/2 (2n + 1 values).

    ``out`` (shape (n + 1) * 3, flat) receives ξ_1, ξ_2, ξ_3 of each grid point.
    """
    n = (len(lam_half) - 1) // 2
    out[0] = x1
    out[1] = x2
    out[2] = x3
    for j in range(n):
        x1, x2, x3 = xi_rk4_step(lam_half[2 * j], lam_half[2 * j + 1], lam_half[2 * j + 2],
                                 x1, x2, x3, h, P)
        out[3 * (j + 1)] = x1
        out[3 * (j + 1) + 1] = x2
        out[3 * (j + 1) + 2] = x3


@_jit
def u2_along(lam, dlam, ddlam, xi, P, out_u2, out_dmin):
    """:func:`u2_required` at every grid point (``xi`` flat, 3 per point, as from :func:`xi_along`)."""
    for j in range(len(lam)):
        u2, dmin = u2_required(lam[j], dlam[j], ddlam[j], xi[3 * j], xi[3 * j + 1], xi[3 * j + 2], P)
        out_u2[j] = u2
        out_dmin[j] = dmin
