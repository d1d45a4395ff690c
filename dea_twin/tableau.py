"""Butcher tableaux as data, with their invariants checked on construction.

The Dormand–Prince 5(4) pair (the method of MATLAB's ``ode45`` and scipy's
``RK45``) is stored as exact fractions. Its last stage is evaluated at the new
5th-order solution (first same as last, FSAL), so a step costs six new
right-hand-side evaluations.

References
----------
J. R. Dormand, P. J. Prince, "A family of embedded Runge-Kutta formulae",
Journal of Computational and Applied Mathematics 6(1), 19-26, 1980.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from fractions import Fraction as Fr

import numpy as np

__all__ = ["ButcherTableau", "DORMAND_PRINCE"]


@dataclass(frozen=True)
class ButcherTableau:
    """An explicit Runge–Kutta pair with an embedded error estimate.

    Parameters
    ----------
    name : str
    order : int
        Order of the propagated solution `b`.
    error_order : int
        Order of the embedded solution `b_hat`.
    c : tuple of Fraction, shape (s,)
        Nodes.
    a : tuple of tuple of Fraction
        Strictly lower-triangular coefficients, row i has i entries.
    b : tuple of Fraction, shape (s,)
        Weights of the propagated solution.
    b_hat : tuple of Fraction, shape (s,)
        Weights of the embedded solution.
    """

    name: str
    order: int
    error_order: int
    c: tuple
    a: tuple
    b: tuple
    b_hat: tuple
    fsal: bool = field(init=False)

    def __post_init__(self) -> None:
        s = len(self.c)
        if len(self.a) != s or any(len(row) != i for i, row in enumerate(self.a)):
            raise ValueError(f"`a` of tableau {self.name!r} must be strictly lower triangular "
                             f"with {s} rows")
        if len(self.b) != s or len(self.b_hat) != s:
            raise ValueError(f"`b` and `b_hat` of tableau {self.name!r} need {s} entries")
        for i, row in enumerate(self.a):
            if sum(row, Fr(0)) != self.c[i]:
                raise ValueError(f"row {i} of `a` in {self.name!r} does not sum to c[{i}]")
        if sum(self.b, Fr(0)) != 1 or sum(self.b_hat, Fr(0)) != 1:
            raise ValueError(f"weights of {self.name!r} must sum to 1")
        fsal = self.c[-1] == 1 and tuple(self.a[-1]) + (Fr(0),) == tuple(self.b)
        object.__setattr__(self, "fsal", fsal)

    @property
    def n_stages(self) -> int:
        return len(self.c)

    @property
    def e(self) -> tuple:
        """Error weights b − b_hat (the estimate is dt·Σ e_i k_i)."""
        return tuple(x - y for x, y in zip(self.b, self.b_hat))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A flattened row-major (s·s,), b, c, e) as float64 arrays for the kernel."""
        s = self.n_stages
        A = np.zeros((s, s))
        for i, row in enumerate(self.a):
            for j, v in enumerate(row):
                A[i, j] = float(v)
        as_f = lambda xs: np.array([float(x) for x in xs])  # noqa: E731
        return A.ravel(), as_f(self.b), as_f(self.c), as_f(self.e)

    def stability_coefficients(self) -> list[Fr]:
        """Exact coefficients γ_j of the stability polynomial R(z) = Σ γ_j z^j.

        For an explicit method, R(z) = 1 + z·bᵀ(I − zA)⁻¹𝟙 = 1 + Σ_j bᵀA^{j−1}𝟙 z^j.
        Computed once per tableau (exact rational arithmetic; every stability bound
        needs them).
        """
        return list(_stability_coefficients(self))

    def stability_radius(self, direction: complex) -> float:
        """Largest r > 0 with |R(r·d)| ≤ 1 on the whole segment (0, r·d], d = direction/|direction|.

        Returns ``inf`` when the ray never leaves the stability region (only for
        purely imaginary-free directions that stay inside, which does not happen
        for explicit methods in the left half-plane beyond a finite radius).
        """
        d = complex(direction)
        if d == 0:
            return float("inf")
        d /= abs(d)
        coeffs = [float(x) for x in self.stability_coefficients()]
        poly = np.polynomial.Polynomial(coeffs)
        # Scan outward, then bisect on the first exit.
        rs = np.linspace(0.0, 20.0, 20001)[1:]
        mags = np.abs(poly(rs * d))
        out = np.nonzero(mags > 1.0 + 1e-13)[0]
        if out.size == 0:
            return float("inf")
        i = int(out[0])
        if i == 0:
            # Leaves at once: directions with Re(d) ≥ 0 near the imaginary axis.
            lo, hi = 0.0, float(rs[0])
        else:
            lo, hi = float(rs[i - 1]), float(rs[i])
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if abs(poly(mid * d)) > 1.0:
                hi = mid
            else:
                lo = mid
        return lo


_c = (Fr(0), Fr(1, 5), Fr(3, 10), Fr(4, 5), Fr(8, 9), Fr(1), Fr(1))
_a = (
    (),
    (Fr(1, 5),),
    (Fr(3, 40), Fr(9, 40)),
    (Fr(44, 45), Fr(-56, 15), Fr(32, 9)),
    (Fr(19372, 6561), Fr(-25360, 2187), Fr(64448, 6561), Fr(-212, 729)),
    (Fr(9017, 3168), Fr(-355, 33), Fr(46732, 5247), Fr(49, 176), Fr(-5103, 18656)),
    (Fr(35, 384), Fr(0), Fr(500, 1113), Fr(125, 192), Fr(-2187, 6784), Fr(11, 84)),
)
_b = (Fr(35, 384), Fr(0), Fr(500, 1113), Fr(125, 192), Fr(-2187, 6784), Fr(11, 84), Fr(0))
_b_hat = (Fr(5179, 57600), Fr(0), Fr(7571, 16695), Fr(393, 640), Fr(-92097, 339200),
          Fr(187, 2100), Fr(1, 40))

#: Dormand–Prince 5(4), FSAL, propagating the 5th-order solution.
DORMAND_PRINCE = ButcherTableau(name="dormand-prince-5(4)", order=5, error_order=4,
                                c=_c, a=_a, b=_b, b_hat=_b_hat)


@functools.lru_cache(maxsize=None)
def _stability_coefficients(tab: ButcherTableau) -> tuple[Fr, ...]:
    s = tab.n_stages
    A = [[Fr(0)] * s for _ in range(s)]
    for i, row in enumerate(tab.a):
        for j, v in enumerate(row):
            A[i][j] = Fr(v)
    vec = [Fr(1)] * s
    coeffs = [Fr(1)]
    for _ in range(s):
        coeffs.append(sum((bi * vi for bi, vi in zip(tab.b, vec)), Fr(0)))
        vec = [sum((A[i][j] * vec[j] for j in range(s)), Fr(0)) for i in range(s)]
    while coeffs and coeffs[-1] == 0:
        coeffs.pop()
    return tuple(coeffs)
