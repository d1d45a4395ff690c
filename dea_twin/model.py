"""The KV-GM dielectric elastomer model: parameters, state layout and right-hand side.

Pure physics, no ROS, no I/O. The equations are those of the project's model
specification: an equi-biaxially pre-stretched square membrane with a
Kelvin–Voigt branch α (Gent spring with a parallel dashpot) in parallel with
three Maxwell branches β_i (Gent spring and dashpot in series), driven by a
voltage across its thickness and held by a constant dead load.

State vector, shape (5,)::

    y[0]  λ      in-plane stretch (-)
    y[1]  dλ/dt  stretch rate (1/s)
    y[2]  ξ_1    viscous stretch of Maxwell branch 1 (-)
    y[3]  ξ_2    viscous stretch of Maxwell branch 2 (-)
    y[4]  ξ_3    viscous stretch of Maxwell branch 3 (-)

Everything inside is SI. The voltage is an explicit argument of :func:`rhs`,
never looked up, so the fixed-step kernel, the ROS node and the scipy reference
all evaluate the same function.
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

__all__ = [
    "N_BRANCHES",
    "N_STATES",
    "STATE_NAMES",
    "Params",
    "ParameterError",
    "rhs",
    "jacobian",
    "stresses",
    "gent_denominators",
    "initial_state",
    "relaxed_equilibrium",
    "pack",
]

N_BRANCHES = 3
N_STATES = 2 + N_BRANCHES
STATE_NAMES = ("lambda", "dlambda", "xi1", "xi2", "xi3")


class ParameterError(ValueError):
    """A parameter set is invalid; the message names the field and the reason."""


def _check_positive(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ParameterError(f"`{name}` must be finite, got {value!r}")
    if value <= 0.0:
        raise ParameterError(f"`{name}` must be positive, got {value!r}")


def _alpha_invariant(lam: float) -> float:
    """First invariant minus 3 of the equi-biaxial stretch λ (incompressible)."""
    return 2.0 * lam * lam + lam ** -4 - 3.0


def _beta_invariant(lam: float, xi: float) -> float:
    """Invariant minus 3 of the elastic part λ/ξ of a Maxwell branch."""
    r = lam / xi
    return 2.0 * r * r + r ** -4 - 3.0


@dataclass(frozen=True)
class Params:
    """A validated KV-GM parameter set in SI units (frozen).

    Give either ``tau_beta_s`` (relaxation times) or ``eta_beta_Ns_m``
    (dashpot coefficients) for the Maxwell branches; the other is derived with
    η_βi = 12·H·μ_βi·τ_i/λ0², the rule under which the linearised branch law
    relaxes with τ_i at λ = ξ = λ0.

    Parameters
    ----------
    side_length_m : float
        Membrane side L (m).
    thickness_m : float
        Membrane thickness H (m).
    density_kg_m3 : float
        Mass density ρ (kg/m³).
    permittivity_F_m : float
        Dielectric permittivity ε (F/m).
    mu_alpha_Pa : float
        Shear modulus μ_α of the Kelvin–Voigt Gent spring (Pa).
    J_alpha : float
        Gent locking parameter J_α of branch α (-).
    mu_beta_Pa : tuple of 3 float
        Shear moduli μ_βi of the Maxwell springs (Pa).
    J_beta : float
        Gent locking parameter J_β shared by the Maxwell springs (-).
    eta_alpha_Ns_m : float
        Kelvin–Voigt dashpot η_α (N·s/m); η_α/H is a viscosity in Pa·s. Zero is
        allowed (an undamped Kelvin–Voigt branch).
    lambda0 : float
        Pre-stretch λ0 (-): the U = 0 equilibrium and the initial stretch.
    tau_beta_s, eta_beta_Ns_m : tuple of 3 float
        Maxwell relaxation times τ_i (s) or dashpots η_βi (N·s/m); one of them.
    xi0 : tuple of 3 float or None
        Initial viscous stretches; ``None`` means relaxed, ξ_i(0) = λ0.
    electrostatic_factor : float
        Factor e in front of ε(U/H)²λ³ (-). 1 as printed in the paper; 2 is the
        value implied by the free energy of the elastic terms.
    breakdown_field_V_m, breakdown_thickness_exponent, breakdown_stretch_exponent : float
        Dielectric breakdown law E_B(λ) = E_B0·(h / 1 mm)^a·λ^b, h = H/λ² (V/m; Huang
        et al. 2012 for acrylic VHB: 51e6 V/m, a = −0.25, b = 0.63). See
        :mod:`dea_twin.electrical`.
    breakdown_warn_margin : float
        Breakdown margin E/E_B above which the twin warns (0 < w <= 1; 0.8, the usual
        derating).
    amplifier_slew_V_s, amplifier_current_A : float or None
        Slew-rate (V/s) and current (A) limits of the high-voltage amplifier; ``None``
        (the default) is unlimited: the membrane gets the commanded voltage.
    leakage_resistance_Ohm : float or None
        Leakage resistance of the membrane (Ω) that adds U/R to the current; ``None``
        (the default) is no leakage.
    """

    side_length_m: float
    thickness_m: float
    density_kg_m3: float
    permittivity_F_m: float
    mu_alpha_Pa: float
    J_alpha: float
    mu_beta_Pa: tuple[float, float, float]
    J_beta: float
    eta_alpha_Ns_m: float
    lambda0: float
    tau_beta_s: tuple[float, float, float] | None = None
    eta_beta_Ns_m: tuple[float, float, float] | None = None
    xi0: tuple[float, float, float] | None = None
    electrostatic_factor: float = 1.0
    breakdown_field_V_m: float = 51e6
    breakdown_thickness_exponent: float = -0.25
    breakdown_stretch_exponent: float = 0.63
    breakdown_warn_margin: float = 0.8
    amplifier_slew_V_s: float | None = None
    amplifier_current_A: float | None = None
    leakage_resistance_Ohm: float | None = None
    # Derived in __post_init__, never set by hand.
    sigma_Pa: float = field(init=False)
    mass_factor_kg_m: float = field(init=False)

    def __post_init__(self) -> None:
        scalars = ("side_length_m", "thickness_m", "density_kg_m3", "permittivity_F_m",
                   "mu_alpha_Pa", "J_alpha", "J_beta", "lambda0")
        for name in scalars:
            value = getattr(self, name)
            object.__setattr__(self, name, _as_float(name, value))
            _check_positive(name, getattr(self, name))
        eta_a = _as_float("eta_alpha_Ns_m", self.eta_alpha_Ns_m)
        if not math.isfinite(eta_a) or eta_a < 0.0:
            raise ParameterError(
                f"`eta_alpha_Ns_m` must be finite and non-negative, got {eta_a!r}")
        object.__setattr__(self, "eta_alpha_Ns_m", eta_a)
        e = _as_float("electrostatic_factor", self.electrostatic_factor)
        if not math.isfinite(e) or e < 0.0:
            raise ParameterError(
                f"`electrostatic_factor` must be finite and non-negative, got {e!r}")
        object.__setattr__(self, "electrostatic_factor", e)

        self._check_rig()

        object.__setattr__(self, "mu_beta_Pa", _as_triple("mu_beta_Pa", self.mu_beta_Pa))
        for i, mu in enumerate(self.mu_beta_Pa):
            _check_positive(f"mu_beta_Pa[{i}]", mu)

        if self.lambda0 < 1.0:
            raise ParameterError(
                f"`lambda0` must be >= 1 (a pre-stretch held by a tensile dead load), "
                f"got {self.lambda0!r}")
        inv_a = _alpha_invariant(self.lambda0)
        if inv_a >= self.J_alpha:
            raise ParameterError(
                f"`J_alpha` = {self.J_alpha!r} is too small for `lambda0` = {self.lambda0!r}: "
                f"the Gent spring locks at 2λ0² + λ0⁻⁴ − 3 = {inv_a:.6g}; "
                f"use J_alpha > {inv_a:.6g}")

        has_tau = self.tau_beta_s is not None
        has_eta = self.eta_beta_Ns_m is not None
        if has_tau == has_eta:
            raise ParameterError(
                "give exactly one of `tau_beta_s` (relaxation times, s) and "
                "`eta_beta_Ns_m` (dashpots, N·s/m) for the Maxwell branches"
                + (", not both" if has_tau else ""))
        lam2 = self.lambda0 * self.lambda0
        H = self.thickness_m
        if has_tau:
            tau = _as_triple("tau_beta_s", self.tau_beta_s)
            for i, t in enumerate(tau):
                _check_positive(f"tau_beta_s[{i}]", t)
            eta = tuple(12.0 * H * mu * t / lam2 for mu, t in zip(self.mu_beta_Pa, tau))
        else:
            eta = _as_triple("eta_beta_Ns_m", self.eta_beta_Ns_m)
            for i, v in enumerate(eta):
                _check_positive(f"eta_beta_Ns_m[{i}]", v)
            tau = tuple(v * lam2 / (12.0 * H * mu) for mu, v in zip(self.mu_beta_Pa, eta))
        object.__setattr__(self, "tau_beta_s", tau)
        object.__setattr__(self, "eta_beta_Ns_m", eta)

        if self.xi0 is None:
            xi0 = (self.lambda0,) * N_BRANCHES
        else:
            xi0 = _as_triple("xi0", self.xi0)
            for i, x in enumerate(xi0):
                _check_positive(f"xi0[{i}]", x)
        object.__setattr__(self, "xi0", xi0)
        for i, x in enumerate(xi0):
            inv_b = _beta_invariant(self.lambda0, x)
            if inv_b >= self.J_beta:
                raise ParameterError(
                    f"`J_beta` = {self.J_beta!r} is too small for `lambda0`/`xi0[{i}]`: "
                    f"the branch invariant is {inv_b:.6g}; use J_beta > {inv_b:.6g}")

        d_a = 1.0 - inv_a / self.J_alpha
        sigma = self.mu_alpha_Pa * (self.lambda0 - self.lambda0 ** -5) / d_a
        object.__setattr__(self, "sigma_Pa", sigma)
        try:   # L**2 as always (L*L differs in the last bit for some L: recorded runs would not replay)
            mass = 2.0 * self.density_kg_m3 * self.side_length_m ** 2 / 3.0
        except OverflowError:
            mass = math.inf   # refused just below
        object.__setattr__(self, "mass_factor_kg_m", mass)
        # finite inputs can still overflow the derived coefficients (e.g. mu_alpha_Pa = 1e308
        # gives sigma = inf), which would poison every later computation: refuse them here
        try:
            bd_coef = self.breakdown_field_V_m * (H / 1e-3) ** self.breakdown_thickness_exponent
        except OverflowError:
            bd_coef = math.inf
        for name, value, source in (
                ("breakdown field coefficient E_B0·(H / 1 mm)^a", bd_coef,
                 "`breakdown_field_V_m`, `breakdown_thickness_exponent` or `thickness_m`"),
                ("sigma_Pa", sigma, "`mu_alpha_Pa`, `lambda0` or `J_alpha`"),
                ("mass_factor_kg_m", self.mass_factor_kg_m, "`density_kg_m3` or `side_length_m`"),
                ("eta_alpha_Ns_m / thickness_m", eta_a / H + 1.0,  # may be 0: test only finiteness
                 "`eta_alpha_Ns_m` or `thickness_m`"),
                *((f"eta_beta_Ns_m[{i}]", v, "`mu_beta_Pa`, `tau_beta_s` or `thickness_m`")
                  for i, v in enumerate(eta)),
                *((f"tau_beta_s[{i}]", v, "`mu_beta_Pa`, `eta_beta_Ns_m` or `thickness_m`")
                  for i, v in enumerate(tau))):
            if not (math.isfinite(value) and value > 0.0):
                raise ParameterError(f"the derived `{name}` is {value!r}, not a positive finite "
                                     f"number: {source} out of range")

    def _check_rig(self) -> None:
        """Validate the electrical (rig) fields: the breakdown law, warn margin, amplifier."""
        e0 = _as_float("breakdown_field_V_m", self.breakdown_field_V_m)
        _check_positive("breakdown_field_V_m", e0)
        object.__setattr__(self, "breakdown_field_V_m", e0)
        for name in ("breakdown_thickness_exponent", "breakdown_stretch_exponent"):
            v = _as_float(name, getattr(self, name))
            if not math.isfinite(v):
                raise ParameterError(f"`{name}` must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        w = _as_float("breakdown_warn_margin", self.breakdown_warn_margin)
        if not (math.isfinite(w) and 0.0 < w <= 1.0):
            raise ParameterError(f"`breakdown_warn_margin` must lie in (0, 1] (a fraction of the "
                                 f"breakdown field; 0.8 is the usual derating), got {w!r}")
        object.__setattr__(self, "breakdown_warn_margin", w)
        for name, what in (("amplifier_slew_V_s", "a slew-rate limit in V/s"),
                           ("amplifier_current_A", "a current limit in A"),
                           ("leakage_resistance_Ohm", "a leakage resistance in Ω")):
            v = getattr(self, name)
            if v is None:
                continue
            v = _as_float(name, v)
            if not (math.isfinite(v) and v > 0.0):
                raise ParameterError(f"`{name}` must be {what}, positive and finite, or left "
                                     f"out (unlimited / none), got {v!r}")
            object.__setattr__(self, name, v)

    @property
    def amplifier_limited(self) -> bool:
        """True when a slew-rate or current limit of the amplifier is set."""
        return self.amplifier_slew_V_s is not None or self.amplifier_current_A is not None

    # -- construction ------------------------------------------------------------
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names that a parameter file may set."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.init)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "Params":
        """Build from a mapping of field names, rejecting unknown and missing keys."""
        known = cls.field_names()
        for key in values:
            if key not in known:
                hint = difflib.get_close_matches(str(key), known, n=1)
                extra = f"; did you mean `{hint[0]}`?" if hint else ""
                shown = str(key) if str(key).isprintable() else repr(str(key))[1:-1]
                raise ParameterError(
                    f"unknown parameter `{shown}`{extra} (known: {', '.join(known)})")
        required = [f.name for f in dataclasses.fields(cls)
                    if f.init and f.default is dataclasses.MISSING]
        missing = [k for k in required if k not in values]
        if missing:
            raise ParameterError(f"missing parameter(s): {', '.join('`%s`' % m for m in missing)}")
        return cls(**dict(values))

    def replace(self, **changes: Any) -> "Params":
        """A copy with some fields changed (``tau``/``eta`` override each other)."""
        base = self.to_mapping()
        if "tau_beta_s" in changes:
            base.pop("eta_beta_Ns_m", None)
        if "eta_beta_Ns_m" in changes:
            base.pop("tau_beta_s", None)
        if "lambda0" in changes and "xi0" not in changes:
            base.pop("xi0", None)
        base.update(changes)
        return Params.from_mapping(base)

    def to_mapping(self) -> dict[str, Any]:
        """The defining fields (τ kept, η derived), suitable for :meth:`from_mapping`."""
        out: dict[str, Any] = {}
        for name in self.field_names():
            if name == "eta_beta_Ns_m":
                continue
            value = getattr(self, name)
            if value is None:   # an unset optional limit: left out, as in a parameter file
                continue
            out[name] = list(value) if isinstance(value, tuple) else value
        if all(x == self.lambda0 for x in self.xi0):
            out.pop("xi0")
        return out

    def derived(self) -> dict[str, Any]:
        """Derived quantities: dead load σ, mass factor m, η_βi, τ_i, lock stretch."""
        return {
            "sigma_Pa": self.sigma_Pa,
            "mass_factor_kg_m": self.mass_factor_kg_m,
            "eta_alpha_over_H_Pa_s": self.eta_alpha_Ns_m / self.thickness_m,
            "eta_beta_Ns_m": list(self.eta_beta_Ns_m),
            "tau_beta_s": list(self.tau_beta_s),
            "lambda_lock_alpha": lock_stretch(self.J_alpha),
            "capacitance_rest_F": (self.permittivity_F_m * self.side_length_m ** 2
                                   * self.lambda0 ** 4 / self.thickness_m),
        }


def _as_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
                hint = " (text, not a number; YAML reads 1e-3 as text: write 1.0e-3)"
            except ValueError:
                pass
        raise ParameterError(f"`{name}` must be a number, got {value!r}{hint}")
    return float(value)


def _as_triple(name: str, value: Any) -> tuple[float, float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise ParameterError(f"`{name}` must be a list of {N_BRANCHES} numbers, got {value!r}")
    if len(value) != N_BRANCHES:
        raise ParameterError(
            f"`{name}` must have {N_BRANCHES} entries (one per Maxwell branch), got {len(value)}")
    out = tuple(_as_float(f"{name}[{i}]", v) for i, v in enumerate(value))
    for i, v in enumerate(out):
        if not math.isfinite(v):
            raise ParameterError(f"`{name}[{i}]` must be finite, got {v!r}")
    return out  # type: ignore[return-value]


def lock_stretch(J: float) -> float:
    """Stretch λ > 1 at which 2λ² + λ⁻⁴ − 3 = J (the Gent lock of branch α)."""
    lo, hi = 1.0, max(2.0, math.sqrt((J + 3.0) / 2.0) + 1.0)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _alpha_invariant(mid) < J:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


# --- packed parameters for the kernels ---------------------------------------------
# Index map of the flat float64 array the compiled kernel reads. Combined constants are
# formed once here, so every evaluator (numba, pure Python, reference) shares one
# operation order.
P_MASS = 0          # m = 2ρL²/3 (kg/m)
P_ETA_A = 1         # η_α/H (Pa·s)
P_ELEC = 2          # e·ε/H² (F/m³)
P_TWO_MU_A = 3      # 2μ_α (Pa)
P_J_A = 4           # J_α
P_TWO_MU_B = 5      # 2μ_βi (Pa), 3 entries
P_J_B = 8           # J_β
P_TWO_SIGMA = 9     # 2σ (Pa)
P_RATE_B = 10       # 2Hμ_βi/η_βi (1/s), 3 entries
P_MECH_SIZE = 13    # the slots above: the mechanics (what runs recorded before the rig read)
# the rig (dea_twin.electrical): capacitance and the breakdown check
P_CAP = 13          # εL²/H (F): C = P_CAP·λ⁴
P_THICK = 14        # H (m): E = U·λ²/H
P_BD_COEF = 15      # E_B0·(H / 1 mm)^a (V/m): E_B = P_BD_COEF·λ^(b − 2a)
P_BD_EXP = 16       # b − 2a
P_BD_FLOOR = 17     # P_BD_COEF when b − 2a >= 0 (then E_B >= it for λ >= 1), else 0
P_LEAK = 18         # 1/R_leak (S), 0 without leakage: the leakage current U·P_LEAK
P_SIZE = 19


def pack(p: Params) -> np.ndarray:
    """Pack `p` into the flat float64 array read by :func:`rhs` and the kernels."""
    a = np.empty(P_SIZE, dtype=np.float64)
    H = p.thickness_m
    a[P_MASS] = p.mass_factor_kg_m
    a[P_ETA_A] = p.eta_alpha_Ns_m / H
    a[P_ELEC] = p.electrostatic_factor * p.permittivity_F_m / (H * H)
    a[P_TWO_MU_A] = 2.0 * p.mu_alpha_Pa
    a[P_J_A] = p.J_alpha
    a[P_J_B] = p.J_beta
    a[P_TWO_SIGMA] = 2.0 * p.sigma_Pa
    for i in range(N_BRANCHES):
        a[P_TWO_MU_B + i] = 2.0 * p.mu_beta_Pa[i]
        a[P_RATE_B + i] = 2.0 * H * p.mu_beta_Pa[i] / p.eta_beta_Ns_m[i]
    a[P_CAP] = p.permittivity_F_m * p.side_length_m ** 2 / H
    a[P_THICK] = H
    a[P_BD_COEF] = p.breakdown_field_V_m * (H / 1e-3) ** p.breakdown_thickness_exponent
    a[P_BD_EXP] = p.breakdown_stretch_exponent - 2.0 * p.breakdown_thickness_exponent
    a[P_BD_FLOOR] = a[P_BD_COEF] if a[P_BD_EXP] >= 0.0 else 0.0
    a[P_LEAK] = 0.0 if p.leakage_resistance_Ohm is None else 1.0 / p.leakage_resistance_Ohm
    return a


def initial_state(p: Params) -> np.ndarray:
    """The rest state y0 = [λ0, 0, ξ0_1, ξ0_2, ξ0_3]."""
    return np.array([p.lambda0, 0.0, *p.xi0], dtype=np.float64)


def _packed(p: Params | np.ndarray) -> np.ndarray:
    return pack(p) if isinstance(p, Params) else p


def rhs(t: float, y: np.ndarray, u: float, params: Params | np.ndarray) -> np.ndarray:
    """Time derivative dy/dt of the KV-GM model.

    Parameters
    ----------
    t : float
        Time (s). The model is autonomous; `t` is accepted for the usual ODE signature.
    y : array_like, shape (5,)
        State [λ, dλ/dt, ξ_1, ξ_2, ξ_3].
    u : float
        Voltage across the membrane (V).
    params : Params or ndarray
        Parameters, or the array from :func:`pack` (faster in loops).

    Returns
    -------
    ndarray, shape (5,)
        [dλ/dt, d²λ/dt², dξ_1/dt, dξ_2/dt, dξ_3/dt]. Values past a Gent lock are
        meaningless; use :func:`gent_denominators` to check.
    """
    P = _packed(params)
    out = _kernel_rhs5()(float(y[0]), float(y[1]), float(y[2]), float(y[3]), float(y[4]),
                         float(u), P)
    return np.array(out[:5], dtype=np.float64)


@functools.cache
def _kernel_rhs5():
    """The kernel's right-hand side, imported on first use (it loads numba) and then looked
    up once: an import statement in every call costs a fifth of a reference solve."""
    from .kernel import rhs5
    return rhs5


def gent_denominators(y: np.ndarray, params: Params | np.ndarray) -> np.ndarray:
    """The four Gent denominators [D_α, D_β1, D_β2, D_β3]; the model holds while all > 0.

    The kernel's operations in its order, so the smallest is its monitor bit for bit.
    """
    P = _packed(params)
    lam = float(y[0])
    il = 1.0 / lam
    l2 = lam * lam
    il2 = il * il
    lm4 = il2 * il2
    out = [1.0 - (2.0 * l2 + lm4 - 3.0) * (1.0 / P[P_J_A])]
    i_jb = 1.0 / P[P_J_B]
    for i in range(N_BRANCHES):
        x = float(y[2 + i])
        ix = 1.0 / x
        ix2 = ix * ix
        x2 = x * x
        x4 = x2 * x2
        out.append(1.0 - (2.0 * l2 * ix2 + lm4 * x4 - 3.0) * i_jb)
    return np.array(out)


def stresses(y: np.ndarray, u: float, params: Params | np.ndarray) -> np.ndarray:
    """Nominal stresses (Pa): [electrostatic e·ε(U/H)²λ³, branch 1, branch 2, branch 3].

    The branch stress is the term 2μ_βi(λξ_i⁻² − λ⁻⁵ξ_i⁴)/D_βi of the balance of forces.
    """
    P = _packed(params)
    lam = float(y[0])
    u = float(u)
    out = [P[P_ELEC] * u * u * lam * lam * lam]
    il = 1.0 / lam
    l2 = lam * lam
    il2 = il * il
    lm4 = il2 * il2
    lm5 = lm4 * il
    i_jb = 1.0 / P[P_J_B]
    for i in range(N_BRANCHES):
        x = float(y[2 + i])
        ix = 1.0 / x
        ix2 = ix * ix
        x2 = x * x
        x4 = x2 * x2
        d = 1.0 - (2.0 * l2 * ix2 + lm4 * x4 - 3.0) * i_jb
        out.append(P[P_TWO_MU_B + i] * (lam * ix2 - lm5 * x4) * (1.0 / d))
    return np.array(out)


def jacobian(y: np.ndarray, u: float, params: Params | np.ndarray) -> np.ndarray:
    """Analytic Jacobian ∂f/∂y of :func:`rhs`, shape (5, 5)."""
    P = _packed(params)
    lam, _, *xis = (float(v) for v in y)
    u = float(u)
    m = P[P_MASS]
    J = np.zeros((5, 5))
    J[0, 1] = 1.0
    # Kelvin–Voigt spring g(λ) = 2μ_α (λ − λ⁻⁵)/D_α, D_α = 1 − (2λ² + λ⁻⁴ − 3)/J_α.
    Ja = P[P_J_A]
    d_a = 1.0 - (2.0 * lam ** 2 + lam ** -4 - 3.0) / Ja
    dd_a = -(4.0 * lam - 4.0 * lam ** -5) / Ja
    num_a = lam - lam ** -5
    dg_a = P[P_TWO_MU_A] * ((1.0 + 5.0 * lam ** -6) * d_a - num_a * dd_a) / d_a ** 2
    dacc_dlam = 3.0 * P[P_ELEC] * u * u * lam ** 2 - dg_a
    Jb = P[P_J_B]
    for i, x in enumerate(xis):
        d = 1.0 - (2.0 * lam ** 2 * x ** -2 + lam ** -4 * x ** 4 - 3.0) / Jb
        dd_dl = -(4.0 * lam * x ** -2 - 4.0 * lam ** -5 * x ** 4) / Jb
        dd_dx = -(-4.0 * lam ** 2 * x ** -3 + 4.0 * lam ** -4 * x ** 3) / Jb
        # branch stress s = 2μ (λξ⁻² − λ⁻⁵ξ⁴)/D
        n_s = lam * x ** -2 - lam ** -5 * x ** 4
        dn_s_dl = x ** -2 + 5.0 * lam ** -6 * x ** 4
        dn_s_dx = -2.0 * lam * x ** -3 - 4.0 * lam ** -5 * x ** 3
        two_mu = P[P_TWO_MU_B + i]
        ds_dl = two_mu * (dn_s_dl * d - n_s * dd_dl) / d ** 2
        ds_dx = two_mu * (dn_s_dx * d - n_s * dd_dx) / d ** 2
        dacc_dlam -= ds_dl
        J[1, 2 + i] = -ds_dx / m
        # flow rule r = c (λ²ξ⁻³ − λ⁻⁴ξ³)/D
        n_r = lam ** 2 * x ** -3 - lam ** -4 * x ** 3
        dn_r_dl = 2.0 * lam * x ** -3 + 4.0 * lam ** -5 * x ** 3
        dn_r_dx = -3.0 * lam ** 2 * x ** -4 - 3.0 * lam ** -4 * x ** 2
        c = P[P_RATE_B + i]
        J[2 + i, 0] = c * (dn_r_dl * d - n_r * dd_dl) / d ** 2
        J[2 + i, 2 + i] = c * (dn_r_dx * d - n_r * dd_dx) / d ** 2
    J[1, 0] = dacc_dlam / m
    J[1, 1] = -P[P_ETA_A] / m
    return J


def static_residual(lam: float, u: float, params: Params | np.ndarray) -> float:
    """Relaxed (ξ = λ) force balance at stretch `lam` and voltage `u` (Pa); zero at equilibrium."""
    P = _packed(params)
    d_a = 1.0 - (2.0 * lam ** 2 + lam ** -4 - 3.0) / P[P_J_A]
    return (P[P_ELEC] * u * u * lam ** 3
            - P[P_TWO_MU_A] * (lam - lam ** -5) / d_a + P[P_TWO_SIGMA])


def relaxed_equilibrium(u: float, params: Params | np.ndarray, *, frozen_xi: float | None = None
                        ) -> float:
    """Equilibrium stretch at constant voltage `u` (V), on the branch through λ0.

    With ``frozen_xi=None`` the Maxwell branches are relaxed (ξ = λ, no branch
    stress); with ``frozen_xi=x`` they are held at ξ_i = x (the instantaneous,
    glassy response). The root is continued from U = 0 in voltage steps that
    adapt to how far it moves (50 V where it moves fast), so it stays on the
    physical branch, and any `u` costs O(log u) steps. Past a pull-in limit point
    it is the snapped-through root. Returns ``nan`` when no root is left below
    the Gent lock at `u`.
    """
    from scipy.optimize import brentq
    P = _packed(params)
    lam_lock = lock_stretch(P[P_J_A])

    def resid(lam: float, v: float) -> float:
        r = static_residual(lam, v, P)
        if frozen_xi is not None:
            y = np.array([lam, 0.0, frozen_xi, frozen_xi, frozen_xi])
            r -= float(np.sum(stresses(y, 0.0, P)[1:]))
        return r

    def first_root_above(lam_start: float, v: float) -> float:
        # resid > 0 below the stable root and < 0 above it; scan right, then bisect
        a = lam_start
        if resid(a, v) <= 0.0:
            return a
        step = 1e-4 * a
        while True:
            b = min(a + step, hi_cap)
            fb = resid(b, v)
            if fb <= 0.0:
                return brentq(resid, a, b, args=(v,), xtol=1e-14, rtol=1e-15, maxiter=200)
            if b >= hi_cap:
                return float("nan")
            a = b
            step *= 1.5

    hi_cap = lam_lock * (1.0 - 1e-12)
    lam = first_root_above(1.0 + 1e-12, 0.0)
    target = abs(float(u))          # the residual depends on U² only
    if not (math.isfinite(lam) and math.isfinite(float(P[P_ELEC]) * target * target)):
        return float("nan")         # no rest state, or an infinite pressure
    # Continue in voltage so the root stays on the branch through the U = 0 rest state. The
    # residual grows with U² at every stretch, so the root only moves right, and each scan
    # takes the first root right of the last one (past a limit point, the snapped-through
    # root). The scan is fine near its start and coarser far from it, so the step is kept
    # where the root moves little: where it moves little (toward the lock) the step doubles,
    # where it moves far (near a limit point) it halves back to the finest step. Thousands
    # of volts cost tens of steps, and any voltage O(log U) of them, not U / 50 V.
    v, h = 0.0, _CONTINUATION_STEP_V
    while v < target:
        w = min(target, v + h)
        nxt = first_root_above(lam * (1.0 - 1e-9), w)
        moved = (nxt - lam) / lam if math.isfinite(nxt) else math.inf
        if moved > _CONTINUATION_MAX_MOVE and h > _CONTINUATION_STEP_V:
            h = max(_CONTINUATION_STEP_V, 0.5 * h)   # retry closer, from the same root
            continue
        if not math.isfinite(nxt):
            return float("nan")
        lam, v = nxt, w
        if moved < _CONTINUATION_GROW_BELOW:
            h *= 2.0
    return float(lam)


# voltage continuation of `relaxed_equilibrium`: finest step (V); relative moves of the root
# above which a coarser step is retried finer, and below which the step doubles
_CONTINUATION_STEP_V = 50.0
_CONTINUATION_MAX_MOVE = 0.02
_CONTINUATION_GROW_BELOW = 0.0025
