"""Fixed-step Dormand–Prince integration of the KV-GM model.

:class:`FixedStepDP5` is a small state machine around the compiled kernel in
:mod:`dea_twin.kernel`: it owns the state, the integer step counter k (time is
always ``k * dt``, never accumulated), the FSAL derivative and the monitors, and
it advances in batches of steps. Two input modes:

* **waveform** — U(t) known in advance (``simulate``, sweeps) is evaluated at the
  stage times, so the method keeps its 5th order;
* **held** — commands from outside (the ROS node, replay) are zero-order-held
  over each step; when the held value changes the first stage is recomputed,
  since the FSAL derivative was taken with the old voltage.

A step that would cross a Gent lock, produce a non-finite state or a
non-positive stretch is not taken; the integrator stops in a failed status that
reports the time, the state and the reason (:class:`StepFailure`).

The numba and pure-Python kernels give bit-identical results, and so does any
split of a run into batches.
"""
from __future__ import annotations

import importlib.util
import math
import sys
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import kernel as _compiled
from .model import (N_STATES, Params, initial_state, jacobian, lock_stretch, pack,
                    relaxed_equilibrium)
from .tableau import DORMAND_PRINCE, ButcherTableau

__all__ = ["check_integrator_args", "is_integer", "is_real", "FixedStepDP5", "StepFailure", "StepSizeError", "StabilityBound", "stability_bound",
           "check_dt", "default_dt", "DtChoice", "pure_kernel", "numba_available",
           "STATUS_MESSAGES", "STATUS_NAMES", "STATUSES", "FULL_STATE_SIZE", "applied_from_u_f"]

#: The kernels' failure codes: (status name, message).
STATUSES = {
    _compiled.GENT_LOCK: ("gent_lock", "the step would cross a Gent lock (a denominator reached 0)"),
    _compiled.NON_FINITE: ("non_finite", "the step produced a non-finite state"),
    _compiled.NON_PHYSICAL: ("non_physical", "the step produced a non-positive stretch"),
    _compiled.DIELECTRIC_BREAKDOWN: (
        "dielectric_breakdown", "dielectric breakdown: the true field U·λ²/H of the step's end "
                                "state reached the breakdown field E_B(λ) (margin >= 1)"),
}
STATUS_MESSAGES = {code: message for code, (_, message) in STATUSES.items()}
STATUS_NAMES = {code: name for code, (name, _) in STATUSES.items()}

def load_pure(module, name: str):
    """`module`'s source executed a second time as plain Python, as module `name`.

    The kernels read their module name to skip numba (``*_pure``), so the same source
    gives the bit-identical fallback. Loaded once; later calls return the same module.
    """
    mod = sys.modules.get(name)
    if mod is None:
        spec = importlib.util.spec_from_file_location(name, module.__file__)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return mod


#: Most sub-steps for a step whose embedded error estimate exceeds REFINE_TOL (see FixedStepDP5).
REFINE_FACTOR = 8
REFINE_TOL = 1e-7


def pure_kernel():
    """The kernel module loaded as plain Python (same source, no numba)."""
    return load_pure(_compiled, "dea_twin._kernel_pure")


def numba_available() -> bool:
    """True when the compiled kernel is in use by default."""
    return _compiled.NUMBA


class StepSizeError(ValueError):
    """A step size is beyond the explicit stability bound of the loaded parameters."""


@dataclass(frozen=True)
class StepFailure:
    """Why the integrator stopped: the step k (from t = k·dt) was not taken."""

    step: int
    t_s: float
    state: tuple
    voltage_V: float
    code: int
    reason: str

    @property
    def status(self) -> str:
        """The failure's name (``gent_lock``, ``dielectric_breakdown``, ...)."""
        return STATUS_NAMES.get(self.code, f"status_{self.code}")

    def __str__(self) -> str:
        y = ", ".join(f"{v:.9g}" for v in self.state)
        return (f"step {self.step} at t = {self.t_s:.9g} s (U = {self.voltage_V:.6g} V) "
                f"not taken: {self.reason}; state [{y}]")


@dataclass(slots=True, frozen=True)
class RunResult:
    """Outcome of one batch: steps done, samples recorded and the failure, if any (frozen:
    a batch that records nothing may return one shared result per step count)."""

    n_done: int
    samples_y: np.ndarray   # shape (m, 5)
    samples_u: np.ndarray   # shape (m,)
    sample_steps: np.ndarray  # step index at each sample, shape (m,)
    failure: StepFailure | None
    err_steps: np.ndarray | None
    #: The voltage the membrane got over each step taken (V), behind a limiting amplifier
    #: (None without one: then it is the held or waveform voltage itself).
    applied_u: np.ndarray | None = None


