"""A bank of N actuators with their own parameters and voltages, on one step counter.

:class:`BankIntegrator` is to :func:`dea_twin.bank.kernel.run_bank` what
:class:`~dea_twin.integrate.FixedStepDP5` is to the scalar kernel: it owns the
states (structure of arrays, one column per actuator), the global step counter k
(time is always k·dt), the per-actuator FSAL derivatives, monitors and failure
statuses, and it advances in batches of steps with held voltages.

Determinism: each actuator's trajectory is bit-identical to a single-actuator
``FixedStepDP5(params_i, dt).advance_held(u_i)`` with the same voltages, whatever
the number of actuators, their order, the split into batches or the backend. Behind
limiting amplifiers (``amplifier_slew_V_s`` / ``amplifier_current_A``, :mod:`.amplifier`)
the voltages are commands, and each actuator is bit-identical to the single twin with the
same commands.
"""
from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .. import kernel as _scalar_compiled
from ..integrate import (FULL_STATE_SIZE, REFINE_FACTOR, REFINE_TOL, STATUS_MESSAGES,
                         FixedStepDP5, StepFailure, applied_from_u_f, check_integrator_args,
                         is_integer, load_pure, pure_kernel)
from ..model import N_STATES, Params, initial_state, pack
from ..runtime.osthread import name_this_thread
from ..tableau import DORMAND_PRINCE, ButcherTableau
from . import kernel as _compiled
from .amplifier import BankAmplifier

__all__ = ["BankIntegrator", "BankResult", "pure_bank_kernel", "FULL_STATE_SIZE", "default_threads",
           "worker_thread_ids", "THREADS_ENV"]

#: Banks of up to this many actuators are stepped one actuator after the other by the
#: scalar kernel (:func:`dea_twin.kernel.run`, the very code of FixedStepDP5): below a few
#: lanes the vectorised kernel's per-step overhead costs about what it saves. Same bits.
SCALAR_MAX_N = 1

#: Lanes stepped together through a whole batch (:func:`dea_twin.bank.kernel.run_bank`'s
#: `block`): their rows (~0.5 kB a lane) stay in a core's second-level cache (0.5–1 MB),
#: and each block-step pays a few µs of fixed cost (the kernel takes ~60 row views).
BLOCK = 1024

#: Banks below this many actuators run on one thread by default: below it a batch is too
#: short for a second thread to pay for its start (tens of µs).
THREADS_MIN_N = 256

#: Environment variable that sets the default thread count of every bank (an integer >= 1).
THREADS_ENV = "DEA_TWIN_BANK_THREADS"

