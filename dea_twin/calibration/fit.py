"""Fitting the twin's parameters to measured data, with honest uncertainty.

The unknowns are fields of :class:`~dea_twin.model.Params` (names as ``dea-twin
params`` prints them; ``mu_beta_Pa`` frees all three entries, ``mu_beta_Pa[1]``
one). They are fitted as natural logarithms inside bounds, with
:func:`scipy.optimize.least_squares` (trust-region reflective) from several
starts. Each file's residuals are divided by its noise level (estimated from
the data's second differences) and multiplied by √weight, so files in different
units (kPa, stretch) share one cost and the residual scale s² = cost/(N − p)
is about 1 when the model fits to noise.

At the optimum, the Jacobian J (columns ∂r/∂ln p) gives the covariance
s²(JᵀJ)⁺ through its singular value decomposition. Directions whose standard
error in log space exceeds :data:`NOT_IDENTIFIED_LOG_SE` are reported as not
identified (with the parameter combination), and the parameters that load on
them get no meaningful digits; parameters at a bound are reported as such. A
bootstrap (over files when there are enough, else over blocks of residuals)
can run on Dask.

Forward models: tensile files through :mod:`.tensile` (compiled), actuator
files through :class:`~dea_twin.integrate.FixedStepDP5` (the twin's kernel). The
Jacobian's actuator rows come from forward sensitivities (:mod:`.sensitivity`: the run
and its derivatives in one pass, exact for the discrete run) or from forward differences
(one perturbed run per parameter), whichever does less work per thread
(``Problem(jac="auto")``; ``"sensitivity"`` and ``"fd"`` force one); its tensile rows from
forward differences.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..integrate import FixedStepDP5, StepSizeError, stability_bound
from ..model import N_BRANCHES, Params, ParameterError, initial_state, pack, relaxed_equilibrium
from ..tableau import DORMAND_PRINCE
from . import sensitivity as SENS
from . import tensile as T
from .data import ACTUATOR, TENSILE, Dataset

__all__ = ["FitError", "FreeParam", "Problem", "FitResult", "fit", "parse_names",
           "default_free", "bootstrap", "NOT_IDENTIFIED_LOG_SE", "predict", "AUTO_LAW",
           "laws_to_fit", "choose_law"]

#: A parameter whose 1σ error in ln p exceeds this is reported as not identified (a 2σ
#: interval wider than a factor e² ≈ 7.4).
NOT_IDENTIFIED_LOG_SE = 0.5
#: Relative singular value below which a direction is treated as exactly singular.
RCOND = 1e-10
#: Log-space step of the finite-difference Jacobian.
FD_STEP = 1e-6
#: How the Jacobian's actuator rows are computed: forward sensitivities (one pass of the run
#: with its tangents), forward differences (one perturbed run per free parameter), or "auto":
#: the one that does less work per thread (see :meth:`Problem.jacobian_mode`).
JAC_MODES = ("auto", "sensitivity", "fd")
#: "auto" takes sensitivities when forward differences would give each thread at least this
#: many perturbed runs: a sensitivity pass costs about 2.3 runs (the state and the right-hand
#: side's partial derivatives) plus 0.37 of a run per tangent (bench/bench_fit.py), so it
#: beats k runs per thread from k = 2.3 / (1 − 0.37) ≈ 3.7 on.
SENS_MIN_RUNS_PER_THREAD = 4
#: Each start of an actuator fit first iterates on a surrogate: the membrane's inertia (its
#: density) times k and the step times k, k at most this (the largest that divides the data's
#: sample spacing). The explicit step is bound by the inertia's fast mode (damping over mass,
#: h·μ ≈ −1.5 at 1e-4 s on vhb4910), not by accuracy, and that mode's 65 µs is far below the
#: data's time scales: a 120 s run at 200 Hz costs 14× less, and at k = 10 its stretch is
#: within 4e-6 RMS (2 % of a 2e-4 noise) of the twin's. The exact model then iterates from the
#: surrogate's optimum with the fit's own tolerances, so the answer is the exact model's.
#: 1 (``Problem.surrogate``) turns it off.
SURROGATE_INERTIA = 10
#: The surrogate's least-squares tolerances (ftol, xtol, gtol): it only picks where the exact
#: iterations begin.
SURROGATE_TOL = 1e-6
#: ... and at most this many of its evaluations (a well-posed start needs 9-16; one that
#: creeps along a direction the data do not fix goes on to the exact model from there).
SURROGATE_MAX_NFEV = 50
#: An actuator run's step is halved at most this many times for a trial point's stability
#: (1/64 of ``dt_s``: 64× the steps of a run); a point that needs more is treated as outside
#: the model's domain, as a Gent lock is (its grid alone would not fit in memory).
MAX_STEP_HALVINGS = 6

_LIST_FIELDS = ("mu_beta_Pa", "tau_beta_s")
_TENSILE_DEFAULT = ("mu_alpha_Pa", "J_alpha", "mu_beta_Pa", "tau_beta_s", "J_beta")
_ACTUATOR_EXTRA = ("eta_alpha_Ns_m", "electrostatic_factor")
_FITTABLE = ("mu_alpha_Pa", "J_alpha", "mu_beta_Pa", "tau_beta_s", "J_beta", "eta_alpha_Ns_m",
             "electrostatic_factor", "permittivity_F_m", "density_kg_m3", "lambda0")


class _Cancelled(Exception):
    """A start stopped because another one failed or the fit was interrupted."""


class FitError(ValueError):
    """A fit cannot be set up (bad names, no data); the message names the remedy."""


@dataclass(frozen=True)
class FreeParam:
    """One fitted scalar: a Params field, or one entry of a list field."""

    field: str
    index: int | None
    lo: float
    hi: float

    @property
    def label(self) -> str:
        return self.field if self.index is None else f"{self.field}[{self.index}]"


def _expand(names: Sequence[str]) -> list[tuple[str, int | None]]:
    out = []
    for raw in names:
        name = raw.strip()
        if not name:
            continue
        if name == "eta_beta_Ns_m":
            name = "tau_beta_s"      # the same unknowns: η_βi and τ_i are tied by fixed H, μ
        m = re.fullmatch(r"([A-Za-z_]+)\[(\d)\]", name)
        if m:
            base, idx = m.group(1), int(m.group(2))
            if base not in _LIST_FIELDS or idx >= N_BRANCHES:
                raise FitError(f"`{name}`: only {', '.join(_LIST_FIELDS)} take an index 0..2")
            out.append((base, idx))
            continue
        if name not in _FITTABLE:
            known = Params.field_names()
            hint = " (a fixed input of the model)" if name in known else ""
            raise FitError(f"`{name}` cannot be fitted{hint}; fittable names: "
                           f"{', '.join(_FITTABLE)} (see `dea-twin params`)")
        if name in _LIST_FIELDS:
            out += [(name, i) for i in range(N_BRANCHES)]
        else:
            out.append((name, None))
    return out


def parse_names(text: str | None) -> list[str]:
    """Comma-separated names -> list (empty for None)."""
    return [s.strip() for s in (text or "").split(",") if s.strip()]


def default_free(datasets: Sequence[Dataset]) -> list[str]:
    """The default unknowns for the kinds of data present."""
    names = list(_TENSILE_DEFAULT)
    if any(d.kind == ACTUATOR for d in datasets):
        names += list(_ACTUATOR_EXTRA)
    return names


def noise_level(y: np.ndarray) -> float:
    """Robust noise estimate of a sampled signal from its second differences."""
    y = np.asarray(y, dtype=np.float64)
    span = float(np.ptp(y)) if y.size else 0.0
    floor = max(1e-9 * max(span, float(np.max(np.abs(y))) if y.size else 0.0), 1e-300)
    if y.size < 5:
        return max(span * 1e-3, floor)
    d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return max(1.4826 * mad / math.sqrt(6.0), floor)


# --- forward models ---------------------------------------------------------------------------
def _sample_steps(ds: Dataset, dt_s: float) -> np.ndarray:
    """The step index of each sample of an actuator file (not a bag's per-step voltages) on
    a grid of `dt_s`."""
    return np.rint((ds.t_s - ds.t_s[0]) / dt_s).astype(np.int64)


def _sample_stride(steps: np.ndarray) -> int:
    """Steps between the samples at `steps`: their greatest common divisor (at least 1)."""
    return max(int(np.gcd.reduce(np.diff(steps))) if steps.size > 1 else 1, 1)


def _actuator_grid(ds: Dataset, dt_s: float):
    """(dt, per-step voltages, sample step indices) of an actuator run on a grid of `dt_s`."""
    if ds.held is not None and ds.held[0] == "steps":
        _, dt_bag, u_steps, steps = ds.held
        rep = max(1, int(round(dt_bag / dt_s)))
        return dt_bag / rep, np.repeat(u_steps, rep), steps * rep
    t = ds.t_s - ds.t_s[0]
    steps = _sample_steps(ds, dt_s)
    n = int(steps[-1])
    mid = (np.arange(n) + 0.5) * dt_s
    if ds.held is not None and ds.held[0] == "zoh":
        _, tv, v = ds.held
        idx = np.searchsorted(tv - ds.t_s[0], np.arange(n) * dt_s, side="right") - 1
        u = np.where(idx >= 0, v[np.maximum(idx, 0)], 0.0)
    else:
        u = np.interp(mid, t, ds.drive)
    return dt_s, u, steps


def _run_actuator(p: Params, ds: Dataset, dt_s: float, initial: str) -> np.ndarray:
    dt, u, steps = _actuator_grid(ds, dt_s)
    y0 = _actuator_y0(p, u, initial)
    integ = FixedStepDP5(p, dt, y0=y0, refine_factor=1)
    g = _sample_stride(steps)
    res = integ.advance_held(u, stride=g)
    if res.failure is not None:
        raise T.TensileError(f"{ds.name}: the membrane model stopped: {res.failure.reason} at "
                             f"t = {res.failure.t_s:.6g} s")
    lam_rec = np.concatenate([[y0[0]], res.samples_y[:, 0]])
    idx = steps // g
    return lam_rec[idx]


def _run_actuator_sens(p: Params, ds: Dataset, dt_s: float, initial: str, dP: np.ndarray,
                       dy0: np.ndarray, pool=None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_run_actuator` (the same stretch, bit for bit) and ∂λ/∂z at every sample,
    shape (n, nz), from the packed-parameter and initial-state tangents `dP`, `dy0`
    (:func:`.sensitivity.param_tangents`). With a thread `pool`, the tangents are split
    over its threads (each integrates the state with its share; the same numbers)."""
    dt, u, steps = _actuator_grid(ds, dt_s)
    y0 = _actuator_y0(p, u, initial)
    g = _sample_stride(steps)
    A, B, _, E = DORMAND_PRINCE.arrays()
    P = pack(p)
    u = np.ascontiguousarray(u, dtype=np.float64)
    nz = dP.shape[0]
    n_out = u.size // g

    def run(idx):
        k = len(idx)
        y = y0.copy()
        S = np.ascontiguousarray(dy0[idx].T).ravel().copy()     # component-major
        Q = np.ascontiguousarray(dP[idx]).ravel()
        lam = np.zeros(max(n_out, 1))
        dlam = np.zeros(max(n_out * k, 1))
        done, status, m = SENS.run_held(y, S, u, dt, P, Q, k, A, B, E, g, lam, dlam)
        if status != SENS.OK:
            from ..integrate import STATUS_MESSAGES
            raise T.TensileError(f"{ds.name}: the membrane model stopped: "
                                 f"{STATUS_MESSAGES[int(status)]} at t = {done * dt:.6g} s")
        return lam[:m], dlam[:m * k].reshape(m, k)

    n_chunks = 1 if pool is None else min(nz, pool._max_workers)
    chunks = [c for c in np.array_split(np.arange(nz), max(n_chunks, 1)) if c.size]
    if len(chunks) <= 1:
        parts = [run(np.arange(nz))]
    else:
        parts = [f.result() for f in [pool.submit(run, c) for c in chunks]]
    lam_rec = np.concatenate([[y0[0]], parts[0][0]])
    d_rec = np.vstack([dy0[:, 0][None, :], np.hstack([d for _, d in parts])])
    idx = steps // g
    return lam_rec[idx], d_rec[idx]


def warm_actuator_kernels(p: Params, sensitivity: bool = True) -> None:
    """Call the kernels of an actuator fit once on a few steps (compiling them, or loading them
    from numba's cache), with the argument types the fit passes: the twin's run, and with
    `sensitivity` the sensitivity pass."""
    u = np.full(10, 1000.0)
    FixedStepDP5(p, 1e-4, refine_factor=1).advance_held(u, stride=2)
    if not sensitivity:
        return
    A, B, _, E = DORMAND_PRINCE.arrays()
    y, nd = initial_state(p), 1
    SENS.run_held(y, np.zeros(5 * nd), u, 1e-4, pack(p), np.zeros(pack(p).size * nd), nd,
                  A, B, E, 2, np.zeros(5), np.zeros(5 * nd))


def _actuator_y0(p: Params, u: np.ndarray, initial: str) -> np.ndarray:
    y0 = initial_state(p)
    if initial == "equilibrium" and u.size:
        lam = relaxed_equilibrium(float(u[0]), p)
        if math.isfinite(lam):
            y0 = np.array([lam, 0.0, lam, lam, lam])
    return y0


@dataclass
class Problem:
    """A calibration problem: base parameters, data, unknowns and their bounds.

    Parameters
    ----------
    base : Params
        Starting parameters; fixed fields stay at their values.
    datasets : list of Dataset
        The files fitted.
    free : list of FreeParam
    law : str
        Dashpot law of the tensile model (:data:`~.tensile.LAWS`).
    dt_s : float
        Fixed step of the membrane model for actuator files (refined when the trial
        parameters need a smaller stable step).
    initial : {"rest", "equilibrium"}
        Actuator runs start at rest at λ0 (U = 0 before the first sample), or at the
        relaxed equilibrium of the first sample's voltage.
    threads : int
        Threads for the columns of the finite-difference Jacobian when there are actuator
        files (the compiled kernel releases the GIL; each column is the same computation
        as on one thread, so the result does not depend on it). 0: one per CPU, at most 8.
        With sensitivities, the threads share the tangents of the actuator runs.
    jac : {"auto", "sensitivity", "fd"}
        The Jacobian's actuator rows: forward sensitivities (one pass per file that gives
        the run and its exact derivatives; the tangents split over the threads), forward
        differences (one perturbed run per free parameter, the columns over the threads), or
        ``auto`` (the default): sensitivities where forward differences would give each thread
        at least :data:`SENS_MIN_RUNS_PER_THREAD` runs, e.g. 5 free parameters on one thread,
        11 on two, else differences. The two agree to the differences' truncation error
        (~1e-6 of a column); tensile rows are forward differences in all modes (their runs
        take milliseconds).
    surrogate : int
        The largest inertia factor of the starts' surrogate (:data:`SURROGATE_INERTIA`,
        :meth:`surrogate_factor`); 1: every iteration on the exact model.
    """

    base: Params
    datasets: list
    free: list
    law: str = T.DEFAULT_LAW
    dt_s: float = 1e-4
    initial: str = "rest"
    sigma: list = field(default_factory=list)
    accuracy: float = 0.5
    threads: int = 0
    jac: str = "auto"
    surrogate: int = SURROGATE_INERTIA

    def __post_init__(self) -> None:
        if self.jac not in JAC_MODES:
            raise FitError(f"`jac` must be one of {', '.join(JAC_MODES)}, got {self.jac!r}")
        if not self.sigma:
            self.sigma = [noise_level(d.measured) for d in self.datasets]
        self._cache: dict = {}   # id(dataset) -> (dataset, its prepared tensile history)
        #: forward runs of the model (every file once) so far: the fit's real work
        self.n_runs = 0
        self._on_run = None
        self._last = None
        self._cancel = None      # a threading.Event that stops a start run side by side
        self._inertia = 1        # k of the surrogate (:meth:`_surrogate`), 1 on the exact model

    # -- parameter vector ----------------------------------------------------------------
    @property
    def labels(self) -> list[str]:
        return [f.label for f in self.free]

    def z_of(self, p: Params) -> np.ndarray:
        vals = []
        for f in self.free:
            v = getattr(p, f.field)
            vals.append(math.log(v if f.index is None else v[f.index]))
        return np.array(vals)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.log([f.lo for f in self.free]), np.log([f.hi for f in self.free]))

    def params_at(self, z: np.ndarray) -> Params:
        changes: dict = {}
        for f, zi in zip(self.free, z):
            v = math.exp(float(zi))
            if f.index is None:
                changes[f.field] = v
            else:
                cur = changes.get(f.field, list(getattr(self.base, f.field)))
                cur[f.index] = v
                changes[f.field] = cur
        p = self.base.replace(**changes) if changes else self.base
        if self._inertia != 1:
            p = p.replace(density_kg_m3=p.density_kg_m3 * self._inertia)
        return p

    # -- model ----------------------------------------------------------------------------
    def actuator_dt(self, p: Params) -> float:
        """Fixed step for the actuator files: `dt_s` (k·`dt_s` on the surrogate), halved
        until stable for `p`. A `p` that would need more than :data:`MAX_STEP_HALVINGS`
        halvings (a stiffness near a Gent lock) is outside the model's usable domain:
        :class:`StepSizeError`, which a trial point gets as a large bounded cost."""
        u_max = max([float(np.max(np.abs(d.drive))) for d in self.datasets
                     if d.kind == ACTUATOR] + [1.0])
        dt = self.dt_s * self._inertia
        bound = stability_bound(p, u_max).dt_max_s
        for _ in range(MAX_STEP_HALVINGS + 1):    # dt_s·k, then each halving in turn
            if not dt > 0.8 * bound:
                return dt
            dt /= 2.0
        raise StepSizeError(f"the stable step {bound:.3g} s of these parameters is below "
                            f"1/{2 ** MAX_STEP_HALVINGS} of the step {self.dt_s:g} s")

    def predict(self, p: Params, grid: list | None = None,
                datasets: Sequence[Dataset] | None = None) -> tuple[list, list]:
        """Model output (SI) at every sample of each dataset, and the grid used.

        The grid holds, per file, the tensile sub-step counts or the actuator step;
        pass it back to evaluate nearby parameters on the same discretisation.
        """
        sets = self.datasets if datasets is None else datasets
        out, used = [], []
        dt_act = None
        Q = None
        for j, d in enumerate(sets):
            g = None if grid is None else grid[j]
            if d.kind == TENSILE:
                if Q is None:
                    Q = T.pack_uniaxial(p, self.law)
                res = T.simulate_history(self._history(d), Q, self.accuracy, g)
                out.append(res.stress_Pa)
                used.append(res.nsub)
            else:
                if g is None:
                    if dt_act is None:
                        dt_act = self.actuator_dt(p)
                    g = dt_act
                out.append(_run_actuator(p, d, g, self.initial))
                used.append(g)
        return out, used

    def _history(self, d: Dataset) -> tuple:
        """The tensile file `d`'s history, prepared once (:func:`.tensile.prepare_history`)."""
        hit = self._cache.get(id(d))
        if hit is None or hit[0] is not d:
            hit = self._cache[id(d)] = (d, T.prepare_history(d.t_s, d.drive))
        return hit[1]

    def residuals(self, z: np.ndarray, grid: list | None = None, measured=None,
                  want_grid: bool = False):
        """Weighted, noise-normalised residuals (model − data) of all files.

        The last evaluation of the data on a grid of its own is kept: the solver asks
        for the Jacobian at the point whose residuals it has just had, and the Jacobian
        starts from them (the same computation, not repeated).
        """
        key = None
        if grid is None and measured is None:
            key = np.asarray(z, dtype=np.float64).tobytes()
            hit = self._last
            if hit is not None and hit[0] == key:
                r, g = hit[1].copy(), hit[2]
                return (r, g) if want_grid else r
        r, g = self._residuals(z, grid, measured)
        if key is not None:
            self._last = (key, r.copy(), g)
        return (r, g) if want_grid else r

    def _count_run(self) -> None:
        if self._cancel is not None and self._cancel.is_set():
            raise _Cancelled()
        self.n_runs += 1
        if self._on_run is not None:
            self._on_run(self.n_runs)

    def _residuals(self, z, grid, measured):
        self._count_run()
        return self._evaluate(z, grid, measured)

    def _evaluate(self, z, grid, measured):
        try:
            p = self.params_at(z)
            preds, used = self.predict(p, grid)
        except (ValueError, ParameterError, FloatingPointError):
            # a trial point outside the model's domain (Gent lock, unstable): a large,
            # bounded cost that the trust region rejects
            return np.full(self.n_points, 1e6), grid
        return self._combine(preds, measured), used

    def _combine(self, preds, measured) -> np.ndarray:
        """Weighted, noise-normalised residuals of model outputs `preds` (one per file)."""
        meas = measured if measured is not None else [d.measured for d in self.datasets]
        parts = [(math.sqrt(d.weight) * (m - y) / s)[d.used]
                 for d, m, y, s in zip(self.datasets, preds, meas, self.sigma)]
        r = np.concatenate(parts)
        if not np.all(np.isfinite(r)):
            return np.full(self.n_points, 1e6)
        return r

    @property
    def n_points(self) -> int:
        return int(sum(int(d.used.sum()) for d in self.datasets))

    def jacobian(self, z: np.ndarray, measured=None) -> np.ndarray:
        """Jacobian of :meth:`residuals` in log space, on the discretisation of `z`:
        sensitivities for the actuator rows (``jac="sensitivity"``), forward differences
        elsewhere."""
        r0, grid = self.residuals(z, None, measured, want_grid=True)
        if self.jacobian_mode() == "sensitivity" and not self.params_at(z).amplifier_limited:
            J = self._sensitivity_jacobian(z, r0, grid, measured)
            if J is not None:
                return J
        return self._fd_jacobian(z, r0, grid, measured)

    def jacobian_mode(self, threads: int | None = None) -> str:
        """"sensitivity" or "fd": what :meth:`jacobian` uses for the actuator rows (`jac`,
        with "auto" resolved by the free parameters per thread, on `threads` threads or
        those of :meth:`_pool_threads`)."""
        if not any(d.kind == ACTUATOR for d in self.datasets):
            return "fd"
        if self.jac != "auto":
            return self.jac
        per_thread = -(-len(self.free) // (threads or self._pool_threads()))
        return "sensitivity" if per_thread >= SENS_MIN_RUNS_PER_THREAD else "fd"

    def _for_start(self) -> "Problem":
        """A copy that runs one start on one thread of its own: its own last-evaluation
        cache and run count, the same data and unknowns (``jac="auto"`` resolves for its
        one thread)."""
        q = copy.copy(self)
        q.threads = 1
        q.n_runs = 0
        q._on_run = None
        q._last = None
        return q

    def surrogate_factor(self) -> int:
        """k of the starts' surrogate: the largest k ≤ :attr:`surrogate` that divides every
        actuator file's sample spacing in steps of `dt_s` (so the coarse grid still lands on
        the samples); 1 (no surrogate) without actuator files or with a bag's per-step
        voltages (they change at every step of the bag)."""
        acts = [d for d in self.datasets if d.kind == ACTUATOR]
        if self.surrogate <= 1 or not acts or any(d.held is not None and d.held[0] == "steps"
                                                  for d in acts):
            return 1
        g = 0
        for d in acts:
            steps = _sample_steps(d, self.dt_s)
            if steps.size > 1:
                g = math.gcd(g, _sample_stride(steps))
        return max(k for k in range(1, self.surrogate + 1) if g % k == 0) if g > 0 else 1

    def _surrogate(self) -> "Problem | None":
        """A view of this problem on the surrogate (inertia and step times
        :meth:`surrogate_factor`), or None where there is none. Its runs count, and are
        cancelled, as this problem's."""
        k = self.surrogate_factor()
        if k <= 1:
            return None
        q = copy.copy(self)
        q._inertia = k
        q._last = None
        q._count_run = self._count_run
        return q

    def _rows(self) -> list[slice]:
        """The rows of each file in the residual vector."""
        out, k = [], 0
        for d in self.datasets:
            n = int(d.used.sum())
            out.append(slice(k, k + n))
            k += n
        return out

    def _sensitivity_jacobian(self, z, r0, grid, measured):
        """Actuator rows from one sensitivity pass per file, tensile rows by forward
        differences of the tensile files alone. Zeros where the centre is the bounded fill
        of a failed run; None (forward differences of everything decide) where a pass fails
        or gives a non-finite entry."""
        J = np.zeros((r0.size, z.size))
        if grid is None:          # the centre is the bounded fill of a failed run
            return J
        p = self.params_at(z)
        self._count_run()
        pool = self._pool()
        rows = self._rows()
        tens = []
        try:
            for j, d in enumerate(self.datasets):
                if d.kind != ACTUATOR:
                    tens.append(j)
                    continue
                u_first = _actuator_grid(d, grid[j])[1][:1]
                dP, dy0 = SENS.param_tangents(
                    z, self.params_at, lambda q: _actuator_y0(q, u_first, self.initial))
                _, dy = _run_actuator_sens(p, d, grid[j], self.initial, dP, dy0, pool)
                J[rows[j]] = (math.sqrt(d.weight) / self.sigma[j]) * dy[d.used]
        except (ValueError, ParameterError, FloatingPointError):
            return None
        if not np.all(np.isfinite(J)):
            return None
        if tens:
            hi = self.bounds()[1]
            meas = measured if measured is not None else [d.measured for d in self.datasets]
            sets = [self.datasets[j] for j in tens]
            for k in range(z.size):
                step = FD_STEP if z[k] + FD_STEP <= hi[k] else -FD_STEP
                zz = z.copy()
                zz[k] += step
                try:
                    preds, _ = self.predict(self.params_at(zz), [grid[j] for j in tens], sets)
                except (ValueError, ParameterError, FloatingPointError):
                    return None
                for j, y in zip(tens, preds):
                    d = self.datasets[j]
                    rj = (math.sqrt(d.weight) * (y - meas[j]) / self.sigma[j])[d.used]
                    if not np.all(np.isfinite(rj)):
                        return None
                    J[rows[j], k] = (rj - r0[rows[j]]) / step
        return J

    def _fd_jacobian(self, z, r0, grid, measured):
        """Forward-difference Jacobian: one perturbed run of every file per column."""
        J = np.empty((r0.size, z.size))
        lo, hi = self.bounds()
        points = []
        for j in range(z.size):
            step = FD_STEP if z[j] + FD_STEP <= hi[j] else -FD_STEP
            zz = z.copy()
            zz[j] += step
            points.append((j, step, zz))
        pool = self._pool()
        if pool is None:
            for j, step, zz in points:
                J[:, j] = (self.residuals(zz, grid, measured) - r0) / step
            return J
        futures = [(j, step, pool.submit(self._evaluate, zz, grid, measured))
                   for j, step, zz in points]
        for j, step, fut in futures:
            r, _ = fut.result()
            self._count_run()
            J[:, j] = (r - r0) / step
        return J

    def _pool_threads(self) -> int:
        pool = self._pool()
        return 1 if pool is None else pool._max_workers

    def _pool(self):
        """The thread pool for Jacobian columns, or None where one thread does as well
        (tensile files only: their runs take milliseconds, mostly Python)."""
        n = self.threads or min(os.cpu_count() or 1, 8)
        if n <= 1 or len(self.free) < 2 or not any(d.kind == ACTUATOR for d in self.datasets):
            return None
        return _thread_pool(n)


_POOLS: dict = {}
_POOLS_LOCK = threading.Lock()


def _thread_pool(n: int) -> ThreadPoolExecutor:
    """A process-wide pool of `n` threads (kept here: a Problem must stay picklable for Dask)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(n)
        if pool is None:
            pool = _POOLS[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="dea-fit")
        return pool


def make_free(names: Sequence[str], base: Params, datasets: Sequence[Dataset],
              fixed: Sequence[str] = ()) -> list[FreeParam]:
    """FreeParams with bounds from the data (stretch range, time scales)."""
    picked = _expand(names)
    drop = set(_expand(fixed)) if fixed else set()
    picked = [x for x in picked if x not in drop]
    seen = []
    for x in picked:
        if x not in seen:
            seen.append(x)
    if not seen:
        raise FitError("no parameter is left free; check --free and --fixed")
    # data scales
    dts = [float(np.min(np.diff(d.t_s))) for d in datasets]
    spans = [float(d.t_s[-1] - d.t_s[0]) for d in datasets]
    lam0_sq = base.lambda0 ** 2
    inv_needed = 0.0
    for d in datasets:
        if d.kind == TENSILE:
            lmax, lmin = float(d.drive.max()), float(d.drive.min())
            inv_needed = max(inv_needed, lmax ** 2 + 2.0 / lmax - 3.0)
            r = lmax / max(lmin, 1e-9)
            inv_needed = max(inv_needed, r ** 2 + 2.0 / r - 3.0)
        else:
            lmax = float(d.measured.max())
            inv_needed = max(inv_needed, 2 * lmax ** 2 + lmax ** -4 - 3.0)
    inv_needed = max(inv_needed, 2 * base.lambda0 ** 2 + base.lambda0 ** -4 - 3.0)
    tau_lo = max(min(dts) / 10.0, 1e-4) * lam0_sq
    tau_hi = max(spans) * 100.0 * lam0_sq
    out = []
    for fld, idx in seen:
        if fld in ("mu_alpha_Pa", "mu_beta_Pa"):
            lo, hi = 10.0, 1e8
        elif fld in ("J_alpha", "J_beta"):
            lo, hi = max(inv_needed * 1.02, 1e-3), 1e5
        elif fld == "tau_beta_s":
            lo, hi = tau_lo, tau_hi
        elif fld == "eta_alpha_Ns_m":
            lo, hi = 1e-3, 30.0
        elif fld == "electrostatic_factor":
            lo, hi = 1e-2, 1e2
        elif fld == "lambda0":
            lo, hi = 1.0 + 1e-6, 10.0
        else:
            v = getattr(base, fld)
            lo, hi = v / 1e3, v * 1e3
        out.append(FreeParam(fld, idx, lo, hi))
    return out


# --- the fit ------------------------------------------------------------------------------------
@dataclass
class FitResult:
    """Outcome of :func:`fit` (see :func:`~.report.report_dict` for the file layout)."""

    problem: Problem
    params: Params
    z: np.ndarray
    residuals: np.ndarray
    jac: np.ndarray
    cost: float
    residual_scale: float
    cov_log: np.ndarray
    stderr_log: np.ndarray
    status: list
    directions: list
    starts: list
    wall_s: float
    nfev: int
    njev: int
    predictions: list
    outliers: list = field(default_factory=list)
    bootstrap: dict | None = None

    @property
    def labels(self) -> list[str]:
        return self.problem.labels

    @property
    def values(self) -> np.ndarray:
        """Fitted values, as stored in :attr:`params` (exactly what fitted.toml holds)."""
        out = []
        for f in self.problem.free:
            v = getattr(self.params, f.field)
            out.append(v if f.index is None else v[f.index])
        return np.array(out)

    @property
    def stderr(self) -> np.ndarray:
        return self.values * self.stderr_log

    def correlation(self) -> np.ndarray:
        se = np.sqrt(np.abs(np.diag(self.cov_log)))
        with np.errstate(invalid="ignore", divide="ignore"):
            c = self.cov_log / np.outer(se, se)
        bad = ~np.isfinite(self.stderr_log)
        c[bad, :] = np.nan
        c[:, bad] = np.nan
        return c


def _starts(problem: Problem, n_starts: int, seed: int) -> list[np.ndarray]:
    lo, hi = problem.bounds()
    z0 = np.clip(problem.z_of(problem.base), lo + 1e-9, hi - 1e-9)
    out = [z0]
    rng = np.random.default_rng(seed)
    tau_idx = [j for j, f in enumerate(problem.free) if f.field == "tau_beta_s"]
    # time scales the data can resolve, for the relaxation-time starts
    dts = [float(np.median(np.diff(d.t_s))) for d in problem.datasets]
    spans = [float(d.t_s[-1] - d.t_s[0]) for d in problem.datasets]
    lam0_sq = problem.base.lambda0 ** 2
    t_lo = math.log(max(min(dts) * 2.0, 1e-4) * lam0_sq)
    t_hi = math.log(max(spans) * lam0_sq)
    for _ in range(max(0, n_starts - 1)):
        z = z0 + rng.uniform(-1.0, 1.0, z0.size) * math.log(10.0)
        if tau_idx:
            taus = np.sort(rng.uniform(t_lo, t_hi, len(tau_idx)))
            for j, v in zip(tau_idx, taus):
                z[j] = v
        out.append(np.clip(z, lo + 1e-9, hi - 1e-9))
    return out


def start_plan(problem: Problem, n_starts: int) -> tuple[int, int]:
    """(starts run side by side, threads per start) of :func:`fit`. With actuator files and
    several threads the starts take one thread each, so every core runs a whole start (its
    forward runs too, not only its Jacobian's columns); otherwise one start at a time gets
    them all."""
    n = problem._pool_threads()
    if n_starts >= 2 and n >= 2:
        return min(n, n_starts), 1
    return 1, n


def _solve_side_by_side(problem: Problem, starts: list, n_threads: int, tick) -> list:
    """:func:`_solve` from every start, `n_threads` at a time, each on a copy of `problem`
    with one thread (:meth:`Problem._for_start`): the same numbers as one after another.
    `tick(done, runs)` is called on this thread about every 0.2 s. The copies' runs are
    added to `problem`'s. A failure or an interrupt stops the other starts at their next
    model run."""
    subs = [problem._for_start() for _ in starts]
    cancel = threading.Event()
    for q in subs:
        q._cancel = cancel
    # the costliest first (longest processing time first: the threads finish together); a
    # start whose parameters need a finer stable step costs that many more steps per run
    def cost(z0):
        try:
            return 1.0 / problem.actuator_dt(problem.params_at(z0))
        except (ValueError, ParameterError, FloatingPointError):
            return 0.0       # outside the model's domain: its runs fail at once

    costs = [cost(z0) for z0 in starts]
    order = sorted(range(len(starts)), key=lambda i: (-costs[i], i))
    with ThreadPoolExecutor(n_threads, thread_name_prefix="dea-fit-start") as pool:
        by_start = {i: pool.submit(_solve_start, subs[i], starts[i]) for i in order}
        futures = [by_start[i] for i in range(len(starts))]
        for f in futures:        # a failed start stops the others at once
            f.add_done_callback(lambda f: f.exception() is not None and cancel.set())
        try:
            pending = set(futures)
            while pending and not cancel.is_set():
                # bounded waits: an interrupt reaches this thread while the others compute
                _, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                tick(len(futures) - len(pending), sum(q.n_runs for q in subs))
        except BaseException:
            cancel.set()
            raise
        finally:
            problem.n_runs += sum(q.n_runs for q in subs)
    # the last evaluation, as after the same starts one after another (a later evaluation
    # at that point is taken from it there, and must be here)
    problem._last = subs[-1]._last
    for f in futures:                          # the first real failure, in start order
        exc = f.exception()
        if exc is not None and not isinstance(exc, _Cancelled):
            raise exc
    return [f.result() for f in futures]


def _solve(problem: Problem, z0: np.ndarray, measured=None, max_nfev: int = 200,
           tol: float = 1e-10):
    from scipy.optimize import least_squares
    lo, hi = problem.bounds()
    res = least_squares(lambda z: problem.residuals(z, None, measured), z0,
                        jac=lambda z: problem.jacobian(z, measured), bounds=(lo, hi),
                        method="trf", x_scale=1.0, ftol=tol, xtol=tol, gtol=tol,
                        max_nfev=max_nfev)
    return res


def _solve_start(problem: Problem, z0: np.ndarray):
    """:func:`_solve` from a start: first on the problem's surrogate (:data:`SURROGATE_INERTIA`),
    to its looser tolerances, then on the exact model from where the surrogate ended. The
    result is the exact model's, with the surrogate's iterations in ``surrogate_nfev`` and
    ``surrogate_njev``."""
    q = problem._surrogate()
    if q is None:
        return _solve(problem, z0)
    warm = _solve(q, z0, max_nfev=SURROGATE_MAX_NFEV, tol=SURROGATE_TOL)
    res = _solve(problem, warm.x)
    res.surrogate_nfev, res.surrogate_njev = int(warm.nfev), int(warm.njev or 0)
    return res


def _sort_branches(problem: Problem, z: np.ndarray) -> np.ndarray:
    """Order the Maxwell branches by relaxation time (they are interchangeable)."""
    idx_mu = {f.index: j for j, f in enumerate(problem.free) if f.field == "mu_beta_Pa"}
    idx_tau = {f.index: j for j, f in enumerate(problem.free) if f.field == "tau_beta_s"}
    if len(idx_mu) != N_BRANCHES or len(idx_tau) != N_BRANCHES:
        return z
    taus = [z[idx_tau[i]] for i in range(N_BRANCHES)]
    order = np.argsort(taus, kind="stable")
    out = z.copy()
    for new, old in enumerate(order):
        out[idx_tau[new]] = z[idx_tau[old]]
        out[idx_mu[new]] = z[idx_mu[old]]
    return out


def uncertainty(problem: Problem, z: np.ndarray, J: np.ndarray, r: np.ndarray):
    """(cov_log, stderr_log, residual scale, status per parameter, weak directions)."""
    n, p = J.shape
    dof = max(n - p, 1)
    s2 = float(r @ r) / dof
    U, S, Vt = np.linalg.svd(J, full_matrices=False)
    keep = S > RCOND * (S[0] if S.size else 0.0)
    inv = np.where(keep, 1.0 / np.where(keep, S, 1.0) ** 2, 0.0)
    cov = s2 * (Vt.T * inv) @ Vt
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    directions = []
    lo, hi = problem.bounds()
    labels = problem.labels
    weak = np.zeros(p, bool)
    for k in range(S.size):
        se_dir = math.sqrt(s2) / S[k] if keep[k] else math.inf
        if se_dir > NOT_IDENTIFIED_LOG_SE:
            v = Vt[k]
            comp = {labels[j]: float(v[j]) for j in np.argsort(-np.abs(v)) if abs(v[j]) >= 0.1}
            directions.append({"stderr_log": se_dir,
                               "singular_value_ratio": float(S[k] / S[0]) if S[0] > 0 else 0.0,
                               "components": comp})
            if not keep[k]:
                weak |= np.abs(v) >= 0.1
    se = np.where(weak, math.inf, se)
    status = []
    for j in range(p):
        at_lo = z[j] - lo[j] < 1e-3
        at_hi = hi[j] - z[j] < 1e-3
        if at_lo or at_hi:
            status.append("at lower bound" if at_lo else "at upper bound")
        elif not (se[j] <= NOT_IDENTIFIED_LOG_SE):
            status.append("not identified")
        else:
            status.append("identified")
    return cov, se, math.sqrt(s2), status, directions


def fit(problem: Problem, *, n_starts: int = 4, seed: int = 0, outlier_sigma: float = 6.0,
        progress=None) -> FitResult:
    """Fit `problem` by bounded least squares in log space from `n_starts` starts.

    Parameters
    ----------
    n_starts : int
        Starts: the base parameters, then random ones (fixed `seed`) spread a decade
        around them, with relaxation times spread over the data's time scales. With
        actuator files and several threads (:attr:`Problem.threads`) they run side by side,
        one thread each (:func:`start_plan`); each start's numbers are those it gets alone
        on one thread, and the best start is the same.
    outlier_sigma : float
        After the fit, points farther than this many robust standard deviations from
        the model are dropped (if they are few: at most 2 % of a file) and the fit is
        repeated from the optimum; 0 disables.
    progress : callable, optional
        Called as ``progress(fraction, note)`` as the work goes on: `fraction` is the share
        of starts finished, `note` says which start runs and how many forward runs of the
        model (every file once) have been made. How many runs a start needs is not known
        in advance, so no time estimate can be made from them.
    """
    if n_starts < 1:
        raise FitError(f"`--starts` must be >= 1, got {n_starts}")
    t0 = time.perf_counter()
    side, _ = start_plan(problem, n_starts)
    runs = []
    best = None
    phase = {"text": f"start 1/{n_starts}", "fraction": 0.0}
    counted = [problem]
    extra = [0]                       # runs of the starts side by side, while they run

    def report(_n=None):
        if progress is not None:
            total = sum(p.n_runs for p in counted) + extra[0]
            progress(phase["fraction"], f"{phase['text']}, {total} model runs")

    def tick(done, n_runs):
        phase.update(text=f"starts side by side ({side} threads), {done}/{n_starts} done",
                     fraction=done / n_starts)
        extra[0] = n_runs
        report()

    problem._on_run = report
    try:
        starts = _starts(problem, n_starts, seed)
        if side > 1:
            results = _solve_side_by_side(problem, starts, side, tick)
            extra[0] = 0
        else:
            results = []
            for i, z0 in enumerate(starts):
                phase.update(text=f"start {i + 1}/{n_starts}", fraction=i / n_starts)
                report()
                results.append(_solve_start(problem, z0))
        for i, res in enumerate(results):
            runs.append({"start": i, "cost": float(res.cost), "nfev": int(res.nfev),
                         "njev": int(res.njev or 0), "status": int(res.status),
                         "message": str(res.message),
                         **{k: res[k] for k in ("surrogate_nfev", "surrogate_njev") if k in res}})
            if best is None or res.cost < best.cost:
                best = res
        phase.update(text=f"{n_starts} start(s) done; outliers, covariance", fraction=1.0)
        report()
        z = _sort_branches(problem, best.x)
        nfev, njev = int(sum(r["nfev"] for r in runs)), int(sum(r["njev"] for r in runs))
        outliers = []
        if outlier_sigma and outlier_sigma > 0:
            problem, dropped = _drop_outliers(problem, z, outlier_sigma)
            outliers = dropped
            if any(o["dropped"] for o in dropped):
                counted.append(problem)
                problem._on_run = report
                phase["text"] = "refit without the outliers"
                res = _solve(problem, z)
                z = _sort_branches(problem, res.x)
                nfev += int(res.nfev)
                njev += int(res.njev or 0)
                runs.append({"start": "after dropping outliers", "cost": float(res.cost),
                             "nfev": int(res.nfev), "njev": int(res.njev or 0),
                             "status": int(res.status), "message": str(res.message)})
        phase["text"] = "covariance at the optimum"
        r = problem.residuals(z)
        J = problem.jacobian(z)
        cov, se, scale, status, directions = uncertainty(problem, z, J, r)
        p = problem.params_at(z)
        preds, _ = problem.predict(p)
    finally:
        for prob in counted:
            prob._on_run = None
    return FitResult(problem, p, z, r, J, 0.5 * float(r @ r), scale, cov, se, status,
                     directions, runs, time.perf_counter() - t0, nfev, njev, preds, outliers)


def _drop_outliers(problem: Problem, z: np.ndarray, k: float):
    p = problem.params_at(z)
    preds, _ = problem.predict(p)
    new_sets, report = [], []
    for d, m in zip(problem.datasets, preds):
        res = d.measured - m
        use = d.used
        med = float(np.median(res[use]))
        sd = 1.4826 * float(np.median(np.abs(res[use] - med)))
        entry = {"file": d.name, "dropped": 0, "note": ""}
        if sd > 0:
            bad = (np.abs(res - med) > k * sd) & use
            nb = int(bad.sum())
            if 0 < nb <= max(1, int(0.02 * d.n)):
                times = ", ".join(f"{t:g}" for t in d.t_s[bad][:6])
                entry.update(dropped=nb, note=f"dropped {nb} outlier(s) beyond {k:g} robust σ "
                                              f"at t = {times} s")
                d = dataclasses.replace(d, mask=use & ~bad, notes=list(d.notes) + [entry["note"]])
            elif nb:
                entry["note"] = (f"{nb} points beyond {k:g} robust σ were kept: too many to be "
                                 "outliers; the model misses part of this file")
        new_sets.append(d)
        report.append(entry)
    if not any(e["dropped"] for e in report):
        return problem, report
    prob = Problem(problem.base, new_sets, problem.free, problem.law, problem.dt_s,
                   problem.initial, sigma=list(problem.sigma), accuracy=problem.accuracy,
                   threads=problem.threads, jac=problem.jac, surrogate=problem.surrogate)
    return prob, report


#: ``--law auto``: fit the tensile data with every dashpot law and keep the better one.
AUTO_LAW = "auto"


def laws_to_fit(law: str, datasets: Sequence[Dataset]) -> list[str]:
    """The dashpot laws a fit runs: `law` itself, or for :data:`AUTO_LAW` every law of
    :data:`~.tensile.LAWS` when there are tensile files (actuator runs do not depend on it:
    both laws reduce to the membrane's equations)."""
    if law != AUTO_LAW:
        T._law_k(law)
        return [law]
    if any(d.kind == TENSILE for d in datasets):
        return list(T.LAWS)
    return [T.DEFAULT_LAW]


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if a.size else math.nan


def choose_law(fits: dict, validation: Sequence[Dataset] = ()) -> dict:
    """Compare fits of the same data with different dashpot laws and pick one.

    Parameters
    ----------
    fits : dict
        law -> (FitResult, validation predictions, or None where they failed).
    validation : sequence of Dataset
        The held-out files.

    With held-out files, the law with the smaller mean held-out RMS wins, each file's RMS
    in units of its own noise level (so files in other units count alike): what predicts
    unseen tests best. Without them, the smaller fit cost wins (the same data and the same
    number of parameters: the larger likelihood), a weaker test, since a law can fit the
    fitted files and still predict others worse. Returns the ``law_comparison`` of
    ``report.json``.
    """
    cand = {}
    for law, (res, vp) in fits.items():
        entry = {"cost": res.cost, "residual_scale": res.residual_scale, "wall_s": res.wall_s,
                 "fit_rms": {d.name: _rms(((m - d.measured) / d.unit_scale)[d.used])
                             for d, m in zip(res.problem.datasets, res.predictions)},
                 "not_identified": [l for l, st in zip(res.labels, res.status)
                                    if st != "identified"]}
        if validation:
            if vp is None:
                entry.update(validation_rms=None, validation_score=None)
            else:
                rms = {d.name: _rms(((m - d.measured) / d.unit_scale)[d.used])
                       for d, m in zip(validation, vp)}
                score = float(np.mean([_rms((m - d.measured)[d.used]) / noise_level(d.measured)
                                       for d, m in zip(validation, vp)]))
                entry.update(validation_rms=rms, validation_score=score)
        cand[law] = entry
    laws = list(fits)
    if len(laws) == 1:
        return {"chosen": laws[0], "chosen_by": "the only law fitted", "candidates": cand}
    if validation:
        scored = [l for l in laws if cand[l]["validation_score"] is not None
                  and math.isfinite(cand[l]["validation_score"])]
        if scored:
            best = min(scored, key=lambda l: cand[l]["validation_score"])
            return {"chosen": best, "candidates": cand,
                    "chosen_by": "held-out RMS (mean over the --validate files, in noise units)"}
    best = min(laws, key=lambda l: cand[l]["cost"])
    return {"chosen": best, "candidates": cand,
            "chosen_by": "fit cost (no held-out files; --validate FILES decides better)"}


def predict(problem: Problem, p: Params, datasets: Sequence[Dataset]) -> list[np.ndarray]:
    """Model output (SI) for other files (validation) with the same settings."""
    return problem.predict(p, None, datasets)[0]


# --- bootstrap ----------------------------------------------------------------------------------
def _boot_one(problem: Problem, z_opt: np.ndarray, preds: list, seed: int, mode: str,
              block: int) -> list:
    rng = np.random.default_rng(seed)
    if mode == "files":
        idx = rng.integers(0, len(problem.datasets), len(problem.datasets))
        sets = [problem.datasets[i] for i in idx]
        sig = [problem.sigma[i] for i in idx]
        prob = Problem(problem.base, sets, problem.free, problem.law, problem.dt_s,
                       problem.initial, sigma=sig, accuracy=problem.accuracy,
                       threads=problem.threads, jac=problem.jac, surrogate=problem.surrogate)
        res = _solve(prob, z_opt, max_nfev=100)
    else:
        meas = []
        for d, m in zip(problem.datasets, preds):
            resid = d.measured - m
            n = resid.size
            L = max(1, min(block, n))
            starts = rng.integers(0, n - L + 1, int(math.ceil(n / L)))
            boot = np.concatenate([resid[s:s + L] for s in starts])[:n]
            meas.append(m + boot)
        res = _solve(problem, z_opt, measured=meas, max_nfev=100)
    return _sort_branches(problem, res.x).tolist()


def bootstrap(result: FitResult, n: int, *, scheduler: str | None = None, client=None,
              n_workers: int | None = None, seed: int = 1, block: int | None = None) -> dict:
    """Bootstrap replicates of the fit on Dask; returns a summary dict.

    Over files (resampled with replacement) when there are at least 4 fit files, else
    over blocks of residuals (moving blocks of `block` samples, default n/10 per file,
    added back to the fitted curves). Each replicate refits from the optimum.

    Parameters
    ----------
    scheduler : str, optional
        ``tcp://host:port`` of a running scheduler, ``"sync"`` to run in this process,
        or None for a local cluster.
    """
    prob = result.problem
    mode = "files" if len(prob.datasets) >= 4 else "residual-blocks"
    blk = block or max(5, min(d.n for d in prob.datasets) // 10)
    seeds = [seed * 100003 + i for i in range(n)]
    t0 = time.perf_counter()
    if scheduler == "sync":
        reps = [_boot_one(prob, result.z, result.predictions, s, mode, blk) for s in seeds]
    else:
        from ..analysis.dmap import dask_client
        with dask_client(client, scheduler, n_workers) as c:
            pf = c.scatter(prob, broadcast=True)
            futs = [c.submit(_boot_one, pf, result.z, result.predictions, s, mode, blk, pure=False)
                    for s in seeds]
            reps = c.gather(futs)
    Z = np.array(reps)
    labels = prob.labels
    sd = Z.std(axis=0, ddof=1) if n > 1 else np.full(len(labels), math.nan)
    lo = np.exp(np.percentile(Z, 2.5, axis=0))
    hi = np.exp(np.percentile(Z, 97.5, axis=0))
    return {"replicates": int(n), "mode": mode, "block_samples": blk if mode != "files" else None,
            "wall_s": time.perf_counter() - t0,
            "stderr_log": dict(zip(labels, map(float, sd))),
            "interval_95": {k: [float(a), float(b)] for k, a, b in zip(labels, lo, hi)}}
