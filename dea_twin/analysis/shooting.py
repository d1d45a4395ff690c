"""Periodic orbits by shooting, and their Floquet multipliers (generic, ROS-free).

A T-periodic forcing makes the period map Φ: y(0) ↦ y(T) well defined (the model
is autonomous except through U(t)). A periodic orbit is a fixed point of Φ; it
is found by Newton's method on r(y) = Φ(y) − y, whose Jacobian is M − I with M
the monodromy matrix ∂Φ/∂y; M is kept (chord steps, one evaluation each) while the
residual falls at least tenfold per step, and refreshed otherwise. Before Newton,
plain iteration y ← Φ(y) is used while it shrinks the residual at least fivefold per
period (cheaper when every multiplier is small). The monodromy
returned is always re-evaluated at the converged point. The eigenvalues of M are the Floquet multipliers:
the orbit is asymptotically stable when all of them lie inside the unit circle.

M comes from central finite differences of Φ itself: 2n extra evaluations of the
same discrete flow, so M is the derivative of the map actually integrated
(the fixed-step Dormand–Prince map, not the exact flow), with an error of order
h² + ε_mach/h. With the default relative step 1e-5 that is about 1e-10 per entry.
For a linear system the central difference is exact up to rounding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

__all__ = ["FlowError", "PeriodicOrbit", "shoot", "monodromy_fd", "verdict_of",
           "VERDICT_STABLE", "VERDICT_UNSTABLE", "VERDICT_NOT_CONVERGED", "VERDICTS"]

#: All multipliers strictly inside the unit circle, Newton converged.
VERDICT_STABLE = "stable_periodic_orbit"
#: Newton converged to an orbit with some |μ| ≥ 1.
VERDICT_UNSTABLE = "unstable"
#: No periodic orbit within the iteration limit (or the flow failed).
VERDICT_NOT_CONVERGED = "not_converged"
VERDICTS = (VERDICT_STABLE, VERDICT_UNSTABLE, VERDICT_NOT_CONVERGED)


class FlowError(RuntimeError):
    """The period map could not be evaluated (e.g. the integrator stopped at a Gent lock)."""


@dataclass
class PeriodicOrbit:
    """Result of :func:`shoot`.

    Attributes
    ----------
    y0 : ndarray, shape (n,)
        State on the section t = 0 (mod T).
    residual : float
        max_j w_j·|Φ(y0) − y0|_j (weighted infinity norm).
    monodromy : ndarray, shape (n, n)
        ∂Φ/∂y at `y0` (NaN when the flow failed).
    multipliers : ndarray, complex, shape (n,)
        Eigenvalues of `monodromy`, sorted by decreasing modulus.
    converged : bool
    iterations : int
        Newton steps taken.
    flow_evals : int
        Evaluations of Φ (each one period of integration).
    verdict : str
        One of :data:`VERDICTS`.
    message : str
    """

    y0: np.ndarray
    residual: float
    monodromy: np.ndarray
    multipliers: np.ndarray
    converged: bool
    iterations: int
    flow_evals: int
    verdict: str
    message: str = ""
    phi: np.ndarray = field(default=None, repr=False)

    @property
    def max_abs_multiplier(self) -> float:
        return float(np.max(np.abs(self.multipliers))) if self.multipliers.size else math.nan


def verdict_of(converged: bool, multipliers: np.ndarray) -> str:
    """Verdict string from convergence and the multipliers."""
    if not converged or multipliers.size == 0 or not np.all(np.isfinite(multipliers)):
        return VERDICT_NOT_CONVERGED
    return VERDICT_STABLE if float(np.max(np.abs(multipliers))) < 1.0 else VERDICT_UNSTABLE


def _fd_steps(y: np.ndarray, weights: np.ndarray, rel_step: float) -> np.ndarray:
    return rel_step * np.maximum(np.abs(y), 1.0 / weights)


def monodromy_fd(flow: Callable[[np.ndarray], np.ndarray], y: np.ndarray, *,
                 weights: np.ndarray | None = None, rel_step: float = 1e-5) -> np.ndarray:
    """Monodromy ∂Φ/∂y at `y` by central differences (2n evaluations of `flow`).

    The step for component j is ``rel_step · max(|y_j|, 1/w_j)``.
    """
    y = np.asarray(y, dtype=np.float64)
    n = y.size
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    h = _fd_steps(y, w, rel_step)
    M = np.empty((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = h[j]
        M[:, j] = (np.asarray(flow(y + e)) - np.asarray(flow(y - e))) / (2.0 * h[j])
    return M


def _sorted_eigs(M: np.ndarray) -> np.ndarray:
    mu = np.linalg.eigvals(M)
    return mu[np.argsort(-np.abs(mu), kind="stable")]


def shoot(flow: Callable[[np.ndarray], np.ndarray], y_guess, *, phi_guess=None,
          weights=None, tol: float = 1e-9, max_iter: int = 12,
          rel_step: float = 1e-5) -> PeriodicOrbit:
    """Find a fixed point of the period map `flow` by Newton's method.

    Parameters
    ----------
    flow : callable
        Φ(y) → y(T), one period of the forced system; may raise :class:`FlowError`.
    y_guess : array_like, shape (n,)
        Starting point, e.g. the state after a few cycles from rest.
    phi_guess : array_like, optional
        Φ(`y_guess`) when already known (saves one evaluation).
    weights : array_like, shape (n,), optional
        Scales of the residual norm (residual = max_j w_j |r_j|); ones by default.
    tol : float
        Convergence threshold on the weighted residual.
    max_iter : int
        Newton steps at most (each costs 2n + 1 evaluations, plus backtracking).
    rel_step : float
        Relative finite-difference step of :func:`monodromy_fd`.

    Returns
    -------
    PeriodicOrbit
        The monodromy and multipliers are evaluated at the returned `y0`.
    """
    y = np.array(y_guess, dtype=np.float64)
    n = y.size
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    if not (tol > 0 and max_iter >= 0):
        raise ValueError("`tol` must be > 0 and `max_iter` >= 0")
    evals = 0
    nan_result = PeriodicOrbit(y, math.nan, np.full((n, n), math.nan), np.array([], complex),
                               False, 0, evals, VERDICT_NOT_CONVERGED)

    def residual(yv, pv):
        return float(np.max(w * np.abs(pv - yv)))

    try:
        if phi_guess is None:
            phi = np.asarray(flow(y), dtype=np.float64)
            evals += 1
        else:
            phi = np.asarray(phi_guess, dtype=np.float64)
        res = residual(y, phi)
        it = 0
        M = None
        message = ""
        counter = [0]

        def counted(v):
            counter[0] += 1
            return flow(v)

        # Plain iteration y <- Φ(y) costs one evaluation against 2n + 1 for a Newton step:
        # use it while it contracts fast (all multipliers small, e.g. at low frequency).
        for _ in range(50):
            if res <= tol:
                break
            y_new = phi
            try:
                phi_new = np.asarray(counted(y_new), dtype=np.float64)
            except FlowError:
                break
            res_new = residual(y_new, phi_new)
            if res_new > 0.2 * res:
                if res_new < res:
                    y, phi, res = y_new, phi_new, res_new
                break
            y, phi, res = y_new, phi_new, res_new
        fresh = False   # M evaluated at the current y
        while res > tol and it < max_iter:
            if M is None:
                M = monodromy_fd(counted, y, weights=w, rel_step=rel_step)
                fresh = True
            try:
                delta = np.linalg.solve(M - np.eye(n), -(phi - y))
            except np.linalg.LinAlgError:
                message = "M − I is singular (a multiplier equals 1)"
                break
            step = 1.0
            accepted = False
            for _ in range(8):  # backtrack when the full step fails or does not reduce r
                y_new = y + step * delta
                try:
                    phi_new = np.asarray(counted(y_new), dtype=np.float64)
                except FlowError:
                    step *= 0.5
                    continue
                res_new = residual(y_new, phi_new)
                if res_new < res or step < 0.01:
                    accepted = True
                    break
                step *= 0.5
            it += 1
            if not accepted:
                message = "Newton step rejected: the flow failed along the whole step"
                break
            # chord steps keep M while they contract well; else refresh it (full Newton)
            if res_new > 0.1 * res or step < 1.0:
                M = None
            y, phi, res = y_new, phi_new, res_new
            fresh = False
        converged = res <= tol
        if M is None or not fresh:
            M = monodromy_fd(counted, y, weights=w, rel_step=rel_step)
        evals += counter[0]
    except FlowError as exc:
        nan_result.message = f"the flow failed: {exc}"
        nan_result.flow_evals = evals
        return nan_result
    mu = _sorted_eigs(M)
    if not converged and not message:
        message = f"residual {res:.3g} > tol {tol:g} after {it} Newton steps"
    return PeriodicOrbit(y, res, M, mu, converged, it, evals, verdict_of(converged, mu),
                         message, phi)
