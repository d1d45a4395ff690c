"""What the engine integrates, behind one interface: the single twin or a bank.

:class:`SinglePlant` wraps a :class:`~dea_twin.integrate.FixedStepDP5` (one actuator; a failed
step freezes the whole engine), :class:`BankPlant` a
:class:`~dea_twin.bank.integrator.BankIntegrator` (a failure freezes one actuator). The engine
calls the same methods on either: advance, reset, the rows of a state message, the monitors, the
voltages the membranes get behind their amplifiers.
"""
from __future__ import annotations

import numpy as np

from ..electrical import amplifier_step
from ..integrate import FixedStepDP5

__all__ = ["SinglePlant", "BankPlant", "plant_of"]


class SinglePlant:
    """A :class:`FixedStepDP5` behind the bank interface: one actuator, the single twin.

    A failure of its step freezes the whole engine (k stands still), as the single
    twin always did.
    """

    freezes_all = True

    def __init__(self, integ: FixedStepDP5) -> None:
        self.integ = integ
        self.params = (integ.params,)
        self.n = 1

    @property
    def k(self) -> int:
        return self.integ.k

    def advance(self, u: np.ndarray, n: int) -> dict:
        res = self.integ.advance_held(float(u[0]), n)
        return {} if res.failure is None else {0: res.failure}

    def reset(self, i: int | None = None, *, k0: int) -> None:
        self.integ.reset(k0=k0)
        self.integ.monitor_reset()

    def rows(self) -> tuple[list, list]:
        return [self.integ.y.tolist()], [self.integ.f.tolist()]

    def stretches(self) -> list:
        return [float(self.integ.y[0])]

    def monitors(self) -> tuple[np.ndarray, np.ndarray]:
        """(min Gent denominator, max error estimate) per actuator since the last call."""
        out = (np.array([self.integ.min_gent_denominator]),
               np.array([self.integ.max_error_estimate]))
        self.integ.monitor_reset()
        return out

    def freeze(self, i: int) -> None:   # the engine freezes itself
        pass

    def applied(self, u: np.ndarray) -> list:
        """The voltage each membrane gets over the next step: behind the amplifier what it
        makes of the held command from the current state (what the kernel applies next),
        else the held command."""
        if not self.integ.amplifier_limited:
            return [float(u[0])]
        ig = self.integ
        return [amplifier_step(ig.u_applied, float(u[0]), float(ig.y[0]), ig.dt_s, ig.params)[0]]

    def amplifier_counts(self) -> tuple[list, list]:
        """Steps spent slew- and current-limited per actuator since its reset."""
        return [self.integ.slew_limited_steps], [self.integ.current_limited_steps]


class BankPlant:
    """A :class:`~dea_twin.bank.integrator.BankIntegrator`: a failure freezes one actuator."""

    freezes_all = False

    def __init__(self, bank) -> None:
        self.bank = bank
        self.params = tuple(bank.params)
        self.n = bank.n_actuators

    @property
    def k(self) -> int:
        return self.bank.k

    def advance(self, u: np.ndarray, n: int) -> dict:
        return self.bank.advance_held(u, n).failures

    def reset(self, i: int | None = None, *, k0: int) -> None:
        if i is None:
            self.bank.reset(k0=k0)
        else:
            self.bank.reset(i)

    def rows(self) -> tuple[np.ndarray, np.ndarray]:
        return self.bank.y, self.bank.f          # (N, 5) copies

    def stretches(self) -> np.ndarray:
        return self.bank.y[:, 0].copy()

    def monitors(self) -> tuple[np.ndarray, np.ndarray]:
        out = (self.bank.min_gent_denominator, self.bank.max_error_estimate)
        self.bank.monitor_reset()
        return out

    def freeze(self, i: int) -> None:
        self.bank.freeze(i)

    def applied(self, u: np.ndarray) -> np.ndarray:
        """The voltage each membrane gets over the next step (behind its amplifier, if
        limited): a new array, the held commands' own where no amplifier limits them."""
        amp = self.bank.amplifier
        if amp is None:
            return u.copy()
        return amp.applied(self.bank.y[:, 0], u)

    def amplifier_counts(self) -> tuple[list, list]:
        amp = self.bank.amplifier
        if amp is None:
            return [0] * self.n, [0] * self.n
        return amp.slew_limited_steps.tolist(), amp.current_limited_steps.tolist()


def plant_of(integrator) -> "SinglePlant | BankPlant":
    """The plant of `integrator`: a FixedStepDP5 is the single twin, anything else a bank."""
    return SinglePlant(integrator) if isinstance(integrator, FixedStepDP5) else BankPlant(integrator)