#: Length of :meth:`FixedStepDP5.get_full_state`: [y (5), f (5), u_f, k, U_applied].
FULL_STATE_SIZE = 13


def applied_from_u_f(u_f: float) -> float:
    """The amplifier's last voltage of a 12-entry full state: u_f where finite, else 0 V."""
    return float(u_f) if math.isfinite(u_f) else 0.0


#: numpy's float64 dtype: the one a voltage array of the kernel's signature has (`is` is
#: the cheap test of advance_held's per-batch path)
_F64 = np.dtype(np.float64)
# the samples of every batch that records none (empty: nothing to share but the shape)
_NO_Y, _NO_U, _NO_STEPS = np.empty((0, 5)), np.empty(0), np.empty(0, dtype=np.int64)


def is_integer(value) -> bool:
    """True for a Python or numpy integer, not a bool (``True`` is no step count)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_real(value) -> bool:
    """True for a Python or numpy real number, not a bool."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)))


def _held_kernel(n_stages: int):
    """The held, unrecorded batch call for a tableau of `n_stages` (the unrolled loop's own
    for 7: numba then compiles that loop alone)."""
    return _compiled.run_held_ws7 if n_stages == 7 else _compiled.run_held_ws


def check_integrator_args(dt_s, tableau: ButcherTableau, backend: str, refine_factor,
                          refine_tol, k0=0) -> None:
    """The argument checks of every fixed-step integrator (single twin and bank alike).

    Raises
    ------
    ValueError
        Naming the argument and what it must be.
    """
    if not (is_real(dt_s) and math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"`dt_s` must be positive and finite, got {dt_s!r}")
    if not tableau.fsal:
        raise ValueError(f"tableau {tableau.name!r} is not FSAL; this integrator needs FSAL")
    if backend not in ("auto", "numba", "python"):
        raise ValueError(f"`backend` must be 'auto', 'numba' or 'python', got {backend!r}")
    if backend == "numba" and not _compiled.NUMBA:
        raise ValueError("`backend='numba'` requested but numba is not available; "
                         "install numba or use backend='python'")
    if not (is_integer(refine_factor) and refine_factor >= 1):
        raise ValueError(f"`refine_factor` must be an integer >= 1, got {refine_factor!r}")
    if not (is_real(refine_tol) and math.isfinite(refine_tol) and refine_tol > 0):
        raise ValueError(f"`refine_tol` must be positive and finite, got {refine_tol!r}")
    if not is_integer(k0):
        raise ValueError(f"`k0` must be an integer, got {k0!r}")


