"""Extended Kalman filter on the KV-GM model: state and slow-parameter observer of a real DEA.

The filter state is the twin's state, optionally augmented with parameter
scales modelled as random walks::

    x = [λ, dλ/dt, ξ1, ξ2, ξ3, θ_1, ..., θ_p]      n = 5 + p

with θ_j one of :data:`PARAM_NAMES` (``mu_alpha_scale`` multiplies μ_α,
``eta_beta_scale`` every η_βi, ``eta_alpha_scale`` η_α and
``electrostatic_scale`` the electrostatic factor e). The dead load σ is that of
the nominal parameters: it is a load, not a material property, so softening
the α spring moves the rest stretch.

Prediction between measurement steps
    the mean with the twin's own fixed-step kernel (:class:`FixedStepDP5`,
    held mode, the applied voltage of every step), so with no measurement the
    estimate *is* the open-loop twin; the covariance with the analytic
    Jacobian, frozen over intervals of at most ``linearization_interval_s``
    and split at every input change, by Van Loan's method on the
    integrator's step and binary powering (:mod:`._kernels`) — I + J·dt would
    be unstable on the fast Kelvin–Voigt mode (≈ −1.5e4 1/s).

Measurement update
    at the measurement's own step ``k = round((stamp − epoch)/dt)``; scalar
    λ with variance ``measurement_noise²``; Joseph form, symmetrised, checked
    positive definite (repaired and counted if not). A NaN, a value more than
    the gate away in NIS (χ²₁), an exact repeat of the same stamp and value
    (duplicate), or the `stuck_count`-th exact repeat in a row of a value
    (stuck sensor) is refused, counted and never absorbed. After
    ``gate_recover_count`` stamps in a row whose measurements were gated (the
    stretch and the capacitance read at one stamp count once) the covariance is
    re-inflated to its initial size and the next measurement of a new stamp taken
    (counted as a recovery): the gate must not lock the filter out for good.

Latency
    see :mod:`.history`: late and out-of-order measurements are put in stamp
    order by going back to a checkpoint and re-applying the later ones.

Determinism
    every operation is a function of the ordered sequence of calls
    (:meth:`Observer.add_input`, :meth:`Observer.process`): the live node and
    the offline ``dea-twin estimate`` call the same methods with the same
    arguments and get the same bits.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np

from .. import electrical
from ..integrate import FixedStepDP5
from ..runtime.layout import JOINT_NAMES
from ..model import (P_CAP, P_ELEC, P_ETA_A, P_RATE_B, P_TWO_MU_A, Params, pack,
                     stresses)
from . import _kernels as K
from . import health as H
from .history import Checkpoint, Entry, History

__all__ = ["PARAM_NAMES", "MEASUREMENT_KINDS", "capacitance_jacobian", "PUBLISHED_STATES",
           "STATUSES", "ObserverConfig", "ObserverError", "Observer", "Update", "Estimate",
           "scaled_packed", "published_names"]

PARAM_NAMES = ("mu_alpha_scale", "eta_beta_scale", "eta_alpha_scale", "electrostatic_scale")
#: Published state order (the ``estimate`` message's position then velocity entries).
PUBLISHED_STATES = (*JOINT_NAMES, *(f"{j}_rate" for j in JOINT_NAMES))

#: What a measurement measures: the stretch λ (-) or the capacitance C(λ) = εL²λ⁴/H (F).
STRETCH = "stretch"
CAPACITANCE = "capacitance"
MEASUREMENT_KINDS = (STRETCH, CAPACITANCE)

ACCEPTED = "accepted"
RECOVERED = "recovered"      # taken after a run of gated ones, covariance re-inflated
GATED = "gated"
STUCK = "stuck"
NAN = "nan"
DUPLICATE = "duplicate"
TOO_OLD = "too_old"
REINIT = "reinitialized"     # the mean left the model's domain; the filter restarted here
#: Every per-measurement status, in report order.
STATUSES = (ACCEPTED, RECOVERED, GATED, STUCK, NAN, DUPLICATE, TOO_OLD, REINIT)
_TAKEN = (ACCEPTED, RECOVERED, REINIT)


class ObserverError(ValueError):
    """Invalid observer settings or arguments; the message names the setting and the remedy."""


def published_names(estimate_params: Sequence[str] = ()) -> tuple[str, ...]:
    """Labels of the published covariance rows/columns: :data:`PUBLISHED_STATES` + the parameters."""
    return PUBLISHED_STATES + tuple(estimate_params)


@dataclass(frozen=True)
class ObserverConfig:
    """Settings of the observer (all SI; standard deviations, not variances).

    Parameters
    ----------
    measurement_noise : float
        Standard deviation of the measured stretch λ (-).
    capacitance_noise_rel : float
        Standard deviation of a measured capacitance (self-sensing), relative to the
        capacitance at rest C(λ0) of the nominal parameters: σ_C = this × εL²λ0⁴/H (F),
        the same for every measurement (0.1 % by default, a typical LCR/self-sensing
        circuit).
    process_noise_lambda, process_noise_dlambda, process_noise_xi, process_noise_param : float
        Square roots of the continuous white-noise spectral densities driving
        λ (1/√s), dλ/dt (1/s/√s), each ξ_i (1/√s) and each parameter scale
        (1/√s; the random-walk speed: the std grows by this × √t).
    initial_std_lambda, initial_std_dlambda, initial_std_xi, initial_std_param : float
        Initial standard deviations about the twin's initial state (scales start at 1).
    estimate_params : tuple of str
        Parameter scales to track, from :data:`PARAM_NAMES` (empty: states only).
    gate_nis : float
        Refuse a measurement whose NIS exceeds this (χ²₁; 25 = 5σ, p ≈ 6e-7).
    gate_recover_count : int
        After this many stamps in a row with gated measurements (the readings of one
        stamp count once), re-inflate and take the next measurement of a new stamp.
    stuck_count : int
        The `stuck_count`-th bit-identical value in a row is refused as a stuck sensor.
    history : int
        Most measurements kept for going back to a late one.
    max_latency_s : float
        A measurement up to this much older than the newest stamp taken is still
        put in its place (see :mod:`.history`).
    linearization_interval_s : float
        Longest interval over which the Jacobian is held constant.
    gap_s : float
        A step between consecutive stamps longer than this is counted as a gap.
    nis_window : int
        Measurements in the health window.
    warn_alpha, error_alpha : float
        Tail probabilities of the WARN and ERROR bounds of the window mean NIS.
    param_min : float
        Floor of a parameter scale (a scale pushed below it is clamped and counted).
    """

    measurement_noise: float = 1e-3
    capacitance_noise_rel: float = 1e-3
    process_noise_lambda: float = 0.0
    process_noise_dlambda: float = 2.0
    process_noise_xi: float = 2e-3
    process_noise_param: float = 2e-3
    initial_std_lambda: float = 1e-2
    initial_std_dlambda: float = 1.0
    initial_std_xi: float = 5e-2
    initial_std_param: float = 0.3
    estimate_params: tuple[str, ...] = ()
    gate_nis: float = 25.0
    gate_recover_count: int = 20
    stuck_count: int = 10
    history: int = 256
    max_latency_s: float = 0.25
    linearization_interval_s: float = 1e-3
    gap_s: float = 0.1
    nis_window: int = 200
    warn_alpha: float = 1e-3
    error_alpha: float = 1e-6
    param_min: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "estimate_params":
                if isinstance(v, str):
                    v = tuple(s for s in v.replace(",", " ").split() if s)
                v = tuple(str(s) for s in v)
                for s in v:
                    if s not in PARAM_NAMES:
                        raise ObserverError(f"`estimate_params`: unknown parameter {s!r}; "
                                            f"use any of {', '.join(PARAM_NAMES)}")
                if len(set(v)) != len(v):
                    raise ObserverError(f"`estimate_params` lists a parameter twice: {v}")
                object.__setattr__(self, f.name, v)
                continue
            if f.type == "int" or isinstance(f.default, int):
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                    raise ObserverError(f"`{f.name}` must be an integer >= 1, got {v!r}")
                object.__setattr__(self, f.name, int(v))
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise ObserverError(f"`{f.name}` must be a number, got {v!r}")
            v = float(v)
            strict = f.name in ("measurement_noise", "capacitance_noise_rel", "gate_nis",
                                "linearization_interval_s", "gap_s",
                                "param_min") or f.name.startswith("initial_std")
            if not math.isfinite(v) or v < 0 or (strict and v == 0):
                raise ObserverError(f"`{f.name}` must be finite and "
                                    f"{'positive' if strict else 'non-negative'}, got {v!r}")
            if f.name.endswith("_alpha") and not v < 1:
                raise ObserverError(f"`{f.name}` must be in (0, 1), got {v!r}")
            object.__setattr__(self, f.name, v)
        if self.max_latency_s < 0:
            raise ObserverError("`max_latency_s` must be >= 0")

    def as_dict(self) -> dict[str, Any]:
        """Plain data (for the bag's metadata record and the offline command)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["estimate_params"] = list(self.estimate_params)
        return out

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "ObserverConfig":
        """Build from a mapping, refusing unknown keys (with the known ones listed)."""
        known = [f.name for f in fields(cls)]
        for k in values:
            if k not in known:
                raise ObserverError(f"unknown observer setting `{k}` (known: {', '.join(known)})")
        d = dict(values)
        if "estimate_params" in d and not isinstance(d["estimate_params"], str):
            d["estimate_params"] = tuple(d["estimate_params"])
        return cls(**d)

    def replace(self, **changes: Any) -> "ObserverConfig":
        d = self.as_dict()
        d.update(changes)
        return ObserverConfig.from_mapping(d)


def scaled_packed(P0: np.ndarray, names: Sequence[str], theta: Sequence[float],
                  out: np.ndarray | None = None) -> np.ndarray:
    """The packed parameter vector of `P0` with the scales `theta` of `names` applied.

    ``mu_alpha_scale`` multiplies 2μ_α, ``eta_beta_scale`` divides every branch
    rate 2Hμ_βi/η_βi, ``eta_alpha_scale`` multiplies η_α/H and
    ``electrostatic_scale`` e·ε/H²; the dead load 2σ is left as in `P0`.
    """
    P = np.array(P0, dtype=np.float64) if out is None else out
    if out is not None:
        P[:] = P0
    for name, th in zip(names, theta):
        th = float(th)
        if name == "mu_alpha_scale":
            P[P_TWO_MU_A] = P0[P_TWO_MU_A] * th
        elif name == "eta_beta_scale":
            for i in range(3):
                P[P_RATE_B + i] = P0[P_RATE_B + i] / th
        elif name == "eta_alpha_scale":
            P[P_ETA_A] = P0[P_ETA_A] * th
        elif name == "electrostatic_scale":
            P[P_ELEC] = P0[P_ELEC] * th
        else:
            raise ObserverError(f"unknown parameter scale {name!r}; use one of {PARAM_NAMES}")
    return P


@dataclass(frozen=True)
class Estimate:
    """The filter's estimate at step `step` in the layout of the twin's ``state`` message.

    position : (4,) [λ, ξ1, ξ2, ξ3]
    velocity : (4,) [dλ/dt, dξ1/dt, dξ2/dt, dξ3/dt] (dξ/dt from the model at the mean)
    effort : (4,) stresses at the mean (Pa), as in ``state``
    covariance : (m, m), m = 8 + p, of the published vector
        [λ, ξ1, ξ2, ξ3, dλ/dt, dξ1/dt, dξ2/dt, dξ3/dt, θ_1..θ_p] (see :func:`published_names`;
        the dξ/dt rows are the model's linearisation, so they carry the parameters' share)
    params, params_std : (p,) tracked scales and their standard deviations
    x, C : the raw augmented mean (n,) and covariance (n, n)
    """

    step: int
    stamp_ns: int
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    covariance: np.ndarray
    params: np.ndarray
    params_std: np.ndarray
    x: np.ndarray
    C: np.ndarray
    voltage_V: float

    @property
    def std(self) -> np.ndarray:
        """Standard deviations of the published vector, shape (m,)."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))


@dataclass(frozen=True)
class Update:
    """What :meth:`Observer.process` did with one measurement (in arrival order).

    status : one of :data:`STATUSES`
    innovation, variance, nis : ν = z − λ̂⁻, its predicted variance S = P⁻_λλ + R and
        ν²/S at the measurement's own step (NaN when not computed: nan, duplicate, too_old)
    reapplied : later measurements re-applied after this late one (0 in order)
    head_step : the filter's newest step after this measurement
    kind : what `value` measures, one of :data:`MEASUREMENT_KINDS`; for a capacitance
        ν is in F and S in F²
    """

    seq: int
    stamp_ns: int
    step: int
    value: float
    status: str
    innovation: float
    variance: float
    nis: float
    reapplied: int
    head_step: int
    kind: str = STRETCH

    @property
    def taken(self) -> bool:
        return self.status in _TAKEN

    def innovation_row(self) -> list[float]:
        """Data of the ``innovation`` message: [ν, S, NIS]."""
        return [self.innovation, self.variance, self.nis]


def capacitance_jacobian(lam: float, P: np.ndarray) -> float:
    """dC/dλ = 4εL²λ³/H (F), the exact derivative of :func:`dea_twin.electrical.capacitance`."""
    return 4.0 * P[P_CAP] * lam * lam * lam


class Observer:
    """The EKF of one actuator; feed it applied inputs and measurements, read estimates.

    Parameters
    ----------
    params : Params
        Nominal model parameters (the twin's).
    dt_s : float
        The twin's step (s), as given to its integrator.
    dt_ns : int, optional
        The step in integer ns (stamp arithmetic); ``round(dt_s * 1e9)`` by default.
    epoch_ns : int
        Stamp of step 0 (the twin's epoch): a measurement stamped `t` belongs to
        step ``round((t − epoch_ns)/dt_ns)``.
    config : ObserverConfig, optional
    y0 : array_like, shape (5,), optional
        Initial mean (the twin's initial state by default).
    k0 : int
        Step of the initial mean.
    u0 : float
        Voltage held before the first :meth:`add_input` record (V).
    backend : {"auto", "numba", "python"}
        Backend of the mean's integrator.

    Notes
    -----
    Not thread-safe: call it from one thread (the node's observer thread).
    """

    def __init__(self, params: Params, dt_s: float, *, dt_ns: int | None = None,
                 epoch_ns: int = 0, config: ObserverConfig | None = None,
                 y0: Sequence[float] | None = None, k0: int = 0, u0: float = 0.0,
                 backend: str = "auto") -> None:
        self.config = cfg = config if config is not None else ObserverConfig()
        if not isinstance(cfg, ObserverConfig):
            raise ObserverError(f"`config` must be an ObserverConfig, got {type(cfg).__name__}")
        self.params = params
        self.dt_s = float(dt_s)
        self.dt_ns = int(round(self.dt_s * 1e9)) if dt_ns is None else int(dt_ns)
        if self.dt_ns <= 0:
            raise ObserverError(f"`dt_ns` must be a positive integer, got {dt_ns!r}")
        self.epoch_ns = int(epoch_ns)
        if not math.isfinite(u0):
            raise ObserverError(f"`u0` must be finite, got {u0!r}")
        self.u0 = float(u0)
        self.names = cfg.estimate_params
        self.p = len(self.names)
        self.n = 5 + self.p
        self._codes = np.array([PARAM_NAMES.index(s) for s in self.names], dtype=np.int64)
        self._P0 = pack(params)
        self._Pw = self._P0.copy()
        self._integ = FixedStepDP5(params, self.dt_s, y0=y0, k0=int(k0), backend=backend)
        y_init = self._integ.y
        self._R = cfg.measurement_noise ** 2
        #: σ_C of a measured capacitance (F): relative to C at the nominal rest stretch
        self.capacitance_noise_F = cfg.capacitance_noise_rel * float(
            electrical.capacitance(float(params.lambda0), self._P0))
        self._R_cap = self.capacitance_noise_F ** 2
        q = [cfg.process_noise_lambda ** 2, cfg.process_noise_dlambda ** 2] \
            + [cfg.process_noise_xi ** 2] * 3 + [cfg.process_noise_param ** 2] * self.p
        self._q = np.array(q, dtype=np.float64)
        s0 = [cfg.initial_std_lambda, cfg.initial_std_dlambda] + [cfg.initial_std_xi] * 3 \
            + [cfg.initial_std_param] * self.p
        self._C0 = np.diag(np.array(s0, dtype=np.float64) ** 2)
        self._lin_steps = max(1, int(round(cfg.linearization_interval_s / self.dt_s)))
        self._gap_steps = max(1, int(round(cfg.gap_s / self.dt_s)))
        x0 = np.concatenate([y_init, np.ones(self.p)])
        self._x = x0
        self._C = self._C0.copy()
        self._A = np.zeros((self.n, self.n))
        self._aux = (math.nan, 0, 0, None)   # stuck-sensor monitor and gated run of the state
        base = Checkpoint(int(k0), x0.copy(), self._C0.copy(), self._integ.get_full_state(),
                          math.nan, 0, 0, None)
        self._hist = History(base, cfg.history,
                             int(round(cfg.max_latency_s / self.dt_s)))
        self._in_steps: list[int] = []
        self._in_u: list[float] = []
        self._seq = 0
        self.counts: dict[str, int] = {s: 0 for s in STATUSES}
        self.events: dict[str, int] = {"reordered": 0, "reapplied": 0, "input_rewinds": 0,
                                       "inputs_too_old": 0, "gaps": 0, "covariance_repairs": 0,
                                       "param_clamped": 0, "model_failures": 0}
        self._nis = np.zeros(cfg.nis_window)
        self._nis_n = 0
        self._nis_i = 0
        self.mismatch = H.MismatchState()
        self.last_stamp_ns: int | None = None   # newest stamp taken
        self.last_arrival_stamp_ns: int | None = None
        self.max_interval_s = 0.0

    # -- inputs ---------------------------------------------------------------------------
    def add_input(self, step: int, voltage_V: float, cause: int | None = None) -> None:
        """The applied voltage is `voltage_V` from step `step` on (the twin's applied-input record).

        Records normally come in step order; of several at one step the last one
        holds (as in the bag contract). A record for a step the filter has
        already propagated through makes it go back to the newest checkpoint at
        or before `step` and re-apply the later measurements; when the history
        no longer reaches that far the record applies from the current step on
        and is counted as ``inputs_too_old``. `cause` (start/command/timeout/reset)
        is accepted and ignored: a reset of the twin does not reset the
        physical actuator.
        """
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise ObserverError(f"`step` must be an integer >= 0, got {step!r}")
        u = float(voltage_V)
        if not math.isfinite(u):
            raise ObserverError(f"`voltage_V` must be finite, got {voltage_V!r}")
        step = int(step)
        old = self._u_at(step)
        i = bisect.bisect_left(self._in_steps, step)
        if i < len(self._in_steps) and self._in_steps[i] == step:
            self._in_u[i] = u
        else:
            self._in_steps.insert(i, step)
            self._in_u.insert(i, u)
        head = self._hist.head.k
        if step >= head or old == u:
            return
        found = self._hist.last_checkpoint_at_or_before(step)
        if found is None:
            self.events["inputs_too_old"] += 1
            # keep the propagation already done; the value holds from the head on
            self._in_u[i] = old
            j = bisect.bisect_left(self._in_steps, head)
            if j < len(self._in_steps) and self._in_steps[j] == head:
                self._in_u[j] = u
            else:
                self._in_steps.insert(j, head)
                self._in_u.insert(j, u)
            return
        pos, cp = found
        self.events["input_rewinds"] += 1
        self._restore(cp)
        self._replay(pos)

    def _u_at(self, k: int) -> float:
        i = bisect.bisect_right(self._in_steps, k) - 1
        return self._in_u[i] if i >= 0 else self.u0

    def _next_change(self, k: int) -> int:
        i = bisect.bisect_right(self._in_steps, k)
        return self._in_steps[i] if i < len(self._in_steps) else 1 << 62

    # -- measurements ---------------------------------------------------------------------
    def step_of(self, stamp_ns: int) -> int:
        """The step a stamp belongs to: round((stamp − epoch)/dt), halves rounded up."""
        q, r = divmod(int(stamp_ns) - self.epoch_ns, self.dt_ns)
        return q + (1 if 2 * r >= self.dt_ns else 0)

    def process(self, stamp_ns: int, value: float, kind: str = STRETCH) -> Update:
        """Take one measurement stamped `stamp_ns` (when it was measured).

        `kind` says what `value` is: ``"stretch"`` (λ, variance
        ``measurement_noise²``) or ``"capacitance"`` (C in F, measurement function
        C(λ) = εL²λ⁴/H linearised at the prior mean, σ_C = :attr:`capacitance_noise_F`).
        A stretch and a capacitance measured at one stamp are two calls: with
        independent noise the two scalar updates in a row are the joint update.

        Returns
        -------
        Update
            What was done, with the innovation at the measurement's own step.
            Never raises for a bad value: NaN, duplicates, stamps older than the
            history and gated values are refused and counted in :attr:`counts`.
        """
        if kind not in MEASUREMENT_KINDS:
            raise ObserverError(f"`kind` must be one of {', '.join(MEASUREMENT_KINDS)}, "
                                f"got {kind!r}")
        seq = self._seq
        self._seq += 1
        stamp_ns = int(stamp_ns)
        z = float(value)
        self.last_arrival_stamp_ns = stamp_ns
        head = self._hist.head.k
        if not math.isfinite(z):
            return self._refused(seq, stamp_ns, z, NAN, head, kind)
        k = self.step_of(stamp_ns)
        if k < self._hist.base.k:
            return self._refused(seq, stamp_ns, z, TOO_OLD, head, kind)
        if self._hist.is_duplicate(stamp_ns, z):
            return self._refused(seq, stamp_ns, z, DUPLICATE, head, kind)
        e = Entry(k, seq, stamp_ns, z, kind=kind)
        pos = self._hist.position(e.key)
        n_after = len(self._hist.entries) - pos
        if n_after == 0:
            prev_k = self._hist.head.k
            if self._hist.entries and k - prev_k > self._gap_steps:
                self.events["gaps"] += 1
            if self._hist.entries:
                self.max_interval_s = max(self.max_interval_s, (k - prev_k) * self.dt_s)
            self._hist.insert(pos, e)
            self._apply(e)
        else:
            self.events["reordered"] += 1
            self.events["reapplied"] += n_after
            self._restore(self._hist.checkpoint_before(pos))
            self._hist.insert(pos, e)
            self._replay(pos)
        self.counts[e.status] += 1
        if e.status in (ACCEPTED, RECOVERED, GATED):
            self._health(min(e.nis, self.config.gate_nis), stamp_ns)
        if e.status in _TAKEN and (self.last_stamp_ns is None or stamp_ns > self.last_stamp_ns):
            self.last_stamp_ns = stamp_ns
        self._hist.fold()
        self._prune_inputs()
        return Update(seq, stamp_ns, k, z, e.status, e.innovation, e.variance, e.nis,
                      n_after, self._hist.head.k, kind)

    def _refused(self, seq, stamp_ns, z, status, head, kind=STRETCH) -> Update:
        self.counts[status] += 1
        k = self.step_of(stamp_ns)
        nan = math.nan
        return Update(seq, stamp_ns, k, z, status, nan, nan, nan, 0, head, kind)

    def _replay(self, pos: int) -> None:
        """Re-process entries[pos:] from the restored checkpoint, updating their counts."""
        for e in self._hist.entries[pos:]:
            old = e.status
            self._apply(e)
            if old and old != e.status:
                self.counts[old] -= 1
                self.counts[e.status] += 1

    def _health(self, nis: float, stamp_ns: int) -> None:
        W = self.config.nis_window
        self._nis[self._nis_i] = nis
        self._nis_i = (self._nis_i + 1) % W
        self._nis_n = min(self._nis_n + 1, W)
        mean = H.window_mean(self._nis) if self._nis_n == W else math.nan
        self.mismatch = H.mismatch_step(self.mismatch, mean, self._nis_n, W, stamp_ns,
                                        warn_alpha=self.config.warn_alpha,
                                        error_alpha=self.config.error_alpha)

    def _prune_inputs(self) -> None:
        kb = self._hist.base.k
        i = bisect.bisect_right(self._in_steps, kb) - 1   # the record holding at the base
        if i > 0:
            del self._in_steps[:i]
            del self._in_u[:i]

    # -- the filter proper ----------------------------------------------------------------
    def _restore(self, cp: Checkpoint) -> None:
        self._x = cp.x.copy()
        self._C = cp.C.copy()
        self._integ.set_full_state(cp.full)
        self._aux = (cp.last_z, cp.run, cp.gated_run, cp.gated_stamp_ns)

    def _checkpoint(self, last_z, run, gated_run, gated_stamp_ns) -> Checkpoint:
        return Checkpoint(self._integ.k, self._x.copy(), self._C.copy(),
                          self._integ.get_full_state(), last_z, run, gated_run, gated_stamp_ns)

    def _set_params(self) -> None:
        if self.p:
            scaled_packed(self._P0, self.names, self._x[5:], out=self._Pw)
            arr = self._integ._arr
            if isinstance(arr["P"], list):
                arr["P"] = self._Pw.tolist()
            else:
                arr["P"][:] = self._Pw

    def _propagate(self, k_end: int) -> bool:
        """Mean and covariance from the current step to `k_end`; False on a model failure."""
        integ = self._integ
        if k_end > integ.k:
            self._set_params()
        while integ.k < k_end:
            k = integ.k
            u = self._u_at(k)
            n = min(k_end, k + self._lin_steps, self._next_change(k)) - k
            K.aug_jacobian(self._x, u, self._Pw, self._codes, self._x[5:], self._A)
            r = integ.advance_held(u, n)
            if r.failure is not None:
                return False
            K.propagate_cov(self._A, self._q, self.dt_s, n, self._C)
            self._x[:5] = integ._state[:5]
        return True

    def _apply(self, e: Entry) -> None:
        """Process entry `e` from the current filter state (at a step <= e.k)."""
        cfg = self.config
        last_z, run, gated_run, gated_stamp = self._aux
        if not self._propagate(e.k):
            self._reinitialize(e)
            return
        if e.kind == STRETCH:
            z_lam, r_lam = e.z, self._R
            nu = e.z - self._x[0]
            S = self._C[0, 0] + self._R
        else:
            # C(λ) linearised at the prior mean: h = C(λ̂), H = (dC/dλ) e0. The EKF update
            # with it is exactly the λ-update with z_λ = λ̂ + ν/H, r_λ = R_C/H² (same gain,
            # same Joseph covariance, same NIS), so the one kernel serves both kinds.
            lam = float(self._x[0])
            h = float(electrical.capacitance(lam, self._Pw))
            Hc = capacitance_jacobian(lam, self._Pw)
            nu = e.z - h
            S = Hc * Hc * self._C[0, 0] + self._R_cap
            z_lam, r_lam = lam + nu / Hc, self._R_cap / (Hc * Hc)
        e.innovation, e.variance, e.nis = nu, S, nu * nu / S
        run = run + 1 if e.z == last_z else 0
        last_z = e.z
        if run >= cfg.stuck_count - 1:
            e.status = STUCK
        elif e.nis > cfg.gate_nis and (e.stamp_ns == gated_stamp
                                       or gated_run + 1 < cfg.gate_recover_count):
            # the run counts stamps: the sensors read at one stamp are one gated instant
            e.status = GATED
            if e.stamp_ns != gated_stamp:
                gated_run += 1
                gated_stamp = e.stamp_ns
        else:
            e.status = ACCEPTED
            if e.nis > cfg.gate_nis:
                # a run of gated values: the filter is lost, not the sensor; start over
                e.status = RECOVERED
                self._C = self._C0.copy()
            gated_run, gated_stamp = 0, None
            K.joseph_update(self._x, self._C, z_lam, r_lam)
            self._check_spd()
            if self.p:
                low = self._x[5:] < cfg.param_min
                if low.any():
                    self._x[5:][low] = cfg.param_min
                    self.events["param_clamped"] += 1
            st = self._integ._state
            st[:5] = self._x[:5]
            st[10] = math.nan   # the FSAL derivative belongs to the prior mean
        self._aux = (last_z, run, gated_run, gated_stamp)
        e.cp = self._checkpoint(last_z, run, gated_run, gated_stamp)

    def _reinitialize(self, e: Entry) -> None:
        self.events["model_failures"] += 1
        z = e.z if e.kind == STRETCH else float((e.z / self._P0[P_CAP]) ** 0.25)
        y = np.array([z, 0.0, z, z, z])
        self._integ.reset(k0=e.k, y0=y)
        self._x = np.concatenate([y, np.ones(self.p)])
        self._C = self._C0.copy()
        e.status = REINIT
        e.innovation = e.variance = e.nis = math.nan
        self._aux = (e.z, 0, 0, None)
        e.cp = self._checkpoint(e.z, 0, 0, None)

    def _check_spd(self) -> None:
        C = self._C
        if K.is_spd(C):
            return
        self.events["covariance_repairs"] += 1
        w, V = np.linalg.eigh(C)
        floor = 1e-18 * max(1.0, float(np.max(np.abs(w))))
        w = np.maximum(w, floor)
        C[:] = (V * w) @ V.T
        K.symmetrize(C)

    # -- outputs --------------------------------------------------------------------------
    @property
    def step(self) -> int:
        """The filter's newest step (of the newest measurement taken or refused by the gate)."""
        return self._hist.head.k

    def estimate(self) -> Estimate:
        """The estimate at the filter's newest step (after the last :meth:`process`)."""
        cp = self._hist.head
        return self._estimate_of(cp.k, cp.x, cp.C)

    def predict(self, step: int) -> Estimate:
        """The estimate propagated to `step` (>= :attr:`step`) with no measurement; changes nothing."""
        cp = self._hist.head
        if step < cp.k:
            raise ObserverError(f"`step` {step} is older than the filter's step {cp.k}; "
                                "use estimate() for the newest estimate")
        saved = (self._x, self._C, self._integ.get_full_state(), self._aux)
        try:
            self._restore(cp)
            if not self._propagate(int(step)):
                raise ObserverError(f"the model fails between steps {cp.k} and {step}")
            return self._estimate_of(int(step), self._x.copy(), self._C.copy())
        finally:
            self._x, self._C = saved[0], saved[1]
            self._integ.set_full_state(saved[2])
            self._aux = saved[3]

    def _estimate_of(self, k: int, x: np.ndarray, C: np.ndarray) -> Estimate:
        from ..kernel import rhs5
        u = self._u_at(k)
        Pw = scaled_packed(self._P0, self.names, x[5:]) if self.p else self._P0
        y = x[:5]
        f = rhs5(float(y[0]), float(y[1]), float(y[2]), float(y[3]), float(y[4]), u, Pw)
        A = np.zeros((self.n, self.n))
        K.aug_jacobian(x, u, Pw, self._codes, x[5:], A)
        m = 8 + self.p
        G = np.zeros((m, self.n))
        G[0, 0] = 1.0
        G[1, 2] = G[2, 3] = G[3, 4] = 1.0
        G[4, 1] = 1.0
        G[5:8, :] = A[2:5, :]
        for j in range(self.p):
            G[8 + j, 5 + j] = 1.0
        cov = G @ C @ G.T
        cov = 0.5 * (cov + cov.T)
        position = np.array([y[0], y[2], y[3], y[4]])
        velocity = np.array([y[1], f[2], f[3], f[4]])
        effort = stresses(y, u, Pw)
        par = x[5:].copy()
        par_std = np.sqrt(np.maximum(np.diag(C)[5:], 0.0))
        return Estimate(k, self.epoch_ns + k * self.dt_ns, position, velocity, effort, cov,
                        par, par_std, x.copy(), C.copy(), u)

    def health(self, now_ns: int | None = None) -> dict[str, Any]:
        """Filter health: mismatch status, NIS window and bounds, counts, measurement age.

        `now_ns` is the caller's clock in the stamps' time base (for the age);
        None leaves the age out.
        """
        cfg = self.config
        W = cfg.nis_window
        lo_w, hi_w = H.nis_bounds(W, cfg.warn_alpha)
        hi_e = H.nis_bounds(W, cfg.error_alpha)[1]
        mm = self.mismatch
        out = {
            "mismatch": mm.name, "mismatch_level": mm.level,
            "mismatch_since_ns": mm.since_ns, "mismatch_error_since_ns": mm.error_since_ns,
            "nis_window_mean": (H.window_mean(self._nis) if self._nis_n == W else math.nan),
            "nis_window": W, "nis_window_filled": self._nis_n,
            "nis_bounds_warn": [lo_w, hi_w], "nis_bound_error": hi_e,
            "counts": dict(self.counts), "events": dict(self.events),
            "last_stamp_ns": self.last_stamp_ns,
            "max_interval_s": self.max_interval_s,
            "filter_step": self.step,
        }
        if now_ns is not None:
            out["measurement_age_s"] = H.measurement_age_s(now_ns, self.last_stamp_ns)
        return out
