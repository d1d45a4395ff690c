"""Independent reference solutions with ``scipy.integrate.solve_ivp``.

The same :func:`dea_twin.model.rhs` is integrated by an adaptive solver at tight
tolerances (Radau with the analytic Jacobian, or DOP853), and the time span is
split wherever the input jumps or kinks, so the reference is accurate to its
tolerance across edges. Two input descriptions, as for the fixed-step twin:

* a :class:`~dea_twin.signals.Waveform`: on each smooth piece the waveform is
  evaluated exactly as the kernel evaluates it;
* held inputs: one voltage per fixed step of length `dt` from step `k0`,
  constant over the step (what the ROS node applied), split at every change.

DOP853 is the default: on the default preset it is both faster and steadier
than Radau at rtol 1e-10 (Radau's Newton iterations stall there and its step
count grows a hundredfold after the start transient).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.integrate import solve_ivp

from .model import Params, initial_state, jacobian, pack, rhs

__all__ = ["reference_waveform", "reference_held", "DEFAULT_RTOL", "DEFAULT_ATOL"]

DEFAULT_RTOL = 1e-10
DEFAULT_ATOL = 1e-12
_METHODS = ("Radau", "DOP853")


def _check(method: str, rtol: float) -> None:
    if method not in _METHODS:
        raise ValueError(f"`method` must be one of {', '.join(_METHODS)}, got {method!r}")
    if not (0 < rtol <= 1e-10):
        raise ValueError(f"`rtol` must lie in (0, 1e-10] for a reference solution, got {rtol!r}")


def _segments(t0: float, t1: float, cuts: Sequence[float]) -> list[tuple[float, float]]:
    pts = [t0] + [c for c in cuts if t0 < c < t1] + [t1]
    return [(a, b) for a, b in zip(pts[:-1], pts[1:]) if b > a]


#: Longest span (s) of one solve_ivp call; longer smooth segments are cut (for progress only).
_MAX_SPAN_S = 2.0


def _solve_piecewise(P: np.ndarray, y0: np.ndarray, segments, u_of, t_eval: np.ndarray,
                     method: str, rtol: float, atol: float, progress=None) -> np.ndarray:
    """Integrate segment by segment; `u_of(i)` returns U(t) on segment i."""
    if segments:
        cut: list = []
        for i, (a, b) in enumerate(segments):
            n = max(1, int(np.ceil((b - a) / _MAX_SPAN_S)))
            edges = [a + (b - a) * j / n for j in range(n)] + [b]
            cut += [(i, e0, e1) for e0, e1 in zip(edges[:-1], edges[1:])]
    else:
        cut = []
    t_total = segments[-1][1] - segments[0][0] if segments else 0.0
    out = np.full((t_eval.size, 5), np.nan)
    y = np.array(y0, dtype=np.float64)
    # t_eval values at or before the start belong to the start state
    at_start = t_eval <= segments[0][0] if segments else np.ones(t_eval.size, bool)
    out[at_start] = y
    for j, (i, a, b) in enumerate(cut):
        u = u_of(i)
        mask = (t_eval > a) & (t_eval <= b)
        if j == len(cut) - 1:
            # times a few ulps past the end (k·dt rounding) belong to the last segment
            mask = t_eval > a
        te = np.minimum(t_eval[mask], b)
        if te.size and te[-1] != b:
            te_full = np.concatenate([te, [b]])
        else:
            te_full = te if te.size else np.array([b])
        fun = lambda t, yy, u=u: rhs(t, yy, u(t), P)  # noqa: E731
        kw = {}
        if method == "Radau":
            kw["jac"] = lambda t, yy, u=u: jacobian(yy, u(t), P)
        sol = solve_ivp(fun, (a, b), y, method=method, t_eval=te_full, rtol=rtol,
                        atol=atol, **kw)
        if not sol.success:
            raise RuntimeError(f"reference solver failed on [{a}, {b}] s: {sol.message}")
        if te.size:
            out[mask] = sol.y[:, : te.size].T
        y = sol.y[:, -1].copy()
        if progress is not None and t_total > 0:
            progress((b - segments[0][0]) / t_total)
    return out


def reference_waveform(params: Params, waveform, t_eval_s: np.ndarray, *,
                       y0: Sequence[float] | None = None, method: str = "DOP853",
                       rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                       progress=None) -> np.ndarray:
    """Reference states at `t_eval_s` (from t = 0) under a waveform.

    Returns
    -------
    ndarray, shape (len(t_eval_s), 5)
    """
    _check(method, rtol)
    t_eval = np.asarray(t_eval_s, dtype=np.float64)
    t_end = float(t_eval.max()) if t_eval.size else 0.0
    y = initial_state(params) if y0 is None else np.asarray(y0, dtype=np.float64)
    P = pack(params)
    if t_end <= 0.0:
        return np.tile(y, (t_eval.size, 1))
    segs = _segments(0.0, t_end, waveform.breakpoints(0.0, t_end))
    pieces = [waveform.piece(0.5 * (a + b)) for a, b in segs]

    def u_of(i: int):
        piece = pieces[i]
        return lambda t: waveform.value_on_piece(piece, t)

    return _solve_piecewise(P, y, segs, u_of, t_eval, method, rtol, atol, progress)


def reference_held(params: Params, dt_s: float, u_steps_V: np.ndarray, t_eval_s: np.ndarray, *,
                   k0: int = 0, y0: Sequence[float] | None = None, method: str = "DOP853",
                   rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                   progress=None) -> np.ndarray:
    """Reference states at `t_eval_s` for voltages held per step.

    Step i covers [(k0+i)·dt, (k0+i+1)·dt) with voltage ``u_steps_V[i]``; the
    integration starts at k0·dt from `y0`. Times beyond the last step are refused.
    """
    _check(method, rtol)
    u = np.asarray(u_steps_V, dtype=np.float64)
    t_eval = np.asarray(t_eval_s, dtype=np.float64)
    t0 = k0 * dt_s
    t_end = (k0 + u.size) * dt_s
    if t_eval.size and (t_eval.max() > t_end * (1 + 1e-12) + 1e-15 or t_eval.min() < t0 - 1e-15):
        raise ValueError(f"`t_eval_s` must lie within the held span [{t0}, {t_end}] s")
    y = initial_state(params) if y0 is None else np.asarray(y0, dtype=np.float64)
    P = pack(params)
    if u.size == 0:
        return np.tile(y, (t_eval.size, 1))
    change = np.nonzero(np.diff(u) != 0.0)[0] + 1  # first step of each new value
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [u.size]])
    segs = [((k0 + s) * dt_s, (k0 + e) * dt_s) for s, e in zip(starts, ends)]
    values = [float(u[s]) for s in starts]

    def u_of(i: int):
        v = values[i]
        return lambda t: v

    return _solve_piecewise(P, y, segs, u_of, t_eval, method, rtol, atol, progress)


def max_abs_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-state maximum absolute difference, shape (5,)."""
    return np.max(np.abs(np.asarray(a) - np.asarray(b)), axis=0)