class FixedStepDP5:
    """Fixed-step explicit Runge–Kutta integrator for the KV-GM model.

    Parameters
    ----------
    params : Params
        The model parameters.
    dt_s : float
        Step (s). Not checked here against the stability bound; use :func:`check_dt`.
    y0 : array_like, shape (5,), optional
        Initial state; the rest state of `params` by default.
    k0 : int
        Initial step index (t0 = k0·dt).
    tableau : ButcherTableau
        Must be FSAL; Dormand–Prince by default.
    backend : {"auto", "numba", "python"}
        ``auto`` uses numba when it is importable.
    refine_factor : int
        A step whose embedded error estimate exceeds `refine_tol` is taken again in
        equal sub-steps, at most this many (1: a plain fixed-step method): the fewest of
        2, 4, 8, ... whose summed error estimate/n⁴ is within `refine_tol`
        (:func:`dea_twin.kernel.refine_subs`). Outputs stay on the grid t = k·dt and the
        result is still deterministic: the decision depends only on the state and the
        input.
    refine_tol : float
        Threshold on the per-step estimate (see :attr:`max_error_estimate`).

    Notes
    -----
    Why refine at all: right after a jump of the input the fast Kelvin–Voigt mode
    (about −1.5e4 1/s on ``vhb4910``, h·μ ≈ −1.5 at dt = 1e-4 s) is excited, and a
    full explicit step, though stable, resolves it poorly: the first steps after a
    3 kV jump carry up to 5e-6 in λ. Eight sub-steps on those few steps bring it
    below 1e-9; elsewhere the estimate stays far below the threshold and nothing
    changes.
    """

    def __init__(self, params: Params, dt_s: float, *, y0: Sequence[float] | None = None,
                 k0: int = 0, tableau: ButcherTableau = DORMAND_PRINCE,
                 backend: str = "auto", refine_factor: int = REFINE_FACTOR,
                 refine_tol: float = REFINE_TOL) -> None:
        check_integrator_args(dt_s, tableau, backend, refine_factor, refine_tol, k0)
        self.refine_factor = int(refine_factor)
        self.refine_tol = float(refine_tol)
        self.params = params
        self.dt_s = float(dt_s)
        self.tableau = tableau
        self.backend = "numba" if (backend != "python" and _compiled.NUMBA) else "python"
        self._mod = _compiled if self.backend == "numba" else pure_kernel()
        A, B, C, E = tableau.arrays()
        self._NS = tableau.n_stages
        P = pack(params)
        self._ws = None
        if self.backend == "python":
            self._arr = dict(P=P.tolist(), A=A.tolist(), B=B.tolist(), C=C.tolist(), E=E.tolist())
            self._K = [0.0] * (self._NS * 5)
            self._Y = [0.0] * 15
        else:
            # one workspace for the kernel's arrays (kernel.run_ws): the state, monitors,
            # parameters, tableau and scratch below are views of it
            NS = self._NS
            sizes = (P.size, NS * NS, NS, NS, NS, NS * 5, 15)
            offs = np.cumsum((_compiled.WS_ARRAYS,) + sizes)
            ws = np.zeros(int(offs[-1]))
            ws[_compiled.WS_DT] = self.dt_s
            ws[_compiled.WS_TOL] = self.refine_tol
            views = [ws[o:o + m] for o, m in zip(offs[:-1], sizes)]
            for v, src in zip(views, (P, A, B, C, E)):
                v[:] = src
            self._arr = dict(zip("PABCE", views[:5]))
            self._K, self._Y = views[5], views[6]
            self._ws = ws
            self._st = ws[_compiled.WS_STATE:_compiled.WS_STATE + 11]
            self._mn = ws[_compiled.WS_MON:_compiled.WS_MON + 2]
            self._iw = np.array([NS, self.refine_factor, offs[0], P.size, *offs[1:7]],
                                dtype=np.int64)
            # out rows of a batch that records nothing, and the held mode's waveform
            self._no_out = (np.zeros(5), np.zeros(1), np.zeros(0))
            self._no_wave = np.zeros(1)
        # advance_held's one compiled call (no amplifier: its loop needs the stretch per step);
        # a 7-stage tableau's compiles the unrolled loop alone
        self._held_ws = None if params.amplifier_limited else self._ws
        self._held_run = None if self._held_ws is None else _held_kernel(self._NS)
        self._done = {}   # steps done -> the result of a batch that took them and recorded none
        # the amplifier: [S·dt (V), I_max·dt (C), the voltage applied last (V)], inf: unlimited
        self._amp = np.array([
            math.inf if params.amplifier_slew_V_s is None else params.amplifier_slew_V_s * self.dt_s,
            math.inf if params.amplifier_current_A is None else params.amplifier_current_A * self.dt_s,
            0.0])
        self._amp_cnt = np.zeros(2, dtype=np.int64)
        self._y_init = (initial_state(params) if y0 is None
                        else np.array(y0, dtype=np.float64).reshape(N_STATES))
        if not np.all(np.isfinite(self._y_init)):
            raise ValueError("all components of the initial state `y0` must be finite")
        self.reset(k0=k0)

    # -- state ------------------------------------------------------------------
    def reset(self, *, k0: int | None = None, y0: Sequence[float] | None = None) -> None:
        """Restore the initial state (or `y0`) and clear monitors and failure."""
        if y0 is not None:
            self._y_init = np.array(y0, dtype=np.float64).reshape(N_STATES)
        self._state = np.empty(11)
        self._state[:5] = self._y_init
        self._state[5:10] = 0.0
        self._state[10] = math.nan  # f unknown: the first step evaluates stage 1
        if k0 is not None:
            self.k = int(k0)
        self.failure: StepFailure | None = None
        self._amp[2] = 0.0          # U_{-1} = 0: the rest state
        self._amp_cnt[:] = 0
        self.monitor_reset()

    def monitor_reset(self) -> None:
        """Reset the running monitors (max error estimate, min Gent denominator)."""
        self._mon = np.array([0.0, math.inf])

    # The state [y, f, u_f] and the monitors live in the kernel's workspace on the numba
    # backend (kernel.run_ws reads them there): assigning either copies into it.
    @property
    def _state(self) -> np.ndarray:
        return self._st

    @_state.setter
    def _state(self, value) -> None:
        if self._ws is None:
            self._st = np.array(value, dtype=np.float64)
        else:
            self._st[:] = value

    @property
    def _mon(self) -> np.ndarray:
        return self._mn

    @_mon.setter
    def _mon(self, value) -> None:
        if self._ws is None:
            self._mn = np.array(value, dtype=np.float64)
        else:
            self._mn[:] = value

    @property
    def y(self) -> np.ndarray:
        """Current state, shape (5,) (a copy)."""
        return self._state[:5].copy()

    @property
    def f(self) -> np.ndarray:
        """dy/dt at the current state from the last step (NaN-free only after a step)."""
        return self._state[5:10].copy()

    @property
    def t_s(self) -> float:
        """Current time k·dt (s)."""
        return self.k * self.dt_s

    @property
    def max_error_estimate(self) -> float:
        """Largest embedded local error estimate since the last monitor reset.

        Per step, max over the states of |y5 − y4| / max(1, |y|) (mixed absolute/relative).
        """
        return float(self._mon[0])

    @property
    def min_gent_denominator(self) -> float:
        """Smallest Gent denominator met at any stage since the last monitor reset (1 = unloaded, 0 = lock)."""
        return float(self._mon[1])

    @property
    def amplifier_limited(self) -> bool:
        """True when the parameters set a slew-rate or current limit (the stepping goes through it)."""
        return self.params.amplifier_limited

    @property
    def held_kernel(self):
        """The compiled kernel that :meth:`advance_held` runs when it records nothing (a
        node's every batch, and a first step's compile: :func:`dea_twin.jitcache.kernels_for`)."""
        return _compiled.run_amp if self.amplifier_limited else _held_kernel(self._NS)

    @property
    def u_applied(self) -> float:
        """The voltage (V) the amplifier applied over the last step taken (0 after a reset)."""
        return float(self._amp[2])

    @u_applied.setter
    def u_applied(self, value: float) -> None:
        self._amp[2] = float(value)

    @property
    def slew_limited_steps(self) -> int:
        """Steps taken slew-rate limited since the last reset."""
        return int(self._amp_cnt[0])

    @property
    def current_limited_steps(self) -> int:
        """Steps taken current limited since the last reset."""
        return int(self._amp_cnt[1])

    def get_full_state(self) -> np.ndarray:
        """[y (5), f (5), u_f, k, U_applied], for checkpointing; see :meth:`set_full_state`.

        ``U_applied`` is :attr:`u_applied`, the voltage the amplifier applied over the last
        step (0 unless the amplifier is limited): the next limited step starts from it.
        """
        return np.concatenate([self._state, [float(self.k), float(self._amp[2])]])

    def set_full_state(self, full: np.ndarray) -> None:
        """Continue from a :meth:`get_full_state` (bit for bit as the run it was taken from).

        A 12-entry [y, f, u_f, k] (the layout before ``U_applied``) takes the amplifier's last
        voltage as u_f where it is finite (the voltage of the last step taken), else 0 V.
        Clears the failure; keeps the monitors and the amplifier's counters.
        """
        arr = np.array(full, dtype=np.float64).reshape(-1)
        if arr.shape[0] not in (FULL_STATE_SIZE - 1, FULL_STATE_SIZE):
            raise ValueError(f"`full` must have {FULL_STATE_SIZE} entries [y, f, u_f, k, "
                             f"U_applied] (or the first 12), got {arr.shape[0]}")
        self._state = arr[:11].copy()
        self.k = int(arr[11])
        self._amp[2] = (arr[12] if arr.shape[0] == FULL_STATE_SIZE
                        else applied_from_u_f(arr[10]))
        self.failure = None

    # -- stepping ---------------------------------------------------------------
    def _call(self, n: int, code: int, wp, tt, tu, nT: int, u_steps, stride: int,
              n_out_max: int, store_err: bool) -> RunResult:
        if self.failure is not None:
            raise RuntimeError("attempt to step a failed integrator; call reset() first "
                               f"({self.failure})")
        k0 = self.k
        if self._ws is not None and n_out_max == 0 and not store_err:
            # the common call of a node: nothing recorded, one compiled call of few arguments
            # (the waveform's arrays are not read in held mode, nor written ever)
            out_y, out_u, err = self._no_out
            done, status, _ = _compiled.run_ws(self._ws, self._iw, k0, n, code, nT, stride,
                                               u_steps, wp, tt, tu, out_y, out_u, err)
            self.k = k0 + done
            if status != _compiled.OK:
                return self._failed(done, status, code, wp, tt, tu, nT, u_steps, k0, stride,
                                    out_y, out_u, 0, None)
            return RunResult(done, _NO_Y, _NO_U, _NO_STEPS, None, None)
        out_y = np.zeros(max(n_out_max, 1) * 5)
        out_u = np.zeros(max(n_out_max, 1))
        err = np.zeros(n if store_err else 0)
        a = self._arr
        if self.backend == "python":
            state = self._state.tolist()
            mon = self._mon.tolist()
            errl = err.tolist()
            done, status, n_out = self._mod.run(
                state, k0, n, self.dt_s, a["P"], a["A"], a["B"], a["C"], a["E"], self._NS,
                code, wp, tt, tu, nT, u_steps, stride, out_y, out_u, mon, errl,
                self.refine_factor, self.refine_tol, self._K, self._Y)
            self._state[:] = state
            self._mon[:] = mon
            if store_err:
                err[:] = errl
        else:
            done, status, n_out = self._mod.run(
                self._state, k0, n, self.dt_s, a["P"], a["A"], a["B"], a["C"], a["E"], self._NS,
                code, wp, tt, tu, nT, u_steps, stride, out_y, out_u, self._mon, err,
                self.refine_factor, self.refine_tol, self._K, self._Y)
        self.k = k0 + int(done)
        return self._failed(int(done), int(status), code, wp, tt, tu, nT, u_steps, k0, stride,
                            out_y, out_u, int(n_out), err if store_err else None)

    def _failed(self, done, status, code, wp, tt, tu, nT, u_steps, k0, stride, out_y, out_u,
                n_out, err) -> RunResult:
        """The RunResult of a batch (its failure recorded when `status` is one)."""
        failure = None
        if status != _compiled.OK:
            kf = self.k
            if code < 0:
                uf = float(u_steps[done])
            else:
                pk = pure_kernel()
                t = kf * self.dt_s
                piece = pk.wave_piece(code, list(wp), list(tt), nT, t + 0.5 * self.dt_s)
                uf = pk.wave_eval(code, list(wp), list(tt), list(tu), nT, piece, t)
            failure = StepFailure(step=kf, t_s=kf * self.dt_s, state=tuple(self._state[:5].tolist()),
                                  voltage_V=uf, code=status, reason=STATUS_MESSAGES[status])
            self.failure = failure
        samples = out_y[: n_out * 5].reshape(n_out, 5).copy()
        steps = _sample_steps(k0, stride, n_out)
        return RunResult(done, samples, out_u[:n_out].copy(), steps, failure,
                         None if err is None else err[:done])

    def advance_held(self, u_V, n: int | None = None, *, stride: int = 0,
                     store_err: bool = False) -> RunResult:
        """Advance with the voltage held constant over each step.

        Parameters
        ----------
        u_V : float or array_like, shape (n,)
            One voltage (V) for all `n` steps, or one per step.
        n : int, optional
            Number of steps (required when `u_V` is a scalar).
        stride : int
            Record the state every `stride` steps of the global step index (0: never; a
            negative value records the step before each multiple of ``-stride`` as well).
        store_err : bool
            Return the per-step error estimates.
        """
        if (type(u_V) is np.ndarray and u_V.dtype is _F64 and u_V.ndim == 1
                and u_V.flags.carray):
            u = u_V   # already what the kernel takes (C-contiguous, aligned and writeable: a
            #           read-only array would be another numba signature, a compile)
            if n is not None and n != u.shape[0]:
                raise ValueError(f"`n` = {n} does not match len(`u_V`) = {u.shape[0]}")
            n = u.shape[0]
        elif np.ndim(u_V) == 0:
            if n is None:
                raise ValueError("`n` is required when `u_V` is a scalar")
            u = np.full(int(n), float(u_V))
        else:
            u = np.ascontiguousarray(u_V, dtype=np.float64)
            if not u.flags.writeable:   # read-only: another numba signature, a compile
                u = u.copy()
            if n is not None and n != u.shape[0]:
                raise ValueError(f"`n` = {n} does not match len(`u_V`) = {u.shape[0]}")
            n = u.shape[0]
        if n < 0:
            raise ValueError(f"`n` must be >= 0, got {n}")
        ws = self._held_ws
        if ws is not None and not stride and not store_err:
            # the call of a node, once per batch: one compiled call of five arguments that
            # also checks the voltages, and nothing recorded
            if self.failure is not None:
                raise RuntimeError("attempt to step a failed integrator; call reset() first "
                                   f"({self.failure})")
            k0 = self.k
            done, status, _ = self._held_run(ws, self._iw, k0, n, u)
            if status == _compiled.NOT_FINITE_INPUT:
                raise ValueError("held voltages `u_V` must be finite")
            self.k = k0 + done
            if status != _compiled.OK:
                d = self._no_wave
                return self._failed(done, status, _compiled.W_HELD, d, d, d, 1, u, k0, 0,
                                    self._no_out[0], self._no_out[1], 0, None)
            r = self._done.get(done)
            if r is None:
                r = RunResult(done, _NO_Y, _NO_U, _NO_STEPS, None, None)
                if len(self._done) < 64:       # a node's batches take a few step counts
                    self._done[done] = r
            return r
        if not np.all(np.isfinite(u)):
            raise ValueError("held voltages `u_V` must be finite")
        if self.amplifier_limited:
            return self._call_amp(u, stride, store_err)
        n_out = _count_samples(self.k, n, stride) if stride else 0
        if self.backend == "python":
            return self._call(n, _compiled.W_HELD, [0.0], [0.0], [0.0], 1, u.tolist(), stride,
                              n_out, store_err)
        d = self._no_wave
        return self._call(n, _compiled.W_HELD, d, d, d, 1, u, stride, n_out, store_err)

    def advance_waveform(self, waveform, n: int, *, stride: int = 0,
                         store_err: bool = False) -> RunResult:
        """Advance `n` steps under a :class:`~dea_twin.signals.Waveform` evaluated at stage times."""
        if n < 0:
            raise ValueError(f"`n` must be >= 0, got {n}")
        if self.amplifier_limited:
            # behind an amplifier the command is sampled at each step's start and the
            # voltage the membrane gets is held over the step
            return self._call_amp(self.waveform_commands(waveform, n), stride, store_err)
        n_out = _count_samples(self.k, n, stride)
        wp, tt, tu = waveform.wp, waveform.table_t_s, waveform.table_u_V
        if self.backend == "python":
            wp, tt, tu = wp.tolist(), tt.tolist(), tu.tolist()
            return self._call(n, waveform.code, wp, tt, tu, waveform.n_table, [0.0], stride,
                              n_out, store_err)
        return self._call(n, waveform.code, wp, tt, tu, waveform.n_table, np.zeros(1), stride,
                          n_out, store_err)


    def waveform_commands(self, waveform, n: int) -> np.ndarray:
        """The waveform at the start of each of the next `n` steps (V): what the loop holds first."""
        out = np.zeros(int(n))
        if n > 0:
            self._mod.wave_commands(waveform.code, waveform.wp, waveform.table_t_s,
                                    waveform.table_u_V, waveform.n_table, self.k, int(n),
                                    self.dt_s, out)
        return out

    def _call_amp(self, u_cmd: np.ndarray, stride: int, store_err: bool) -> RunResult:
        """Step by step behind the amplifier (:func:`dea_twin.kernel.run_amp`)."""
        if self.failure is not None:
            raise RuntimeError("attempt to step a failed integrator; call reset() first "
                               f"({self.failure})")
        n = int(u_cmd.shape[0])
        n_out_max = _count_samples(self.k, n, stride)
        out_y = np.zeros(max(n_out_max, 1) * 5)
        out_u = np.zeros(max(n_out_max, 1))
        u_out = np.zeros(n)
        err = np.zeros(n if store_err else 0)
        a = self._arr
        k0 = self.k
        if self.backend == "python":
            state, mon, amp = self._state.tolist(), self._mon.tolist(), self._amp.tolist()
            cnt, oy, ou, uo, el = (self._amp_cnt.tolist(), out_y.tolist(), out_u.tolist(),
                                   u_out.tolist(), err.tolist())
            done, status, n_out = self._mod.run_amp(
                state, k0, n, self.dt_s, a["P"], a["A"], a["B"], a["C"], a["E"], self._NS,
                u_cmd.tolist(), amp, cnt, stride, oy, ou, uo, mon, el, self.refine_factor,
                self.refine_tol, self._K, self._Y, [0.0], [0.0] * 5, [0.0], [0.0])
            self._state[:], self._mon[:], self._amp[:], self._amp_cnt[:] = state, mon, amp, cnt
            out_y[:], out_u[:], u_out[:] = oy, ou, uo
            if store_err:
                err[:] = el
        else:
            done, status, n_out = self._mod.run_amp(
                self._state, k0, n, self.dt_s, a["P"], a["A"], a["B"], a["C"], a["E"], self._NS,
                np.ascontiguousarray(u_cmd, dtype=np.float64), self._amp, self._amp_cnt, stride,
                out_y, out_u, u_out, self._mon, err, self.refine_factor, self.refine_tol,
                self._K, self._Y, np.zeros(1), np.zeros(5), np.zeros(1), np.zeros(1))
        self.k = k0 + int(done)
        failure = None
        if status != _compiled.OK:
            kf = self.k
            failure = StepFailure(step=kf, t_s=kf * self.dt_s, state=tuple(self._state[:5].tolist()),
                                  voltage_V=float(u_out[done]), code=int(status),
                                  reason=STATUS_MESSAGES[int(status)])
            self.failure = failure
        samples = out_y[: n_out * 5].reshape(n_out, 5).copy()
        steps = _sample_steps(k0, stride, n_out)
        return RunResult(int(done), samples, out_u[:n_out].copy(), steps, failure,
                         err[:done] if store_err else None, u_out[:done].copy())


