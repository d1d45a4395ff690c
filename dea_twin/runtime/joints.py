"""``joint_commands`` and ``joint_states``: the twin as ros2_control hardware, ROS-free rules.

ros2_control's topic-based hardware interface (``JointStateTopicSystem``) sends
``sensor_msgs/JointState`` commands whose names are the URDF joints and whose
``effort`` holds the command of each joint with an ``effort`` command interface, and
reads back ``sensor_msgs/JointState`` states. The twin's joints are its actuators
(a single twin has one, named by the ``joint_name`` parameter); the effort command
is the voltage (V). :func:`match_command` decides what one command message does;
:class:`JointInput` counts what each message did (each known entry is then judged like
any other voltage command) and :func:`joint_commands_status` reports the counts.

``joint_states`` (one entry per actuator): position = stretch λ, velocity = dλ/dt,
effort = the voltage held from that step on (V).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

from . import diagnostics as diag
from .commands import Counters

__all__ = ["JointCommand", "joint_names_for", "match_command", "JOINT_COUNTERS",
           "joint_commands_status", "JointInput"]

#: Counters of the ``joint_commands`` topic (per message, or per name for ``unknown_names``).
JOINT_COUNTERS = ("messages", "applied", "refused", "unknown_names")


def joint_names_for(actuators: Sequence[str], joint_name: str) -> tuple[str, ...]:
    """The joints of ``joint_states`` / ``joint_commands``: a bank's actuators, or the one
    joint of a single twin (`joint_name`)."""
    return tuple(actuators) if actuators else (joint_name,)


@dataclass(frozen=True)
class JointCommand:
    """What one ``joint_commands`` message asks for.

    Attributes
    ----------
    targets : tuple of (int, float)
        (joint index, voltage V) for each known name, in message order; the other
        joints keep their held voltage.
    unknown : tuple of str
        Names that are none of the twin's joints (refused; the rest still applies).
    refused : str or None
        Why the whole message is refused (then `targets` is empty).
    """

    targets: tuple[tuple[int, float], ...] = ()
    unknown: tuple[str, ...] = ()
    refused: str | None = None


def match_command(names: Sequence[str], efforts: Sequence[float],
                  joints: Sequence[str], *, positions: int = 0,
                  velocities: int = 0) -> JointCommand:
    """Match a command message (`names`, `efforts`) to the twin's `joints`.

    A message whose ``effort`` does not hold one value per name, or that names a joint
    twice, is refused whole (which value is whose is unknown). `positions` and
    `velocities` (the lengths of those arrays) only make the refusal say where the
    voltages belong. Names in any order and any subset are fine.
    """
    names = [str(n) for n in names]
    if len(efforts) != len(names):
        where = ""
        if not efforts and (positions or velocities):
            where = ("; the voltages go in `effort` (command interface `effort`), "
                     "position and velocity commands are not taken")
        return JointCommand(refused=f"`effort` has {len(efforts)} value(s) for {len(names)} "
                                    f"name(s){where}")
    seen: set[str] = set()
    for n in names:
        if n in seen:
            return JointCommand(refused=f"joint `{n}` is named twice")
        seen.add(n)
    index = {j: i for i, j in enumerate(joints)}
    targets = tuple((index[n], float(v)) for n, v in zip(names, efforts) if n in index)
    unknown = tuple(n for n in names if n not in index)
    return JointCommand(targets, unknown)


def joint_commands_status(name: str, hardware_id: str, *, joints: Sequence[str],
                          totals: Mapping[str, int], period: Mapping[str, int],
                          last_unknown: Sequence[str] = (), last_refusal: str = "") -> diag.Status:
    """The ``<node>: joint_commands`` status: WARN when a message or a name was refused
    in the last period, OK otherwise (the verdicts on the voltages themselves are in each
    actuator's own status)."""
    values: dict = {"joints": ", ".join(joints)}
    for key in JOINT_COUNTERS:
        values[key] = totals.get(key, 0)
        values[key + "_period"] = period.get(key, 0)
    values["last_unknown_names"] = ", ".join(last_unknown)
    values["last_refusal"] = last_refusal
    if period.get("refused", 0):
        level, msg = diag.WARN, f"refused {period['refused']} message(s): {last_refusal}"
    elif period.get("unknown_names", 0):
        level, msg = diag.WARN, (f"refused {period['unknown_names']} unknown joint name(s) "
                                 f"({', '.join(last_unknown)}); joints are {', '.join(joints)}")
    else:
        level, msg = diag.OK, "ok"
    return diag.Status(level, name, msg, hardware_id,
                       tuple((k, diag.fmt(v)) for k, v in values.items()))


class JointInput:
    """The ``joint_commands`` topic of a twin whose joints are `joints`: counts and last refusals."""

    def __init__(self, joints: Sequence[str] = ()) -> None:
        self.joints = tuple(joints)
        self.reset()

    def reset(self) -> None:
        self.counters = Counters(JOINT_COUNTERS)
        self.last_unknown: tuple[str, ...] = ()
        self.last_refusal = ""

    def take(self, cmd: JointCommand) -> tuple[tuple[int, float], ...]:
        """Count one message's :class:`JointCommand`; returns the (joint, voltage) to judge."""
        c = self.counters
        c.add("messages")
        if cmd.refused is not None:
            self.last_refusal = cmd.refused
            c.add("refused")
            return ()
        if cmd.unknown:
            self.last_unknown = cmd.unknown
            c.add("unknown_names", n=len(cmd.unknown))
        if cmd.targets:
            c.add("applied")
        return cmd.targets

    def status(self, name: str, hardware_id: str) -> diag.Status:
        """:func:`joint_commands_status` of the period that ends now."""
        totals, period = self.counters.take_period()
        return joint_commands_status(name, hardware_id, joints=self.joints, totals=totals[0],
                                     period=period[0], last_unknown=self.last_unknown,
                                     last_refusal=self.last_refusal)
