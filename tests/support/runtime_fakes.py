"""Stand-ins for the engine and the node's parameters in tests of the ROS-free rules of the
node (:mod:`dea_twin.runtime`)."""
from __future__ import annotations

import dataclasses
import typing

from dea_twin.runtime.stats import ActuatorStats, EngineStats
from dea_twin.runtime.parameters import PARAMETERS

__all__ = ["FakeEngine", "healthy_stats", "healthy_actuator", "parameter_values"]

#: Fields that make a figure look unhealthy when zero.
_HEALTHY = {"gent_min_denominator": 1.0, "gent_min_denominator_run": 1.0,
            "real_time_factor": 1.0, "sim_over_wall_run": 1.0}


def _filled(cls, kw: dict):
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
            continue
        t = hints[f.name]
        values[f.name] = (None if type(None) in typing.get_args(t) else
                          _HEALTHY.get(f.name, t()))
    values.update(kw)
    return cls(**values)


def healthy_stats(**kw) -> EngineStats:
    """An :class:`EngineStats` of a twin that runs fine (zeros, no fault) but for `kw`."""
    return _filled(EngineStats, kw)


def healthy_actuator(**kw) -> ActuatorStats:
    """An :class:`ActuatorStats` of an actuator that runs fine but for `kw`."""
    return _filled(ActuatorStats, kw)


class FakeEngine:
    """What :class:`~dea_twin.runtime.commands.CommandInput` asks of the engine.

    `accept` False makes every submit fail (a full queue); :attr:`submitted` keeps
    (value_V, recv_mono_ns, actuator) of each accepted one (a batch's in its order).
    """

    def __init__(self, running: bool = True, accept: bool = True) -> None:
        self.running = running
        self.accept = accept
        self.submitted: list[tuple[float, int, int]] = []

    def submit(self, value_V: float, recv_mono_ns: int, i: int = 0) -> bool:
        if self.accept:
            self.submitted.append((value_V, recv_mono_ns, i))
        return self.accept

    def submit_many(self, values_V, recv_mono_ns: int, actuators) -> bool:
        """All of `values_V` (for `actuators`, in order) or, refused, none of them."""
        if self.accept:
            self.submitted += [(float(v), recv_mono_ns, int(i))
                               for v, i in zip(values_V, actuators)]
        return self.accept


def parameter_values(**kw) -> typing.Callable[[str], typing.Any]:
    """``value_of(name)`` of a node whose parameters are the defaults but for `kw`."""
    values = {p.name: p.default for p in PARAMETERS}
    unknown = set(kw) - set(values)
    assert not unknown, f"not node parameters: {sorted(unknown)}"
    values.update(kw)
    return values.__getitem__
