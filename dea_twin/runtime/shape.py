"""A single twin or a bank of N named actuators: everything that differs, in one place.

ROS-free. The node holds one of these (:func:`shape_for` of its ``actuators``
parameter) and asks it instead of branching: which counters a command input keeps,
how an applied-input row is laid out, which integrator runs, which topic a command
came in on, how the diagnostics name the engine and judge the command input.
Interfaces: ``msgs_doc/node.md`` (single twin) and ``msgs_doc/bank.md`` (bank).
"""
from __future__ import annotations

from typing import Sequence

from . import diagnostics as diag
from .layout import applied_dims, bank_applied_dims

__all__ = ["Single", "Bank", "SINGLE", "shape_for"]


class Single:
    """The single twin: one unnamed actuator on ``voltage_cmd``."""

    bank = False
    names: tuple[str, ...] = ()
    n = 1
    #: command-input counters (``/diagnostics``)
    counters = diag.COUNTERS
    #: values per ``~/applied_input`` row: step, voltage_V, cause
    applied_width = 3
    #: the name of the engine's diagnostic status after ``<node>: ``
    engine_status = "integrator"

    def applied_row(self, step: int, actuator: int, voltage_V: float, cause: float) -> list[float]:
        return [float(step), voltage_V, cause]

    def applied_dims(self, rows: int):
        return applied_dims(rows)

    def integrator(self, params: Sequence, dt_s: float):
        """The integrator (its kernels are warmed by :func:`dea_twin.jitcache.warm_up`)."""
        from ..integrate import FixedStepDP5
        return FixedStepDP5(params[0], dt_s)

    def command_role(self, i: int) -> str:
        """The topic role (key of the node's topics) that actuator `i`'s voltage commands use."""
        return "voltage_cmd"

    def who(self, i: int | None) -> str:
        """How a reply names actuator `i` (None: the whole twin)."""
        return ""

    def configured_intro(self) -> str:
        return "configured: "

    def command_status_slice(self, fqn: str, hw: str, lo: int, hi: int, *, stats, info, totals,
                             period, voltage_limit_V: float, allow_negative: bool) -> list:
        """The command statuses of actuators `lo` to `hi` (the single twin: its one)."""
        return [diag.command_status(f"{fqn}: command input", hw, stats=stats, info=info,
                                    totals=totals[0], period=period[0],
                                    voltage_limit_V=voltage_limit_V,
                                    allow_negative=allow_negative)]


class Bank(Single):
    """A bank: actuators named in order, ``commands`` and ``<name>/voltage_cmd`` each."""

    bank = True
    counters = diag.BANK_COUNTERS
    applied_width = 4
    engine_status = "engine"

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self.n = len(self.names)

    def applied_row(self, step: int, actuator: int, voltage_V: float, cause: float) -> list[float]:
        return [float(step), float(actuator), voltage_V, cause]

    def applied_dims(self, rows: int):
        return bank_applied_dims(rows)

    def integrator(self, params: Sequence, dt_s: float):
        from ..bank.integrator import BankIntegrator
        return BankIntegrator(list(params), dt_s)

    def command_role(self, i: int) -> str:
        return f"{self.names[i]}/voltage_cmd"

    def who(self, i: int | None) -> str:
        return f"actuator `{self.names[i]}`: " if i is not None else ""

    def configured_intro(self) -> str:
        return f"configured a bank of {self.n} actuators ({', '.join(self.names)}): "

    def command_status_slice(self, fqn: str, hw: str, lo: int, hi: int, *, stats, info, totals,
                             period, voltage_limit_V: float, allow_negative: bool) -> list:
        names = self.names[lo:hi]
        return diag.actuator_statuses([f"{fqn}: {name}" for name in names],
                                      [f"{hw}/{name}" for name in names], stats.actuators[lo:hi],
                                      info=info, totals=totals[lo:hi], period=period[lo:hi],
                                      voltage_limit_V=voltage_limit_V)


SINGLE = Single()


def shape_for(names: Sequence[str] | None) -> Single:
    """:data:`SINGLE` for no names, else a :class:`Bank` of them."""
    return Bank(names) if names else SINGLE