def _usable_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def default_threads(n_actuators: int) -> int:
    """Threads a bank of `n_actuators` steps on when none is asked for.

    ``$DEA_TWIN_BANK_THREADS`` when set; else 1 below :data:`THREADS_MIN_N` actuators, and
    above it one thread per 256 actuators up to the usable CPUs, less one where there
    are more than two (the ROS executor, the recorder and the sinks keep a core). On two
    cores a large bank takes both, for the time of a batch only: the batch is computed
    while the engine waits for it, and the threads release the GIL, so the ROS side
    runs between batches and beside them. Results never depend on the count.
    """
    env = os.environ.get(THREADS_ENV, "").strip()
    if env:
        try:
            t = int(env)
        except ValueError:
            t = 0
        if t < 1:
            raise ValueError(f"${THREADS_ENV} must be an integer >= 1, got {env!r}")
        return t
    if n_actuators < THREADS_MIN_N:
        return 1
    cpus = _usable_cpus()
    cap = cpus - 1 if cpus > 2 else cpus
    return max(1, min(cap, n_actuators // 256))


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()
_WORKER_TIDS: list[int] = []


def _worker_start() -> None:
    """A worker thread's start: it is recorded (:func:`worker_thread_ids`), and it never keeps
    a real-time policy inherited from the thread that happened to create it (a SCHED_FIFO
    integration thread): whoever wants the workers raised says so (the engine gives them its
    own policy, SCHED_FIFO or its nice value, and moves them with it:
    :meth:`~dea_twin.runtime.priority.ThreadPriority.follow`)."""
    with _POOL_LOCK:
        _WORKER_TIDS.append(threading.get_native_id())
    name_this_thread()
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux, or not permitted
        pass


def worker_thread_ids() -> tuple[int, ...]:
    """Native ids of the bank worker threads started so far in this process."""
    with _POOL_LOCK:
        return tuple(_WORKER_TIDS)


def _pool(workers: int) -> ThreadPoolExecutor:
    """The process's worker threads for bank batches (at least `workers` of them)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < workers:
            _POOL = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="dea_twin_bank",
                                       initializer=_worker_start)
        return _POOL


def lane_ranges(n_actuators: int, threads: int) -> list[tuple[int, int]]:
    """The contiguous lane ranges of `threads` threads: near-equal, split on multiples of 8
    lanes (a cache line of float64: no two threads write one line), none empty."""
    t = max(1, min(int(threads), -(-n_actuators // 8)))
    cuts = [0] + [min(n_actuators, (n_actuators * i // t + 4) // 8 * 8) for i in range(1, t)]
    cuts.append(n_actuators)
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]


def _kernel_rows(PT: np.ndarray) -> np.ndarray:
    """The kernel's parameter rows: the packed rows (P_ROWS, N), then the reciprocals of the
    mass, J_α and J_β that its right-hand side multiplies by (``1.0 / row``: the values the
    scalar kernel takes once per call, so a lane keeps its single twin's bits)."""
    K = _compiled
    out = np.empty((K.PX_ROWS, PT.shape[1]))
    out[: K.P_ROWS] = PT
    out[K._P_INV_MASS] = 1.0 / PT[K._P_MASS]
    out[K._P_INV_J_A] = 1.0 / PT[K._P_J_A]
    out[K._P_INV_J_B] = 1.0 / PT[K._P_J_B]
    return out


def pure_bank_kernel():
    """The bank kernel module loaded as plain Python (same source, no numba)."""
    return load_pure(_compiled, "dea_twin.bank._kernel_pure")


@dataclass
class BankResult:
    """Outcome of one :meth:`BankIntegrator.advance_held` batch.

    Attributes
    ----------
    n_steps : int
        Steps of the global counter advanced (always the `n` asked for).
    n_done : ndarray of int, shape (N,)
        Steps each actuator actually took: `n_steps` unless it failed (or was
        already frozen) in this batch.
    failures : dict of int to StepFailure
        The actuators that failed in this batch, by index, with the step not taken.
    samples_y : ndarray, shape (m, N, 5)
        State of every actuator after each step whose end index is a multiple of
        `stride`. A frozen actuator repeats its last valid state; its samples at
        steps after its failure step are not part of its trajectory.
    samples_u : ndarray, shape (m, N)
        The held voltage (V) of the step that ended at each sample.
    sample_steps : ndarray of int, shape (m,)
        Global step index k of each sample (state at t = k·dt).
    applied_u : ndarray, shape (n, N), or None
        Behind limiting amplifiers (:mod:`.amplifier`): the voltage each membrane got over
        each step it took (NaN for steps it did not take); None without them (the held
        voltages are what the membranes get).
    """

    n_steps: int
    n_done: np.ndarray
    failures: dict
    samples_y: np.ndarray
    samples_u: np.ndarray
    sample_steps: np.ndarray
    applied_u: np.ndarray | None = None


class BankIntegrator:
    """N actuators stepped together by fixed-step Dormand–Prince with held voltages.

    Parameters
    ----------
    params_list : sequence of Params, length N >= 1
        Each actuator's parameters (heterogeneous allowed).
    dt_s : float
        Step (s), shared by all actuators. Not checked against the stability
        bound; use :func:`dea_twin.integrate.check_dt` per parameter set.
    y0 : array_like, shape (N, 5), optional
        Initial states; each actuator's rest state by default.
    k0 : int
        Initial global step index (t0 = k0·dt).
    tableau : ButcherTableau
        Must be FSAL; Dormand–Prince by default.
    backend : {"auto", "numba", "python"}
        ``auto`` uses numba when it is importable; both give identical bits.
    refine_factor, refine_tol : int, float
        As in :class:`~dea_twin.integrate.FixedStepDP5`: a step whose embedded
        estimate exceeds `refine_tol` is redone in sub-steps (at most `refine_factor`,
        as many as its estimate needs), per actuator.
    threads : int, optional
        Threads that step the actuators, each a contiguous share of them (numba
        backend; :attr:`threads` may be set later). :func:`default_threads` when None.
        Every actuator's bits are the same for any count.

    Notes
    -----
    An actuator whose step would cross a Gent lock, give a non-finite state or a
    non-positive stretch is **frozen** at its last valid state from that step on
    (its status, step and reason in :attr:`failures`); the others go on. Only
    :meth:`reset` (of that actuator or of all) or :meth:`set_full_state` revives it.

    Publishing states at given steps: pass ``stride`` to :meth:`advance_held`
    (samples at every global step index multiple of `stride`, as FixedStepDP5
    does), or split the batches at the publish boundaries and read :attr:`y`.

    Two routes give the same bits (:attr:`route`): ``"soa"``, the kernel vectorised
    over the actuators (:mod:`dea_twin.bank.kernel`), and ``"scalar"``, the scalar
    kernel of FixedStepDP5 run actuator by actuator (the default for N = 1). One
    difference, outside any trajectory: where a stage meets an exactly zero
    divisor (a zero or underflowing stretch), the scalar kernel raises
    ZeroDivisionError and the vectorised one reports a failure for that actuator.
    """

    def __init__(self, params_list: Sequence[Params], dt_s: float, *, y0=None, k0: int = 0,
                 tableau: ButcherTableau = DORMAND_PRINCE, backend: str = "auto",
                 refine_factor: int = REFINE_FACTOR, refine_tol: float = REFINE_TOL,
                 threads: int | None = None) -> None:
        params_list = tuple(params_list)
        if len(params_list) == 0:
            raise ValueError("`params_list` must hold at least one Params")
        for i, p in enumerate(params_list):
            if not isinstance(p, Params):
                raise TypeError(f"`params_list[{i}]` must be a Params, got {type(p).__name__}")
        check_integrator_args(dt_s, tableau, backend, refine_factor, refine_tol, k0)
        self.params = params_list
        self.n_actuators = N = len(params_list)
        self.dt_s = float(dt_s)
        self.tableau = tableau
        self.refine_factor = int(refine_factor)
        self.refine_tol = float(refine_tol)
        self.backend = "numba" if (backend != "python" and _compiled.NUMBA) else "python"
        self._mod = _compiled if self.backend == "numba" else pure_bank_kernel()
        self._smod = _scalar_compiled if self.backend == "numba" else pure_kernel()
        #: "soa" (vectorised over the actuators) or "scalar" (one after the other, the
        #: default up to SCALAR_MAX_N actuators); may be set, both give the same bits.
        self.route = "scalar" if N <= SCALAR_MAX_N else "soa"
        A, B, C, E = tableau.arrays()
        self._NS = NS = tableau.n_stages
        self._A, self._B, self._C, self._E = A, B, C, E
        self._PT = _kernel_rows(np.stack([pack(p) for p in params_list], axis=1))
        if y0 is None:
            self._y_init = np.stack([initial_state(p) for p in params_list], axis=0)
        else:
            self._y_init = self._check_states(y0, "y0")
        # scratch, reused by every call (numba backend)
        self._K = np.zeros((NS * 5, N))
        self._Z = np.zeros((5, N))
        self._S = np.zeros((5, N))
        self._SE = np.zeros((5, N))
        self._EST = np.zeros(N)
        self._BAD = np.zeros(N, dtype=np.int64)
        self._Yc = np.zeros((5, N))
        self._Uc = np.zeros(N)
        self._PTc = np.zeros((_compiled.PX_ROWS, N))
        self._MON1c = np.zeros(N)
        self._BADc = np.zeros(N, dtype=np.int64)
        self._R = np.zeros(N, dtype=np.int64)
        self._RS = np.zeros(N, dtype=np.int64)
        self._Y = np.empty((5, N))
        self._F = np.zeros((5, N))
        self._UF = np.full(N, math.nan)
        self._ST = np.zeros(N, dtype=np.int64)
        self._FK = np.zeros(N, dtype=np.int64)
        self._MON0 = np.zeros(N)
        self._MON1 = np.full(N, math.inf)
        self._no_y = np.zeros((5, N))  # out rows of a call that records nothing
        self._no_u = np.zeros((1, N))
        self._scalar_scratch = None
        self.failures: list[StepFailure | None] = [None] * N
        #: The actuators' amplifiers (:class:`~dea_twin.bank.amplifier.BankAmplifier`) when
        #: any of them sets a limit, else None: the held voltages go to the membranes.
        self.amplifier = (BankAmplifier(params_list, self.dt_s)
                          if any(p.amplifier_limited for p in params_list) else None)
        self.threads = default_threads(N) if threads is None else threads
        self.k = int(k0)
        self.reset(k0=k0)

    @property
    def threads(self) -> int:
        """Threads the actuators are stepped on (an integer >= 1; the bits never depend on it)."""
        return self._threads

    @threads.setter
    def threads(self, value) -> None:
        if not (is_integer(value) and value >= 1):
            raise ValueError(f"`threads` must be an integer >= 1, got {value!r}")
        self._threads = int(value)
        self._ranges = lane_ranges(self.n_actuators, self._threads)

    def _check_states(self, y, name: str) -> np.ndarray:
        arr = np.array(y, dtype=np.float64)
        if arr.shape != (self.n_actuators, N_STATES):
            raise ValueError(f"`{name}` must have shape ({self.n_actuators}, {N_STATES}), "
                             f"got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"all components of the initial states `{name}` must be finite")
        return arr

    def _index(self, i) -> int:
        if not is_integer(i):
            raise TypeError(f"actuator index `i` must be an integer, got {i!r}")
        if not -self.n_actuators <= i < self.n_actuators:
            raise IndexError(f"actuator index `i` = {i} is out of range for "
                             f"{self.n_actuators} actuators")
        return int(i) % self.n_actuators

    # -- state ------------------------------------------------------------------
    def reset(self, i: int | None = None, *, k0: int | None = None, y0=None) -> None:
        """Restore the initial state (or `y0`) of all actuators or of actuator `i`.

        Clears the failure and the monitors of the actuators reset and marks their
        FSAL derivative unknown (the next step evaluates stage 1).

        Parameters
        ----------
        i : int, optional
            One actuator; all of them when None.
        k0 : int, optional
            New global step index (only when resetting all).
        y0 : array_like, shape (N, 5), or (5,) with `i`; optional
            New initial state(s), kept for later resets.
        """
        if i is None:
            if y0 is not None:
                self._y_init = self._check_states(y0, "y0")
            if k0 is not None:
                if not is_integer(k0):
                    raise ValueError(f"`k0` must be an integer, got {k0!r}")
                self.k = int(k0)
            lanes = range(self.n_actuators)
        else:
            if k0 is not None:
                raise ValueError("`k0` applies to the whole bank: reset one actuator without it")
            a = self._index(i)
            if y0 is not None:
                row = np.array(y0, dtype=np.float64)
                if row.shape != (N_STATES,) or not np.all(np.isfinite(row)):
                    raise ValueError(f"`y0` for one actuator must be {N_STATES} finite values")
                self._y_init[a] = row
            lanes = [a]
        for a in lanes:
            self._Y[:, a] = self._y_init[a]
            self._F[:, a] = 0.0
            self._UF[a] = math.nan
            self._ST[a] = _compiled.OK
            self._FK[a] = 0
            self.failures[a] = None
        if self.amplifier is not None:
            self.amplifier.reset(list(lanes))
        self.monitor_reset(i)

    def monitor_reset(self, i: int | None = None) -> None:
        """Reset the monitors (max error estimate, min Gent denominator) of all or of `i`."""
        if i is None:
            self._MON0[:] = 0.0
            self._MON1[:] = math.inf
        else:
            a = self._index(i)
            self._MON0[a] = 0.0
            self._MON1[a] = math.inf

    @property
    def y(self) -> np.ndarray:
        """Current states, shape (N, 5) (a copy). Column-major, as the rows are kept: each
        component across the actuators is contiguous, and the bank's message arrays, made a
        column at a time, take half the time they take from a row-major copy."""
        return self._Y.copy().T

    @property
    def f(self) -> np.ndarray:
        """dy/dt at the current states from the last step (FSAL), shape (N, 5) (a copy),
        column-major as :attr:`y`."""
        return self._F.copy().T

    @property
    def u_f(self) -> np.ndarray:
        """Voltage (V) each row of :attr:`f` was computed with (NaN: unknown), shape (N,)."""
        return self._UF.copy()

    @property
    def t_s(self) -> float:
        """Current time k·dt (s)."""
        return self.k * self.dt_s

    @property
    def status(self) -> np.ndarray:
        """Per-actuator status code, shape (N,): 0 running, else the kernel's failure code."""
        return self._ST.copy()

    @property
    def max_error_estimate(self) -> np.ndarray:
        """Per-actuator largest local error estimate since its monitor reset, shape (N,)."""
        return self._MON0.copy()

    @property
    def min_gent_denominator(self) -> np.ndarray:
        """Per-actuator smallest Gent denominator since its monitor reset, shape (N,)."""
        return self._MON1.copy()

    def get_full_state(self, i: int) -> np.ndarray:
        """[y (5), f (5), u_f, k, U_applied] of actuator `i`: FixedStepDP5's layout.

        ``FixedStepDP5(params_i, dt).set_full_state(bank.get_full_state(i))`` continues
        the actuator bit for bit as a single twin (U_applied: its amplifier's last voltage).
        """
        a = self._index(i)
        u_amp = 0.0 if self.amplifier is None else float(self.amplifier.u_last[a])
        return np.concatenate([self._Y[:, a], self._F[:, a],
                               [self._UF[a], float(self.k), u_amp]])

    def set_full_state(self, i: int, full) -> None:
        """Set actuator `i` from a [y, f, u_f, k, U_applied] (e.g. FixedStepDP5.get_full_state();
        12 entries without U_applied are read as :meth:`FixedStepDP5.set_full_state` reads them).

        Its k must be the bank's step index. Clears the actuator's failure; keeps its monitors
        and its amplifier's counters.
        """
        a = self._index(i)
        arr = np.array(full, dtype=np.float64)
        if arr.shape not in ((FULL_STATE_SIZE,), (FULL_STATE_SIZE - 1,)):
            raise ValueError(f"`full` must have {FULL_STATE_SIZE} entries [y, f, u_f, k, "
                             f"U_applied] (or the first 12), got shape {arr.shape}")
        if int(arr[11]) != self.k:
            raise ValueError(f"`full` is at step {int(arr[11])}, the bank at step {self.k}")
        if not np.all(np.isfinite(arr[:5])):
            raise ValueError("the state in `full` must be finite")
        self._Y[:, a] = arr[:5]
        self._F[:, a] = arr[5:10]
        self._UF[a] = arr[10]
        self._ST[a] = _compiled.OK
        self._FK[a] = 0
        self.failures[a] = None
        if self.amplifier is not None:
            self.amplifier.set_last(a, arr[12] if arr.shape[0] == FULL_STATE_SIZE
                                    else applied_from_u_f(arr[10]))

    def freeze(self, i: int) -> None:
        """Freeze actuator `i` at its current state (a fault found outside the kernel, e.g. a
        Gent margin): it takes no further steps until :meth:`reset` or :meth:`set_full_state`."""
        a = self._index(i)
        if self._ST[a] == _compiled.OK:
            self._ST[a] = _compiled.GENT_LOCK
            self._FK[a] = self.k

    def single(self, i: int, *, backend: str | None = None) -> FixedStepDP5:
        """A FixedStepDP5 for actuator `i`, continuing from its current full state."""
        ig = FixedStepDP5(self.params[self._index(i)], self.dt_s, tableau=self.tableau,
                          backend=backend or self.backend, refine_factor=self.refine_factor,
                          refine_tol=self.refine_tol)
        ig.set_full_state(self.get_full_state(i))
        return ig

    # -- stepping ---------------------------------------------------------------
    def advance_held(self, u_V, n: int | None = None, *, stride: int = 0) -> BankResult:
        """Advance the bank with each actuator's voltage held over each step.

        Parameters
        ----------
        u_V : array_like, shape (N,) or (n, N)
            One voltage (V) per actuator held for all `n` steps, or one per step
            and actuator.
        n : int, optional
            Number of steps (required with shape (N,)).
        stride : int
            Record the states every `stride` steps of the global step index (0: never).

        Returns
        -------
        BankResult
        """
        N = self.n_actuators
        u = np.ascontiguousarray(u_V, dtype=np.float64)
        if u.ndim == 1:
            if u.shape[0] != N:
                raise ValueError(f"`u_V` must have shape ({N},) or (n, {N}), got {u.shape}")
            if n is None:
                raise ValueError("`n` is required when `u_V` has one voltage per actuator")
            per_step = False
            u = u.reshape(1, N)
        elif u.ndim == 2:
            if u.shape[1] != N:
                raise ValueError(f"`u_V` must have shape ({N},) or (n, {N}), got {u.shape}")
            if n is not None and n != u.shape[0]:
                raise ValueError(f"`n` = {n} does not match len(`u_V`) = {u.shape[0]}")
            n = u.shape[0]
            per_step = True
        else:
            raise ValueError(f"`u_V` must have shape ({N},) or (n, {N}), got {u.shape}")
        if not is_integer(n) or n < 0:
            raise ValueError(f"`n` must be an integer >= 0, got {n!r}")
        n = int(n)
        if not np.isfinite(u).all():
            raise ValueError("held voltages `u_V` must be finite")
        if not is_integer(stride) or stride < 0:
            raise ValueError(f"`stride` must be an integer >= 0, got {stride!r}")
        stride = int(stride)
        if self.amplifier is not None:
            return self.amplifier.advance(self, u, per_step, n, stride)
        return self._advance_held(u, per_step, n, stride)

    def _advance_held(self, u: np.ndarray, per_step: bool, n: int, stride: int) -> BankResult:
        """:meth:`advance_held` of validated arguments, `u` (1 or n, N) what the membranes get."""
        N = self.n_actuators
        k0 = self.k
        m = (k0 + n) // stride - k0 // stride if stride > 0 else 0
        if m:
            out_y = np.zeros((m * 5, N))
            out_u = np.zeros((m, N))
        else:  # nothing is recorded
            out_y, out_u = self._no_y, self._no_u
        nd = np.zeros(N, dtype=np.int64)
        st_before = self._ST.copy()
        n_fail = 0
        if n > 0:
            if self.route == "scalar":
                n_fail = self._run_scalar(k0, n, u, per_step, stride, m, out_y, out_u, nd)
            else:
                n_fail = self._run(k0, n, u, per_step, stride, out_y, out_u, nd)
        self.k = k0 + n
        failures = {}
        if n_fail:
            for a in np.flatnonzero(self._ST != st_before):
                a = int(a)
                kf = int(self._FK[a])
                code = int(self._ST[a])
                uf = float(u[kf - k0, a] if per_step else u[0, a])
                failures[a] = StepFailure(step=kf, t_s=kf * self.dt_s,
                                          state=tuple(self._Y[:, a].tolist()), voltage_V=uf,
                                          code=code, reason=STATUS_MESSAGES[code])
                self.failures[a] = failures[a]
        if m:
            samples = out_y.reshape(m, 5, N).transpose(0, 2, 1).copy()
            first = ((k0 // stride) + 1) * stride
            steps = first + stride * np.arange(m, dtype=np.int64)
            return BankResult(n, nd, failures, samples, out_u, steps)
        return BankResult(n, nd, failures, np.empty((0, N, 5)), np.empty((0, N)),
                          np.empty(0, dtype=np.int64))

    def _run(self, k0, n, u, per_step, stride, out_y, out_u, nd) -> int:
        if not u.flags.writeable:   # a read-only array is another numba signature: a compile
            u = u.copy()
        args = (self._Y, self._F, self._UF, self._ST, self._FK, nd, self._MON0, self._MON1,
                self._PT, u)
        scratch = (self._K, self._Z, self._S, self._SE, self._EST, self._BAD, self._Yc,
                   self._Uc, self._PTc, self._MON1c, self._BADc, self._R, self._RS)
        tab = (self._A, self._B, self._E, self._NS)
        if self.backend == "numba":
            run = self._mod.run_bank

            def part(lo, hi):
                return run(lo, hi, BLOCK, k0, n, self.dt_s, *args, per_step, *tab, stride, out_y,
                           out_u, self.refine_factor, self.refine_tol, *scratch)[1]

            ranges = self._ranges
            if len(ranges) == 1:
                return part(*ranges[0])
            # the kernel releases the GIL: the other ranges on worker threads, the first here
            futs = [_pool(len(ranges) - 1).submit(part, lo, hi) for lo, hi in ranges[1:]]
            n_fail = part(*ranges[0])
            return n_fail + sum(f.result() for f in futs)
        # plain Python: rows as lists (numpy scalars are slow), copied back afterwards; the
        # ranges one after the other (the same split as the threads')
        la = [x.tolist() for x in args]
        ls = [x.tolist() for x in scratch]
        lo_y, lo_u = out_y.tolist(), out_u.tolist()
        ltab = (self._A.tolist(), self._B.tolist(), self._E.tolist(), self._NS)
        n_fail = 0
        for lo, hi in self._ranges:
            n_fail += self._mod.run_bank(lo, hi, BLOCK, k0, n, self.dt_s, *la, per_step, *ltab,
                                         stride, lo_y, lo_u, self.refine_factor, self.refine_tol,
                                         *ls)[1]
        for dst, src in zip(args[:8], la[:8]):
            dst[...] = src
        out_y[...] = lo_y
        out_u[...] = lo_u
        return n_fail

    def _run_scalar(self, k0, n, u, per_step, stride, m, out_y, out_u, nd) -> int:
        """The scalar kernel, actuator by actuator; samples after a failure repeat its state."""
        N, NS = self.n_actuators, self._NS
        py = self.backend == "python"
        if self._scalar_scratch is None:
            PA = np.ascontiguousarray(self._PT[:_compiled.P_ROWS].T)
            self._scalar_scratch = (PA, np.empty(11), np.empty(2),
                                    np.zeros(NS * 5), np.zeros(15), np.zeros(1), np.zeros(0))
        PA, state, mon, Ks, Ys, dummy, no_err = self._scalar_scratch
        oy = np.zeros(max(m, 1) * 5)
        ou = np.zeros(max(m, 1))
        first = ((k0 // stride) + 1) * stride if m else 0
        A, B, C, E = self._A, self._B, self._C, self._E
        n_fail = 0
        for a in range(N):
            n_out = 0
            if self._ST[a] == _compiled.OK:
                state[:5] = self._Y[:, a]
                state[5:10] = self._F[:, a]
                state[10] = self._UF[a]
                mon[0] = self._MON0[a]
                mon[1] = self._MON1[a]
                ucol = np.ascontiguousarray(u[:, a]) if per_step else np.full(n, u[0, a])
                if py:
                    sl, ml, yl, ul = state.tolist(), mon.tolist(), oy.tolist(), ou.tolist()
                    done, status, n_out = self._smod.run(
                        sl, k0, n, self.dt_s, PA[a].tolist(), A.tolist(), B.tolist(),
                        C.tolist(), E.tolist(), NS, _scalar_compiled.W_HELD, [0.0], [0.0], [0.0],
                        1, ucol.tolist(), stride, yl, ul, ml, [], self.refine_factor,
                        self.refine_tol, [0.0] * (NS * 5), [0.0] * 15)
                    state[:], mon[:], oy[:], ou[:] = sl, ml, yl, ul
                else:
                    done, status, n_out = self._smod.run(
                        state, k0, n, self.dt_s, PA[a], A, B, C, E, NS, _scalar_compiled.W_HELD,
                        dummy, dummy, dummy, 1, ucol, stride, oy, ou, mon, no_err,
                        self.refine_factor, self.refine_tol, Ks, Ys)
                self._Y[:, a] = state[:5]
                self._F[:, a] = state[5:10]
                self._UF[a] = state[10]
                self._MON0[a] = mon[0]
                self._MON1[a] = mon[1]
                nd[a] = done
                if status != _compiled.OK:
                    self._ST[a] = status
                    self._FK[a] = k0 + done
                    n_fail += 1
                if n_out:
                    out_y[: n_out * 5, a] = oy[: n_out * 5]
                    out_u[:n_out, a] = ou[:n_out]
            for j in range(n_out, m):  # frozen: the last valid state, the commanded voltage
                out_y[j * 5: j * 5 + 5, a] = self._Y[:, a]
                i = first + j * stride - 1 - k0
                out_u[j, a] = u[i, a] if per_step else u[0, a]
        return n_fail