def _count_samples(k0: int, n: int, stride: int) -> int:
    """Samples the kernel records over steps k0+1 .. k0+n (end indices) for `stride`."""
    if stride == 0:
        return 0
    if stride > 0 or stride == -1:
        s = abs(stride)
        return (k0 + n) // s - k0 // s
    s = -stride
    return (k0 + n) // s - k0 // s + (k0 + n + 1) // s - (k0 + 1) // s


def _sample_steps(k0: int, stride: int, n_out: int) -> np.ndarray:
    """End step index of each of the first `n_out` samples after k0 (see :func:`_count_samples`)."""
    steps = np.empty(n_out, dtype=np.int64)
    if not n_out:
        return steps
    s = abs(stride)
    first = ((k0 // s) + 1) * s
    if stride > 0 or s == 1:
        steps[:] = first + s * np.arange(n_out)
        return steps
    mult = first + s * np.arange(n_out // 2 + 2)
    both = np.stack([mult - 1, mult], axis=1).ravel()
    both = both[both > k0]
    steps[:] = both[:n_out]
    return steps


# --- the step-size guard ----------------------------------------------------------------
@dataclass(frozen=True)
class StabilityBound:
    """Linear stability bound of an explicit method on the model's Jacobians."""

    dt_max_s: float
    voltage_V: float          # voltage of the limiting point
    state: tuple              # state of the limiting point
    eigenvalue: complex       # limiting eigenvalue (1/s)
    u_max_V: float            # voltage range examined: [0, u_max]


def stability_bound(params: Params, u_max_V: float, *, tableau: ButcherTableau = DORMAND_PRINCE,
                    n_voltages: int = 9) -> StabilityBound:
    """Largest dt (s) for which every Jacobian eigenvalue h·μ lies in the stability region.

    The Jacobian is evaluated on a voltage grid over [0, `u_max_V`] at two states
    each: the relaxed equilibrium (ξ = λ) and the instantaneous one with the
    branches frozen at their initial stretch (where the membrane is stiffest,
    the start of a transient). For each eigenvalue μ the step limit is the
    stability radius of the method along the ray of μ divided by |μ|.
    Eigenvalues with a positive real part (physically unstable equilibria) are
    skipped: they limit no step size.

    Raises :class:`StepSizeError` when a voltage of the range has no
    equilibrium (the stretch runs into the Gent lock): no step is stable there.

    The result is a pure function of its arguments and costs about 0.2 s (many
    equilibrium solves), so it is memoised: a bank of 1000 actuators with a few
    parameter sets configures in the time of those few.
    """
    key = (params, abs(float(u_max_V)), tableau, int(n_voltages))
    hit = _BOUND_CACHE.get(key)
    if hit is None:
        hit = _stability_bound(params, u_max_V, tableau, n_voltages)
        if len(_BOUND_CACHE) >= _BOUND_CACHE_SIZE:
            _BOUND_CACHE.pop(next(iter(_BOUND_CACHE)))
        _BOUND_CACHE[key] = hit
    return hit


_BOUND_CACHE: dict = {}
_BOUND_CACHE_SIZE = 4096


def _stability_bound(params: Params, u_max_V: float, tableau: ButcherTableau,
                     n_voltages: int) -> StabilityBound:
    u_max = abs(float(u_max_V))
    xi0 = params.xi0[0]
    P = pack(params)
    best = None
    cache: dict[complex, float] = {}
    voltages = np.linspace(0.0, u_max, max(2, n_voltages)) if u_max > 0 else np.array([0.0])
    for u in voltages:
        states = []
        lam_r = relaxed_equilibrium(u, P)
        if not math.isfinite(lam_r):
            # pressed against the lock the Gent stiffness grows without bound: no step is stable
            raise StepSizeError(
                f"no equilibrium at U = {u:g} V for these parameters: the stretch runs into the "
                f"Gent lock λ = {lock_stretch(params.J_alpha):.4g}, where no explicit step is "
                f"stable; lower the voltage range")
        states.append(np.array([lam_r, 0.0, lam_r, lam_r, lam_r]))
        lam_f = relaxed_equilibrium(u, P, frozen_xi=xi0)
        if math.isfinite(lam_f):
            states.append(np.array([lam_f, 0.0, *params.xi0]))
        if u == 0.0:
            states.append(initial_state(params))
        for y in states:
            for mu in np.linalg.eigvals(jacobian(y, u, P)):
                # a growing mode (Re μ > 0, e.g. past a pull-in limit point) is physics, not
                # a step-size limit: no explicit step can make it decay, so it bounds nothing
                if abs(mu) < 1e-300 or mu.real > 1e-9 * abs(mu):
                    continue
                d = complex(round(mu.real / abs(mu), 12), round(mu.imag / abs(mu), 12))
                if d not in cache:
                    cache[d] = tableau.stability_radius(d)
                dt = cache[d] / abs(mu)
                if best is None or dt < best[0]:
                    best = (dt, float(u), tuple(float(v) for v in y), complex(mu))
    if best is None:  # every mode grows: nothing to bound
        return StabilityBound(math.inf, 0.0, tuple(initial_state(params).tolist()), 0j, u_max)
    return StabilityBound(best[0], best[1], best[2], best[3], u_max)


def check_dt(params: Params, dt_s: float, u_max_V: float) -> StabilityBound:
    """Refuse `dt_s` beyond the stability bound; return the bound otherwise.

    Raises
    ------
    StepSizeError
        With the bound and where it comes from.
    """
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise StepSizeError(f"`dt` must be positive and finite, got {dt_s!r}")
    b = stability_bound(params, u_max_V)
    if dt_s > b.dt_max_s:
        raise StepSizeError(
            f"`dt` = {dt_s:.6g} s is beyond the explicit Dormand–Prince stability bound "
            f"{b.dt_max_s:.6g} s for these parameters over 0–{b.u_max_V:g} V (limiting eigenvalue "
            f"{b.eigenvalue.real:.6g}{b.eigenvalue.imag:+.6g}j 1/s at U = {b.voltage_V:g} V); "
            f"use dt <= {b.dt_max_s:.4g} s")
    return b


@dataclass(frozen=True)
class DtChoice:
    """The step a run uses when none is given, and why."""

    dt_s: float
    bound: StabilityBound
    note: str | None      # set when the recommended step was replaced


_FINEST_DT_S = 1e-9


def _round_down_nice(x: float) -> float:
    """Largest m·10^e ≤ `x` with m in {1, 2, 2.5, 5}, at least 1 ns."""
    e = math.floor(math.log10(x))
    for m in (5.0, 2.5, 2.0, 1.0):
        v = float(f"{m}e{e}")
        if v <= x:
            return max(v, _FINEST_DT_S)
    return max(float(f"1e{e - 1}"), _FINEST_DT_S)


def default_dt(params: Params, recommended_dt_s: float, u_max_V: float) -> DtChoice:
    """The recommended step when it is stable for `params` over 0..`u_max_V`, else one below the bound.

    A parameter file on top of a preset can make the preset's recommended step
    unstable (a stiffer Kelvin–Voigt dashpot, say). Then the step becomes the
    largest "round" value (1, 2, 2.5 or 5 × 10^e s) at or below 0.9 × the bound,
    and `note` says so. Raises :class:`StepSizeError` when no such step of at
    least 1 ns exists, or (from :func:`stability_bound`) no equilibrium does.
    """
    b = stability_bound(params, u_max_V)
    if recommended_dt_s <= b.dt_max_s:
        return DtChoice(float(recommended_dt_s), b, None)
    if 0.9 * b.dt_max_s < _FINEST_DT_S:
        raise StepSizeError(
            f"the stability bound {b.dt_max_s:.4g} s of these parameters over 0–{b.u_max_V:g} V "
            f"is below the finest step the twin takes ({_FINEST_DT_S:g} s: stamps are whole "
            f"nanoseconds); lower the voltage range")
    dt = _round_down_nice(0.9 * b.dt_max_s)
    return DtChoice(dt, b, f"the recommended dt {recommended_dt_s:g} s is beyond the stability "
                           f"bound {b.dt_max_s:.4g} s of these parameters (0–{b.u_max_V:g} V); "
                           f"using dt = {dt:g} s")
